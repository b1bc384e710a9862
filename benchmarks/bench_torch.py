"""ours' training forward and backward, JAX against its PyTorch twin (eager and torch.compile), same weights.

    python benchmarks/bench_torch.py --out torch.json                      # GPU: the config's shapes, f32 and bf16
    python benchmarks/bench_torch.py --small --out /tmp/torch_small.json   # CPU check, about a minute
    python benchmarks/bench_torch.py --small --check-only                  # the agreement check alone (tests/)
    # torch in another venv: --torch-site /tmp/tvenv/lib/python3.11/site-packages (or GPHYS_TORCH_SITE=DIR)
    # on the GPU machine (its python has torch): T=590 bash scripts/device/run.sh bench_torch

PyTorch is a dependency of this script only (benchmarks/torch_twin.py is the twin), not of the package.

Model: the config's (--config, default experiments/configs/paper_1obj.py: 'ours' with the push-frame head,
16^3 crops at 1.5 scene voxels, action gain 4), built by experiments.train.build_model_config, with the
view decoder off (nothing of the motion reads it). Shapes from the config: train.num_views views of
data.image_size RGB-D, the data.grid_shape grid, model.feat memory channels, data.n_objects objects per
scene; batch sizes train.batch_size and 32 (--batch-sizes). --small: 2 scenes of 2 objects (one a padding
object), 2 views of 32x32, a 16^3 grid of 2 cm voxels, the config's channels, crops and head, compiled
by XLA without its costly optimisations (SMALL_XLA_FLAGS). Parameters: random, of the model's shapes
(`init_jax`). Inputs: random images and depth, cameras as envs places them, objects and pushes on the
table (`make_inputs`).

What is timed, per framework, variant, precision and batch:
  fwd      the model's predicted motion per object, dp f32[B, O, 3] and dq f32[B, O, 4] (eq. 1's inputs),
           from the views and the gt object centres, as gphys_jax.model.model_losses computes it: the kind's
           perceive (train=True, boxes='gt') then predict, i.e. scene encoder -> M, a crop of M at each
           object, the crop and the push turned into the push's frame, the action fields, the dynamics
           head, the motion turned back to the world frame. perceive also runs the detector, which nothing
           of the motion reads (no dyn_mask_input), so XLA drops it; the twin has none.
  fwd+bwd  the value of s = sum(dp * w_dp) + sum(dq * w_dq) (w: fixed random arrays) and its gradient with
           respect to every parameter the motion depends on (unet2d, view3d, agg3d, dynamics).
JAX: jax.jit of each; bf16 = ModelConfig.compute_dtype 'bfloat16' (f32 params cast inside). PyTorch:
benchmarks.torch_twin.OursTorch eager and torch.compile(mode=--compile-mode, dynamic=False; a fresh
torch._dynamo state per row), fwd under no_grad; bf16 = torch.autocast(bfloat16) over f32 params. f32
uses TF32 tensor cores in both frameworks, as XLA's default precision does for f32 convolutions and dots
(cuDNN allow_tf32 is torch's default for convolutions; its matmuls get TF32 from --torch-matmul-tf32 'on',
the default; both flags recorded). --torch-padding: 'exact' (default: flax's (0, 1)
'SAME' padding of stride-2 convs as F.pad, the network checked equal) or 'symmetric' (padding=1, what
one writes in PyTorch; the same FLOPs; the check still runs on the exact twin, and the rows' agreement
column shows how far the symmetric network is from it). Both frameworks share the card:
XLA_PYTHON_CLIENT_PREALLOCATE=false unless set, so JAX takes memory as it needs it.

Timing: wall clock of each call until its results are ready (JAX block_until_ready; torch
cuda.synchronize), median of --iters calls after --warmup, alternating two input sets staged on the device.
compile s = the first fwd and the first fwd+bwd call together (JAX: jit compile; torch.compile: Dynamo and
Inductor; eager: cuDNN autotuning). ex/s = batch / fwd+bwd ms. agreement = relative L2 error of the row's
motion (dp and dq's vector part, on input set 0) against the JAX f32 row of the same batch.

Agreement check, before timing (f32, TF32 off in both: JAX default_matmul_precision 'highest', torch
allow_tf32 off): the JAX parameters are copied into the twin (benchmarks.torch_twin.load_flax_params) and
on one batch of --check-batch scenes the relative L2 errors of M, of the crops, the turned crops, the
action fields and dp, dq are measured, and (unless --no-check-grads) of the gradient of s. The crop and
the frame turn are also checked alone, the twin's trilinear sampling fed JAX's own M and crops. A check
over --tol fails the run (exit 1) before any timing.

Rows: JAX and torch.compile for every batch and precision first, eager last, so that a run cut short by a
time limit keeps the comparison the aim is about (JAX at least 1.2x torch.compile's fwd+bwd).
Prints a table (framework, variant, dtype, batch, fwd ms, fwd+bwd ms, ex/s, compile s, agreement) and the
JAX speed-up over each torch variant; writes JSON to --out after every row (`complete` once done) with
the card, the commit and the command.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import platform
import shlex
import statistics
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks.check_speed import commit  # noqa: E402  (what every benchmark result records)

TRAINED = ("unet2d", "view3d", "agg3d", "dynamics")   # the parameters the motion depends on
SMALL_GRID = ((-0.16, -0.16, -0.02), (0.16, 0.16, 0.30), (16, 16, 16))
SMALL_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
TOL = dict(geometry=1e-5, network=1e-4, grads=1e-3)     # --tol's defaults per kind of check (f32, TF32 off)


def parse_args(argv=None):
    """The command line (see the module docstring) -> argparse.Namespace."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="")
    p.add_argument("--small", action="store_true", help="tiny shapes on the CPU (a check, not a measurement)")
    p.add_argument("--config", default=os.path.join(ROOT, "experiments", "configs", "paper_1obj.py"))
    p.add_argument("--batch-sizes", default=None, help="comma list (default: train.batch_size and 32; --small: 2)")
    p.add_argument("--dtypes", default=None, help="comma list of f32 | bf16 (default both; --small: f32)")
    p.add_argument("--variants", default=None,
                   help="comma list of jax | compile | eager (default all; --small: jax,eager)")
    p.add_argument("--compile-mode", default="default", help="torch.compile mode")
    p.add_argument("--torch-matmul-tf32", default="on", choices=("on", "off"),
                   help="torch f32 matmuls in TF32 (on: as XLA's default precision; off: torch's default)")
    p.add_argument("--torch-padding", default="exact", choices=("exact", "symmetric"))
    p.add_argument("--iters", type=int, default=None, help="timed calls (default 20; --small: 2)")
    p.add_argument("--warmup", type=int, default=None, help="untimed calls after the first (default 3; --small: 1)")
    p.add_argument("--check-only", action="store_true", help="the agreement check, no timing")
    p.add_argument("--no-check", action="store_true", help="skip the agreement check")
    p.add_argument("--no-check-grads", action="store_true", help="check outputs only, not gradients")
    p.add_argument("--check-batch", type=int, default=2)
    p.add_argument("--tol", type=float, default=None,
                   help=f"one tolerance for every check instead of {TOL} (geometry / network outputs / grads)")
    p.add_argument("--torch-threads", type=int, default=None,
                   help="torch CPU threads (default: torch's; --small: 1, as a loaded 2-core VM runs torch's "
                   "OpenMP threads tens of times slower than one)")
    p.add_argument("--torch-site", default=os.environ.get("GPHYS_TORCH_SITE", ""),
                   help="a site-packages dir holding torch, appended to sys.path")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name, allowed in (("dtypes", {"f32", "bf16"}), ("variants", {"jax", "compile", "eager"})):
        v = getattr(args, name)
        if v is not None and (not v or set(v.split(",")) - allowed):
            p.error(f"--{name} {v!r}: a comma list of {' | '.join(sorted(allowed))}")
    return args


