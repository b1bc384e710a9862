"""How much better than 'xyz' can any model be on our push data? The shape-oracle ceiling.

    python -m studies.ceiling --config envs/configs/paper_1obj.py --out runs/ceiling \
        [--trajectories 1200] [--gpu-n 256] [--large-sizes 600,0] [--workers 2] [--steps 12000] [--seeds 3]
        [--models 'NAME;NAME'] [--head-steps 6000] [--head-batch 64] [--train-config experiments/configs/paper_1obj.py]
    (--large-sizes none: the 'gpu' training set only)

Table 1's gap between ours and xyz rests on one premise: the motion of an object under a push
depends on its shape, which xyz (pose + action) cannot see and ours (3D features) can. This study
measures how much that dependence is worth on our benchmark, without images and without the
expensive models: it fits the same MLP as the 'xyz' baseline (`nets.XYZMLP`, the exact input
encoding of `gphys_jax.model`'s xyz kind, 1 object; also 4 x 128 wide) with and without an oracle
of the object's shape, on the same pushes:
  'id'        a one-hot of the mesh id (in our scenes the id fixes shape, size, mass and friction);
  'geometry'  the footprint's radius at 16 angles from the push direction, mass and friction
              (`features`): shape in a form shared across objects, as a 3D feature map gives it.
If the oracles do not beat xyz by much, no image model will at this amount of data, and Table 1's
0.51x is out of reach on this benchmark; if they do, ours' gap to the paper is a matter of training.

Two more models ask the same of ours' own dynamics head (`fit_head`; `nets.DynamicsHead` with the
`--train-config` model's crop, action encoding and widths), with perception replaced by the truth:
  'dynamics head, action only'        the gripper mask + flow in the object's crop, nothing else;
  'dynamics head + occupancy oracle'  plus the object's true voxel occupancy in that crop
              (`occupancy_crops`): ours given a perfect scene memory.
If the occupancy head does not come near the geometry oracle, the head or the action encoding is
what holds ours back; if it does, it is the scene memory and its training. The head's 3D convs
cost about 0.74 s a step at batch 64 on 2 CPU cores (with `nets.conv3d`'s im2col; 11 s with XLA's
own CPU convolution), so the full grid is GPU work (`--models 'dynamics head, action only;dynamics
head + occupancy oracle'`, CUDA jax); on a CPU, `--large-sizes none --seeds 1 --head-batch 32`.

Data: physics-only trajectories (`envs.push.simulate_trajectory(render=False)`) of the config's
scenes, trajectory indices 0..N-1 with `envs.generate`'s seeds (seed, index, attempt). The first
`--gpu-n` of them are exactly the trajectories of `experiments.reproduce`'s paper_1obj set (the
generator's split: its last 10% are Table 1's test set), so the 'gpu' rows train on the very data
the GPU models trained on and are scored on the same 130 test pushes ('test_gpu'). The others give
a larger training set ('large:K', the first K of it in a random order, `--large-sizes`; 0 = all
of it: every trajectory outside both test sets) and a second, larger test set ('test_large', the last
10% of N). The simulation is cached in OUT/sim/, one file per trajectory, written atomically; a
rerun (or a larger --trajectories) simulates only what is missing.

Fit: eq. 1 loss (`losses.motion_loss`), Adam 1e-3, batch 64, `--steps` steps; 10% of the training
trajectories are held out for model selection (the parameters of the evaluation with the lowest
validation loss, every 250 steps, are kept). `--seeds` seeds per cell; cells are the mean over
seeds of the test error (mean over pushes), +- the std over seeds.

Writes OUT/ceiling.json, OUT/ceiling.md (the table) and OUT/ceiling.png (test error against the
number of training trajectories, per model).
"""
from __future__ import annotations

import functools
import json
import multiprocessing as mp
import os
import sys
import time
from types import SimpleNamespace

import numpy as np

from envs import cli
from envs.fileio import write_json_atomic, write_npz_atomic, write_text_atomic

__all__ = ["simulate", "examples", "footprint_profiles", "features", "fit", "head_config", "occupancy_crops",
           "fit_head", "splits", "train_sets", "run", "write_outputs", "main", "MODELS", "HEAD_MODELS",
           "PROFILE_ANGLES"]

