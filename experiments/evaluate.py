"""Evaluate one trained checkpoint: the paper's single-step tables, multi-step unrolling, detection, figures.

    python -m experiments.evaluate --config experiments/configs/paper_1obj.py --checkpoint runs/paper_1obj \\
        [--data DIR] [--out DIR] [--views 3,1] [--boxes gt|detected] [--extra novel=data/novel,...]
        [--detector WORKDIR [--detector-config CFG.py]] [--max-examples N] [--batch-size B] [--figures 3]
        [--multistep=false] [--gt-masks=false] [--no_progress]

Over the WHOLE test split of `--data` (default `config.data.path`; `--max-examples` subsamples only
when asked), jitted per batch:
  * single-step error per example (one valid object in one push step): translation (mm, Euclidean)
    and rotation (deg, geodesic) of the predicted (dp, dq), and of zero motion on the same examples;
    mean, std, 95% CI, n -- for each number of views in `--views` (default config.eval.num_views);
    and the bias a mean error hides, `metrics.displacement_gain`: how far along the true motion the
    predicted one goes (1 = right on average; < 1 = motion under-predicted);
  * multi-step: from the t = 0 observation of each test trajectory, `gphys_jax.rollout` over its T
    actions, with temporal skip connections and without (3D kinds), and with skip connections and the
    other rollout background setting (`model.rollout_background`, not in the paper, on in the paper
    configs: 'skip_nobg' is then eq. 4's crops as the paper has them; 'skip_bg' where the config
    leaves it off); eq. 4's object masks are the detector's, and (3D kinds, unless `--gt-masks=false`)
    'skip_gtmask' is the ablation with ground-truth occupancy masks; error of the poses after each
    push vs the dataset's poses at t = 1..T;
  * detection (kinds with a detector, 'ours' and 'ours-depth'): box AP@0.25 / AP@0.5 and mask IoU
    (`metrics.detection_metrics`);
  * figures: Figure 2 style overhead footprints of the first `--figures` trajectories and error vs
    unroll step (PNG next to the JSON).
The model is the one the checkpoint's run trained: every `config.model` key of its config.json except
`boxes`, `rollout_background`, `compute_dtype` and `rollout_compose_dtype` replaces the `--config`'s
(one log line per change; `adopt_trained_model`), so a `--config` without the run's overrides (e.g. `model.dyn_push_frame`, which
changes no parameter shape) cannot silently evaluate another function; `data.image_size` and
`data.n_objects` come from the run too; the test set is checked against the image size, and may hold
any number of objects (more or fewer than the run trained on: the model's object count is a padding
size, `ModelConfig.num_objects`, raised to each test set's). Every error is also reported for the
pushed object ('pushed': the object the push aimed at, the dataset's `target`; after several pushes,
any object a push of the trajectory aimed at) and the others ('others') apart. Multi-step errors are of
absolute poses, so with `--boxes detected` they include the detector's error in the starting position.
`--boxes detected` crops at the nearest detection to each gt object; kinds without a detector ('xyz',
'2d-multiview') take the object centres from a detector checkpoint (`--detector` workdir of an
'ours' run, its config file `--detector-config`). `--extra label=DIR,...` evaluates further test
sets (novel objects/viewpoints: `novel`; other effectors: `varfinger`) the same way.
Writes `eval.json` and `eval.md` (tables in the paper's layout beside the paper's numbers) in `--out`
(default <checkpoint workdir>/eval_<boxes>). `python -m experiments.report` combines several.
`errors.npz` beside them holds every example's errors (single step, with the predicted and true
dp in metres as `...|single|dp_pred` / `dp_true`; each object's error after each push, for every
multi-step variant) with its trajectory, and each test set's path and trajectories fingerprint
(`path|<set>`, `sha|<set>`: compare pairs by the fingerprint), for paired comparisons of two runs on
the same test set: `python -m experiments.compare A/errors.npz B/errors.npz`.
"""
from __future__ import annotations

import functools
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import cli
from envs.cli import ConfigError
from envs.fileio import write_json_atomic, write_npz_atomic

__all__ = ["load_checkpoint", "adopt_trained_model", "pad_objects", "single_step_batches", "single_step",
           "initial_observation", "multi_step", "evaluate_checkpoint", "main"]