# ----------------------------------------------------------------------------------------------
# the model and its inputs


def model_setup(config_path: str, small: bool):
    """-> (ModelConfig in f32, views V, objects O, default batch sizes) from an experiments config file;
    --small shrinks the grid, images and batch (channels, crop and head stay the config's)."""
    from envs.cli import load_config_file
    from experiments.train import build_model_config
    from gphys_jax import geometry as geo

    config, _ = load_config_file(config_path)
    cfg = build_model_config(config)
    V, O = int(config.train.num_views), int(config.data.n_objects)
    batches = sorted({int(config.train.batch_size), 32})
    if small:
        V, O, batches = 2, 2, [2]
        cfg = dataclasses.replace(cfg, grid=geo.GridSpec(*SMALL_GRID), image_hw=(32, 32), num_objects=O)
    cfg = dataclasses.replace(cfg, view_prediction=False, compute_dtype="float32")
    check_supported(cfg)
    return cfg, V, O, batches


def check_supported(cfg) -> None:
    """SystemExit naming the field if the twin does not implement this ModelConfig."""
    bad = [(k, v) for k, v, ok in (("kind", cfg.kind, cfg.kind in ("ours", "ours-depth")),
                                   ("norm", cfg.norm, cfg.norm == "group"),
                                   ("dyn_push_vector", cfg.dyn_push_vector, not cfg.dyn_push_vector),
                                   ("dyn_mask_input", cfg.dyn_mask_input, not cfg.dyn_mask_input),
                                   ("dyn_fc_norm", cfg.dyn_fc_norm, not cfg.dyn_fc_norm)) if not ok]
    if bad:
        raise SystemExit("bench_torch: the PyTorch twin does not implement "
                         + ", ".join(f"model.{k}={v!r}" for k, v in bad))


