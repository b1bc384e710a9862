"""Train one model (ours, ours-depth, xyz, ...) on a push dataset.

    python -m experiments.train --config experiments/configs/quickstart.py [--config.key=value ...] [--workdir DIR]

Loads (or, where `config.data.auto_generate`, first generates) the dataset, checks it matches the
config, trains with one donated jitted step per batch (device prefetch, tqdm bar; each batch split
over all devices, every host's once `jax.distributed.initialize()` ran: docs/PARALLEL.md), writes
`config.json`, `metrics.jsonl` and TensorBoard events in the workdir, evaluates on the dataset's own
held-out split (the validation split: no test set of a table is ever used here) every `eval.every`
steps (translation mm / rotation deg, and the zero-motion baseline on the same examples), keeps the
checkpoint of lowest validation error in WORKDIR/best (`eval.select`; `selection.json` holds the
record) and stops once it has not improved for `train.patience` evaluations (with `train.lr_decays`,
first lowers the learning rate that many times, each time the patience runs out; `train.init_from` starts a
new run from another run's selected parameters), checkpoints with Orbax
(resumes from the latest on restart; `train.chunk_seconds` leaves a run part-done on purpose, for
machines lent by the call), stops on a non-finite loss
(`nan_policy='stop'`, naming the step and loss part; the last good checkpoint stays) or skips such
updates (`'skip'`), and writes `final_metrics.json`. The logic lives in functions tests import.
"""
from __future__ import annotations

import json
import os
import sys
import time
from typing import Optional

import jax
import numpy as np

from envs import cli
from envs.cli import ConfigError
from envs.fileio import write_json_atomic, write_text_atomic

__all__ = ["build_model_config", "build_train_config", "ensure_dataset", "open_datasets", "evaluate",
           "train", "main", "TrainingDiverged"]


# config.model's ModelConfig fields that come from config.data instead (the dataset fixes them)
MODEL_FROM_DATA = ("grid", "image_hw", "num_objects")


def default_config():
    """Defaults every experiments/configs/*.py starts from (paper-scale model, 1-object data).

    `model` holds every `gphys_jax.model.ModelConfig` field but MODEL_FROM_DATA, and `train` every
    `gphys_jax.train.TrainConfig` field, at the dataclasses' defaults (the one place they are written);
    the rest is this command's own settings. A config file sets only what differs.
    """
    import ml_collections

    from gphys_jax.model import ModelConfig
    from gphys_jax.train import TrainConfig
    c = ml_collections.ConfigDict()
    c.name = "default"
    c.seed = 0
    c.nan_policy = "stop"                 # 'stop' | 'skip'
    c.workdir = ""                        # default runs/<name>; --workdir overrides
    d = c.data = ml_collections.ConfigDict()
    d.path = "data/paper_1obj"
    d.generator_config = "envs/configs/paper_1obj.py"
    d.auto_generate = False
    d.workers = 2
    d.image_size = (128, 128)             # must match the dataset (checked)
    d.n_objects = 1
    d.grid_lo = (-0.32, -0.32, -0.02)
    d.voxel_size = 0.01
    d.grid_shape = (64, 64, 16)
    c.model = cli.dataclass_group(ModelConfig, exclude=MODEL_FROM_DATA)
    c.train = cli.dataclass_group(TrainConfig, **TRAIN_KEYS)
    e = c.eval = ml_collections.ConfigDict()
    e.every = 1000
    e.num_views = (3, 1)
    e.batch_size = 8
    e.max_batches = 0                      # 0 = the whole test split
    e.final = True                         # evaluate at the end and write final_metrics.json
    e.select = True                        # keep the checkpoint of lowest validation translation error (at
                                           # eval.num_views[0]) in WORKDIR/best; evaluate/control load it
    k = c.checkpoint = ml_collections.ConfigDict()
    k.every = 1000
    k.keep = 3
    return c