# model keys an evaluation may set differently from training; every other model key is how the network
# was trained, and comes from the run's config.json (`adopt_trained_model`)
EVAL_MODEL_KEYS = ("boxes", "rollout_background", "compute_dtype", "rollout_compose_dtype")
_GRID_KEYS = ("grid_lo", "voxel_size", "grid_shape")


def adopt_trained_model(config, checkpoint: str, log=print) -> list[str]:
    """Set `config.model` to what the run in `checkpoint` was trained with; returns the keys changed.

    Keys such as `dyn_push_frame` change no parameter shape, so a checkpoint restores under a config
    that lacks them and the model then runs a function it was never trained as (silently wrong numbers).
    Every model key of WORKDIR/config.json except EVAL_MODEL_KEYS is copied into `config` (in place),
    with one log line per change; so are `data.image_size` and `data.n_objects` (the test set is then
    checked against the image size the model was trained on, e.g. a 128x128 run under the 64x64
    quickstart config; `data.n_objects` is the trained count the results record, while a test set may
    hold any number of objects, `pad_objects`). A run
    whose scene grid differs from `config.data`'s is a ConfigError (the test set must match the
    config's grid). Without a config.json nothing changes.
    """
    from experiments.checkpoint import run_config, run_dirs
    work = run_dirs(checkpoint)[0]
    saved = run_config(work)
    if saved is None:
        return []
    bad = [k for k in _GRID_KEYS if k in saved.get("data", {}) and
           not np.allclose(np.asarray(saved.data[k], float), np.asarray(config.data[k], float))]
    if bad:
        raise ConfigError(f"{checkpoint} was trained on another scene grid than the config's: "
                          + ", ".join(f"data.{k} {tuple(np.atleast_1d(saved.data[k]))} vs "
                                      f"{tuple(np.atleast_1d(config.data[k]))}" for k in bad))
    changed = []
    for k, norm in (("image_size", tuple), ("n_objects", int)):
        v = saved.get("data", {}).get(k)
        if v is not None and k in config.data and norm(v) != norm(config.data[k]):
            log(f"data.{k} = {norm(v)!r} as trained ({os.path.join(work, 'config.json')}; the config had "
                f"{norm(config.data[k])!r})")
            with config.unlocked():
                config.data[k] = norm(v)
            changed.append(k)
    for k, v in saved.get("model", {}).items():
        if k in EVAL_MODEL_KEYS or k not in config.model or config.model[k] == v:
            continue
        log(f"model.{k} = {v!r} as trained ({os.path.join(work, 'config.json')}; the config had "
            f"{config.model[k]!r})")
        with config.unlocked():
            config.model[k] = v
        changed.append(k)
    return changed


def load_checkpoint(config, checkpoint: str, boxes: str | None = None, log=print):
    """Params of the latest checkpoint in `checkpoint` for `config` -> (Params, step).

    The model keys the run was trained with (its config.json) replace `config`'s (`adopt_trained_model`,
    in place); `boxes` (None: the config's) and the other EVAL_MODEL_KEYS stay as given.
    """
    from experiments.checkpoint import restore_run
    from experiments.train import build_model_config, build_train_config
    from gphys_jax import train as train_lib
    adopt_trained_model(config, checkpoint, log)
    if boxes is not None:
        config.model.boxes = boxes
    mcfg = build_model_config(config)
    tcfg = build_train_config(config)
    # shapes only: a real init runs op by op (hundreds of small compiles, ~30 s on the CPU)
    template = jax.eval_shape(lambda: train_lib.create_train_state(mcfg, tcfg, int(config.seed)))
    got = restore_run(checkpoint, template, f"config {config.name!r} (model kind {mcfg.kind!r})")
    return got.params, int(got.step)


# ----------------------------------------------------------------------------------------------
# jitted model calls


def _detected_pos(det_params, obs):
    from gphys_jax import model as M
    st, _, _ = M.perceive_batch(det_params, obs, False, "detected")
    return st.pos


@jax.jit
def _single_fn(params, det_params, batch):
    from gphys_jax import model as M
    cfg = params.config
    kind = M.kind_of(cfg)
    if det_params is not None:
        batch = dict(batch, obj_pos=_detected_pos(det_params, batch))
    state, aux, _ = kind.perceive(params.variables, cfg, batch, False, None)
    dp, dq = kind.predict(params.variables, cfg, state, jnp.asarray(batch["action"], jnp.float32))
    out = {"dp": dp, "dq": dq}
    if "det_boxes" in aux:
        out.update(det_boxes=aux["det_boxes"], det_scores=aux["det_scores"], det_valid=aux["det_valid"],
                   det_masks=M.instance_masks(aux["det"]["mask"], aux["det_boxes"], aux["det_valid"], cfg.grid))
    return out