def twin_kwargs(cfg) -> dict:
    """benchmarks.torch_twin.OursTorch's keyword arguments for a ModelConfig."""
    from gphys_jax.model import kind_of
    g = cfg.grid
    return dict(grid_lo=g.lo, grid_hi=g.hi, grid_shape=g.shape, unet2d_features=cfg.unet2d_features,
                feat2d=cfg.feat2d, out_stride=cfg.out_stride, unet3d_channels=cfg.unet3d_channels,
                feat_view=cfg.feat_view, feat=cfg.feat, depth_only=kind_of(cfg).input == "depth",
                crop_size=cfg.crop_size, crop_scale=cfg.crop_scale, dyn_channels=cfg.dyn_channels,
                dyn_strides=cfg.dyn_strides, dyn_hidden=cfg.dyn_hidden, dp_scale=cfg.dp_scale,
                push_frame=cfg.dyn_push_frame, effector_radius=cfg.effector_radius,
                effector_length=cfg.effector_length, push_height=cfg.push_height, softness=cfg.softness,
                flow_scale=cfg.flow_scale, action_gain=cfg.action_gain)


def make_inputs(cfg, B: int, V: int, O: int, seed: int) -> dict:
    """A numpy batch: rgb f32[B, V, H, W, 3] in [0, 1], depth f32[B, V, H, W] (10% no-return zeros), K, T_wc
    (cameras 1 m from (0, 0, 0.1) looking at it, as in envs), obj_pos f32[B, O, 3] in the middle 60% of the
    grid's xy, 6 cm above its floor, obj_quat f32[B, O, 4] (random yaw), obj_valid bool[B, O] (with O > 1 the
    last scene's last object is padding), action f32[B, 4] (a push from 8-15 cm away through object 0's
    centre, +- 5 cm), and the fixed weights w_dp f32[B, O, 3], w_dq f32[B, O, 4] of the scalar s."""
    from benchmarks.bench_train import look_at
    rng = np.random.default_rng(seed)
    H, W = cfg.image_hw
    lo, hi = np.asarray(cfg.grid.lo), np.asarray(cfg.grid.hi)
    f = (H / 2) / np.tan(np.deg2rad(45.0) / 2)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float32)
    T = np.zeros((B, V, 4, 4), np.float32)
    for b in range(B):
        for v in range(V):
            az, el = np.deg2rad(rng.uniform(-90, 90)), np.deg2rad(rng.choice([20.0, 40.0, 60.0]))
            T[b, v] = look_at(np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]) + [0, 0, 0.1])
    depth = rng.uniform(0.7, 1.3, (B, V, H, W)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0
    mid, half = (lo[:2] + hi[:2]) / 2, 0.3 * (hi[:2] - lo[:2])
    pos = np.concatenate([mid + rng.uniform(-half, half, (B, O, 2)), np.full((B, O, 1), lo[2] + 0.06)], -1)
    yaw = rng.uniform(-np.pi, np.pi, (B, O))
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
    valid = np.ones((B, O), bool)
    if O > 1:
        valid[-1, -1] = False
    th, dist = rng.uniform(-np.pi, np.pi, B), rng.uniform(0.08, 0.15, B)
    start = pos[:, 0, :2] - dist[:, None] * np.stack([np.cos(th), np.sin(th)], -1)
    action = np.concatenate([start, pos[:, 0, :2] + rng.uniform(-0.05, 0.05, (B, 2))], -1)
    f32 = lambda a: np.asarray(a, np.float32)
    return dict(rgb=f32(rng.uniform(0, 1, (B, V, H, W, 3))), depth=depth, K=f32(np.broadcast_to(K, (B, V, 3, 3))),
                T_wc=T, obj_pos=f32(pos), obj_quat=f32(quat), obj_valid=valid, action=f32(action),
                w_dp=f32(rng.normal(size=(B, O, 3))), w_dq=f32(rng.normal(size=(B, O, 4))))


TORCH_ARGS = ("rgb", "depth", "K", "T_wc", "obj_pos", "action", "obj_valid")   # OursTorch.forward's, in order


# ----------------------------------------------------------------------------------------------
# JAX


def init_jax(cfg, seed: int) -> dict:
    """Random parameters of the model's shapes (the detector's too) as numpy: kernels N(0, 1 / fan-in),
    biases and GroupNorm offsets N(0, 0.1^2), GroupNorm scales 1 + N(0, 0.1^2). Not gphys_jax's initialisers
    (zero biases, unit scales and a tiny motion layer would leave their copy unchecked and the motion near
    zero); the shapes come from `init_params` traced, not run (its CPU compile takes longer than the check)."""
    import jax
    from gphys_jax.model import init_params
    shapes = jax.eval_shape(lambda: init_params(cfg, 0).variables["params"])
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = getattr(path[-1], "key", str(path[-1]))
        if name == "kernel":
            return (rng.normal(size=leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))).astype(np.float32)
        return ((name == "scale") + 0.1 * rng.normal(size=leaf.shape)).astype(np.float32)
    return jax.tree_util.tree_map_with_path(draw, shapes)