# config.train's keys besides TrainConfig's fields: the training loop's own, with their defaults
TRAIN_KEYS = dict(
    steps=20000,
    max_seconds=0.0,      # >0: stop after this much training wall time (after compile), then evaluate
    chunk_seconds=0.0,    # >0: leave after this much training wall time in this process, checkpointed and
                          # unfinished (no final evaluation): the next run resumes it
    leave_at=0.0,         # >0: a wall-clock time (Unix seconds) to leave at as chunk_seconds does: the end of
                          # a device call, whatever the start-up and compile took
    patience=0,           # >0: stop once this many validation evaluations in a row (eval.every apart) found
                          # no new lowest error; the selected checkpoint is kept
    lr_decays=0,          # >0 (with patience): the first lr_decays times the patience runs out, multiply the
                          # learning rate by lr_decay_factor and go on (patience counts again); not in the paper
    lr_decay_factor=0.1,
    lr_decay_from="last",  # where a decay goes on from: 'last' (the run's current state) or 'best' (the selected
                          # checkpoint's parameters with a fresh Adam: `init_from`'s second phase within one run)
    init_from="",         # a run (a WORKDIR of this command, or one `experiments.checkpoint import` made, eval-only
                          # included) whose selected checkpoint's parameters start a new run at step 0 with a
                          # fresh optimizer (a second phase, e.g. at a lower train.learning_rate); validation runs
                          # at step 0 too, so the start is one of the checkpoints selection chooses from
    batch_size=8,
    num_views=3,
    unroll=1,             # >1: also train on the next unroll-1 pushes, teacher-forced from the perceived
                          # scene (unroll.teacher_forced; not in the paper)
    log_every=50,
    loader_workers=2,
)


def validate_config(c) -> None:
    """The config's checks, one line each (ConfigError): this command's own settings here, the model's
    and the optimiser's by building their dataclasses (`build_model_config`, `build_train_config`)."""
    cli.check_range("seed", c.seed, 0)
    cli.check_range("data.n_objects", c.data.n_objects, 1, 4)
    if c.nan_policy not in ("stop", "skip"):
        raise ConfigError(f"config.nan_policy = {c.nan_policy!r}: choose 'stop' or 'skip'")
    cli.check_range("train.steps", c.train.steps, 1)
    cli.check_range("train.max_seconds", c.train.max_seconds, 0.0)
    cli.check_range("train.chunk_seconds", c.train.chunk_seconds, 0.0)
    cli.check_range("train.leave_at", c.train.leave_at, 0.0)
    cli.check_range("train.patience", c.train.patience, 0)
    if c.train.patience and not c.eval.every:
        raise ConfigError("config.train.patience needs validation evaluations: set --config.eval.every=N (N > 0)")
    if c.train.patience and not c.eval.get("select", True):
        raise ConfigError("config.train.patience counts evaluations since the lowest validation error, which "
                          "--config.eval.select=False does not track: set eval.select=True or train.patience=0")
    cli.check_range("train.lr_decays", c.train.lr_decays, 0)
    if c.train.lr_decays and not c.train.patience:
        raise ConfigError("config.train.lr_decays lowers the learning rate when the patience runs out: "
                          "set --config.train.patience=N (N > 0)")
    if c.train.lr_decay_from not in ("last", "best"):
        raise ConfigError(f"config.train.lr_decay_from = {c.train.lr_decay_from!r}: choose 'last' or 'best'")
    if c.train.lr_decay_from == "best" and not c.train.lr_decays:
        raise ConfigError("config.train.lr_decay_from='best' says where a learning-rate decay goes on from: set "
                          "--config.train.lr_decays=N (N > 0) too")
    if not 0.0 < c.train.lr_decay_factor < 1.0:
        raise ConfigError(f"config.train.lr_decay_factor = {c.train.lr_decay_factor!r}: choose a factor in (0, 1)")
    if c.train.init_from and not os.path.isdir(c.train.init_from):
        raise ConfigError(f"config.train.init_from = {c.train.init_from!r}: no run folder there (give a WORKDIR of "
                          f"experiments.train, or '' to start from a fresh initialisation)")
    cli.check_range("train.batch_size", c.train.batch_size, 1)
    cli.check_range("train.num_views", c.train.num_views, 1, 27)
    cli.check_range("train.unroll", c.train.unroll, 1, 20)
    cli.check_range("train.log_every", c.train.log_every, 1)
    cli.check_range("checkpoint.keep", c.checkpoint.keep, 1)
    cli.check_range("checkpoint.every", c.checkpoint.every, 0)
    cli.check_range("eval.every", c.eval.every, 0)
    for v in c.eval.num_views:
        cli.check_range("eval.num_views", v, 1, 27)
    mc = build_model_config(c)
    build_train_config(c)
    # the towers halve the grid and the images once per level (the model works at other sizes too, so
    # this is the command's check of its data against its model, not ModelConfig's)
    n_down = len(mc.unet3d_channels)
    for s in mc.grid.shape:
        if s % (2 ** n_down):
            raise ConfigError(f"config.data.grid_shape {tuple(mc.grid.shape)} must be divisible by "
                              f"{2 ** n_down} (model.unet3d_channels has {n_down} levels)")
    n2 = 2 ** (len(mc.unet2d_features) - 1)
    for s in mc.image_hw:
        if s % n2:
            raise ConfigError(f"config.data.image_size {tuple(mc.image_hw)} must be divisible by {n2}")