# name: (oracle: None | 'id' | 'geometry' [+ '@frame': in the push's frame, `fit`], hidden layers) for the xyz MLP;
#       ('head' | 'occupancy' [+ '+push' | '@frame'], None) for ours' dynamics head (`fit_head`)
MODELS = {
    "xyz": (None, (32, 32, 32, 32)),
    "xyz, wide": (None, (128, 128, 128, 128)),
    "xyz + id oracle": ("id", (32, 32, 32, 32)),
    "xyz + id oracle, wide": ("id", (128, 128, 128, 128)),
    "xyz + geometry oracle": ("geometry", (32, 32, 32, 32)),
    "xyz + geometry oracle, wide": ("geometry", (128, 128, 128, 128)),
    "xyz, push frame": ("@frame", (32, 32, 32, 32)),
    "xyz, wide, push frame": ("@frame", (128, 128, 128, 128)),
    "xyz + geometry oracle, wide, push frame": ("geometry@frame", (128, 128, 128, 128)),
    "dynamics head, action only": ("head", None),
    "dynamics head + occupancy oracle": ("occupancy", None),
    "dynamics head + push numbers": ("head+push", None),
    "dynamics head + occupancy oracle + push numbers": ("occupancy+push", None),
    "dynamics head, action only, push frame": ("head@frame", None),
    "dynamics head + occupancy oracle, push frame": ("occupancy@frame", None),
}
HEAD_MODELS = ("head", "occupancy", "head+push", "occupancy+push", "head@frame", "occupancy@frame")
PROFILE_ANGLES = 16   # the geometry oracle's footprint samples, every 22.5 degrees from the push direction
_SIM_KEYS = ("obj_pos", "obj_quat", "obj_id", "action", "dp", "dq", "contact")


# ----------------------------------------------------------------------------------------------
# physics-only data


def _sim_one(args):
    from envs import generate as G
    cfg_dict, index = args
    _, attempt, arr, rejects = G.run_trajectory(cfg_dict, index, render=False)
    return index, attempt, {k: arr[k] for k in _SIM_KEYS}, dict(rejects)


def _traj_path(sim_dir: str, i: int) -> str:
    return os.path.join(sim_dir, f"traj_{i:05d}.npz")


def _save(sim_dir: str, r) -> None:
    index, attempt, arr, rejects = r
    write_npz_atomic(_traj_path(sim_dir, index),
                     dict(attempt=np.int32(attempt), rejected_json=np.array(json.dumps(rejects)), **arr), compressed=False)


def simulate(cfg, n: int, sim_dir: str, workers: int = 1, progress: bool = True) -> dict:
    """Physics-only trajectories 0..n-1 of ``cfg``, cached one file per trajectory in ``sim_dir``, stacked.

    Returns dict of numpy arrays with a leading trajectory axis N = n: obj_pos f32[N, T+1, O, 3],
    obj_quat f32[N, T+1, O, 4], obj_id i16[N, O], action f32[N, T, 4], dp f32[N, T, O, 3],
    dq f32[N, T, O, 4], contact bool[N, T], attempt i32[N]; plus 'rejected' (a dict reason -> count).
    Only missing trajectories are simulated. Raises ValueError if ``sim_dir`` holds a simulation of
    another config.
    """
    from tqdm import tqdm

    from envs import generate as G

    os.makedirs(sim_dir, exist_ok=True)
    meta_path = os.path.join(sim_dir, "meta.json")
    cj = G.config_json(cfg)
    if os.path.isfile(meta_path):
        with open(meta_path) as f:
            old = json.load(f)
        if not G._same_config(old["config"], cj):
            raise ValueError(f"{meta_path}: a simulation of another config is cached here; use another --out")
    else:
        write_json_atomic(meta_path, {"config": cj, "code_version": G.code_version()})
    todo = [i for i in range(n) if not os.path.isfile(_traj_path(sim_dir, i))]
    jobs = [(cfg.to_dict(), i) for i in todo]
    with tqdm(total=len(todo), desc="simulate (physics only)", unit="traj", disable=not progress) as bar:
        if workers > 1 and len(todo) > 1:
            with mp.get_context("spawn").Pool(workers) as pool:
                for r in pool.imap_unordered(_sim_one, jobs):
                    _save(sim_dir, r)
                    bar.update(1)
        else:
            for j in jobs:
                _save(sim_dir, _sim_one(j))
                bar.update(1)
    parts = []
    for i in range(n):
        with np.load(_traj_path(sim_dir, i)) as z:
            parts.append({key: z[key] for key in z.files})
    out = {key: np.stack([p[key] for p in parts]) for key in (*_SIM_KEYS, "attempt")}
    rej: dict = {}
    for p in parts:
        for key, v in json.loads(str(p["rejected_json"])).items():
            rej[key] = rej.get(key, 0) + v
    out["rejected"] = rej
    return out