# multi-step variants (names and labels: `compare.VARIANT_LABELS`): name -> (skip connections, rollout
# background: None as the config has it, True / False forced, ground-truth masks). Eq. 4's object masks m
# are the detector's (perceived without `obj_occ`), as the paper's system has them; 'skip_gtmask' is the
# ablation with the true occupancy cropped at each object instead.
_VARIANTS = {"skip": (True, None, False), "noskip": (False, None, False), "skip_bg": (True, True, False),
             "skip_nobg": (True, False, False), "skip_gtmask": (True, None, True)}


@functools.partial(jax.jit, static_argnames=("variants",))
def _multi_fn(params, det_params, obs, actions, variants):
    from gphys_jax import model as M
    from gphys_jax.unroll import rollout_batch
    if det_params is not None:
        obs = dict(obs, obj_pos=_detected_pos(det_params, obs))
    state, _, _ = M.perceive_batch(params, {k: v for k, v in obs.items() if k != "obj_occ"}, False, None)
    gt = M.perceive_batch(params, obs, False, None)[0] if any(_VARIANTS[v][2] for v in variants) else None
    def model(bg):
        return params if bg is None else params.with_config(rollout_background=bg)
    return tuple(rollout_batch(model(_VARIANTS[v][1]), gt if _VARIANTS[v][2] else state, actions, skip=_VARIANTS[v][0])
                 for v in variants)


# ----------------------------------------------------------------------------------------------
# evaluations


def _pad_rows(tree, size: int):
    """Batched arrays [n, ...] (0 < n <= size) -> [size, ...], the last row repeated, so every batch
    of an evaluation has one shape (one jit trace); `_head` drops the padding again."""
    return jax.tree.map(lambda x: np.concatenate([x, np.repeat(x[-1:], size - len(x), 0)]) if len(x) < size else x,
                        tree)


def _head(tree, n: int):
    """The first n rows of every array of a dict (or pytree) of batched arrays."""
    return jax.tree.map(lambda x: x[:n], tree)


_NOT_ERRORS = ("traj", "dp_pred", "dp_true", "pushed")   # per-example arrays that are not errors


def pad_objects(params, n_objects: int):
    """`params` whose object padding (`ModelConfig.num_objects`, no parameter depends on it) holds
    `n_objects`: raised to it where smaller, else as given; None stays None."""
    if params is None or params.config.num_objects >= int(n_objects):
        return params
    return params.with_config(num_objects=int(n_objects))


def _pushed_objects(a: dict) -> np.ndarray:
    """bool[O]: the objects some push of trajectory `a` (`ds.trajectory(i)`) aimed at (its `target`);
    all False where the dataset does not record targets."""
    O = a["obj_valid"].shape[0]
    t = np.asarray(a["target"]) if "target" in a else np.zeros(0, int)
    return np.isin(np.arange(O), t)


def _split_pushed(per: dict, metrics) -> dict:
    """Summaries of per-example errors for the pushed objects and the others apart:
    -> {'pushed_<metric>': summary, 'others_<metric>': summary}."""
    from gphys_jax import metrics as mx
    p = np.asarray(per["pushed"], bool)
    return {f"{part}_{m}": mx.summarize(np.asarray(per[m])[sel]) for m in metrics
            for part, sel in (("pushed", p), ("others", ~p))}


