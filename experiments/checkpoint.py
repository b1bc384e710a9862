"""Orbax checkpoints of a `gphys_jax.train.TrainState`: save every N steps, keep the last k, resume.

Saves are Orbax's own atomic writes (a temporary directory renamed when complete), so a run killed
mid-save leaves the previous checkpoint intact. A checkpoint is the pytree
`{'step', 'params' (flax variables), 'opt_state', 'rng'}`; the static model config lives in the
workdir's config.json. Restoring into a state of another config raises `CheckpointMismatch` naming
the parameters whose shapes differ.
"""
from __future__ import annotations

import os
from typing import Optional

import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp

from gphys_jax.train import TrainState

__all__ = ["Checkpointer", "CheckpointMismatch", "restore_latest", "run_dirs", "run_config", "has_checkpoint",
           "BEST"]


class CheckpointMismatch(ValueError):
    """The checkpoint on disk does not fit the configured model."""


def _tree(state: TrainState) -> dict:
    return {"step": state.step, "params": state.params.variables, "opt_state": state.opt_state,
            "rng": state.rng}


def _path_str(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", getattr(k, "name", k)))) for k in path)


def _shapes(tree) -> dict:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {_path_str(p): tuple(getattr(v, "shape", np.shape(v))) for p, v in flat}


class Checkpointer:
    """Thin wrapper over `ocp.CheckpointManager` (synchronous saves: simple and kill-safe)."""

    def __init__(self, directory: str, save_every: int = 100, keep: int = 3):
        self.directory = os.path.abspath(directory)
        self.save_every = int(save_every)
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=max(1, self.save_every),
                                                 create=True, enable_async_checkpointing=False),
            item_handlers=ocp.StandardCheckpointHandler())

    def latest_step(self) -> Optional[int]:
        return self.manager.latest_step()

    def maybe_save(self, state: TrainState, force: bool = False) -> bool:
        step = int(state.step)
        if not force and (self.save_every <= 0 or step % self.save_every):
            return False
        if step in self.manager.all_steps():
            return False
        self.manager.save(step, args=ocp.args.StandardSave(_tree(state)), force=True)
        self.manager.wait_until_finished()
        return True

    def check_compatible(self, template: TrainState, step: int) -> None:
        """Raise CheckpointMismatch listing parameter paths whose shapes differ (or are missing)."""
        meta = self.manager.item_metadata(step)
        meta = getattr(meta, "tree", meta)
        try:
            have = _shapes(meta["params"])
        except (KeyError, TypeError):
            have = {}
        want = _shapes(template.params.variables)
        diffs = []
        for k in sorted(set(have) | set(want)):
            a, b = have.get(k), want.get(k)
            if a != b:
                diffs.append(f"{k}: checkpoint {a if a is not None else 'missing'} vs config "
                             f"{b if b is not None else 'missing'}")
        if diffs:
            more = f" (and {len(diffs) - 8} more)" if len(diffs) > 8 else ""
            raise CheckpointMismatch(
                f"checkpoint {self.directory}/{step} was written by another model config; "
                f"{len(diffs)} parameter shapes differ: " + "; ".join(diffs[:8]) + more)

    def restore(self, template: TrainState, step: Optional[int] = None) -> Optional[TrainState]:
        """Restore the latest (or given) step into `template`'s structure; None if there is none."""
        if step is not None:
            candidates = [step]
        else:  # newest first; an unreadable (corrupted) step falls back to the one before it
            candidates = sorted(self.manager.all_steps(), reverse=True)
        if not candidates:
            return None
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _tree(template))
        for i, s in enumerate(candidates):
            try:
                self.check_compatible(template, s)
                tree = self.manager.restore(s, args=ocp.args.StandardRestore(abstract))
            except CheckpointMismatch:
                raise
            except Exception as e:  # noqa: BLE001 (tensorstore/orbax raise many types for bad files)
                if i + 1 >= len(candidates):
                    raise CheckpointMismatch(f"checkpoint {self.directory}/{s} is unreadable and no earlier "
                                             f"one exists: {str(e).splitlines()[0][:200]}") from None
                warnings.warn(f"checkpoint {self.directory}/{s} is unreadable ({str(e).splitlines()[0][:120]}); "
                              f"falling back to step {candidates[i + 1]}")
                continue
            return TrainState(tree["step"], template.params.replace(variables=tree["params"]), tree["opt_state"],
                              tree["rng"])

    def close(self) -> None:
        self.manager.close()


def restore_latest(directory: str, template: TrainState) -> Optional[TrainState]:
    """The newest readable checkpoint in `directory` restored into `template`'s structure, or None.

    For evaluation and control (a fresh process reading a finished run): `template` may be abstract
    (`jax.eval_shape(create_train_state ...)`), which skips a real initialisation. Same checks as
    `Checkpointer.restore`: CheckpointMismatch for another model config, fall back past a corrupted
    newest step with a warning. A missing `directory` gives None and is not created.
    """
    if not os.path.isdir(directory):
        return None
    ckpt = Checkpointer(directory, 0, 1)
    try:
        return ckpt.restore(template)
    finally:
        ckpt.close()


BEST = "best"   # WORKDIR/best: the validation-selected checkpoint (`experiments.train`, `eval.select`)


def has_checkpoint(directory: str) -> bool:
    """Whether `directory` holds at least one Orbax step (a folder named by an integer)."""
    return os.path.isdir(directory) and any(d.isdigit() for d in os.listdir(directory))


def run_dirs(path: str) -> tuple[str, str]:
    """(workdir, Orbax directory) of a finished experiments.train run given as its workdir (holding
    config.json and checkpoints/) or as one of its checkpoint folders. For the `--checkpoint` flags of
    experiments.evaluate and experiments.control: a workdir gives its validation-selected checkpoint
    (WORKDIR/best) where training kept one, else its latest (WORKDIR/checkpoints); a folder given
    directly is used as it is. An `envs.cli.ConfigError` if `path` is no folder."""
    from envs.cli import ConfigError
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise ConfigError(f"no checkpoint directory at {path}")
    if os.path.isdir(os.path.join(path, "checkpoints")) or os.path.isfile(os.path.join(path, "config.json")):
        best = os.path.join(path, BEST)
        return path, best if has_checkpoint(best) else os.path.join(path, "checkpoints")
    return os.path.dirname(path), path


def run_config(workdir: str):
    """The ConfigDict a training run saved as WORKDIR/config.json (JSON lists back to tuples), or None
    when the workdir has none. `workdir` may also be its checkpoints/ folder (`run_dirs`)."""
    import json

    import ml_collections
    path = os.path.join(run_dirs(workdir)[0], "config.json")
    if not os.path.isfile(path):
        return None

    def tup(x):
        if isinstance(x, dict):
            return {k: tup(v) for k, v in x.items()}
        return tuple(tup(v) for v in x) if isinstance(x, list) else x
    with open(path) as f:
        return ml_collections.ConfigDict(tup(json.load(f)))