class JaxModel:
    """Jitted functions of the trained parameters tp = {k: params[k] for k in TRAINED} and a batch dict:
    fwd(tp, obs) -> (dp, dq); fwdbwd(tp, obs) -> (s, grads of s like tp); parts(tp, obs) -> the check's
    intermediates (M, crops, turned, fields, yaw, act, dp, dq)."""

    def __init__(self, cfg, params: dict, dtype: str):
        import jax
        import jax.numpy as jnp
        from gphys_jax.kinds.ours import _action_fields
        from gphys_jax.model import kind_of, push_frame, turn_crops

        cfg = dataclasses.replace(cfg, compute_dtype="bfloat16" if dtype == "bf16" else "float32")
        kind = kind_of(cfg)
        frozen = {k: v for k, v in params.items() if k not in TRAINED}
        self.tp = {k: params[k] for k in TRAINED}

        def perceive(tp, obs):
            variables = {"params": {**frozen, **tp}}
            state, _, _ = kind.perceive(variables, cfg, obs, True, "gt")      # model_losses' call
            return variables, state

        def motion(tp, obs):
            variables, state = perceive(tp, obs)
            return kind.predict(variables, cfg, state, obs["action"])

        def score(tp, obs):
            dp, dq = motion(tp, obs)
            return jnp.sum(dp * obs["w_dp"]) + jnp.sum(dq * obs["w_dq"])

        def parts(tp, obs):       # the calls kinds.ours._predict makes, kept apart
            variables, state = perceive(tp, obs)
            B, O = state.pos.shape[:2]
            S = cfg.crop_size
            out = dict(M=state.memory, crops=state.crops)
            act = obs["action"]
            if cfg.dyn_push_frame:
                yaw, act = push_frame(state.pos, act)
                voxel = jnp.asarray(cfg.grid.voxel_size, jnp.float32) * cfg.crop_scale
                crops = state.crops.reshape(B * O, S, S, S, -1).astype(cfg.dtype)
                out.update(yaw=yaw, turned=turn_crops(crops, jnp.repeat(yaw, O), voxel))
            out.update(act=act, fields=_action_fields(cfg, state, act))
            out["dp"], out["dq"] = kind.predict(variables, cfg, state, obs["action"])
            return out

        self.fwd = jax.jit(motion)
        self.fwdbwd = jax.jit(jax.value_and_grad(score))
        self.parts = jax.jit(parts)


def block(x):
    """x (any pytree of JAX arrays) once every array in it is computed."""
    import jax
    return jax.block_until_ready(x)


# ----------------------------------------------------------------------------------------------
# PyTorch


def torch_model(cfg, params: dict, padding: str, device):
    """OursTorch with the JAX parameters copied in."""
    from benchmarks import torch_twin as tt
    m = tt.OursTorch(**twin_kwargs(cfg), exact=(padding == "exact")).to(device)
    tt.load_flax_params(m, {k: params[k] for k in TRAINED})
    return m


def to_torch(batch: dict, device) -> dict:
    """A numpy batch (`make_inputs`) as torch tensors of the same shapes and dtypes on `device`."""
    import torch
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in batch.items()}


@contextlib.contextmanager
def no_tf32():
    """TF32 off in both frameworks (JAX: traced under 'highest' precision, off the CPU backend only, where
    f32 is f32 anyway and the timing rows then reuse the check's compiles; torch: the allow_tf32 flags)."""
    import jax
    import torch
    old = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    prec = jax.default_matmul_precision("highest") if jax.default_backend() != "cpu" else contextlib.nullcontext()
    try:
        with prec:
            yield
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = old