def single_step_batches(ds, num_views: int, batch_size: int, run, view_seed: tuple, ids=None,
                        max_batches: int = 0):
    """The single-step pass over held-out examples, one batch at a time: what `single_step` and training's
    validation (`experiments.train.evaluate`) share. Yields (batch, out, errors) per batch:

    batch: `ds.make_batch` of the next `batch_size` of `ids` (default every example of `ds`, in order; the
    last batch may be shorter), without a held-out view, batch b's `num_views` views per example drawn from
    `np.random.default_rng([*view_seed, b])`; out = `run(gphys_jax.train.model_batch(batch))`, host arrays
    with dp f[B, O, 3] and dq f[B, O, 4] (any other keys pass through); errors =
    `metrics.single_step_errors` of out's (dp, dq) against the batch's: f64[n valid objects] each.
    `max_batches` > 0 stops after that many batches.

    The two callers pass different `view_seed`s and `run`s, on purpose, and keep different things:
      * views: validation draws batch b's from `[seed, 1, 0, b]` (`Dataset.batches`' key for epoch 0's
        batch b, what validation iterated before it shared this loop), `single_step` from `[seed, 1, b]`.
        Both seeds are `config.seed + 1` and, at `config.eval.batch_size` over the whole split, both passes
        see the same examples in the same batches, but not the same views: a run's final_metrics.json and
        its eval.json (the same checkpoint: `checkpoint.run_dirs`) differ by the view draw. Each
        keeps its key because changing either re-draws views: every selected checkpoint (selection.json)
        or every table number would change.
      * `run`: validation's is the training eval step (`gphys_jax.train.make_eval_step`: also the loss
        parts validation logs, on the training mesh, each batch at its own size); `single_step`'s is
        `_single_fn` (centres from a separate detector for kinds without one; every batch padded to one
        shape, one compilation per test set). A batch's shape can change the last digits of XLA's
        results, so neither path can take the other's batching without changing its numbers.
      * results: validation keeps means (logged, and what selects the checkpoint), `single_step` every
        example's errors (summaries, gain, pushed / others, errors.npz); for detection, validation keeps
        every batch's masks for one `detection_metrics` call, `single_step` the mask IoU of each batch
        (weighted by its objects: a test set's masks need not fit in memory), the same mean up to
        summation order.
    """
    from gphys_jax import metrics as mx
    from gphys_jax.train import model_batch
    ids = np.arange(len(ds)) if ids is None else np.asarray(ids)
    for bi, s in enumerate(range(0, len(ids), batch_size)):
        if max_batches and bi >= max_batches:
            return
        b = ds.make_batch(ids[s:s + batch_size], num_views, np.random.default_rng([*view_seed, bi]), with_view=False)
        out = run(model_batch(b))
        yield b, out, mx.single_step_errors(out["dp"], out["dq"], b["dp"], b["dq"], b["obj_valid"])


def single_step(params, ds, num_views: int, batch_size: int, seed: int = 0, max_examples: int = 0,
                det_params=None, progress: bool = False) -> dict:
    """Per-example single-step errors over the test split -> summaries (+ detection metrics);
    `progress`: a tqdm bar over the batches. `single_step_batches` with views from `[seed, 1, b]` and
    every batch padded to one shape (how and why training's validation differs: there)."""
    from tqdm import tqdm

    from gphys_jax import metrics as mx
    n_all = len(ds)
    ids = np.arange(n_all)
    if max_examples and max_examples < n_all:
        ids = np.sort(np.random.default_rng([seed, 3]).choice(n_all, max_examples, replace=False))
    errs = {k: [] for k in mx.SINGLE_STEP_ERRORS + ("traj", "dp_pred", "dp_true", "pushed")}
    det = {k: [] for k in ("det_boxes", "det_scores", "det_valid", "obj_box", "obj_valid")}
    mask_iou, n_gt_mask = 0.0, 0
    size = min(batch_size, len(ids))                          # every batch padded to this: one compilation

    def run(mb):
        return _head(jax.device_get(_single_fn(params, det_params, _pad_rows(mb, size))), len(mb["action"]))

    passes = single_step_batches(ds, num_views, batch_size, run, (seed, 1), ids)
    for b, out, e in tqdm(passes, total=-(-len(ids) // batch_size), desc=f"single step, {num_views} views",
                          disable=not progress, dynamic_ncols=True, leave=False):
        v = np.asarray(b["obj_valid"], bool)
        for k, x in e.items():
            errs[k].append(x)
        errs["traj"].append(np.broadcast_to(np.asarray(b["traj"])[:, None], v.shape)[v])
        errs["dp_pred"].append(np.asarray(out["dp"], np.float32)[v])
        errs["dp_true"].append(np.asarray(b["dp"], np.float32)[v])
        errs["pushed"].append((np.arange(v.shape[1])[None, :] == np.asarray(b["target"])[:, None])[v])
        if "det_boxes" in out:
            for k in ("det_boxes", "det_scores", "det_valid"):
                det[k].append(np.asarray(out[k]))
            det["obj_box"].append(b["obj_box"])
            det["obj_valid"].append(v)
            dm = mx.detection_metrics(out["det_boxes"], out["det_scores"], out["det_valid"], b["obj_box"], v,
                                      out["det_masks"], b["obj_occ"] >= 128, thresholds=())
            if dm["num_gt"]:
                mask_iou += dm["mask_iou"] * dm["num_gt"]
                n_gt_mask += dm["num_gt"]
    per = {k: np.concatenate(v) for k, v in errs.items()}
    res = {k: mx.summarize(v) for k, v in per.items() if k not in _NOT_ERRORS}
    res["gain"] = mx.displacement_gain(per["dp_pred"], per["dp_true"])
    res.update(_split_pushed(per, mx.SINGLE_STEP_ERRORS))
    res["_per_example"] = per                 # for errors.npz (paired comparisons, `experiments.compare`)
    res["num_examples"] = int(len(ids))
    res["num_test_examples"] = int(n_all)
    res["num_views"] = int(num_views)
    if det["det_boxes"]:
        cat = {k: np.concatenate(v) for k, v in det.items()}
        dm = mx.detection_metrics(cat["det_boxes"], cat["det_scores"], cat["det_valid"], cat["obj_box"], cat["obj_valid"])
        dm["mask_iou"] = mask_iou / n_gt_mask if n_gt_mask else float("nan")
        res["detection"] = dm
    return res


def _points_local(occ, grid, p0, q0, max_points=1500):
    """Occupied voxel centres (occupancy >= 0.5) of one object at t = 0 in its object frame: f64[n, 3]."""
    from experiments.report import _rot
    idx = np.argwhere(np.asarray(occ) >= 128)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(int)]
    lo, vs = np.asarray(grid["lo"], np.float64), float(grid["voxel_size"])
    world = lo + (idx + 0.5) * vs
    return (world - np.asarray(p0, np.float64)) @ _rot(q0)