class TrainingDiverged(RuntimeError):
    """A loss part or the gradient became NaN/Inf (nan_policy='stop')."""


def build_model_config(config):
    """ml_collections config -> gphys_jax.model.ModelConfig (grid and sizes from config.data); a
    ConfigError for an unknown key or a value ModelConfig rejects."""
    from gphys_jax import geometry as geo
    from gphys_jax.model import ModelConfig
    d = config.data
    lo = tuple(float(x) for x in d.grid_lo)
    shape = tuple(int(s) for s in d.grid_shape)
    hi = tuple(l + s * float(d.voxel_size) for l, s in zip(lo, shape))
    return cli.build_dataclass(ModelConfig, config.model, "model", grid=geo.GridSpec(lo, hi, shape),
                               image_hw=tuple(d.image_size), num_objects=int(d.n_objects))


def build_train_config(config):
    """ml_collections config -> gphys_jax.train.TrainConfig (config.train's TrainConfig fields; the
    training loop's own keys, TRAIN_KEYS, stay in the config)."""
    from gphys_jax.train import TrainConfig
    return cli.build_dataclass(TrainConfig, config.train, "train", extra=tuple(TRAIN_KEYS))


def _expect(config) -> dict:
    d = config.data
    return {"image_size": tuple(d.image_size), "n_objects": int(d.n_objects), "grid_shape": tuple(d.grid_shape),
            "voxel_size": float(d.voxel_size), "grid_lo": tuple(d.grid_lo)}


def _gen_command(config) -> str:
    return (f"python -m envs.generate --config {config.data.generator_config} --out {config.data.path} "
            f"--workers {config.data.workers}")


def ensure_dataset(config, log=print) -> str:
    """The dataset directory; generated first (envs.generate's Python entry point) if it is missing
    and `config.data.auto_generate`, else a ConfigError with the command that makes it."""
    path = config.data.path
    if os.path.isfile(os.path.join(path, "manifest.json")):
        with open(os.path.join(path, "manifest.json")) as f:
            if json.load(f).get("complete"):
                return path
    if not config.data.auto_generate:
        raise ConfigError(f"no dataset at {path}; make it with: {_gen_command(config)}")
    from envs import generate as gen
    gcfg, validate = cli.load_config_file(config.data.generator_config)
    (validate or gen.validate_config)(gcfg)
    log(f"dataset {path} missing: generating it ({_gen_command(config)})")
    gen.generate(gcfg, path, workers=int(config.data.workers), progress=True)
    return path


def open_datasets(config):
    from envs.dataset import Dataset, DatasetError
    path = ensure_dataset(config)
    try:
        return Dataset(path, "train", expect=_expect(config)), Dataset(path, "test", expect=_expect(config))
    except DatasetError as e:
        raise ConfigError(f"dataset does not match the config: {e}") from None


