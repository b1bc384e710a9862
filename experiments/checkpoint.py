"""Orbax checkpoints of a `gphys_jax.train.TrainState`: save every N steps, keep the last k, resume.

Saves are Orbax's own atomic writes (a temporary directory renamed when complete), so a run killed
mid-save leaves the previous checkpoint intact. A checkpoint is the pytree
`{'step', 'params' (flax variables), 'opt_state', 'rng'}`; the static model config lives in the
workdir's config.json. Restoring into a state of another config raises `CheckpointMismatch` naming
the parameters whose shapes differ.

A run moves between machines as parts of bounded size (the GPU machines return files of at most
16 MiB), `export_parts` / `import_parts`:

    python -m experiments.checkpoint export RUN_WORKDIR DEST [--part-mib 16] [--eval-only]
    python -m experiments.checkpoint import DEST RUN_WORKDIR

The export holds the run's small files (config.json, selection.json, metrics.jsonl, final_metrics.json),
its latest Orbax step and its validation-selected one, as one gzipped tar split into `NAME.partNNN`
files and `NAME.parts.json` (sizes and sha256 of every part); import checks every part before it writes
anything, so a missing or damaged part is an error and the run folder is left as it was. Training
resumes from the imported run's latest step. The selected step is only ever read for its parameters, so
it travels with its optimizer state zeroed, which compresses to nothing (with Adam, a third of a step).

`--eval-only` exports the selected step alone (the latest where none was kept), in the same form: the
imported run evaluates and plans like the original (the same parameters); it holds `EVAL_ONLY` and
training refuses to resume it, as its Adam moments are gone.
"""
from __future__ import annotations

import os
from typing import Optional

import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp

from gphys_jax.train import TrainState

_RUN_FILES = ("config.json", "selection.json", "metrics.jsonl", "final_metrics.json")
EVAL_ONLY = "eval_only.json"   # in an imported run: exported without its optimizer state

__all__ = ["Checkpointer", "CheckpointMismatch", "restore_latest", "run_dirs", "run_config", "has_checkpoint",
           "BEST", "EVAL_ONLY", "export_parts", "import_parts", "main"]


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


def restore_run(path: str, template: TrainState, misfit: str, name: str = "") -> TrainState:
    """The checkpoint run `path` selected (`run_dirs`: WORKDIR/best, else its latest; a checkpoint folder as
    it is) restored into `template`'s structure (`restore_latest`). A one-line `envs.cli.ConfigError`,
    prefixed by `name` (what asked for it) where given, when the folder holds no checkpoint or one that does
    not fit `misfit` (what the template is, for the message)."""
    from envs.cli import ConfigError
    _, d = run_dirs(path)
    pre = f"{name}: " if name else ""
    try:
        got = restore_latest(d, template)
    except CheckpointMismatch as e:
        raise ConfigError(f"{pre}checkpoint in {d} does not fit {misfit}: {str(e).splitlines()[0][:300]}") from None
    if got is None:
        raise ConfigError(f"{pre}no checkpoint in {d}")
    return got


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


def _latest_step_dir(directory: str) -> Optional[str]:
    steps = sorted(int(d) for d in os.listdir(directory) if d.isdigit()) if os.path.isdir(directory) else []
    return os.path.join(directory, str(steps[-1])) if steps else None


def _zero_opt_copy(workdir: str, step_dir: str, dest: str) -> str:
    """The checkpoint `step_dir` of run `workdir` saved again under `dest` (same step) with every optimizer
    state leaf zeroed; returns the new step folder. The template comes from the run's config.json."""
    from experiments.train import build_model_config, build_train_config
    from gphys_jax.train import create_train_state
    cfg = run_config(workdir)
    mcfg, tcfg = build_model_config(cfg), build_train_config(cfg)
    template = jax.eval_shape(lambda: create_train_state(mcfg, tcfg, int(cfg.seed)))
    src = Checkpointer(os.path.dirname(step_dir), 0, 1)
    try:
        state = src.restore(template, step=int(os.path.basename(step_dir)))
    finally:
        src.close()
    state = state.replace(opt_state=jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), state.opt_state))
    out = Checkpointer(dest, 0, 1)
    try:
        out.maybe_save(state, force=True)
    finally:
        out.close()
    return os.path.join(dest, os.path.basename(step_dir))