def initial_observation(ds, a: dict, i: int, num_views: int, seed: int, t: int = 0) -> dict:
    """What a rollout of trajectory i starts from: its views at time t (default 0; num_views of the
    set's cameras, drawn from seed and i, the same for every t) and ground truth, one scene, no
    batch axis. a = ds.trajectory(i) -> dict(rgb u8[V, H, W, 3], depth f32[V, H, W] (m), K f32[V, 3, 3],
    T_wc f32[V, 4, 4], obj_pos f32[O, 3], obj_quat f32[O, 4], obj_box, obj_occ (at t), obj_valid bool[O])."""
    v = np.sort(np.random.default_rng([seed, 2, i]).choice(ds.n_cameras, num_views, replace=False))
    obs = {"rgb": a["rgb"][t, v], "depth": a["depth"][t, v].astype(np.float32) * np.float32(0.001),
           "K": a["K"][v], "T_wc": a["T_wc"][v], "obj_valid": a["obj_valid"]}
    obs.update({k: a[k][t] for k in ("obj_pos", "obj_quat", "obj_box", "obj_occ")})
    return obs


def multi_step(params, ds, num_views: int, batch_size: int, seed: int = 0, max_trajectories: int = 0,
               det_params=None, n_figure: int = 3, progress: bool = False, gt_masks: bool = True) -> dict:
    """Unroll from each test trajectory's t = 0 observation -> per-step summaries and figure examples.

    3D feature kinds: with skip connections ('skip'), without ('noskip'), with the other rollout
    background setting ('skip_bg' where the config leaves it off, 'skip_nobg' where it is on: eq. 4's
    crops as in the paper), all with the detector's masks in eq. 4; `gt_masks`
    adds 'skip_gtmask', the same as 'skip' with ground-truth occupancy masks (the ablation).
    `progress`: a tqdm bar over the batches."""
    from tqdm import tqdm

    from gphys_jax import metrics as mx
    from gphys_jax.model import kind_of
    cfg = params.config
    pose_model = kind_of(cfg).rollout_mode == "poses"
    # 3D kinds: skip, no skip, skip with the other rollout background setting, and the gt-mask ablation
    variants = ("skip",) if pose_model else (("skip", "noskip", "skip_nobg" if cfg.rollout_background else "skip_bg")
                                             + (("skip_gtmask",) if gt_masks else ()))
    n = ds.n_trajectories if not max_trajectories else min(max_trajectories, ds.n_trajectories)
    preds = {s: {"pos": [], "quat": []} for s in variants}
    gts = {"pos": [], "quat": [], "valid": [], "pushed": []}
    figs = []
    grid = ds.manifest["grid"]
    size = min(batch_size, n)                                 # every batch padded to this: one compilation
    for s in tqdm(range(0, n, batch_size), desc=f"multi-step, {num_views} views", disable=not progress,
                  dynamic_ncols=True, leave=False):
        ids = range(s, min(n, s + batch_size))
        cols: dict = {}
        acts, gp, gq = [], [], []
        trajs = []
        for i in ids:
            a = ds.trajectory(i)
            trajs.append(a)
            for k, x in initial_observation(ds, a, i, num_views, seed).items():
                cols.setdefault(k, []).append(x)
            acts.append(a["action"])
            gp.append(a["obj_pos"][1:])
            gq.append(a["obj_quat"][1:])
        obs = {k: np.stack(v) for k, v in cols.items()}
        outs = jax.device_get(_multi_fn(params, det_params, _pad_rows(obs, size),
                                        _pad_rows(np.stack(acts).astype(np.float32), size), variants))
        outs = [_head(o, len(ids)) for o in outs]
        for sk, o in zip(variants, outs):
            preds[sk]["pos"].append(np.asarray(o["pos"]))
            preds[sk]["quat"].append(np.asarray(o["quat"]))
        gts["pos"].append(np.stack(gp))
        gts["quat"].append(np.stack(gq))
        # zero motion: every object stays where it started, at every step
        gts.setdefault("pos0", []).append(np.stack([np.repeat(a["obj_pos"][:1], len(x), 0) for a, x in zip(trajs, gp)]))
        gts.setdefault("quat0", []).append(np.stack([np.repeat(a["obj_quat"][:1], len(x), 0) for a, x in zip(trajs, gq)]))
        gts["valid"].append(obs["obj_valid"])
        gts["pushed"].append(np.stack([_pushed_objects(a) for a in trajs]))
        for j, (i, a) in enumerate(zip(ids, trajs)):
            if len(figs) >= n_figure:
                break
            O = a["obj_pos"].shape[1]
            figs.append({
                "traj": int(i), "voxel": float(grid["voxel_size"]), "valid": a["obj_valid"].tolist(),
                "pose_model": pose_model,
                "points_local": [_points_local(a["obj_occ"][0, o], grid, a["obj_pos"][0, o], a["obj_quat"][0, o]).tolist()
                                 if a["obj_valid"][o] else [] for o in range(O)],
                "gt_pos": np.asarray(a["obj_pos"]).tolist(), "gt_quat": np.asarray(a["obj_quat"]).tolist(),
                "action": np.asarray(a["action"]).tolist(),
                "pred": {sk: {"pos": np.asarray(o["pos"][j]).tolist(), "quat": np.asarray(o["quat"][j]).tolist()}
                         for sk, o in zip(variants, outs)}})
    valid = np.concatenate(gts["valid"])
    gP, gQ = np.concatenate(gts["pos"]), np.concatenate(gts["quat"])
    res = {"pose_model": pose_model, "num_trajectories": int(n), "num_views": int(num_views)}
    per = {"traj": np.broadcast_to(np.arange(n)[:, None], valid.shape)[valid],
           "pushed": np.concatenate(gts["pushed"])[valid]}
    for name in ("skip", "noskip", *variants[2:]):            # variants[2:]: skip_bg / skip_nobg, skip_gtmask
        src = preds.get(name, preds["skip"])                 # pose models: one variant, reported twice
        e = mx.multistep_errors(np.concatenate(src["pos"]), np.concatenate(src["quat"]), gP, gQ, valid)
        res[name] = {"trans_mm": e["trans_mm"], "rot_deg": e["rot_deg"]}
        per[f"{name}_trans_mm"] = np.swapaxes(e["trans_mm_all"], 1, 2)[valid]        # [n valid objects, T]
        per[f"{name}_rot_deg"] = np.swapaxes(e["rot_deg_all"], 1, 2)[valid]
        res[name].update({f"{part}_{m}": [mx.summarize(x) for x in per[f"{name}_{m}"][sel].T]
                          for part, sel in (("pushed", per["pushed"]), ("others", ~per["pushed"]))
                          for m in ("trans_mm", "rot_deg")})
    e = mx.multistep_errors(np.concatenate(gts["pos0"]), np.concatenate(gts["quat0"]), gP, gQ, valid)
    res["zero"] = {"trans_mm": e["trans_mm"], "rot_deg": e["rot_deg"]}
    res["_per_example"] = per
    return res, figs