def _eval_put(batch, mesh):
    """An eval batch on the mesh: split over 'data' where it divides (one host), else whole on every
    device (every host loads the same eval batches, so replicated outputs are readable everywhere)."""
    from gphys_jax import parallel
    if mesh is None:
        return batch
    if jax.process_count() == 1 and len(batch["action"]) % mesh.size == 0:
        return parallel.shard_batch(batch, mesh)
    return parallel.replicate(batch, mesh)


def evaluate(params, ds, eval_step, num_views: int, batch_size: int, seed: int = 0,
             max_batches: int = 0, detection: bool = False, mesh=None) -> dict:
    """Held-out single-step errors of the model and the zero-motion baseline, mean over valid objects, and
    the eval step's loss parts (means over batches) -> {'trans_mm', 'rot_deg', 'zero_trans_mm',
    'zero_rot_deg', 'loss_*', 'num_examples', 'num_objects'} (+ 'det_*' with `detection`).

    `experiments.evaluate.single_step_batches` over every example of `ds` in batches of `batch_size`, views
    from `[seed, 1, 0, b]`, each batch through `eval_step` (on `mesh`) at its own size; why
    `experiments.evaluate.single_step` draws other views and pads its batches: there."""
    from experiments.evaluate import single_step_batches
    from gphys_jax import metrics as mx
    bs = min(batch_size, len(ds))
    acc = {k: [] for k in mx.SINGLE_STEP_ERRORS}
    losses: dict = {}
    det = {k: [] for k in ("det_boxes", "det_scores", "det_valid", "det_masks", "obj_box", "obj_valid", "obj_occ")}
    n = 0

    def run(mb):
        return jax.device_get(eval_step(params, _eval_put(mb, mesh)))

    for b, out, e in single_step_batches(ds, num_views, bs, run, (seed, 1, 0), max_batches=max_batches):
        for k, x in e.items():
            acc[k].append(x)
        for k, val in out.items():
            if k.startswith("loss_"):
                losses.setdefault(k, []).append(float(val))
        if detection and "det_boxes" in out:
            for k in ("det_boxes", "det_scores", "det_valid", "det_masks"):
                det[k].append(np.asarray(out[k]))
            for k in ("obj_box", "obj_valid", "obj_occ"):
                det[k].append(np.asarray(b[k]))
        n += len(b["action"])
    res = {k: float(np.mean(np.concatenate(v))) if v else float("nan") for k, v in acc.items()}
    res.update({k: float(np.mean(v)) for k, v in losses.items()})
    res["num_examples"] = n
    res["num_objects"] = int(sum(len(x) for x in acc["trans_mm"]))
    if detection and det["det_boxes"]:
        cat = {k: np.concatenate(v) for k, v in det.items()}
        dm = mx.detection_metrics(cat["det_boxes"], cat["det_scores"], cat["det_valid"], cat["obj_box"],
                                  cat["obj_valid"], cat["det_masks"], cat["obj_occ"] >= 128)
        res.update({f"det_{k}": v for k, v in dm.items()})
    return res


def _scalars(d: dict) -> dict:
    return {k: float(v) for k, v in d.items() if np.ndim(v) == 0}


def _eval_all(params, test_ds, eval_step, config, detection, mesh=None):
    out = {}
    for v in config.eval.num_views:
        out[str(v)] = evaluate(params, test_ds, eval_step, int(v), int(config.eval.batch_size),
                               seed=int(config.seed) + 1, max_batches=int(config.eval.max_batches),
                               detection=detection, mesh=mesh)
    return out


def init_params(path: str, template):
    """(Params, step) of the checkpoint that run `path` selected (`checkpoint.run_dirs`: WORKDIR/best, else
    its latest; a checkpoint folder as it is), restored into `template`'s structure (a TrainState of this
    run's config). A one-line ConfigError when there is no checkpoint or it is another model's."""
    from experiments.checkpoint import restore_run
    got = restore_run(path, template, "this run's model config", name=f"train.init_from={path}")
    return got.params, int(got.step)