def examples(sim: dict, traj: np.ndarray, occ: np.ndarray | None = None) -> dict:
    """Per-push examples of trajectories ``traj`` (int[n]) of a 1-object simulation.

    Returns pos f32[E, 3], quat f32[E, 4], action f32[E, 4], obj_id i32[E], dp f32[E, 3], dq f32[E, 4],
    contact bool[E], traj i32[E] (E = n * T); with ``occ`` (`occupancy_crops`' u8[N, T, S, S, S])
    also occ u8[E, S, S, S].
    """
    traj = np.asarray(traj, int)
    T = sim["action"].shape[1]
    pos = sim["obj_pos"][traj, :T, 0]
    out = dict(pos=pos.reshape(-1, 3), quat=sim["obj_quat"][traj, :T, 0].reshape(-1, 4),
               action=sim["action"][traj].reshape(-1, 4),
               obj_id=np.repeat(sim["obj_id"][traj, 0].astype(np.int32), T),
               dp=sim["dp"][traj, :, 0].reshape(-1, 3), dq=sim["dq"][traj, :, 0].reshape(-1, 4),
               contact=sim["contact"][traj].reshape(-1), traj=np.repeat(traj.astype(np.int32), T))
    if occ is not None:
        out["occ"] = occ[traj].reshape((-1,) + occ.shape[2:])
    return out


def footprint_profiles(names, samples: int = 360) -> np.ndarray:
    """Radial footprint of each object: f32[len(names), samples], the distance (m) from the object's
    origin to the boundary of the convex hull of its visual mesh projected on the object's xy plane,
    along object-frame angle 2 pi k / samples. The origin is the visual AABB centre, which for the
    right triangles (tri1-3) lies on the hypotenuse: their profile is 0 over the half of the angles
    that leave through it (still a complete description of the outline, seen from that point)."""
    from scipy.spatial import ConvexHull

    from envs import objects as _objects

    ang = 2 * np.pi * np.arange(samples) / samples
    d = np.stack([np.cos(ang), np.sin(ang)], -1)                       # [S, 2]
    out = np.zeros((len(names), samples), np.float32)
    for i, n in enumerate(names):
        v = np.asarray(_objects.get_object(n).visual.vertices, float)[:, :2]
        h = ConvexHull(v)
        # facets: normal . x + offset <= 0 inside; ray t d hits facet at t = -offset / (normal . d)
        nrm, off = h.equations[:, :2], h.equations[:, 2]
        nd = d @ nrm.T                                                   # [S, F]
        t = np.where(nd > 1e-12, -off[None] / np.where(nd > 1e-12, nd, 1.0), np.inf)
        out[i] = t.min(-1)
    return out


@functools.lru_cache(maxsize=1)
def _object_table() -> tuple[np.ndarray, np.ndarray]:
    """(footprint_profiles f32[31, 360], (mass, friction) f32[31, 2]) of every object in OBJECT_NAMES."""
    from envs import objects as _objects
    names = _objects.OBJECT_NAMES
    phys = np.array([[_objects.get_object(n).mass, _objects.get_object(n).friction] for n in names], np.float32)
    return footprint_profiles(names), phys