def torch_score(model, tb: dict):
    """The scalar s = sum(dp * w_dp) + sum(dq * w_dq) of the twin's motion on a torch batch: f32[]."""
    dp, dq = model(*(tb[k] for k in TORCH_ARGS))
    return (dp.float() * tb["w_dp"]).sum() + (dq.float() * tb["w_dq"]).sum()


# ----------------------------------------------------------------------------------------------
# the agreement check


def rel(a, b) -> float:
    """Relative L2 error of a against the reference b."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def motion_vec(dp, dq) -> np.ndarray:
    """dp and dq's vector part, flattened: what the agreement column compares (dq's w is ~1 everywhere)."""
    return np.concatenate([np.asarray(dp, np.float32).ravel(), np.asarray(dq, np.float32)[..., 1:].ravel()])


def agreement(cfg, params, V, O, args, device, jm=None) -> dict:
    """The check of the module docstring: {name: relative L2 error, ...}, on check_batch scenes; `jm`: the
    f32 JaxModel to use (default a new one)."""
    import torch
    from benchmarks import torch_twin as tt
    B = args.check_batch
    batch = make_inputs(cfg, B, V, O, args.seed + 100)
    S = cfg.crop_size
    jm = jm or JaxModel(cfg, params, "f32")
    tm = torch_model(cfg, params, "exact", device)
    tb = to_torch(batch, device)
    cl = lambda a: np.array(np.moveaxis(np.asarray(a), -1, 1))     # JAX channels-last -> torch channels-first (a copy)
    flat = lambda a: np.asarray(a).reshape((B * O,) + np.shape(a)[2:])   # [B, O, ...] -> [B * O, ...]
    out = {"batch": B, "params_jax": int(sum(np.size(x) for x in _leaves(jm.tp))),
           "params_torch": tt.param_count(tm)}
    with no_tf32():
        jp = {k: np.asarray(v) for k, v in block(jm.parts(jm.tp, batch)).items()}
        with torch.no_grad():
            tp = tm.parts(*(tb[k] for k in TORCH_ARGS))
            tp = {k: (None if v is None else v.cpu().numpy()) for k, v in tp.items()}
            # the sampling maths alone: the twin's crop of JAX's M, its turn of JAX's crops, its fields of JAX's push
            crop_alone = tm.crop_objects(torch.from_numpy(cl(jp["M"])).to(device), tb["obj_pos"]).cpu().numpy()
            act = np.broadcast_to(np.asarray(jp["act"], np.float32).reshape(B, -1, 4), (B, O, 4)).copy()
            fields_alone = tm.action_fields(tb["obj_pos"], torch.from_numpy(act).to(device)).cpu().numpy()
            turn_alone = None
            if cfg.dyn_push_frame:
                turn_alone = tm.turn(torch.from_numpy(cl(flat(jp["crops"]))).to(device),
                                     torch.from_numpy(np.repeat(jp["yaw"], O)).to(device)).cpu().numpy()
        out.update(rel_err_M=rel(tp["M"], cl(jp["M"])), max_abs_err_M=float(np.max(np.abs(tp["M"] - cl(jp["M"])))),
                   rel_err_crop_alone=rel(crop_alone, cl(flat(jp["crops"]))),
                   rel_err_crops=rel(tp["crops"], cl(flat(jp["crops"]))),
                   rel_err_fields=rel(tp["fields"], cl(flat(jp["fields"]))),
                   rel_err_fields_alone=rel(fields_alone, cl(flat(jp["fields"]))),
                   rel_err_dp=rel(tp["dp"], jp["dp"]), rel_err_dq=rel(tp["dq"], jp["dq"]),
                   rel_err_motion=rel(motion_vec(tp["dp"], tp["dq"]), motion_vec(jp["dp"], jp["dq"])))
        if cfg.dyn_push_frame:
            out.update(rel_err_turn_alone=rel(turn_alone, cl(jp["turned"])),
                       rel_err_turned=rel(tp["turned"], cl(jp["turned"])), rel_err_yaw=rel(tp["yaw"], jp["yaw"]))
        if not args.no_check_grads:
            s_j, g_j = block(jm.fwdbwd(jm.tp, batch))
            for p in tm.parameters():
                p.grad = None
            s_t = torch_score(tm, tb)
            s_t.backward()
            g_j = tt.torch_arrays(tm, _device_get(g_j))
            names = [n for n, _ in tm.named_parameters()]
            g_t = {n: p.grad.cpu().numpy() for n, p in tm.named_parameters()}
            per = {n: rel(g_t[n], g_j[n]) for n in names}
            worst = max(per, key=per.get)
            out.update(rel_err_score=rel(s_t.item(), float(s_j)),
                       rel_err_grads=rel(np.concatenate([g_t[n].ravel() for n in names]),
                                         np.concatenate([g_j[n].ravel() for n in names])),
                       worst_grad_tensor=worst, rel_err_worst_grad=per[worst])
    return out


def _device_get(tree):
    """A pytree of JAX arrays as numpy arrays."""
    import jax
    return jax.device_get(tree)


def _leaves(tree):
    """The leaves of a pytree."""
    import jax
    return jax.tree.leaves(tree)


def check_failures(chk: dict, tol: float | None) -> list:
    """The checks over their tolerance, as 'name err > tol' strings."""
    kinds = {"geometry": ("rel_err_crop_alone", "rel_err_turn_alone", "rel_err_fields_alone", "rel_err_yaw"),
             "network": ("rel_err_M", "rel_err_crops", "rel_err_turned", "rel_err_fields", "rel_err_dp",
                         "rel_err_dq", "rel_err_motion", "rel_err_score"),
             "grads": ("rel_err_grads",)}
    bad = [f"params {chk['params_jax']} (JAX) != {chk['params_torch']} (torch)"] \
        if chk["params_jax"] != chk["params_torch"] else []
    for kind, names in kinds.items():
        t = TOL[kind] if tol is None else tol
        bad += [f"{n} {chk[n]:.2e} > {t:.0e}" for n in names if n in chk and not chk[n] <= t]
    return bad


# ----------------------------------------------------------------------------------------------
# timing


def time_calls(call, sync, n_sets: int, iters: int, warmup: int):
    """Median and all wall-clock ms of `iters` calls call(i % n_sets), each synced, after `warmup` calls."""
    for i in range(warmup):
        sync(call(i % n_sets))
    ts = []
    for i in range(iters):
        t0 = time.perf_counter()
        sync(call(i % n_sets))
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), ts


def jax_row(jm, sets, iters, warmup) -> dict:
    """fwd and fwd+bwd timings of one JAX model on device-staged input sets, and its motion on set 0."""
    import jax
    import jax.numpy as jnp
    tp = jax.device_put(jm.tp)
    dev = [jax.device_put(s) for s in sets]
    t0 = time.perf_counter()
    block(jm.fwd(tp, dev[0]))
    block(jm.fwdbwd(tp, dev[0]))
    compile_s = time.perf_counter() - t0
    f_ms, f_all = time_calls(lambda i: jm.fwd(tp, dev[i]), block, len(dev), iters, warmup)
    b_ms, b_all = time_calls(lambda i: jm.fwdbwd(tp, dev[i]), block, len(dev), iters, warmup)
    s, g = jm.fwdbwd(tp, dev[0])
    finite = bool(jnp.isfinite(s)) and all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(g))
    dp, dq = jm.fwd(tp, dev[0])
    return dict(fwd_ms=f_ms, fwdbwd_ms=b_ms, compile_s=compile_s, finite=finite, fwd_all=f_all, fwdbwd_all=b_all,
                motion=motion_vec(dp, dq))


def torch_row(model, variant, dtype, sets, iters, warmup, compile_mode, device) -> dict:
    """fwd and fwd+bwd timings of the twin (eager or torch.compile'd), and its motion on set 0."""
    import torch
    run = model
    if variant == "compile":
        torch._dynamo.reset()
        run = torch.compile(model, mode=None if compile_mode == "default" else compile_mode, dynamic=False)
    params = list(model.parameters())
    ac = lambda: torch.autocast(device.type, dtype=torch.bfloat16, enabled=(dtype == "bf16"))
    tin = [to_torch(s, device) for s in sets]
    sync = (lambda _: torch.cuda.synchronize()) if device.type == "cuda" else (lambda _: None)

    def fwd(i):
        with torch.no_grad(), ac():
            return run(*(tin[i][k] for k in TORCH_ARGS))

    def fwdbwd(i):
        for p in params:
            p.grad = None
        with ac():
            s = torch_score(run, tin[i])
        s.backward()
        return s

    t0 = time.perf_counter()
    sync(fwd(0))
    sync(fwdbwd(0))
    compile_s = time.perf_counter() - t0
    f_ms, f_all = time_calls(fwd, sync, len(tin), iters, warmup)
    b_ms, b_all = time_calls(fwdbwd, sync, len(tin), iters, warmup)
    s = fwdbwd(0)
    finite = bool(torch.isfinite(s)) and all(bool(torch.isfinite(p.grad).all()) for p in params if p.grad is not None)
    dp, dq = fwd(0)
    return dict(fwd_ms=f_ms, fwdbwd_ms=b_ms, compile_s=compile_s, finite=finite, fwd_all=f_all, fwdbwd_all=b_all,
                motion=motion_vec(dp.float().cpu().numpy(), dq.float().cpu().numpy()))


# ----------------------------------------------------------------------------------------------


def print_table(rows) -> None:
    """The rows as the table of the module docstring, on stdout."""
    print(f"\n{'framework':<9} {'variant':<8} {'dtype':<5} {'batch':>5} {'fwd ms':>9} {'fwd+bwd ms':>11} "
          f"{'ex/s':>9} {'compile s':>10} {'agreement':>10}")
    for r in rows:
        head = f"{r['framework']:<9} {r['variant']:<8} {r['dtype']:<5} {r['batch']:>5}"
        if "error" in r:
            print(f"{head} error: {r['error'][:70]}")
            continue
        ag = "" if r.get("agreement") is None else f"{r['agreement']:.1e}"
        print(f"{head} {r['fwd_ms']:>9.2f} {r['fwdbwd_ms']:>11.2f} {r['examples_per_s']:>9.1f} "
              f"{r['compile_s']:>10.1f} {ag:>10}")


def speedups(rows) -> dict:
    """{'dtype/batch/variant': {'fwd': torch ms / JAX ms, 'fwdbwd': ...}} (> 1: JAX faster)."""
    ok = [r for r in rows if "error" not in r]
    out = {}
    for j in (r for r in ok if r["framework"] == "jax"):
        for t in (r for r in ok if r["framework"] == "torch" and (r["dtype"], r["batch"]) == (j["dtype"], j["batch"])):
            out[f"{j['dtype']}/{j['batch']}/{t['variant']}"] = {"fwd": t["fwd_ms"] / j["fwd_ms"],
                                                                "fwdbwd": t["fwdbwd_ms"] / j["fwdbwd_ms"]}
    return out


def main(argv=None):
    """Run the check and the rows the command line asks for; -> the result dict (also written to --out)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.torch_site:
        sys.path.append(args.torch_site)
    if args.small:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_backend_optimization_level" not in flags:   # a check, not a measurement: compile fast
            os.environ["XLA_FLAGS"] = f"{flags} {SMALL_XLA_FLAGS}".strip()
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")    # both frameworks share the card's memory
    import jax
    try:
        import torch
    except ImportError:
        raise SystemExit("bench_torch: torch is not importable (pass --torch-site DIR or set GPHYS_TORCH_SITE)")
    from envs.fileio import write_json_atomic

    cfg, V, O, batches = model_setup(args.config, args.small)
    if args.batch_sizes:
        batches = [int(b) for b in args.batch_sizes.split(",") if b]
    dtypes = (args.dtypes or ("f32" if args.small else "f32,bf16")).split(",")
    variants = (args.variants or ("jax,eager" if args.small else "jax,compile,eager")).split(",")
    iters = args.iters or (2 if args.small else 20)
    warmup = args.warmup if args.warmup is not None else (1 if args.small else 3)
    device = torch.device("cuda" if torch.cuda.is_available() and not args.small else "cpu")
    torch.backends.cudnn.benchmark = True
    # f32 rows: TF32 for matmuls as for convolutions, as XLA's default precision does on this card
    # (torch's own default leaves f32 matmuls in full f32); the agreement check turns both off (no_tf32)
    torch.backends.cuda.matmul.allow_tf32 = args.torch_matmul_tf32 == "on"
    threads = args.torch_threads if args.torch_threads is not None else (1 if args.small else None)
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(args.seed)

    H, W = cfg.image_hw
    res = {"card": jax.devices()[0].device_kind, "torch_card": torch.cuda.get_device_name() if device.type == "cuda"
           else platform.processor() or "cpu", "commit": commit(),
           "command": shlex.join(["python", os.path.relpath(os.path.abspath(__file__), ROOT), *argv]),
           "config": os.path.relpath(os.path.abspath(args.config), ROOT), "small": args.small,
           "shape": dict(views=V, image_hw=[H, W], grid=list(cfg.grid.shape), feat=cfg.feat, objects=O,
                         crop_size=cfg.crop_size, crop_scale=cfg.crop_scale, push_frame=cfg.dyn_push_frame),
           "jax": jax.__version__, "jax_device": str(jax.devices()[0]), "torch": torch.__version__,
           "torch_device": str(device), "torch_cuda": torch.version.cuda,
           "cudnn": torch.backends.cudnn.version() if device.type == "cuda" else None,
           "torch_cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
           "torch_matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32, "torch_threads": torch.get_num_threads(),
           "torch_padding": args.torch_padding, "compile_mode": args.compile_mode, "iters": iters, "warmup": warmup,
           "python": platform.python_version(), "jax_compilation_cache": os.environ.get("JAX_COMPILATION_CACHE_DIR"),
           "rows": [], "complete": False}
    save = lambda: args.out and write_json_atomic(args.out, res)
    print(f"{os.path.basename(args.config)}{' (--small)' if args.small else ''}: {V} views of {H}x{W}, grid "
          f"{cfg.grid.shape}, F {cfg.feat}, {O} object(s), crops {cfg.crop_size}^3 x {cfg.crop_scale}, push frame "
          f"{cfg.dyn_push_frame}; JAX {jax.__version__} on {jax.devices()[0]}, torch {torch.__version__} on {device}")

    params = init_jax(cfg, args.seed)
    jax_models = {"f32": JaxModel(cfg, params, "f32")}
    if not args.no_check:
        t0 = time.time()
        chk = res["check"] = agreement(cfg, params, V, O, args, device, jax_models["f32"])
        bad = chk["failures"] = check_failures(chk, args.tol)
        print(f"agreement (f32, TF32 off, batch {chk['batch']}; {chk['params_jax']:,} parameters) "
              f"[{time.time() - t0:.1f} s]:")
        for k, v in chk.items():
            if k.startswith("rel_err") or k.startswith("max_abs"):
                print(f"  {k:<22} {v:.2e}")
        if "worst_grad_tensor" in chk:
            print(f"  worst gradient tensor: {chk['worst_grad_tensor']}")
        save()
        if bad:
            print("agreement FAILED: " + "; ".join(bad), file=sys.stderr)
            raise SystemExit(1)
    if args.check_only:
        res["complete"] = True
        save()
        return res

    # rows: JAX and torch.compile for every (batch, dtype) first (the comparison the issue asks for), eager last
    tmodel = None
    order = [(v, dt, B) for B in batches for dt in dtypes for v in ("jax", "compile") if v in variants]
    order += [("eager", dt, B) for B in batches for dt in dtypes if "eager" in variants]
    refs = {}
    for variant, dt, B in order:
        sets = [make_inputs(cfg, B, V, O, args.seed + i) for i in range(2)]
        tag = f"{variant} {dt} batch {B}"
        row = dict(framework="jax" if variant == "jax" else "torch", variant="jit" if variant == "jax" else variant,
                   dtype=dt, batch=B)
        try:
            if variant == "jax":
                if dt not in jax_models:
                    jax_models[dt] = JaxModel(cfg, params, dt)
                r = jax_row(jax_models[dt], sets, iters, warmup)
                if dt == "f32":
                    refs[B] = r["motion"]
            else:
                if tmodel is None:
                    tmodel = torch_model(cfg, params, args.torch_padding, device)
                r = torch_row(tmodel, variant, dt, sets, iters, warmup, args.compile_mode, device)
        except Exception as e:  # noqa: BLE001  (out of memory, a torch.compile failure: record it, go on)
            row["error"] = repr(e)[:500]
            print(f"  {tag}: failed: {e!r}"[:300])
        else:
            motion = r.pop("motion")
            row.update(r, examples_per_s=B / r["fwdbwd_ms"] * 1e3,
                       agreement=rel(motion, refs[B]) if B in refs else None)
            print(f"  {tag}: fwd {r['fwd_ms']:.2f} ms, fwd+bwd {r['fwdbwd_ms']:.2f} ms "
                  f"(first calls {r['compile_s']:.1f} s)")
        res["rows"].append(row)
        res["speedups"] = speedups(res["rows"])
        save()
        if device.type == "cuda":
            torch.cuda.empty_cache()

    print_table(res["rows"])
    if res["speedups"]:
        print("\nJAX speed-up (torch ms / JAX ms; the aim: >= 1.2x torch.compile's fwd+bwd):")
        for k, v in res["speedups"].items():
            print(f"  {k:<22} fwd {v['fwd']:.2f}x  fwd+bwd {v['fwdbwd']:.2f}x")
    res["complete"] = True     # `complete`: experiments.reproduce's convention for a finished result file
    save()
    if args.out:
        print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