def _load_selection(workdir: str, start: int, patience: int = 0, lr_decays: int = 0,
                    factor: float = 0.1) -> dict:
    """The validation record of a run (WORKDIR/selection.json) as of step `start` (evaluations after the
    checkpoint a run resumes from are dropped: that part of the run is done again), with the learning-rate
    decays those evaluations made (`_plateau`: a function of the record, so a resumed run goes on at the
    rate it left with)."""
    sel = {"best_step": None, "best_trans_mm": float("inf"), "best_rot_deg": float("nan"), "since_best": 0,
           "lr_scale": 1.0, "lr_decays": [], "history": []}
    path = os.path.join(workdir, "selection.json")
    if os.path.isfile(path):
        with open(path) as f:
            hist = [h for h in json.load(f).get("history", []) if h[0] <= start]
        for h in hist:
            _select(sel, *h)
            _plateau(sel, patience, lr_decays, factor)
    return sel


def _plateau(sel: dict, patience: int, lr_decays: int, factor: float) -> str:
    """After an evaluation recorded in `sel` (`_select`): '' while the patience lasts (or without one);
    'decay' when it ran out and a learning-rate decay is left (sel's lr_scale times `factor`, the step in
    its lr_decays, since_best back to 0); 'stop' when it ran out and none is."""
    if not patience or sel["since_best"] < patience:
        return ""
    if len(sel["lr_decays"]) < lr_decays:
        sel["lr_decays"].append(int(sel["history"][-1][0]))
        sel["lr_scale"] *= factor
        sel["since_best"] = 0
        return "decay"
    return "stop"


# A run whose selected checkpoint's translation error is not below this fraction of zero motion's did not
# learn (e.g. a head that stayed at zero output): final_metrics.json says so ('learned') and the tables mark it.
LEARNED_BELOW = 0.9


def _select(sel: dict, step: int, trans_mm: float, rot_deg: float) -> bool:
    """Record one validation evaluation in `sel`; True when it is the new lowest translation error."""
    sel["history"].append([int(step), float(trans_mm), float(rot_deg)])
    if trans_mm < sel["best_trans_mm"]:
        sel.update(best_step=int(step), best_trans_mm=float(trans_mm), best_rot_deg=float(rot_deg), since_best=0)
        return True
    sel["since_best"] += 1
    return False


def _save_selection(workdir: str, sel: dict) -> None:
    write_json_atomic(os.path.join(workdir, "selection.json"), sel, sort_keys=False)


def make_mesh(config):
    """The data-parallel mesh over every device; ConfigError unless train.batch_size divides over it."""
    from gphys_jax import parallel
    mesh = parallel.make_mesh()
    try:
        parallel.check_batch_size(int(config.train.batch_size), mesh)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return mesh


# Printed once the first (compiling) step of a run has finished: experiments.reproduce starts the next
# run's compile when it sees this line (staggered compiles; a later seed loads the program from the cache).
FIRST_STEP = "first step done"