def _dataset_label(ds) -> str:
    c = ds.config
    if c.get("object_pool") == "novel" or not c.get("camera_ids", (0,)):
        return "novel"
    if len(c.get("effectors", ()) or ()) > 1:
        return "varfinger"
    return "test"


def evaluate_checkpoint(config, checkpoint: str, out: str, data: str | None = None, views=None,
                        boxes: str | None = None, extra: dict | None = None, batch_size: int = 0,
                        max_examples: int = 0, n_figure: int = 3, detector=None, multistep: bool = True,
                        log=print, progress: bool = True, gt_masks: bool = True) -> dict:
    """The library behind the CLI: evaluate, write eval.json + eval.md + PNGs in `out`, return the results.

    A number of views in `views` above a test set's cameras is a ConfigError (before any evaluation);
    `progress`: tqdm bars over each evaluation's batches; `gt_masks`: the multi-step ablation with
    ground-truth masks (`multi_step`)."""
    from envs.dataset import Dataset, DatasetError
    from experiments import report
    from experiments.train import _expect
    params, step = load_checkpoint(config, checkpoint, boxes, log)
    cfg = params.config
    det_params = None
    from gphys_jax.model import kind_of
    if cfg.boxes == "detected" and not kind_of(cfg).has_detector:
        if detector is None:
            raise ConfigError(f"--boxes detected for model kind {cfg.kind!r} needs a detector: "
                              f"--detector WORKDIR --detector-config CONFIG.py (an 'ours' run)")
        det_params, _ = detector
        det_params = det_params.with_config(boxes="detected")
    views = tuple(int(v) for v in (views or config.eval.num_views))
    bs = int(batch_size or config.eval.batch_size)
    sets = {}
    main_path = data or config.data.path
    expect = {k: v for k, v in _expect(config).items() if k != "n_objects"}   # any number of objects
    for label, path in [(None, main_path)] + list((extra or {}).items()):
        try:
            ds = Dataset(path, "test", expect=expect)
        except DatasetError as e:
            raise ConfigError(f"test set {path}: {e}") from None
        sets[label or _dataset_label(ds)] = ds
    for label, ds in sets.items():
        if max(views) > ds.n_cameras:
            raise ConfigError(f"--views {max(views)}: the {label} set {ds.path} has {ds.n_cameras} cameras "
                              f"(ask for 1 to {ds.n_cameras})")
    os.makedirs(out, exist_ok=True)
    res = {"meta": {"kind": cfg.kind, "boxes": cfg.boxes, "n_objects": cfg.num_objects, "config_name": config.name,
                    "checkpoint": os.path.abspath(checkpoint), "step": step, "seed": int(config.seed),
                    "views": list(views), "time": time.strftime("%Y-%m-%d %H:%M:%S")},
           "datasets": {}}
    seed = int(config.seed) + 1
    per_example = {}                           # errors.npz: "{set}|{views}|{single|multi}|{metric}" -> array
    for label, ds in sets.items():
        d = res["datasets"][label] = {"path": os.path.abspath(ds.path),
                                      "trajectories_sha256": ds.manifest.get("trajectories_sha256", ""),
                                      "n_trajectories": ds.n_trajectories,
                                      "n_examples": len(ds), "n_objects": int(ds.n_objects),
                                      "single_step": {}, "multistep": {}, "detection": {}}
        p_ds, det_ds = pad_objects(params, ds.n_objects), pad_objects(det_params, ds.n_objects)
        for v in views:
            t0 = time.time()
            s = single_step(p_ds, ds, v, bs, seed, max_examples, det_ds, progress)
            per_example.update({f"{label}|{v}|single|{k}": a for k, a in s.pop("_per_example").items()})
            if "detection" in s:
                d["detection"][str(v)] = s.pop("detection")
            d["single_step"][str(v)] = s
            log(f"{label} {v} views: translation {s['trans_mm']['mean']:.2f} ± {s['trans_mm']['std']:.2f} mm, "
                f"rotation {s['rot_deg']['mean']:.2f} ± {s['rot_deg']['std']:.2f} deg over {s['trans_mm']['n']} "
                f"examples; gain along the true motion {s['gain']['gain']:.2f} ({time.time() - t0:.1f} s)")
            if ds.n_objects > 1:
                log(f"{label} {v} views: pushed object {s['pushed_trans_mm']['mean']:.2f} mm "
                    f"(zero motion {s['pushed_zero_trans_mm']['mean']:.2f}, n {s['pushed_trans_mm']['n']}), "
                    f"others {s['others_trans_mm']['mean']:.2f} mm (zero motion {s['others_zero_trans_mm']['mean']:.2f}, "
                    f"n {s['others_trans_mm']['n']})")
            if multistep:
                m, figs = multi_step(p_ds, ds, v, bs, seed, max_examples and max(1, max_examples // ds.n_steps),
                                     det_ds, n_figure if v == views[0] else 0, progress, gt_masks)
                per_example.update({f"{label}|{v}|multi|{k}": a for k, a in m.pop("_per_example").items()})
                d["multistep"][str(v)] = m
                if figs:
                    d["figure_examples"] = figs
    write_json_atomic(os.path.join(out, "eval.json"), res, sort_keys=False)
    write_npz_atomic(os.path.join(out, "errors.npz"),
                     {**per_example, **{"meta|" + k: np.asarray(str(v)) for k, v in res["meta"].items()},
                      **{f"path|{k}": np.asarray(d["path"]) for k, d in res["datasets"].items()},
                      **{f"sha|{k}": np.asarray(d["trajectories_sha256"]) for k, d in res["datasets"].items()
                         if d["trajectories_sha256"]}})
    rep = report.build_report([res], out, figures=True, stem="eval")
    res["figures"] = rep["figures"]
    write_json_atomic(os.path.join(out, "eval.json"), res, sort_keys=False)
    log(f"wrote {os.path.join(out, 'eval.json')}, errors.npz (per example: `python -m experiments.compare`) "
        f"and eval.md ({len(rep['figures'])} figures)")
    return res


def config_from_workdir(workdir: str):
    """The ConfigDict a training run saved as WORKDIR/config.json (lists back to tuples)."""
    from experiments.checkpoint import run_config
    saved = run_config(workdir)
    if saved is None:
        raise ConfigError(f"no config.json in {workdir}: pass --detector-config CONFIG.py")
    return saved


def main(argv) -> None:
    config, ex = cli.parse_args(argv, extra={"checkpoint": None, "data": None, "out": None, "views": None,
                                             "boxes": None, "extra": None, "batch-size": 0, "max-examples": 0,
                                             "figures": 3, "detector": None, "detector-config": None,
                                             "multistep": True, "gt-masks": True, "no_progress": False})
    if not ex["checkpoint"]:
        raise ConfigError("missing --checkpoint DIR (a training workdir or its checkpoints/ folder)")
    if ex["boxes"] not in (None, "gt", "detected"):
        raise ConfigError(f"--boxes must be 'gt' or 'detected', got {ex['boxes']!r}")
    views = None
    if ex["views"]:
        try:
            views = [int(v) for v in str(ex["views"]).split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"--views expects numbers like 3 or 3,1; got {ex['views']!r}") from None
        if any(v < 1 or v > 27 for v in views):
            raise ConfigError(f"--views {ex['views']!r}: each number of views must be in [1, 27]")
    extra = {}
    for item in (ex["extra"] or "").split(","):
        if item.strip():
            if "=" not in item:
                raise ConfigError(f"--extra expects label=DIR[,label=DIR], got {item!r}")
            k, v = item.split("=", 1)
            extra[k.strip()] = v.strip()
    detector = None
    if ex["detector"]:
        if ex["detector-config"]:
            dcfg, dval = cli.load_config_file(ex["detector-config"])
            if dval:
                dval(dcfg)
        else:  # the detector run's own config.json (written by experiments.train), overrides included
            dcfg = config_from_workdir(ex["detector"])
        detector = load_checkpoint(dcfg, ex["detector"], "detected")
    from experiments.checkpoint import run_dirs
    workdir, _ = run_dirs(ex["checkpoint"])
    boxes = ex["boxes"] or config.model.boxes
    out = ex["out"] or os.path.join(workdir, f"eval_{boxes}")
    evaluate_checkpoint(config, ex["checkpoint"], out, data=ex["data"], views=views, boxes=ex["boxes"],
                        extra=extra, batch_size=int(ex["batch-size"]), max_examples=int(ex["max-examples"]),
                        n_figure=int(ex["figures"]), detector=detector, multistep=bool(ex["multistep"]),
                        progress=not ex["no_progress"], gt_masks=bool(ex["gt-masks"]))


if __name__ == "__main__":
    cli.run_main(main)