def _yaw(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def features(ex: dict, oracle: str | None, n_ids: int, profiles: np.ndarray | None = None):
    """The xyz kind's inputs (`gphys_jax.kinds.xyz`, 1 object): own f32[E, 3] = (0, 0, 10 z),
    quat f32[E, 4], the push start/end relative to the object's centre in decimetres f32[E, 4 + k]
    followed by the oracle's k features, and the neighbour slot f32[E, 7] (zeros: one object).

    oracle None: k = 0. 'id': a one-hot f32[E, n_ids] of the mesh id (in our scenes it fixes shape,
    size, mass and friction). 'geometry': the object's footprint radius (`footprint_profiles`
    f32[n_ids, S], decimetres) at PROFILE_ANGLES angles from the push direction, at the object's
    current yaw, then its mass (kg) and friction: what a model that sees the shape could know,
    in a form shared across objects.
    """
    from gphys_jax import model as M
    from gphys_jax.kinds.xyz import xyz_own_features
    pos = ex["pos"]
    own = np.asarray(xyz_own_features(pos))
    rel = np.asarray(M.push_vector(pos[:, None], ex["action"]))[:, 0]     # xyz's own encoding of the push
    if oracle == "id":
        rel = np.concatenate([rel, np.eye(n_ids, dtype=np.float32)[ex["obj_id"]]], -1)
    elif oracle == "geometry":
        table, phys = _object_table()
        profiles = table if profiles is None else profiles
        S = profiles.shape[1]
        u = ex["action"][:, 2:] - ex["action"][:, :2]
        phi = np.arctan2(u[:, 1], u[:, 0])[:, None] + 2 * np.pi * np.arange(PROFILE_ANGLES) / PROFILE_ANGLES
        k = np.round((phi - _yaw(ex["quat"])[:, None]) / (2 * np.pi) * S).astype(int) % S
        prof = 10.0 * profiles[ex["obj_id"][:, None], k]
        rel = np.concatenate([rel, prof, phys[ex["obj_id"]]], -1)
    elif oracle is not None:
        raise ValueError(f"oracle must be None, 'id' or 'geometry', got {oracle!r}")
    return (own.astype(np.float32), ex["quat"].astype(np.float32), rel.astype(np.float32),
            np.zeros((len(pos), 7), np.float32))


# ----------------------------------------------------------------------------------------------
# fitting


def fit(train: dict, val: dict, tests: dict, oracle: str | None, hidden, n_ids: int, steps: int, seed: int,
        batch: int = 64, lr: float = 1e-3, every: int = 250) -> dict:
    """Train one `nets.XYZMLP` on ``train`` (an `examples` dict), select on ``val``, score ``tests``.

    Returns {test name: {"trans_mm": float, "rot_deg": float, "n": int}} (mean over pushes) and
    "best_step", "val_loss".
    """
    import jax

    from gphys_jax import geometry as geo
    from gphys_jax import model as M
    from gphys_jax import nets

    net = nets.XYZMLP(tuple(hidden))
    framed = oracle is not None and oracle.endswith("@frame")
    base = (oracle[:-len("@frame")] or None) if framed else oracle

    def feats(ex):
        if not framed:
            return features(ex, base, n_ids)
        yaw, act = M.push_frame(np.asarray(ex["pos"])[:, None], np.asarray(ex["action"]))
        yaw = np.asarray(yaw, np.float32)
        quat = np.asarray(geo.quat_mul(geo.quat_from_yaw(-yaw), ex["quat"]), np.float32)
        return (*features(dict(ex, action=np.asarray(act[:, 0]), quat=quat), base, n_ids), yaw)

    X = {k: feats(v) for k, v in (("train", train), ("val", val), *tests.items())}
    Y = {k: (v["dp"], v["dq"]) for k, v in (("train", train), ("val", val), *tests.items())}
    params = net.init(jax.random.PRNGKey(seed), *(x[:1] for x in X["train"][:4]))
    forward = ((lambda p, x: M.from_push_frame(*net.apply(p, *x[:4]), x[4])) if framed
               else (lambda p, x: net.apply(p, *x)))
    return _train_select_score(forward, params, X, Y, list(tests), steps, seed, batch, lr, every, chunk=None)


def _train_select_score(forward, params, X: dict, Y: dict, tests, steps: int, seed: int, batch: int,
                        lr: float, every: int, chunk: int | None) -> dict:
    """The fit protocol shared by `fit` and `fit_head`: Adam on eq. 1 over random batches of
    X['train'] (a tuple of arrays, one row per example) against Y['train'] = (dp, dq); every `every`
    steps the eq. 1 loss on X['val'], keeping the parameters of the lowest; then the kept ones
    scored on each name in ``tests``. forward(params, x) -> (dp, dq); ``chunk``: predict that many
    examples per call (None: all at once). Returns {"best_step", "val_loss", name: {...}}."""
    import jax
    import optax

    from gphys_jax import losses, metrics

    opt = optax.adam(lr)
    state = opt.init(params)

    @jax.jit
    def step(p, s, x, y):
        l, g = jax.value_and_grad(lambda p: losses.motion_loss(*forward(p, x), y[0], y[1]))(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, l

    predict_jit = jax.jit(forward)

    def predict(p, name):
        x = X[name]
        if chunk is None:
            return predict_jit(p, x)
        out = [predict_jit(p, tuple(a[i:i + chunk] for a in x)) for i in range(0, len(x[0]), chunk)]
        return np.concatenate([o[0] for o in out]), np.concatenate([o[1] for o in out])

    rng = np.random.default_rng(seed)
    n = len(Y["train"][0])
    best = (np.inf, params, 0)
    for it in range(1, steps + 1):
        b = rng.integers(0, n, size=batch)
        params, state, _ = step(params, state, tuple(x[b] for x in X["train"]), (Y["train"][0][b], Y["train"][1][b]))
        if it % every == 0 or it == steps:
            vl = float(losses.motion_loss(*predict(params, "val"), *Y["val"]))
            if vl < best[0]:
                best = (vl, params, it)
    out = {"best_step": best[2], "val_loss": best[0]}
    for name in tests:
        dp, dq = predict(best[1], name)
        out[name] = {"trans_mm": float(np.mean(metrics.translation_error_mm(dp, Y[name][0]))),
                     "rot_deg": float(np.mean(metrics.rotation_error_deg(dq, Y[name][1]))), "n": int(len(dp))}
    return out


def head_config(train_config: str = "experiments/configs/paper_1obj.py"):
    """The `gphys_jax.model.ModelConfig` of a training config (crop size and scale, action encoding,
    dynamics head): the head models are fitted with exactly ours' settings."""
    import importlib.util

    from experiments.train import build_model_config
    spec = importlib.util.spec_from_file_location("_ceiling_train_config", train_config)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return build_model_config(mod.get_config())


def occupancy_crops(sim: dict, sim_dir: str, size: int, voxel: float, progress: bool = True) -> np.ndarray:
    """Ground-truth occupancy of the object before each push, in ours' object crop: u8[N, T, S, S, S]
    (fraction x 255; `envs.objects.occupancy`, 2^3 samples per voxel) on the axis-aligned S^3 grid of
    `voxel` metres centred on the object's position, the placement of `gphys_jax.action.crop_points`.
    Cached in ``sim_dir`` (recomputed when the simulation grew)."""
    from tqdm import tqdm

    from envs import objects as _objects

    N, T = sim["action"].shape[:2]
    path = os.path.join(sim_dir, f"occ_s{size}_v{voxel * 1000:.1f}mm.npz")
    if os.path.isfile(path):
        with np.load(path) as z:
            occ = z["occ"]
        if occ.shape[0] >= N:
            return occ[:N]
    out = np.zeros((N, T, size, size, size), np.uint8)
    names = _objects.OBJECT_NAMES
    for i in tqdm(range(N), desc="occupancy crops", unit="traj", disable=not progress):
        a = _objects.get_object(names[int(sim["obj_id"][i, 0])])
        for t in range(T):
            p, q = sim["obj_pos"][i, t, 0].astype(np.float64), sim["obj_quat"][i, t, 0].astype(np.float64)
            o = _objects.occupancy(a, p, q, lo=p - 0.5 * size * voxel, voxel_size=voxel, shape=(size,) * 3)
            out[i, t] = np.round(np.clip(o, 0, 1) * 255).astype(np.uint8)
    write_npz_atomic(path, dict(occ=out))          # mostly zeros: compressed, a small fraction of the raw size
    return out


def fit_head(train: dict, val: dict, tests: dict, occupancy: bool, mc, steps: int, seed: int,
             batch: int = 64, lr: float = 1e-3, every: int = 250, push_vector: bool = False,
             push_frame: bool = False) -> dict:
    """Train ours' dynamics head (`nets.DynamicsHead` with ``mc``'s channels, strides, width and
    dp_scale) on ``train``, select on ``val``, score ``tests``: the same protocol and returns as `fit`.

    Its input is what ours' head sees, with perception replaced by the truth: the push as ours
    encodes it (`gphys_jax.kinds.ours._action_fields`: gripper mask + flow in the object's crop, times
    mc.action_gain) and, with ``occupancy``, the object's true occupancy in that crop (the examples'
    'occ' u8[E, S, S, S]) as one more channel, in place of the scene memory. So 'occupancy' is ours
    with perfect perception, and 'head' is ours with none (it knows only the push relative to the object).
    With ``push_vector`` the head also gets the push as 4 numbers at its dense layer
    (`gphys_jax.model.push_vector`, ours' `dyn_push_vector` option). With ``push_frame`` it works in
    the push's frame (`gphys_jax.model.push_frame`): crop and push rotated about the object's centre so
    that every push runs along +x, the prediction rotated back (`from_push_frame`) before the loss.
    """
    import jax
    import jax.numpy as jnp

    from gphys_jax import model as M
    from gphys_jax import nets
    from gphys_jax.kinds.frames import push_vector as push_numbers
    from gphys_jax.kinds.ours import _action_fields

    net = nets.DynamicsHead(mc.dyn_channels, mc.dyn_strides, mc.dyn_hidden, mc.dp_scale, fc_norm=mc.dyn_fc_norm)
    S = mc.crop_size

    def inputs(pos, action, occ):
        st = SimpleNamespace(grid=mc.grid, pos=pos[:, None], crop_scale=mc.crop_scale)
        f = _action_fields(mc, st, action)[:, 0]                                 # [B, S, S, S, 4]
        if occupancy:
            f = jnp.concatenate([occ[..., None].astype(jnp.float32) / 255.0, f], -1)
        return f

    def data(ex):
        occ = ex["occ"] if occupancy else np.zeros((len(ex["dp"]), 1, 1, 1), np.uint8)
        return (ex["pos"].astype(np.float32), ex["action"].astype(np.float32), occ), (ex["dp"], ex["dq"])

    voxel = jnp.asarray(mc.grid.voxel_size, jnp.float32) * mc.crop_scale

    def apply(p, x):
        pos, action, occ = x
        if not push_frame:
            vec = push_numbers(pos[:, None], action)[:, 0] if push_vector else None
            return net.apply(p, inputs(pos, action, occ), vec=vec)
        yaw, act = M.push_frame(pos[:, None], action)
        act = act[:, 0]
        if occupancy:
            occ = M.turn_crops(occ[..., None].astype(jnp.float32), yaw, voxel)[..., 0]
        vec = push_numbers(pos[:, None], act)[:, 0] if push_vector else None
        dp, dq = net.apply(p, inputs(pos, act, occ), vec=vec)
        return M.from_push_frame(dp, dq, yaw)

    D = {k: data(v) for k, v in (("train", train), ("val", val), *tests.items())}
    params = net.init(jax.random.PRNGKey(seed), jnp.zeros((1, S, S, S, 5 if occupancy else 4)),
                      vec=jnp.zeros((1, 4)) if push_vector else None)
    return _train_select_score(apply, params, {k: v[0] for k, v in D.items()},
                               {k: v[1] for k, v in D.items()}, list(tests), steps, seed, batch, lr, every, chunk=512)


def _zero(ex: dict) -> dict:
    from gphys_jax import metrics
    q0 = np.zeros_like(ex["dq"])
    q0[:, 0] = 1.0
    return {"trans_mm": float(np.mean(metrics.translation_error_mm(np.zeros_like(ex["dp"]), ex["dp"]))),
            "rot_deg": float(np.mean(metrics.rotation_error_deg(q0, ex["dq"]))), "n": int(len(ex["dp"]))}


def splits(n: int, gpu_n: int, test_fraction: float, val_fraction: float = 0.1, seed: int = 0) -> dict:
    """Trajectory index sets: 'test_gpu' (`envs.generate.split_indices`' test split of a gpu_n set),
    'test_large' (its test split of an n set), and per training set ('gpu', 'large') its train / val indices."""
    from envs import generate as G

    gpu = {k: np.asarray(v, int) for k, v in
           G.split_indices(SimpleNamespace(n_trajectories=gpu_n, test_fraction=test_fraction)).items()}
    full = {k: np.asarray(v, int) for k, v in
            G.split_indices(SimpleNamespace(n_trajectories=n, test_fraction=test_fraction)).items()}
    if len(full["train"]) <= gpu_n:
        raise cli.ConfigError(f"--trajectories {n} leaves no trajectory beyond --gpu-n {gpu_n} for the large "
                              f"training set; use at least {int(np.ceil((gpu_n + 1) / (1 - test_fraction)))}")
    test_gpu, test_large = gpu["test"], full["test"]
    rng = np.random.default_rng(seed)
    out = {"test_gpu": test_gpu, "test_large": test_large}
    for name, pool in (("gpu", gpu["train"]), ("large", np.setdiff1d(full["train"], test_gpu))):
        p = rng.permutation(pool)
        k = max(1, int(round(val_fraction * len(p))))
        out[name] = {"train": np.sort(p[k:]), "val": np.sort(p[:k])}
        out[name]["order"] = p[k:]          # the train set in a random order: its prefixes are the subsets
    return out


def train_sets(sp: dict, sizes) -> dict:
    """{'gpu': ..., 'large:K': ... (the first K of the large train set's random order; 0 = all)}:
    train / val index sets; every 'large' subset shares the large set's validation trajectories."""
    out = {"gpu": {"train": sp["gpu"]["train"], "val": sp["gpu"]["val"]}}
    n_large = len(sp["large"]["train"])
    for k in sizes:
        k = n_large if int(k) <= 0 or int(k) >= n_large else int(k)
        out[f"large:{k}"] = {"train": np.sort(sp["large"]["order"][:k]), "val": sp["large"]["val"]}
    return out


def run(cfg, out: str, n: int, gpu_n: int, workers: int, steps: int, seeds: int, progress: bool = True,
        sizes=(0,), models=None, head_steps: int | None = None,
        train_config: str = "experiments/configs/paper_1obj.py", head_batch: int = 64) -> dict:
    """The whole study; writes OUT/ceiling.{json,md,png}. ``sizes``: the large training subsets
    (trajectories; 0 = all; empty: the 'gpu' set only); ``models``: names of MODELS (default all);
    ``head_steps``, ``head_batch``: the head models' steps (default ``steps``) and batch, their
    ModelConfig from ``train_config``. Cells already in
    OUT/ceiling.json from a run of the same study (same data, seeds and steps) are kept, not refitted,
    so a run that adds models or sizes fits only those. Returns the results dict."""
    from tqdm import tqdm

    from envs import objects as _objects

    if int(cfg.n_objects) != 1:
        raise cli.ConfigError(f"the ceiling study is for 1-object scenes; {cfg.n_objects} objects given")
    models = list(MODELS) if models is None else list(models)
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise cli.ConfigError(f"unknown model(s) {unknown}; choose from {list(MODELS)}")
    head_steps = int(head_steps or steps)
    sp = splits(n, gpu_n, float(cfg.test_fraction))
    t0 = time.time()
    sim_dir = os.path.join(out, "sim")
    sim = simulate(cfg, n, sim_dir, workers, progress)
    sim_s = time.time() - t0
    mc = occ = None
    if any(MODELS[m][0] in HEAD_MODELS for m in models):
        mc = head_config(train_config)
        if any(MODELS[m][0].startswith("occupancy") for m in models if MODELS[m][0]):
            occ = occupancy_crops(sim, sim_dir, mc.crop_size, mc.crop_scale * float(mc.grid.voxel_size[0]), progress)
    n_ids = len(_objects.OBJECT_NAMES)
    tests = {"test_gpu": examples(sim, sp["test_gpu"], occ), "test_large": examples(sim, sp["test_large"], occ)}
    sets = train_sets(sp, sizes)
    conf = {"n": n, "gpu_n": gpu_n, "steps": steps, "seeds": seeds, "workers": workers,
            "seed": int(cfg.seed), "test_fraction": float(cfg.test_fraction)}
    res = {"config": conf,
           "sim": {"seconds": sim_s, "rejected": sim["rejected"],
                   "contact_fraction": float(np.mean(sim["contact"])),
                   "distinct_objects": int(len(np.unique(sim["obj_id"])))},
           "zero": {k: _zero(v) for k, v in tests.items()}, "cells": {}}
    old_path = os.path.join(out, "ceiling.json")
    if os.path.isfile(old_path):
        with open(old_path) as f:
            old = json.load(f)
        same = all(old["config"].get(k) == conf[k] for k in ("n", "gpu_n", "seeds", "seed", "test_fraction"))
        if same:
            res["cells"] = {k: c for k, c in old.get("cells", {}).items()
                            if c.get("steps", old["config"]["steps"]) == (
                                head_steps if MODELS.get(k.split(" | ")[0], (None,))[0] in HEAD_MODELS else steps)}
    jobs = [(m, t) for t in sets for m in models if f"{m} | {t}" not in res["cells"]]
    bar = tqdm(total=len(jobs) * seeds, desc="fit", disable=not progress)
    for m, t in jobs:
        oracle, hidden = MODELS[m]
        head = oracle in HEAD_MODELS
        tr, va = examples(sim, sets[t]["train"], occ), examples(sim, sets[t]["val"], occ)
        runs = []
        t1 = time.time()
        for s in range(seeds):
            if head:
                runs.append(fit_head(tr, va, tests, oracle.startswith("occupancy"), mc, head_steps, seed=s,
                                     batch=head_batch, push_vector=oracle.endswith("+push"),
                                     push_frame=oracle.endswith("@frame")))
            else:
                runs.append(fit(tr, va, tests, oracle, hidden, n_ids, steps, seed=s))
            bar.update(1)
        cell = {"train_trajectories": int(len(sets[t]["train"])), "train_examples": int(len(tr["dp"])),
                "steps": head_steps if head else steps, "batch": head_batch if head else 64, "fit_seconds": time.time() - t1, "runs": runs}
        for name in tests:
            for q in ("trans_mm", "rot_deg"):
                v = np.array([r[name][q] for r in runs])
                cell[f"{name}_{q}"] = [float(v.mean()), float(v.std())]
        res["cells"][f"{m} | {t}"] = cell
        _write_json(out, res)
    bar.close()
    write_outputs(out, res)
    return res


def _write_json(out: str, res: dict) -> None:
    write_json_atomic(os.path.join(out, "ceiling.json"), res)


def write_outputs(out: str, res: dict) -> None:
    """ceiling.json, ceiling.md and ceiling.png from a results dict."""
    _write_json(out, res)
    z = res["zero"]
    c = res["config"]
    lines = [f"Shape-oracle ceiling ({c['n']} physics-only trajectories, {c['seeds']} seeds x {c['steps']} steps; "
             f"contact in {100 * res['sim']['contact_fraction']:.1f}% of pushes)", "",
             f"| model | train set (trajectories) | steps | test_gpu mm ({z['test_gpu']['n']} pushes) | test_gpu deg "
             f"| test_large mm ({z['test_large']['n']} pushes) | test_large deg |",
             "|---|---|---|---|---|---|---|",
             f"| zero motion | - | - | {z['test_gpu']['trans_mm']:.2f} | {z['test_gpu']['rot_deg']:.2f} "
             f"| {z['test_large']['trans_mm']:.2f} | {z['test_large']['rot_deg']:.2f} |"]
    for name, cell in res["cells"].items():
        m, t = name.split(" | ")
        f = lambda k: f"{cell[k][0]:.2f} ± {cell[k][1]:.2f}"  # noqa: E731
        lines.append(f"| {m} | {t} ({cell['train_trajectories']}) | {cell.get('steps', c['steps'])} | {f('test_gpu_trans_mm')} | {f('test_gpu_rot_deg')} "
                     f"| {f('test_large_trans_mm')} | {f('test_large_rot_deg')} |")
    write_text_atomic(os.path.join(out, "ceiling.md"), "\n".join(lines) + "\n")
    from experiments.report import pyplot, save_png
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    models = list(dict.fromkeys(k.split(" | ")[0] for k in res["cells"]))
    for ax, test in zip(axes, ("test_gpu", "test_large")):
        for m in models:
            cells = sorted((v for k, v in res["cells"].items() if k.split(" | ")[0] == m),
                           key=lambda v: v["train_trajectories"])
            x = [v["train_trajectories"] for v in cells]
            y = np.array([v[f"{test}_trans_mm"] for v in cells])
            color = ("tab:red" if "occupancy" in m else "tab:purple") if "head" in m else (
                "tab:blue" if "oracle" not in m else ("tab:orange" if "id oracle" in m else "tab:green"))
            style = dict(color=color, ls="--" if "wide" in m or "head" in m else "-", marker="o")
            ax.errorbar(x, y[:, 0], yerr=y[:, 1], label=m, capsize=3, **style)
        ax.axhline(z[test]["trans_mm"], color="k", ls=":", label="zero motion")
        ax.set_xscale("log")
        ax.set_ylim(0, None)
        ax.set_xlabel("training trajectories (5 pushes each)")
        ax.set_title(f"{test} ({z[test]['n']} pushes)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("translation error, mm")
    axes[1].legend(fontsize=7, loc="upper right")
    fig.suptitle("What knowing the object's shape is worth over xyz (same MLP, same pushes)")
    save_png(plt, fig, os.path.join(out, "ceiling.png"))


def main(argv) -> None:
    cfg, ex = cli.parse_args(argv, extra={"out": None, "trajectories": 1200, "gpu-n": 256, "workers": 1,
                                          "steps": 12000, "seeds": 3, "large-sizes": "0", "models": "",
                                          "head-steps": 0, "head-batch": 64,
                                          "train-config": "experiments/configs/paper_1obj.py"})
    if not ex["out"]:
        raise cli.ConfigError("--out DIR is required")
    for k, lo in (("trajectories", 2), ("gpu-n", 2), ("workers", 1), ("steps", 1), ("seeds", 1), ("head-steps", 0), ("head-batch", 1)):
        cli.check_range(f"--{k}", int(ex[k]), lo)
    try:
        sizes = [] if str(ex["large-sizes"]) == "none" else [
            int(k) for k in str(ex["large-sizes"]).split(",") if k.strip()]
    except ValueError:
        raise cli.ConfigError(f"--large-sizes must be comma-separated integers, got {ex['large-sizes']!r}") from None
    models = [m.strip() for m in str(ex["models"]).split(";") if m.strip()] or None   # names hold commas
    if not os.path.isfile(ex["train-config"]):
        raise cli.ConfigError(f"--train-config {ex['train-config']}: no such file")
    res = run(cfg, ex["out"], int(ex["trajectories"]), int(ex["gpu-n"]), int(ex["workers"]), int(ex["steps"]),
              int(ex["seeds"]), progress=sys.stderr.isatty(), sizes=sizes, models=models,
              head_steps=int(ex["head-steps"]) or None, train_config=ex["train-config"],
              head_batch=int(ex["head-batch"]))
    with open(os.path.join(ex["out"], "ceiling.md")) as f:
        print(f.read())
    print(f"simulated in {res['sim']['seconds']:.0f} s; wrote {ex['out']}/ceiling.json, ceiling.md, ceiling.png")


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