def train(config, workdir: str, log=print, progress: bool = True, max_steps: Optional[int] = None) -> dict:
    """Train per `config` in `workdir` (resuming from its latest checkpoint). Returns final metrics.

    `max_steps` stops early (without final evaluation) after that global step: used by tests.
    Batches are split over all devices (`make_mesh`); `train.batch_size` is the global batch.
    """
    from tensorboardX import SummaryWriter
    from tqdm import tqdm

    from experiments.checkpoint import BEST, EVAL_ONLY, Checkpointer
    from gphys_jax import model as model_lib
    from gphys_jax import parallel
    from gphys_jax import train as train_lib

    if os.path.isfile(os.path.join(workdir, EVAL_ONLY)):
        raise ConfigError(f"{workdir} was imported for evaluation only (exported with --eval-only: no optimizer "
                          f"state); evaluate it, or import a full export to train it further")
    t_launch = time.time()
    model_cfg = build_model_config(config)
    tcfg = build_train_config(config)
    mesh = make_mesh(config)
    train_ds, test_ds = open_datasets(config)
    os.makedirs(workdir, exist_ok=True)
    write_text_atomic(os.path.join(workdir, "config.json"), config.to_json(indent=2))

    state = train_lib.create_train_state(model_cfg, tcfg, int(config.seed), mesh=mesh)
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), int(config.checkpoint.every), int(config.checkpoint.keep))
    restored = ckpt.restore(state)   # raises CheckpointMismatch for another config
    init_from = str(config.train.get("init_from", "") or "")
    if restored is not None:
        state = restored
        log(f"resumed from {ckpt.directory} at step {int(state.step)}")
    else:
        log(f"model {model_cfg.kind}: {model_lib.param_count(state.params.variables):,} parameters")
        if init_from:
            params, init_step = init_params(init_from, state)
            state = state.replace(params=params)
            log(f"parameters from {init_from} (its step {init_step}); step and optimizer state start afresh")
    if mesh.size > 1:
        log(f"data parallel: batch {int(config.train.batch_size)} split over {mesh.size} devices "
            f"({jax.process_count()} process(es))")
    select = bool(config.eval.get("select", True)) and int(config.eval.every) > 0
    best_ckpt = Checkpointer(os.path.join(workdir, BEST), 0, 1) if select else None
    patience = int(config.train.get("patience", 0))
    lr_decays, lr_factor = int(config.train.get("lr_decays", 0)), float(config.train.get("lr_decay_factor", 0.1))
    sel = _load_selection(workdir, int(state.step), patience, lr_decays, lr_factor)
    # the step's lr_scale: None (the step without one, so a run is bit for bit the run without decays until
    # its first) until a decay lowered it, then a traced scalar (one more compile; later decays none)
    lr_scale = lambda: None if sel["lr_scale"] == 1.0 else np.float32(sel["lr_scale"])
    if sel["lr_decays"]:
        log(f"learning rate x{sel['lr_scale']:g} (lowered at steps {sel['lr_decays']})")
    step_fn = train_lib.make_train_step(tcfg, mesh)
    detection = model_lib.kind_of(model_cfg).has_detector
    eval_step = train_lib.make_eval_step(tcfg, detection=detection)

    start = int(state.step)
    total = int(config.train.steps)
    stop_at = total if max_steps is None else min(total, int(max_steps))
    B, V = int(config.train.batch_size), int(config.train.num_views)
    with_view = train_lib.needs_view(model_cfg, tcfg)
    U = int(config.train.unroll)
    if U > train_ds.n_steps:
        raise ConfigError(f"config.train.unroll = {U} > {train_ds.n_steps}, the push steps of {train_ds.path}")
    batches = train_ds.batches(B, V, rng_seed=int(config.seed), shuffle=True, with_view=with_view,
                               start_step=start, workers=int(config.train.loader_workers), unroll=U)
    if jax.process_count() > 1:
        # every host draws the same seeded global batch and keeps the rows its devices hold
        rows = parallel.process_rows(mesh, B)
        batches = ({k: v[rows] for k, v in b.items()} for b in batches)
    writer = SummaryWriter(os.path.join(workdir, "tb"))
    mfile = open(os.path.join(workdir, "metrics.jsonl"), "a")

    def write(rec: dict) -> None:
        mfile.write(json.dumps(rec) + "\n")
        mfile.flush()
        for k, v in rec.items():
            if k != "step" and isinstance(v, (int, float)):
                writer.add_scalar(k, v, rec["step"])

    bar = tqdm(total=stop_at, initial=start, disable=not progress, dynamic_ncols=True, desc="train")
    t_last, n_last = time.time(), 0
    last_good = start
    max_s = float(config.train.get("max_seconds", 0.0))
    chunk_s = float(config.train.get("chunk_seconds", 0.0))
    leave_at = float(config.train.get("leave_at", 0.0))
    stopped = "steps"
    planned_steps = total   # differs from the steps run when train.max_seconds stops the run early
    t_start = None   # the budget starts after the first (compiling) step

    def handle(step: int, m) -> None:
        """Host side of one finished step: NaN guard (sets last_good), progress bar, metrics log."""
        nonlocal last_good, t_last, n_last
        m = jax.device_get(m)
        if not m["isfinite"]:
            bad = sorted(k[len("finite_"):] for k, v in m.items() if k.startswith("finite_") and not v)
            bad = bad or ["gradient"]
            msg = (f"non-finite loss at step {step}: {', '.join(bad)} "
                   f"(loss={m['loss']}, grad_norm={m['grad_norm']}); update skipped")
            write({"step": step, "event": "nonfinite", "parts": bad})
            if config.nan_policy == "stop":
                raise TrainingDiverged(msg + f"; stopping, last good checkpoint is step "
                                       f"{ckpt.latest_step()} in {ckpt.directory}")
            log(msg)
        else:
            last_good = step
        n_last += B
        bar.update(1)
        if step % int(config.train.log_every) == 0 or step == stop_at:
            dt = time.time() - t_last
            rec = {"step": step, **_scalars(m), "examples_per_s": n_last / max(dt, 1e-9)}
            write(rec)
            bar.set_postfix(loss=f"{m['loss']:.4f}", ex_s=f"{rec['examples_per_s']:.1f}")
            t_last, n_last = time.time(), 0

    decay_from = str(config.train.get("lr_decay_from", "last"))

    def validate(step: int) -> str:
        """Evaluate the state at `step` on the validation split and record it; with selection (and `step`
        a good one), keep it if it is the best so far and return `_plateau`'s verdict ('', 'decay', 'stop').
        A decay with train.lr_decay_from='best' puts the selected checkpoint's parameters and a fresh
        optimizer state into the run (its step count goes on) before the checkpoint of `step` is written."""
        nonlocal state
        ev = _eval_all(state.params, test_ds, eval_step, config, detection, mesh)
        for v, r in ev.items():
            write({"step": step, **{f"eval_{v}v/{k}": x for k, x in _scalars(r).items()}})
        if not (select and step == last_good):
            return ""
        first = ev[str(config.eval.num_views[0])]
        if _select(sel, step, first["trans_mm"], first["rot_deg"]):
            best_ckpt.maybe_save(state, force=True)
        since = sel["since_best"]
        plateau = _plateau(sel, patience, lr_decays, lr_factor)
        if plateau == "decay" and decay_from == "best":
            best = best_ckpt.restore(state)
            fresh = train_lib.make_optimizer(tcfg).init(best.params.variables["params"])
            fresh = jax.tree.map(lambda new, old: jax.device_put(new, old.sharding), fresh, state.opt_state)
            state = state.replace(params=best.params, opt_state=fresh)   # placed as the run's own (a mesh's)
            log(f"train.lr_decay_from=best: parameters of step {sel['best_step']}, a fresh optimizer state")
        ckpt.maybe_save(state, force=True)   # resuming never re-runs an evaluation already counted
        _save_selection(workdir, sel)
        log(f"validation step {step}: {first['trans_mm']:.2f} mm, {first['rot_deg']:.2f} deg "
            f"(best {sel['best_trans_mm']:.2f} mm at step {sel['best_step']}, "
            f"{since} evaluation(s) since)")
        if plateau == "decay":
            log(f"train.lr_decays={lr_decays}: no new lowest validation error for {patience} "
                f"evaluations; learning rate x{sel['lr_scale']:g} from step {step} "
                f"(decay {len(sel['lr_decays'])} of {lr_decays})")
        if plateau == "stop":
            log(f"train.patience={patience}: no new lowest validation error for {patience} "
                f"evaluations; stopping at step {step}, keeping step {sel['best_step']}")
        return plateau

    try:
        if init_from and start == 0 and select and not sel["history"]:
            validate(0)   # the start is a candidate: a second phase never selects worse than where it began
        it = train_lib.device_prefetch(batches, 2, mesh=mesh)
        step = start   # host-side step count: reading state.step would wait for the device every step
        pending = None  # (step, metrics) of the step before: its metrics are read after the next is queued
        while step < stop_at:
            if max_s and t_start is not None and time.time() - t_start > max_s:
                # A wall-clock budget (experiments.reproduce gives every model the same one): the run
                # counts as finished at this step, so the final evaluation below still happens.
                log(f"train.max_seconds={max_s:g} reached at step {step} of {total} planned "
                    f"({100 * step / max(total, 1):.0f}%); --config.train.max_seconds=0 runs them all")
                total = stop_at = step
                stopped = "max_seconds"
                break
            now = time.time()
            past_leave = bool(leave_at) and now > leave_at
            if past_leave or (chunk_s and t_start is not None and now - t_start > chunk_s):
                why = "train.leave_at passed" if past_leave else f"train.chunk_seconds={chunk_s:g} reached"
                log(f"{why} at step {step} of {total}: checkpointed, run the same command again to resume")
                stopped = "chunk"
                break
            batch = next(it)
            state, m = step_fn(state, batch, lr_scale())
            step += 1
            if t_start is None:
                jax.block_until_ready(state.step)
                t_start = time.time()
                log(f"{FIRST_STEP} {t_start - t_launch:.0f} s after start (compile included)")
                sys.stdout.flush()   # the line is read from the log by experiments.reproduce while this runs
            # The step just queued runs on the device while the host reads the previous one's metrics
            # (a skipped non-finite update leaves the parameters as they were, so reading one step late
            # is safe: the state saved below is never a diverged one).
            if pending is not None:
                handle(*pending)
            pending = (step, m)
            evaluate_now = config.eval.every and step % int(config.eval.every) == 0 and (step < total or select)
            save_now = ckpt.save_every > 0 and step % ckpt.save_every == 0
            if evaluate_now or save_now or step == stop_at:
                handle(*pending)
                pending = None
            if evaluate_now and validate(step) == "stop":
                total = stop_at = step
                stopped = "patience"
            if save_now and step == last_good:
                ckpt.maybe_save(state)
        if pending is not None:
            handle(*pending)
        if step == last_good:
            ckpt.maybe_save(state, force=True)
    finally:
        bar.close()
        mfile.close()
        writer.close()
        ckpt.close()
    if int(state.step) < total or not config.eval.final:
        if best_ckpt is not None:
            best_ckpt.close()
        return {"step": int(state.step)}
    params, best_step = state.params, int(state.step)
    if best_ckpt is not None:
        restored = best_ckpt.restore(state)
        best_ckpt.close()
        if restored is not None:
            params, best_step = restored.params, int(restored.step)
    ev = _eval_all(params, test_ds, eval_step, config, detection, mesh)
    first = ev[str(config.eval.num_views[0])]
    final = {"step": best_step, "steps_run": int(state.step), "planned_steps": planned_steps, "stopped": stopped,
             "selected_on": "validation" if select else "last",
             "validation_history": sel["history"] if select else [],
             "lr_decays": sel["lr_decays"] if select else [],
             "init_from": init_from,
             "kind": model_cfg.kind, "boxes": model_cfg.boxes,
             "trans_mm": first["trans_mm"], "rot_deg": first["rot_deg"],
             "zero_motion_trans_mm": first["zero_trans_mm"], "zero_motion_rot_deg": first["zero_rot_deg"],
             "learned": bool(first["trans_mm"] < LEARNED_BELOW * first["zero_trans_mm"]),
             "by_views": ev}
    write_json_atomic(os.path.join(workdir, "final_metrics.json"), final, indent=2, sort_keys=False)
    if not final["learned"]:
        log(f"WARNING: the selected checkpoint is no better than zero motion ({final['trans_mm']:.2f} against "
            f"{final['zero_motion_trans_mm']:.2f} mm): the run did not learn (final_metrics.json 'learned': "
            f"false); train it again with another --config.seed")
    log(f"validation split, step {best_step} of {int(state.step)} (views={config.eval.num_views[0]}): translation {final['trans_mm']:.2f} mm "
        f"(zero motion {final['zero_motion_trans_mm']:.2f}), rotation {final['rot_deg']:.2f} deg "
        f"(zero motion {final['zero_motion_rot_deg']:.2f})")
    return final


def main(argv) -> None:
    config, extra = cli.parse_args(argv, extra={"workdir": None})
    workdir = extra["workdir"] or config.get("workdir") or os.path.join("runs", config.name)
    from experiments.checkpoint import CheckpointMismatch
    try:
        train(config, workdir)
    except (TrainingDiverged, CheckpointMismatch) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    cli.run_main(main)