def export_parts(workdir: str, dest: str, part_mib: float = 16.0, name: str | None = None,
                 eval_only: bool = False) -> list[str]:
    """Write run `workdir` (its small files, latest checkpoint and validation-selected one, the latter with its
    optimizer state zeroed) to `dest` as gzipped tar parts of at most `part_mib` MiB plus a NAME.parts.json
    manifest; returns the paths written. `eval_only`: the validation-selected step alone (else the latest)
    and an EVAL_ONLY marker (see the module docstring)."""
    import hashlib
    import io
    import json
    import tarfile
    import tempfile
    from envs.cli import ConfigError
    from envs.fileio import atomic_open, write_json_atomic
    workdir = os.path.abspath(workdir)
    latest = _latest_step_dir(os.path.join(workdir, "checkpoints"))
    best = _latest_step_dir(os.path.join(workdir, BEST))
    if latest is None and best is None:
        raise ConfigError(f"{workdir}: no checkpoint to export (expected {workdir}/checkpoints/<step>)")
    name = name or os.path.basename(workdir.rstrip("/"))
    buf = io.BytesIO()
    with tempfile.TemporaryDirectory() as tmp, tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for f in _RUN_FILES if eval_only else _RUN_FILES + (EVAL_ONLY,):   # an eval-only run stays one
            if os.path.isfile(os.path.join(workdir, f)):
                tar.add(os.path.join(workdir, f), f)
        if eval_only:
            keep = best if best is not None else latest
            rel = os.path.relpath(keep, workdir)
            tar.add(_zero_opt_copy(workdir, keep, os.path.join(tmp, os.path.dirname(rel))), rel)
            marker = os.path.join(tmp, EVAL_ONLY)
            with open(marker, "w") as f:
                json.dump({"run": name, "checkpoint": os.path.relpath(keep, workdir),
                           "why": "exported with --eval-only: parameters kept, optimizer state zeroed"}, f)
            tar.add(marker, EVAL_ONLY)
        else:   # training resumes from the latest step; the selected one only gives parameters
            if latest is not None:
                tar.add(latest, os.path.relpath(latest, workdir))
            if best is not None:
                tar.add(_zero_opt_copy(workdir, best, os.path.join(tmp, BEST)), os.path.relpath(best, workdir))
    data = buf.getvalue()
    size = max(1, int(part_mib * 2 ** 20))
    os.makedirs(dest, exist_ok=True)
    parts, paths = [], []
    for i in range(0, len(data), size):
        chunk = data[i:i + size]
        p = os.path.join(dest, f"{name}.part{i // size:03d}")
        with atomic_open(p, "wb") as f:
            f.write(chunk)
        parts.append({"file": os.path.basename(p), "bytes": len(chunk), "sha256": hashlib.sha256(chunk).hexdigest()})
        paths.append(p)
    man = os.path.join(dest, f"{name}.parts.json")
    write_json_atomic(man, {"name": name, "bytes": len(data), "eval_only": bool(eval_only), "parts": parts},
                      sort_keys=False)
    return paths + [man]


def import_parts(src: str, workdir: str, name: str | None = None) -> str:
    """Rebuild a run exported by `export_parts` from `src` into `workdir` (created; existing files of the
    same names replaced). Every part's size and sha256 are checked first. Returns `workdir`."""
    import hashlib
    import io
    import json
    import shutil
    import tarfile
    from envs.cli import ConfigError
    mans = [f for f in os.listdir(src) if f.endswith(".parts.json")] if os.path.isdir(src) else []
    if name is not None:
        mans = [f for f in mans if f == f"{name}.parts.json"]
    if len(mans) != 1:
        raise ConfigError(f"{src}: expected one *.parts.json of an exported run"
                          + (f" named {name}" if name else "") + f", found {len(mans)}")
    with open(os.path.join(src, mans[0])) as f:
        man = json.load(f)
    chunks = []
    for part in man["parts"]:
        p = os.path.join(src, part["file"])
        if not os.path.isfile(p):
            raise ConfigError(f"{p}: missing part of {man['name']}")
        with open(p, "rb") as f:
            b = f.read()
        if len(b) != part["bytes"] or hashlib.sha256(b).hexdigest() != part["sha256"]:
            raise ConfigError(f"{p}: damaged part of {man['name']} (size or sha256 differs from the manifest)")
        chunks.append(b)
    with tarfile.open(fileobj=io.BytesIO(b"".join(chunks)), mode="r:*") as tar:   # gzipped, or plain
        members = tar.getmembers()
        for m in members:
            if m.name.startswith(("/", "..")) or ".." in m.name.split("/"):
                raise ConfigError(f"{src}: unsafe path {m.name!r} in {man['name']}")
        os.makedirs(workdir, exist_ok=True)
        for top in {m.name.split("/")[0] + "/" + m.name.split("/")[1] for m in members if m.name.count("/") >= 1}:
            shutil.rmtree(os.path.join(workdir, top), ignore_errors=True)   # a step folder is replaced whole
        tar.extractall(workdir, filter="data")
    if EVAL_ONLY not in {m.name for m in members}:   # a full export replaces an eval-only one: resumable again
        try:
            os.remove(os.path.join(workdir, EVAL_ONLY))
        except FileNotFoundError:
            pass
    return workdir


def main(argv=None) -> None:
    import argparse
    import sys
    from envs.cli import ConfigError
    ap = argparse.ArgumentParser(prog="python -m experiments.checkpoint",
                                 description="Move a training run between machines in parts of bounded size.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="RUN_WORKDIR DEST: write the run as parts")
    e.add_argument("workdir")
    e.add_argument("dest")
    e.add_argument("--part-mib", type=float, default=16.0)
    e.add_argument("--eval-only", action="store_true",
                   help="the validation-selected step without its optimizer state (evaluation and control only)")
    i = sub.add_parser("import", help="SRC RUN_WORKDIR: rebuild the run from its parts")
    i.add_argument("src")
    i.add_argument("workdir")
    i.add_argument("--name", default=None)
    a = ap.parse_args(argv)
    try:
        if a.cmd == "export":
            for p in export_parts(a.workdir, a.dest, a.part_mib, eval_only=a.eval_only):
                print(p)
        else:
            print(f"imported into {import_parts(a.src, a.workdir, a.name)}")
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
