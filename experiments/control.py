"""Closed-loop pushing to goals in MuJoCo with a learned or reference model (paper 4.3, Table 4).

    python -m experiments.control --config experiments/configs/control_1obj.py --config.model=analytic --out /tmp/ctl1
    python -m experiments.control --config experiments/configs/control_2obj.py --config.model=analytic,mjx --out /tmp/ctl2
    python -m experiments.control --config experiments/configs/control_1obj.py --checkpoint WORKDIR
    python -m experiments.control --config experiments/configs/control_2obj.py --out /tmp/ctl2 --merge /tmp/ctl1

With --checkpoint, the checkpoint's own kind runs (its config.json) and labels the results; a
`--config.model` that names another learned kind is an error (`resolve_models`). Without it, the
config's reference model runs ('analytic' by default). The output folder is printed at the start and the end.

Per episode (seed (config.seed, episode)): a fresh scene (envs.scene.build_scene), random goals 10-25 cm
from the objects (inside the workspace and reachable), 1 or 3 random cameras of the 27 (the scene and
goals do not depend on how many: `episode_cameras`). Each step renders
the live scene, perceives, plans (gphys_jax.mpc.plan, receding horizon: only the first push is executed
with the arm, envs.push.execute_push) and re-plans, until the objects are within `success_dist` (5 cm)
of their goals on average (success) or `max_steps` pushes were made. A push the arm or physics rejects
(envs.push.Rejected) ends the episode as a failure. Harder settings: `goal_dist` farther; `still_objects`
= k keeps the last k objects' goals where they stand, and `success_rule` = 'max' judges the episode by
its farthest object instead of the mean (so a kept object moved more than 5 cm fails it).

Models (`config.model`, comma-separated to run several on the same episodes):
  'analytic'  gphys_jax.mpc.analytic_rollout on the true poses (disc objects): a sanity baseline;
  'mjx'       envs.mjx_push physics on the true poses (simulator in the loop: the upper bound);
  'ours', 'xyz', ...: a trained gphys_jax model from --checkpoint (load_model): perceive on the
              rendered views (`config.state`, below), its rollout (with the static scene
              kept in the crops where it was trained so, or as `planner.rollout_background` = 0/1 says),
              in the compute dtype it was trained with or `planner.compute_dtype` (e.g. bfloat16 for an
              f32-trained model: docs/RESULTS.md "bf16 inference of an f32-trained model"), and with its
              rollout's crops composed in f32 or, `planner.rollout_compose_dtype` = 'compute', in that dtype.
State (`config.state`; kinds with a detector, 'ours' and 'ours-depth'):
  'perceived' (default; the paper's agent): the model sees only the rendered views (rgb, depth, K,
      T_wc). Objects are its detections (`gphys_jax.perceive` with boxes='detected'): centres from the
      detector's boxes, crops of M there, masks from its voxel occupancy, footprint radii for push
      placement from those masks (`mpc.state_fields`). No true pose, radius or occupancy reaches it.
      Which detection is which goal object (the matching rule): the task is given as a user would
      give it, a click on each object where it stands at the start (its true start centre) and a goal
      for it. At the first step each click is assigned one detection (`match_detections`: the one-to-
      one assignment of least total distance, a pair farther than `match_radius` (m) not made); after
      every push the agent looks for each object where its own model predicted the executed push would
      take it or where it last saw it (the nearer of the two to a detection counts) and assigns the new
      detections the same way (`Tracker`). The
      clicks fix identity only: positions are always the detections'. An object left unassigned is
      left out of that plan (its expectation kept for the next step); no object assigned ends the
      episode ('lost_objects'). Detections assigned to no object are not planned with.
  'gt' (the ablation, labelled "gt state" in table4.md): the true centres and orientations (crops
      and masks of the model's own M and detector there), as before perception was wired in.
  Kinds without a detector ('xyz', '2d-multiview') and the reference models always take the true
  state, as the paper's XYZ does. Each perceived step's detections are checked against the truth
  (after planning, for the record only: `detection_record`): an object is wrongly detected when its
  assigned detection's centre is farther than `detection_error_dist` (m) from its true centre
  ('off', or 'swapped' when it is within that of another object) or none is assigned ('missed');
  valid detections near no object are 'spurious'. Episodes record which objects were detected
  wrongly at which steps; table4.md lists them for the failed episodes.

Writes OUT/results.json (per episode + per model aggregate), OUT/table4.md (Table 4's layout; --merge
adds other runs' results.json), and for the first `num_videos` episodes OUT/videos/*.gif (the agent's
first camera rendered apart at `video_size` px, VIDEO_SIZE by default: goals marked, each push filmed
with its planned path as an arrow) and OUT/videos/*_paths.png (overhead object paths, labelled axes, legend).

Memory: `planner.rollout_chunk` = -1 (default) scores the candidates in chunks of mpc.CPU_ROLLOUT_CHUNK on a
CPU (ours over a thousand candidates in one vmap would take gigabytes there) and all at once on a GPU.
"""
from __future__ import annotations

from envs import gl as _gl

_gl.configure_gl()

import collections  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from envs import arm as _arm  # noqa: E402
from envs import cli  # noqa: E402
from envs.fileio import write_json_atomic, write_text_atomic  # noqa: E402
from envs import push as _push  # noqa: E402
from envs import scene as _scene  # noqa: E402
from gphys_jax import mpc  # noqa: E402
from gphys_jax.model import MODEL_KINDS, ROLLOUT_COMPOSE_DTYPES  # noqa: E402

__all__ = ["wilson_interval", "validate_config", "sample_goals", "project_points", "draw_marker", "planner_config_from",
           "override_flag", "checkpoint_kind", "resolve_models", "load_model", "make_model", "model_state", "model_label",
           "match_detections", "episode_cameras", "Tracker", "detection_record", "detection_summary", "run_episode", "run", "merge_results",
           "write_table4", "paired_episodes", "main", "REFERENCE_MODELS", "perceiving", "PERCEIVED_KEYS"]

REFERENCE_MODELS = ("analytic", "mjx")


# ----------------------------------------------------------------------------------------------
# small helpers


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate k / n (n = 0 -> (0, 1))."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, c - h), min(1.0, c + h)


def _reachable_xy(xy, h):
    xy = np.atleast_2d(np.asarray(xy, float))
    return _arm.tip_reachable(np.concatenate([xy, np.full((len(xy), 1), h)], 1))


def sample_goals(rng: np.random.Generator, obj_xy: np.ndarray, radius: np.ndarray, cfg) -> np.ndarray:
    """Goals f64[O, 2]: each `goal_dist` (range) from its object, inside WORKSPACE - goal_margin, the goal
    and the start of a straight push toward it reachable by the tip, goals `goal_separation` apart. The
    last `still_objects` objects' goals are where they stand (the others' goals keep that separation
    from them)."""
    O = len(obj_xy)
    still = int(cfg.get("still_objects", 0))
    lim = _scene.WORKSPACE - float(cfg.goal_margin)
    h = float(cfg.push.push_height)
    stuck = 0                      # rounds in which some object had no goal in 200 draws: give up after 20
    for _ in range(1000):
        goals = []
        for i in range(O):
            if i >= O - still:
                goals.append(np.asarray(obj_xy[i], float))
                continue
            for _ in range(200):
                d = rng.uniform(*cfg.goal_dist)
                a = rng.uniform(-math.pi, math.pi)
                u = np.array([math.cos(a), math.sin(a)])
                g = obj_xy[i] + d * u
                start = obj_xy[i] - u * (radius[i] + 0.03)
                if np.all(np.abs(g) <= lim) and np.all(_reachable_xy(np.stack([g, start]), h)):
                    goals.append(g)
                    break
            else:
                stuck += 1
                break
        if stuck >= 20:
            break
        if len(goals) == O and all(np.linalg.norm(goals[i] - goals[j]) >= float(cfg.goal_separation)
                                   for i in range(O) for j in range(i)):
            return np.asarray(goals)
    raise RuntimeError("no reachable goals found; loosen goal_dist / goal_margin")


def project_points(K: np.ndarray, T_wc: np.ndarray, pts: np.ndarray):
    """World points f[N, 3] -> (uv f64[N, 2] pixel coordinates, in_front bool[N]) (ARCHITECTURE.md)."""
    pts = np.asarray(pts, float)
    Tcw = np.linalg.inv(np.asarray(T_wc, float))
    Xc = pts @ Tcw[:3, :3].T + Tcw[:3, 3]
    D = -Xc[:, 2]
    Ds = np.where(D > 1e-6, D, 1e-6)
    u = K[0, 0] * Xc[:, 0] / Ds + K[0, 2]
    v = -K[1, 1] * Xc[:, 1] / Ds + K[1, 2]
    return np.stack([u, v], 1), D > 1e-6


def draw_marker(img: np.ndarray, uv, color, size: int = 4) -> np.ndarray:
    """Draw an X with a ring of `size` pixels at continuous pixel position uv on a copy of u8[H, W, 3]."""
    out = img.copy()
    H, W = out.shape[:2]
    u, v = float(uv[0]), float(uv[1])
    col = np.asarray(color, np.uint8)
    for t in np.linspace(-size, size, 4 * size + 1):
        for (du, dv) in ((t, t), (t, -t)):
            j, i = int(math.floor(u + du)), int(math.floor(v + dv))
            if 0 <= i < H and 0 <= j < W:
                out[i, j] = col
    for a in np.linspace(0, 2 * math.pi, 8 * size, endpoint=False):
        j, i = int(math.floor(u + size * 1.5 * math.cos(a))), int(math.floor(v + size * 1.5 * math.sin(a)))
        if 0 <= i < H and 0 <= j < W:
            out[i, j] = col
    return out


# config.planner's keys besides PlannerConfig's fields: evaluation-time switches of a trained model
PLANNER_KEYS = dict(
    rollout_background=-1,       # trained models' rollouts keep the static scene: -1 as trained, 0 no, 1 yes
    compute_dtype="",            # trained models' perception and rollouts: "" as trained, or float32 / bfloat16
    rollout_compose_dtype="",    # their rollouts' crop composition: "" as trained, float32, or compute
)


def default_config():
    """Defaults every control config starts from: Table 4's 1-object setting with the reference model.

    `planner` holds every `gphys_jax.mpc.PlannerConfig` field (plus PLANNER_KEYS) and `push` every
    `envs.push.PushConfig` field at the dataclasses' defaults, the one place they are written; a config
    file sets only what differs.
    """
    import ml_collections
    c = ml_collections.ConfigDict()
    c.model = "analytic"            # analytic | mjx | ours | xyz | ... (comma-separated: several)
    c.seed = 0
    c.episodes = 50
    c.first_episode = 0             # episodes first_episode .. first_episode + episodes - 1 (shards merge)
    c.max_steps = 10
    c.success_dist = 0.05           # m, mean over objects (section 4.3)
    # how an episode's distance to its goals is measured: 'mean' over the objects (the paper) or 'max'
    # (every object within success_dist: with still_objects, the kept object may not move that far)
    c.success_rule = "mean"
    c.still_objects = 0             # the last k objects' goals are where they stand: they must not be moved
    # m: tighter goal distances also reported (reproduce's Table 4: 2 and 3 cm). An episode goes on past
    # success_dist until the smallest is reached (or max_steps); up to each distance it is the episode a run
    # stopping there makes (same seeds). () = the paper's task only, which stops at success_dist
    c.report_dists = ()
    c.setting = ""                  # a name for the setting, beside the object count in Table 4's rows
    c.n_objects = 1
    c.object_pool = "train"
    c.effector = "rod"
    c.image_size = (128, 128)
    c.num_views = 1
    c.settle_s = 0.5
    c.goal_dist = (0.10, 0.25)      # m from the object's start
    c.goal_margin = 0.05            # goals inside |x|, |y| <= 0.3 - this
    c.goal_separation = 0.12        # m between goals of different objects
    c.num_videos = 2
    c.video_size = VIDEO_SIZE       # px, the GIFs' camera
    c.video_frame_s = VIDEO_FRAME_S
    c.state = "perceived"           # learned kinds with a detector: 'perceived' (the views only) | 'gt' (ablation)
    c.match_radius = 0.10           # m: a detection farther than this from an object's expected place is not it
    c.detection_error_dist = 0.03   # m: a detection farther than this from the true centre is recorded wrong
    c.planner = cli.dataclass_group(mpc.PlannerConfig, **PLANNER_KEYS)
    c.push = cli.dataclass_group(_push.PushConfig)
    m = c.mjx = ml_collections.ConfigDict()   # the 'mjx' model (simulator in the loop)
    m.num_candidates = 256          # > 0: overrides planner.num_candidates for mjx (CPU cost)
    m.timestep = 0.005
    m.collision = "hull"
    m.settle_time = 0.3
    m.max_push_length = 0.2
    return c


def validate_config(c) -> None:
    """Raise ConfigError on out-of-range control settings (called by the config files' validate): this
    command's own settings here, the planner's and the push's by building their dataclasses."""
    cli.check_range("episodes", c.episodes, 1)
    cli.check_range("first_episode", c.first_episode, 0)
    cli.check_range("max_steps", c.max_steps, 1)
    cli.check_range("n_objects", c.n_objects, 1, 4)
    cli.check_range("num_views", c.num_views, 1, _scene.N_CAMERAS)
    cli.check_range("success_dist", c.success_dist, 0.0)
    if c.success_rule not in ("mean", "max"):
        raise cli.ConfigError(f"config.success_rule must be 'mean' or 'max', got {c.success_rule!r}")
    cli.check_range("still_objects", c.still_objects, 0, c.n_objects - 1)
    for d in c.report_dists:
        cli.check_range("report_dists", d, 0.0)
    cli.check_range("planner.rollout_background", c.planner.rollout_background, -1, 1)
    if c.planner.compute_dtype not in ("", "float32", "bfloat16"):
        raise cli.ConfigError(f"config.planner.compute_dtype must be '' (as trained), float32 or bfloat16, "
                              f"got {c.planner.compute_dtype!r}")
    if c.planner.rollout_compose_dtype not in ("",) + ROLLOUT_COMPOSE_DTYPES:
        raise cli.ConfigError(f"config.planner.rollout_compose_dtype must be '' (as trained) or one of "
                              f"{ROLLOUT_COMPOSE_DTYPES}, got {c.planner.rollout_compose_dtype!r}")
    if len(c.goal_dist) != 2 or not 0 < c.goal_dist[0] <= c.goal_dist[1]:
        raise cli.ConfigError(f"config.goal_dist must be (lo, hi) with 0 < lo <= hi, got {c.goal_dist!r}")
    names = [m.strip() for m in str(c.model).split(",") if m.strip()]
    if not names:
        raise cli.ConfigError("config.model is empty")
    for name in names:
        planner_config_from(c, name)
    cli.build_dataclass(_push.PushConfig, c.push, "push")


def planner_config_from(cfg, model: str) -> mpc.PlannerConfig:
    """The PlannerConfig `model` plans with: config.planner's fields, except that 'mjx' takes
    `mjx.num_candidates` (> 0) and samples at random where the config says 'grad' (no gradients)."""
    p = cfg.planner
    n = int(cfg.mjx.num_candidates) if model == "mjx" and int(cfg.mjx.num_candidates) > 0 else int(p.num_candidates)
    method = p.method if not (model == "mjx" and p.method == "grad") else "random"   # MJX: no gradients
    return cli.build_dataclass(mpc.PlannerConfig, p, "planner",
                               extra=(*PLANNER_KEYS, "num_candidates", "method", "cem_elites"),
                               num_candidates=n, method=method, cem_elites=min(int(p.cem_elites), n))


def override_flag(key: str, value) -> str:
    """`--config.KEY=VALUE` as a command-line word that pastes into bash as is: tuples without spaces,
    quoted where the shell would read a character (e.g. the parentheses of a tuple)."""
    import shlex
    if isinstance(value, (tuple, list)):
        value = "(" + ",".join(str(v) for v in value) + ("," if len(value) == 1 else "") + ")"
    return shlex.quote(f"--config.{key}={value}")


# ----------------------------------------------------------------------------------------------
# models


def checkpoint_kind(checkpoint: str) -> str:
    """The model kind ('ours', 'xyz', ...) an experiments.train workdir (or its checkpoint folder) was
    trained as, from its config.json; a ConfigError when it has none."""
    return str(_trained_run(checkpoint)[2].model.kind)


def _trained_run(checkpoint: str):
    """(workdir, Orbax folder, its config.json as a ConfigDict) of an experiments.train run; a ConfigError
    when `checkpoint` is no training workdir."""
    from experiments import checkpoint as ck
    if checkpoint is None or not os.path.isdir(checkpoint):
        raise cli.ConfigError(f"--checkpoint must be a training workdir, got {checkpoint!r}")
    work, ckdir = ck.run_dirs(checkpoint)
    tconf = ck.run_config(work)
    if tconf is None:
        raise cli.ConfigError(f"{work} has no config.json (not an experiments.train workdir)")
    return work, ckdir, tconf


def resolve_models(cfg, checkpoint: str | None, explicit: bool) -> list[str]:
    """The model names to run -> list[str], set into `cfg.model` (comma-separated).

    With a checkpoint, its own kind runs and labels the results: `config.model` given on the command
    line (`explicit`) may name it and reference models; a learned kind other than the checkpoint's is
    a ConfigError naming both, as is a list of reference models only (the checkpoint would go unused).
    Without `explicit`, the config file's choice is replaced by the checkpoint's kind. Without a
    checkpoint, only reference models (REFERENCE_MODELS) can run.
    """
    names = [m.strip() for m in str(cfg.model).split(",") if m.strip()]
    if checkpoint is None:
        for m in names:
            if m not in REFERENCE_MODELS:
                raise cli.ConfigError(f"model {m!r} needs --checkpoint DIR (reference models: {', '.join(REFERENCE_MODELS)})")
        return names
    kind = checkpoint_kind(checkpoint)
    if explicit:
        learned = [m for m in names if m not in REFERENCE_MODELS]
        for m in learned:
            if m != kind:
                raise cli.ConfigError(f"--config.model names {m!r} but {checkpoint} holds a {kind!r} model: "
                                      f"drop --config.model or pass {override_flag('model', kind)}")
        if not learned:
            raise cli.ConfigError(f"--config.model={cfg.model} runs no learned model, so --checkpoint {checkpoint} "
                                  f"would go unused: pass {override_flag('model', ','.join(names + [kind]))} "
                                  f"or drop --checkpoint")
    else:
        names = [kind]
    with cfg.unlocked():
        cfg.model = ",".join(names)
    return names


def load_model(checkpoint: str):
    """A trained model from an experiments.train workdir -> (params, perceive_fn, rollout_fn).

    `checkpoint`: the workdir (config.json + checkpoints/) or its checkpoints/ folder. The model config is
    rebuilt from config.json (experiments.train.build_model_config), a fresh TrainState is the template,
    experiments.checkpoint.Checkpointer restores the latest step. rollout_fn is `gphys_jax.rollout` (every
    kind; 3D feature kinds warp the initial crops by the cumulative motion, the paper's skip connections).
    """
    from experiments import checkpoint as ck
    from experiments import train as T
    from gphys_jax import model as M
    from gphys_jax.train import create_train_state

    work, ckdir, tconf = _trained_run(checkpoint)
    mcfg, tcfg = T.build_model_config(tconf), T.build_train_config(tconf)
    # shapes only: a real init runs op by op (slow); the checkpoint fills in every array
    template = jax.eval_shape(lambda: create_train_state(mcfg, tcfg, 0))
    try:
        state = ck.restore_latest(ckdir, template)
    except ck.CheckpointMismatch as e:
        raise cli.ConfigError(str(e).splitlines()[0]) from None
    if state is None:
        raise cli.ConfigError(f"no checkpoint under {ckdir}")
    from gphys_jax.unroll import rollout
    return state.params, M.perceive, rollout


class Model:
    """What the loop needs of a model: perceive(scene, obs) -> state, and (params, rollout_fn).

    `perceived`: perceive reads the rendered views only (never `scene`) and returns the detections'
    SceneState, which the loop's `Tracker` turns into the goal objects' state. `label`: the model's
    column in table4.md (`model_label`)."""

    def __init__(self, name, params, rollout_fn, perceive, per_episode=None, perceived=False, label=None):
        self.name, self.params, self.rollout_fn, self._perceive = name, params, rollout_fn, perceive
        self._per_episode = per_episode
        self.perceived, self.label = bool(perceived), label or name

    def start_episode(self, scene):
        if self._per_episode is not None:
            self.params, self.rollout_fn = self._per_episode(scene)

    def perceive(self, scene, obs):
        return self._perceive(scene, obs)


def _radii(scene):
    """(ring radius = circumscribed xy radius, contact radius = mean support of the footprint) f32[O]."""
    half = np.array([a.half_extents[:2] for a in scene.object_assets], float)
    return (np.linalg.norm(half, axis=1).astype(np.float32),
            (2 * (half[:, 0] + half[:, 1]) / math.pi).astype(np.float32))


def _gt_state(scene):
    pos, quat = scene.object_poses()
    ring, _ = _radii(scene)
    return {"obj_pos": jnp.asarray(pos, jnp.float32), "obj_quat": jnp.asarray(quat, jnp.float32),
            "obj_valid": jnp.ones(len(pos), bool), "obj_radius": jnp.asarray(ring)}


# ----------------------------------------------------------------------------------------------
# perception: which detection is which object (module docstring, "State"), and the record of it

PERCEIVED_KEYS = ("rgb", "depth", "K", "T_wc")   # all a perceiving model is handed of an observation


def match_detections(ref_xy: np.ndarray, det_xy: np.ndarray, det_valid: np.ndarray, max_dist: float) -> np.ndarray:
    """One-to-one assignment of detections to objects -> int[n] (the detection's index, -1: none).

    ref_xy f[n, 2] or f[n, K, 2]: where the agent looks for each object (the task's clicks; later its
    own prediction and where it last saw it: an object's distance to a detection is the least over
    its K points); det_xy f[D, 2], det_valid bool[D]. The assignment pairs as many objects as it can
    with valid detections within `max_dist` (m), with the least total distance among those."""
    from scipy.optimize import linear_sum_assignment
    ref, det = np.asarray(ref_xy, float), np.asarray(det_xy, float)[:, :2]
    ref = (ref[:, None] if ref.ndim == 2 else ref)[..., :2]                       # [n, K, 2]
    out = np.full(len(ref), -1, np.int64)
    cand = np.flatnonzero(np.asarray(det_valid, bool))
    if not len(cand) or not len(ref):
        return out
    d = np.linalg.norm(ref[:, :, None] - det[cand][None, None], axis=-1).min(1)   # [n, D']
    r, c = linear_sum_assignment(np.where(d <= max_dist, d, 1e6))
    for i, j in zip(r, c):
        if d[i, j] <= max_dist:
            out[i] = cand[j]
    return out


class Tracker:
    """The goal objects' state from a perceiving model's detections (module docstring, "State").

    clicks f[n, 2]: the task's click on each object at the start. `observe(state)` takes the
    detections' SceneState (D slots) -> (the planner's SceneState, one slot per goal object, in
    the goals' order; assigned int[n]); `advance(pred)` adds the model's predicted positions f[n, 3]
    after the executed push to where each object was last seen, as the places to look for it next
    (a push the model got wrong still finds its object where it was). Reads nothing but its arguments."""

    def __init__(self, clicks: np.ndarray, max_dist: float):
        self.seen = np.asarray(clicks, np.float64)[:, :2].copy()
        self.ref = self.seen[:, None]                                           # [n, K, 2]
        self.max_dist = float(max_dist)

    def observe(self, state):
        det_xy, det_valid = np.asarray(state.pos)[:, :2], np.asarray(state.valid, bool)
        idx = match_detections(self.ref, det_xy, det_valid, self.max_dist)
        ok = idx >= 0
        self.seen = np.where(ok[:, None], det_xy[np.maximum(idx, 0)], self.seen)
        take = jnp.asarray(np.maximum(idx, 0))
        pos = jnp.where(jnp.asarray(ok)[:, None], state.pos[take], 0.0)        # an unassigned slot: invalid, at 0
        planned = state.replace(pos=pos, quat=state.quat[take], valid=jnp.asarray(ok), crops=state.crops[take],
                                masks=state.masks[take], radius=None)
        return planned, idx

    def advance(self, pred_pos) -> None:
        self.ref = np.stack([np.asarray(pred_pos, np.float64)[:, :2], self.seen], 1)


def detection_record(det_xy, det_valid, assigned, true_xy, err_dist: float) -> dict:
    """One step's detections against the truth (for the record; nothing here reaches the planner).

    det_xy f[D, 2], det_valid bool[D], assigned int[n] (`match_detections`), true_xy f[n, 2] (the
    goal objects' true centres, in the goals' order). Per object: 'ok' (its detection within
    err_dist m of it), 'missed' (none assigned), 'swapped' (assigned one within err_dist of another
    object), 'off' (farther); err: the assigned centre's distance (m) or None; centre: its xy or
    None. spurious: valid detections farther than err_dist from every object."""
    det, true = np.asarray(det_xy, float)[:, :2], np.asarray(true_xy, float)[:, :2]
    valid = np.asarray(det_valid, bool)
    status, err, centre = [], [], []
    for i, j in enumerate(np.asarray(assigned)):
        if j < 0:
            status.append("missed")
            err.append(None)
            centre.append(None)
            continue
        e = float(np.linalg.norm(det[j] - true[i]))
        err.append(round(e, 4))
        centre.append(det[j].round(4).tolist())
        near = np.linalg.norm(true - det[j], axis=1) <= err_dist
        status.append("ok" if e <= err_dist else "swapped" if near.any() else "off")
    dv = det[valid]
    far = (np.linalg.norm(dv[:, None] - true[None], axis=-1) > err_dist).all(1) if len(true) else np.ones(len(dv), bool)
    return dict(status=status, err=err, centre=centre, spurious=int(far.sum()), detections=dv.round(4).tolist())


def detection_summary(records: list[dict], names) -> dict:
    """An episode's step records -> {'wrong': [{object, name, steps, kinds}], 'spurious_steps': [...],
    'any_wrong': bool}: which objects were detected wrongly, at which steps (0-based) and how."""
    wrong = []
    for i, name in enumerate(names):
        steps = [t for t, r in enumerate(records) if r["status"][i] != "ok"]
        if steps:
            kinds = sorted({records[t]["status"][i] for t in steps})
            wrong.append(dict(object=i, name=str(name), steps=steps, kinds=kinds))
    spur = [t for t, r in enumerate(records) if r["spurious"]]
    return dict(wrong=wrong, spurious_steps=spur, any_wrong=bool(wrong or spur))


def planner_model_overrides(params, planner):
    """A trained model's params with the planner config's evaluation-time switches applied (no parameter
    depends on them, as experiments.evaluate's EVAL_MODEL_KEYS): `rollout_background` -1 (as trained) / 0 / 1,
    `compute_dtype` '' (as trained) / 'float32' / 'bfloat16' (the weights stay f32; compute is cast),
    `rollout_compose_dtype` '' (as trained) / 'float32' / 'compute'."""
    bg = int(planner.get("rollout_background", -1))
    if bg >= 0 and bool(bg) != params.config.rollout_background:
        params = params.with_config(rollout_background=bool(bg))
    dt = str(planner.get("compute_dtype", ""))
    if dt and dt != params.config.compute_dtype:
        params = params.with_config(compute_dtype=dt)
    cd = str(planner.get("rollout_compose_dtype", ""))
    if cd and cd != params.config.rollout_compose_dtype:
        params = params.with_config(rollout_compose_dtype=cd)
    return params


STATES = ("perceived", "gt")


def perceiving(name: str) -> bool:
    """Whether model `name` can plan from its own perception, so that `config.state` applies to it: a
    registered kind with a detector. The reference models and kinds without one take the true state."""
    return name in MODEL_KINDS and MODEL_KINDS[name].has_detector


def model_state(name: str, cfg) -> str:
    """The state model `name` plans from: `config.state` ('perceived' by default) where it is `perceiving`,
    'gt' for every other model (the reference models, 'xyz', '2d-multiview')."""
    st = str(cfg.state)
    if st not in STATES:
        raise cli.ConfigError(f"config.state must be one of {', '.join(STATES)}, got {st!r}")
    return st if perceiving(name) else "gt"


def model_label(name: str, cfg) -> str:
    """Table 4's column for model `name` under `cfg`: perceiving kinds name their state and views
    ('ours, perceived, 1 view'; the gt-state ablation 'ours, gt state (ablation), 1 view'), the others
    'xyz (gt state)'."""
    if not perceiving(name):
        return f"{name} (gt state)"
    v = int(cfg.num_views)
    views = f"{v} view" + ("s" if v != 1 else "")
    return f"{name}, perceived, {views}" if model_state(name, cfg) == "perceived" else f"{name}, gt state (ablation), {views}"


def make_model(name: str, cfg, checkpoint=None) -> Model:
    if name == "analytic":
        def per_episode(scene):
            _, contact = _radii(scene)
            eff = _push.EFFECTOR_RADIUS.get(scene.config.effector, 0.005)
            return mpc.analytic_params(contact, eff), mpc.analytic_rollout
        return Model(name, None, mpc.analytic_rollout, lambda scene, obs: _gt_state(scene), per_episode,
                     label=model_label(name, cfg))
    if name == "mjx":
        from envs import mjx_push

        def per_episode(scene):
            m = mjx_push.build_push_model(scene.object_names, scene.config.effector,
                                          timestep=float(cfg.mjx.timestep), collision=str(cfg.mjx.collision))
            sim = mjx_push.MJXPusher(m, push_speed=float(cfg.push.speed), push_height=float(cfg.push.push_height),
                                     settle_time=float(cfg.mjx.settle_time),
                                     max_push_length=float(cfg.mjx.max_push_length))
            return None, mpc.mjx_rollout(sim)
        return Model(name, None, None, lambda scene, obs: _gt_state(scene), per_episode, label=model_label(name, cfg))
    params, perceive_fn, rollout_fn = load_model(checkpoint)
    if params.config.kind != name:
        raise cli.ConfigError(f"model {name!r} asked for, but {checkpoint} holds a {params.config.kind!r} model")
    params = planner_model_overrides(params, cfg.planner)
    O = params.config.num_objects
    hw = tuple(int(x) for x in cfg.image_size)
    if tuple(params.config.image_hw) != hw:
        raise cli.ConfigError(f"the model in {checkpoint} was trained on {tuple(params.config.image_hw)} images; "
                              f"the config renders {hw}: pass {override_flag('image_size', params.config.image_hw)}")

    if model_state(name, cfg) == "perceived":
        det_params = params if params.config.boxes == "detected" else params.with_config(boxes="detected")
        if int(cfg.n_objects) > O:   # detection slots (a padding size, no parameter) for the scene's objects
            det_params = det_params.with_config(num_objects=int(cfg.n_objects))

        def perceive_views(scene, obs):   # the views only: `scene` is not read
            return perceive_fn(det_params, {k: obs[k] for k in PERCEIVED_KEYS})
        return Model(name, det_params, rollout_fn, perceive_views, perceived=True, label=model_label(name, cfg))

    if perceiving(name) and params.config.boxes != "gt":   # the gt-state ablation crops at the true centres
        params = params.with_config(boxes="gt")

    def perceive(scene, obs):
        pos, quat = scene.object_poses()
        n = len(pos)
        # the scene's own n objects, unpadded (the state then matches the n goals): the object count is a
        # shape, and the model's `num_objects` a padding size, raised where the scene has more
        ob = {"rgb": obs["rgb"], "depth": obs["depth"], "K": obs["K"], "T_wc": obs["T_wc"],
              "obj_pos": pos.astype(np.float32), "obj_quat": quat.astype(np.float32), "obj_valid": np.ones(n, bool),
              # gt footprint radii: used by kinds without object masks (xyz, 2d-multiview), which get
              # the gt object state anyway; 'ours' places pushes by its own perceived masks
              "obj_radius": _radii(scene)[0].astype(np.float32)}
        return perceive_fn(params if n <= O else params.with_config(num_objects=n), ob)
    return Model(name, params, rollout_fn, perceive, label=model_label(name, cfg))


# ----------------------------------------------------------------------------------------------
# episodes


def episode_cameras(seed: int, ep: int, num_views: int, rng: np.random.Generator | None = None) -> tuple:
    """Episode `ep`'s cameras: `num_views` distinct ids of the 27, sorted. The first is drawn from the
    episode's scene stream `rng` (default_rng([seed, ep]), as for one view), the others from a stream of
    their own, so the scene and goals of an episode do not depend on the number of views and the
    one-view camera is one of the several views' (rows with 1 and 3 views run the same episodes)."""
    rng = np.random.default_rng([int(seed), int(ep)]) if rng is None else rng
    first = int(rng.choice(_scene.N_CAMERAS, size=1, replace=False)[0])
    rest = [c for c in range(_scene.N_CAMERAS) if c != first]
    more = np.random.default_rng([int(seed), int(ep), 1]).choice(rest, size=int(num_views) - 1, replace=False)
    return tuple(sorted([first, *(int(c) for c in more)]))


# scenes drawn for one episode until one has reachable goals: the first from the episode's stream (what
# nearly every episode uses), the others from streams (seed, episode, 2, attempt)
SCENE_ATTEMPTS = 10


def _scene_for(cfg, ep):
    rng = np.random.default_rng([int(cfg.seed), int(ep)])
    cams = episode_cameras(cfg.seed, ep, cfg.num_views, rng)
    pool = cfg.object_pool
    from envs import objects as _objects
    pool = {"train": _objects.TRAIN_OBJECTS, "novel": _objects.NOVEL_OBJECTS, "all": _objects.OBJECT_NAMES}.get(
        pool, tuple(s.strip() for s in str(pool).split(",") if s.strip()))
    scfg = _scene.SceneConfig(n_objects=int(cfg.n_objects), object_pool=tuple(pool), effector=str(cfg.effector),
                              image_size=tuple(int(x) for x in cfg.image_size), camera_ids=cams,
                              max_objects=max(4, int(cfg.n_objects)))
    for attempt in range(SCENE_ATTEMPTS):
        scene = _scene.build_scene(scfg, rng)
        scene.settle(float(cfg.settle_s))
        pos, _ = scene.object_poses()
        ring, _ = _radii(scene)
        try:
            return scene, sample_goals(rng, pos[:, :2], ring, cfg), cams
        except RuntimeError:    # no reachable goal for some object here (e.g. far goals, an object at the edge)
            rng = np.random.default_rng([int(cfg.seed), int(ep), 2, attempt + 1])
    raise RuntimeError(f"episode {ep}: none of {SCENE_ATTEMPTS} scenes has reachable goals; loosen goal_dist / "
                       "goal_margin")


VIDEO_SIZE = 256        # px, square: the GIFs' camera (the agent's first view, rendered apart at this size)
VIDEO_FRAME_S = 0.2     # s of simulated time between GIF frames during a push
VIDEO_FRAME_MS = 100    # ms each GIF frame shows (a push plays at 2x)


class _FilmedArm:
    """The scene's arm controller, calling `grab()` every `every`-th `set_target` (envs.push.execute_push
    sets the arm's target once per control step), so a GIF shows the arm's pushes. Rendering only reads
    MjData: a filmed push is the same push."""

    def __init__(self, arm, every: int, grab):
        self._arm, self._every, self._grab, self._n = arm, max(1, int(every)), grab, 0

    def set_target(self, m, d, target):
        self._arm.set_target(m, d, target)
        self._n += 1
        if self._n % self._every == 0:
            self._grab()

    def __getattr__(self, name):
        return getattr(self._arm, name)


def _video_frame(rend, scene, cam: int, goals, push=None, caption: str = "", push_height: float = 0.02,
                 detections=None):
    """One GIF frame u8[S, S, 3] of camera `cam`: goals marked in their objects' colours, the push being
    made (x0, y0, x1, y1) drawn as a yellow arrow at tip height, a perceiving model's detected centres
    f[D, 3] as white rings, `caption` at the top left."""
    from PIL import Image, ImageDraw, ImageFont
    o = rend.render(scene.data, [int(cam)], seg=False, depth=False)
    img, K, T = o["rgb"][0], o["K"][0], o["T_wc"][0]
    S = img.shape[0]
    uv, ok = project_points(K, T, np.concatenate([goals, np.zeros((len(goals), 1))], 1))
    for i in range(len(goals)):
        if ok[i]:
            img = draw_marker(img, uv[i], (scene.object_rgba[i][:3] * 255).astype(np.uint8), max(2, S // 32))
    im = Image.fromarray(img)
    dr = ImageDraw.Draw(im)
    if push is not None:
        a = np.asarray(push, float)
        (p0, p1), okp = project_points(K, T, np.array([[a[0], a[1], push_height], [a[2], a[3], push_height]]))
        if okp.all() and np.linalg.norm(p1 - p0) > 1:
            w = max(1, S // 128)
            dr.line([tuple(p0), tuple(p1)], fill=(255, 220, 0), width=w)
            u = (p1 - p0) / np.linalg.norm(p1 - p0)
            n = np.array([-u[1], u[0]])
            hl = max(4.0, S / 32)
            for side in (1, -1):
                dr.line([tuple(p1), tuple(p1 - hl * u + side * 0.5 * hl * n)], fill=(255, 220, 0), width=w)
    if detections is not None and len(detections):
        uvd, okd = project_points(K, T, np.asarray(detections, float))
        r = max(3.0, S / 40)
        for (u, v), o in zip(uvd, okd):
            if o:
                dr.ellipse([u - r, v - r, u + r, v + r], outline=(255, 255, 255), width=max(1, S // 128))
    if caption:
        font = ImageFont.load_default(size=max(10, S // 21))
        box = dr.textbbox((3, 2), caption, font=font)
        dr.rectangle([0, 0, box[2] + 3, box[3] + 3], fill=(0, 0, 0))
        dr.text((3, 2), caption, fill=(255, 255, 255), font=font)
    return np.asarray(im)


def _overhead_png(path, paths, goals, thresh, colors, title, names=None, perceived=None):
    """Overhead plot of the objects' paths f[T, O, 2] (one point per push) towards goals f[O, 2]; with
    `perceived` (per perceived step, per object: the assigned detection's xy or None) those too."""
    from experiments.report import pyplot, save_png
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.6, 3.6))
    W = _scene.WORKSPACE
    ax.plot([-W, W, W, -W, -W], [-W, -W, W, W, -W], "k-", lw=0.8, label="object workspace")
    for i in range(paths.shape[1]):
        c = colors[i][:3]
        name = str(names[i]) if names is not None else f"object {i}"
        ax.plot(paths[:, i, 0], paths[:, i, 1], "-o", color=c, ms=3, label=f"{name}: true position after each push")
        ax.plot(*paths[0, i], "o", color=c, ms=8, mfc="none", mew=1.5, label=f"{name}: start")
        ax.plot(*goals[i], "x", color=c, ms=10, mew=2, label=f"{name}: goal")
        seen = np.array([r[i] for r in perceived or [] if r[i] is not None]).reshape(-1, 2)
        if len(seen):
            ax.plot(seen[:, 0], seen[:, 1], "+", color=c, ms=9, mew=1.2, label=f"{name}: detected (before each push)")
        ax.add_patch(plt.Circle(goals[i], thresh, color=c, fill=False, ls="--",
                                label=f"{thresh * 100:.0f} cm around the goal" if i == 0 else None))
    ax.plot(*_arm.ARM_BASE_POS[:2], "ks", ms=8, label="arm base")
    ax.set_aspect("equal")
    ax.set_xlim(-0.5, 0.35)
    ax.set_ylim(-0.35, 0.35)
    ax.set_xlabel("x (m), table frame")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    save_png(plt, fig, path)


def run_episode(cfg, ep: int, model: Model, video_dir: str | None = None) -> dict:
    """One closed-loop episode -> a JSON-able record (see the module docstring)."""
    from envs import render as _render
    import mujoco

    scene, goals, cams = _scene_for(cfg, ep)
    model.start_episode(scene)
    pcfg_plan = planner_config_from(cfg, model.name)
    pcfg = _push.push_config_from(cfg)
    thresh = float(cfg.success_dist)
    H, W = (int(x) for x in cfg.image_size)
    rend = _render.MultiViewRenderer(scene.model, H, W)
    goal_j = jnp.asarray(goals, jnp.float32)
    key = jax.random.PRNGKey(int(cfg.seed) * 100003 + ep)
    pos0, _ = scene.object_poses()
    path = [pos0[:, :2].copy()]
    frames, steps, t_plan, t_perc, t_render = [], [], [], [], []
    failure = None
    tracker, det_records = None, []
    if model.perceived:
        O = model.params.config.num_objects
        if len(pos0) > O:
            raise cli.ConfigError(f"the model detects at most {O} objects, the scene has {len(pos0)}")
        # the task as a user gives it: a click on each object where it starts (identity only)
        tracker = Tracker(pos0[:, :2], float(cfg.match_radius))
    err_dist = float(cfg.detection_error_dist)

    def agent_state(obs):
        """The planner's state and, when perceiving, (detected centres f[D, 3], valid, assignment)."""
        state = model.perceive(scene, obs)
        if tracker is None:
            return state, None
        planned, idx = tracker.observe(state)
        return planned, (np.asarray(state.pos), np.asarray(state.valid, bool), idx)

    def dist():   # the episode's distance to its goals (config.success_rule)
        p, _ = scene.object_poses()
        d = np.linalg.norm(p[:, :2] - goals, axis=1)
        return float(np.max(d) if cfg.success_rule == "max" else np.mean(d))

    vrend = None
    durations = []   # ms per GIF frame: the stills before and after the pushes show longer

    def frame(push=None, caption="", still=True, detections=None):
        frames.append(_video_frame(vrend, scene, cams[0], goals, push, caption, pcfg.push_height, detections))
        durations.append(VIDEO_FRAME_MS * (8 if still else 1))

    try:
        if video_dir is not None:
            vs = int(cfg.video_size)
            vrend = _render.MultiViewRenderer(scene.model, vs, vs)
        # warm-up (compile) on the initial state: excluded from the planning times
        mujoco.mj_forward(scene.model, scene.data)
        obs = rend.render(scene.data, scene.camera_ids, seg=False)
        t0 = time.perf_counter()
        state, _ = agent_state(obs)
        jax.block_until_ready(mpc.plan(model.rollout_fn, model.params, state, goal_j, key, pcfg_plan))
        compile_s = time.perf_counter() - t0
        d0 = dist()
        stop = min([thresh, *(float(d) for d in cfg.report_dists)])
        for step in range(int(cfg.max_steps)):
            if dist() <= stop:
                break
            mujoco.mj_forward(scene.model, scene.data)
            t0 = time.perf_counter()
            obs = rend.render(scene.data, scene.camera_ids, seg=False)
            t_render.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            state, det = agent_state(obs)
            state = jax.block_until_ready(state)
            t_perc.append(time.perf_counter() - t0)
            if vrend is not None:
                frame(caption=f"{model.name} ep {ep}: step {step}, {dist() * 100:.1f} cm to go",
                      detections=None if det is None else det[0][det[1]])
            if det is not None:
                det_records.append(detection_record(*det, scene.object_poses()[0][:, :2], err_dist))
                if not np.any(det[2] >= 0):     # nothing to plan with: no push made
                    failure = "lost_objects"
                    break
            key, k = jax.random.split(key)
            t0 = time.perf_counter()
            action, info = jax.block_until_ready(mpc.plan(model.rollout_fn, model.params, state, goal_j, k, pcfg_plan))
            t_plan.append(time.perf_counter() - t0)
            action = np.asarray(action, np.float32)
            pred = np.asarray(info["best_final_pos"])
            p_now, _ = scene.object_poses()
            target = int(np.argmin(np.linalg.norm(p_now[:, :2] - action[:2], axis=1)))
            rec = dict(action=action.round(4).tolist(), predicted_cost=float(info["best_cost"]),
                       predicted_pos=pred[:, :2].round(4).tolist())
            if det is not None:
                tracker.advance(pred)
            arm = scene.arm
            if vrend is not None:   # film the push: a frame every VIDEO_FRAME_S of simulated time
                cap = f"{model.name} ep {ep}: push {step + 1}"
                scene.arm = _FilmedArm(arm, round(float(cfg.video_frame_s) / pcfg.control_dt),
                                       lambda: frame(action, cap, still=False))
            try:
                _push.execute_push(scene, action, pcfg, target=target)
            except _push.Rejected as e:
                failure = e.reason
                rec["rejected"] = str(e)
                steps.append(rec)
                break
            finally:
                scene.arm = arm
            p, _ = scene.object_poses()
            path.append(p[:, :2].copy())
            rec["dist"] = dist()
            steps.append(rec)
        final = dist()
        if vrend is not None:
            mujoco.mj_forward(scene.model, scene.data)
            frame(caption=f"{model.name} ep {ep}: end, {final * 100:.1f} cm from the goals")
    finally:
        rend.close()
        if vrend is not None:
            vrend.close()
    reached = reached_within(d0, [s.get("dist") for s in steps], [thresh, *cfg.report_dists])
    k = reached[_dist_key(thresh)]        # the episode a run stopping at success_dist makes ends after k pushes
    success = k is not None
    out = dict(episode=ep, objects=list(scene.object_names), cameras=list(cams), goals=goals.round(4).tolist(),
               start=pos0[:, :2].round(4).tolist(), initial_dist=d0,
               final_dist=(d0 if k == 0 else steps[k - 1]["dist"]) if success else final, success=success,
               steps=k if success else len(steps), failure=None if success else failure, reached=reached,
               end_dist=final, pushes_run=len(steps), failure_after_success=failure if success else None,
               plan_s=t_plan, perceive_s=t_perc, render_s=t_render,
               compile_s=compile_s, trace=steps, state="perceived" if tracker is not None else "gt")
    if tracker is not None:   # det_records[t]: before push t (one more than the pushes when objects were lost)
        out["detection"] = detection_summary(det_records, scene.object_names)
        out["detection_steps"] = det_records
    if video_dir is not None:
        import imageio
        os.makedirs(video_dir, exist_ok=True)
        base = os.path.join(video_dir, f"{model.name}_ep{ep:03d}")
        imageio.mimsave(base + ".gif", frames, duration=durations, loop=0)   # pillow's writer: ms
        # a success names the 5-cm episode the tables count, then where the run past it (report_dists) ended
        what = (f"success within {thresh * 100:g} cm after {k} pushes ({out['final_dist'] * 100:.1f} cm); "
                f"{final * 100:.1f} cm after {len(steps)}" if success else
                f"failure ({final * 100:.1f} cm, {len(steps)} pushes)")
        _overhead_png(base + "_paths.png", np.stack(path), goals, thresh, scene.object_rgba,
                      f"{model.label}, episode {ep}: {what}", names=scene.object_names,
                      perceived=[r["centre"] for r in det_records] if tracker is not None else None)
        out["video"] = os.path.relpath(base + ".gif", os.path.dirname(video_dir))
        out["paths_png"] = os.path.relpath(base + "_paths.png", os.path.dirname(video_dir))
    return out


def _dist_key(d: float) -> str:
    return f"{float(d) * 100:g} cm"


def reached_within(d0: float, dists: list, thresholds) -> dict:
    """Pushes an episode needed to first bring the objects within each distance: d0 the episode's distance
    to its goals (the mean over objects, or the farthest's with success_rule 'max') before the first
    push, dists[i] after push i (None: the push was rejected). -> {'5 cm': k | None} (0: within before
    any push; None: never)."""
    out = {}
    for t in sorted({float(x) for x in thresholds}):
        k = 0 if d0 <= t else next((i + 1 for i, d in enumerate(dists) if d is not None and d <= t), None)
        out[_dist_key(t)] = k
    return out


def _failure_reasons(agg: dict) -> str:
    """"tipped 7, left_workspace 2, short of the goals 5" of an aggregate: each physics check that ended a
    failed episode (`envs.push.REJECT_REASONS`, or the loop's own), most first; the rest ran out of pushes
    short of the goal distance. "-" without failures."""
    rej = agg.get("rejections", {})
    short = agg["episodes"] - agg["successes"] - sum(rej.values())
    parts = [f"{r} {n}" for r, n in sorted(rej.items(), key=lambda kv: (-kv[1], kv[0]))]
    return ", ".join(parts + ([f"short of the goals {short}"] if short else [])) or "-"


def _aggregate(eps: list[dict]) -> dict:
    n = len(eps)
    k = sum(e["success"] for e in eps)
    lo, hi = wilson_interval(k, n)
    plan = [t for e in eps for t in e["plan_s"]]
    perc = [t for e in eps for t in e["perceive_s"]]
    med = lambda x: float(np.median(x)) if x else float("nan")
    fails = dict(collections.Counter(e["failure"] for e in eps if e["failure"]))
    det = {}
    if any("detection" in e for e in eps):   # perceived state: failures with wrong detections
        failed = [e for e in eps if not e["success"]]
        det = dict(failures_detection_wrong=sum(bool(e.get("detection", {}).get("any_wrong")) for e in failed),
                   episodes_detection_wrong=sum(bool(e.get("detection", {}).get("any_wrong")) for e in eps))
    return dict(**det,episodes=n, successes=int(k), success_rate=k / n if n else float("nan"), wilson95=[lo, hi],
                mean_final_dist=float(np.mean([e["final_dist"] for e in eps])) if n else float("nan"),
                mean_steps=float(np.mean([e["steps"] for e in eps])) if n else float("nan"),
                mean_steps_success=float(np.mean([e["steps"] for e in eps if e["success"]])) if k else float("nan"),
                plan_s_median=med(plan), plan_s_mean=float(np.mean(plan)) if plan else float("nan"),
                perceive_s_median=med(perc), rejections=fails, success_at=_success_at(eps))


def _success_at(eps: list[dict]) -> dict:
    """Success rate at every distance the episodes report (`reached`): {'2 cm': {successes, rate, wilson95}}."""
    keys = sorted({k for e in eps for k in e.get("reached", {})}, key=lambda k: float(k.split()[0]))
    out = {}
    for key in keys:
        es = [e for e in eps if key in e.get("reached", {})]
        k = sum(e["reached"][key] is not None for e in es)
        out[key] = dict(successes=k, episodes=len(es), rate=k / len(es), wilson95=list(wilson_interval(k, len(es))))
    return out


def _same_scene(a: dict, b: dict) -> bool:
    return a["objects"] == b["objects"] and a["goals"] == b["goals"] and a["start"] == b["start"]


def paired_episodes(eps_a: list[dict], eps_b: list[dict], n_boot: int = 2000) -> dict | None:
    """Two models on the same episodes: the paired difference B - A of success (5 cm; and within 2 cm
    where both report it) and of the final distance (cm), each with a 95% bootstrap interval over the
    episodes both ran on the same scene (same objects, start and goals; experiments.compare.paired).
    -> {'episodes': n, 'success': {...}, 'success_2cm': {...}, 'final_cm': {...}} (each compare.paired's
    dict), or None when no episode matches."""
    from experiments.compare import paired
    by_a = {e["episode"]: e for e in eps_a}
    both = [(by_a[e["episode"]], e) for e in eps_b if e["episode"] in by_a and _same_scene(by_a[e["episode"]], e)]
    if not both:
        return None
    ids = [a["episode"] for a, _ in both]
    col = lambda f: (np.array([f(a) for a, _ in both], float), np.array([f(b) for _, b in both], float))  # noqa: E731
    out = {"episodes": len(both)}
    for key, f in (("success", lambda e: e["success"]), ("final_cm", lambda e: 100 * e["final_dist"])):
        out[key] = paired(*col(f), ids, n_boot=n_boot)
    if all("2 cm" in a.get("reached", {}) and "2 cm" in b.get("reached", {}) for a, b in both):
        out["success_2cm"] = paired(*col(lambda e: e["reached"]["2 cm"] is not None), ids, n_boot=n_boot)
    return out


def write_table4(path: str, results: list[dict]) -> str:
    """Table 4's layout from results.json dicts: rows 'success rate 1 object / 2 objects', columns the
    models (each cell: rate [95% Wilson] (n), median plan time); then every two models of a setting
    paired on their common episodes (`paired_episodes`), the failed episodes' wrong detections, videos."""
    cells, models, rows, videos, failed, eps_of = {}, [], [], [], [], {}
    for r in results:
        row = f"{r['n_objects']} object" + ("s" if r["n_objects"] > 1 else "") + (
            f", {r['setting']}" if r.get("setting") else "")
        if row not in rows:
            rows.append(row)
        label = lambda m: r.get("labels", {}).get(m, m)   # noqa: E731  (runs before labels: the name)
        for m, agg in r["aggregate"].items():
            if label(m) not in models:
                models.append(label(m))
            cells[(row, label(m))] = agg
        for m, eps in r["episodes"].items():
            eps_of.setdefault((row, label(m)), []).extend(eps)
            for e in eps:
                if "video" in e:
                    videos.append((row, label(m), e, r.get("out", ".")))
                if "detection" in e and not e["success"]:
                    failed.append((row, label(m), e))
    rows.sort()
    lines = ["# Table 4: success rate for pushing objects to target locations", "",
             "Success: objects within 5 cm of their goals on average (section 4.3). Cell: rate "
             "[95% Wilson interval] (episodes); plan = median planning time per step (jitted). "
             "'perceived': the model plans from its own detections in the views it is given (no true "
             "pose, radius or occupancy); 'gt state': from the true object poses (xyz as in the paper; "
             "for ours an ablation). 'Success within 2 / 3 cm': the same episodes, which go on past 5 cm "
             "until 2 cm (`report_dists`); mean final distance and pushes are those of the 5-cm episode.", "",
             "| Setting | " + " | ".join(models) + " |", "|---|" + "---|" * len(models)]
    for row in rows:
        cs = []
        for m in models:
            a = cells.get((row, m))
            cs.append("-" if a is None else f"{a['success_rate']:.2f} [{a['wilson95'][0]:.2f}, {a['wilson95'][1]:.2f}]"
                      f" ({a['episodes']})")
        lines.append(f"| success rate, {row} | " + " | ".join(cs) + " |")
    lines += ["", "| Setting | model | mean final dist (cm) | mean pushes | success within 2 / 3 / 5 cm | "
              "plan s/step | perceive s/step | failures with a wrong detection | failures by reason |",
              "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        for m in models:
            a = cells.get((row, m))
            if a is not None:
                fd = (f"{a['failures_detection_wrong']} of {a['episodes'] - a['successes']}"
                      if "failures_detection_wrong" in a else "-")
                at = a.get("success_at", {})
                sa = " / ".join(f"{at[k]['rate']:.2f}" if k in at else "-" for k in ("2 cm", "3 cm", "5 cm"))
                lines.append(f"| {row} | {m} | {a['mean_final_dist'] * 100:.1f} | {a['mean_steps']:.1f} | {sa} | "
                             f"{a['plan_s_median']:.3f} | {a['perceive_s_median']:.4f} | {fd} | {_failure_reasons(a)} |")
    cks = []   # which trained run planned each model's episodes (the shards may take a model's seeds in turn)
    for row in rows:
        for m in models:
            n = collections.Counter(os.path.basename(os.path.normpath(e["checkpoint"]))
                                    for e in eps_of.get((row, m), []) if e.get("checkpoint"))
            if n:
                cks.append(f"- {row}, {m}: " + ", ".join(f"{k} ({v} episode{'s' * (v != 1)})" for k, v in sorted(n.items())))
    if cks:
        lines += ["", "Checkpoints:", ""] + cks
    pairs = []
    for row in rows:
        ms = [m for m in models if (row, m) in eps_of]
        for i, b in enumerate(ms):
            for a in ms[i + 1:]:
                p = paired_episodes(eps_of[(row, a)], eps_of[(row, b)])
                if p is not None:
                    pairs.append((row, a, b, p))
    if pairs:
        ci = lambda d, f="+.2f": f"{d['diff']:{f}} [{d['lo']:{f}}, {d['hi']:{f}}]"   # noqa: E731
        lines += ["", "## Paired on the same episodes", "",
                  "B - A over the episodes both models ran on the same scene (same objects, start and goals), "
                  "95% bootstrap interval over episodes: success above 0 and final distance below 0 mean B did "
                  "better; an interval that holds 0 gives no verdict. A is the later column of the table above.", "",
                  "| Setting | A | B | episodes | success (5 cm), B - A | success within 2 cm, B - A | "
                  "final dist (cm), B - A |", "|---|---|---|---|---|---|---|"]
        for row, a, b, p in pairs:
            s2 = ci(p["success_2cm"]) if "success_2cm" in p else "-"
            lines.append(f"| {row} | {a} | {b} | {p['episodes']} | {ci(p['success'])} | {s2} | {ci(p['final_cm'])} |")
    if failed:
        lines += ["", "## Failed episodes: objects detected wrongly", "",
                  "Per perceived step, an object is wrongly detected when its assigned detection's centre is "
                  "off its true centre by more than the run's `detection_error_dist` ('off'; 'swapped' when on "
                  "another object) or it has none ('missed'); 'spurious': detections near no object. Steps from 0.", ""]
        for row, m, e in sorted(failed, key=lambda x: (x[0], x[1], x[2]["episode"])):
            d = e["detection"]
            what = "; ".join(f"{w['name']} {'/'.join(w['kinds'])} at steps {','.join(map(str, w['steps']))}"
                             for w in d["wrong"]) or "none"
            spur = f"; spurious detections at steps {','.join(map(str, d['spurious_steps']))}" if d["spurious_steps"] else ""
            lines.append(f"- {row}, {m}, episode {e['episode']} ({e['failure'] or 'not within the goal distance'}, "
                         f"{e['final_dist'] * 100:.1f} cm): wrongly detected: {what}{spur}")
    if videos:
        lines += ["", "## Videos", ""]
        base = os.path.dirname(os.path.abspath(path))
        for row, m, e, out in videos:
            rel = os.path.relpath(os.path.join(out, e["video"]), base)
            relp = os.path.relpath(os.path.join(out, e["paths_png"]), base)
            lines.append(f"- {row}, {m}, episode {e['episode']} ({'success' if e['success'] else 'failure'}, "
                         f"{e['final_dist'] * 100:.1f} cm): [gif]({rel}) ![paths]({relp})")
    text = "\n".join(lines) + "\n"
    write_text_atomic(path, text)
    return text


def _resumable(out: str, config: dict, checkpoint) -> dict:
    """The episodes a killed run of the same config and checkpoint left in out/results.json, per model
    ({} when there is none, it finished, or it was another run): a rerun continues after them."""
    try:
        with open(os.path.join(out, "results.json")) as f:
            old = json.load(f)
    except (OSError, ValueError):
        return {}
    if old.get("complete") or old.get("config") != config or old.get("checkpoint") != checkpoint:
        return {}
    return old.get("episodes", {})


def run(cfg, out: str, checkpoint=None, progress: bool = True) -> dict:
    """All episodes for every model of `cfg.model`; writes results.json and table4.md under `out`.

    results.json is rewritten after every episode; a rerun with the same config and checkpoint keeps
    the episodes a killed run finished and runs the rest."""
    from tqdm import tqdm
    os.makedirs(out, exist_ok=True)
    names = [m.strip() for m in str(cfg.model).split(",") if m.strip()]
    config = json.loads(cfg.to_json())
    done = _resumable(out, config, checkpoint)
    res = dict(n_objects=int(cfg.n_objects), setting=str(cfg.setting), config=config,
               out=os.path.abspath(out),
               checkpoint=checkpoint, device=str(jax.devices()[0]), episodes={}, aggregate={}, labels={},
               complete=False)
    first = int(cfg.first_episode)
    for name in names:
        model = make_model(name, cfg, checkpoint)
        res["labels"][name] = model.label
        eps = list(done.get(name, []))    # same config: the first len(eps) episodes of this range, in order
        if eps:
            print(f"control {name}: {len(eps)} episodes kept from an unfinished run in {out}", flush=True)
            res["episodes"][name], res["aggregate"][name] = eps, _aggregate(eps)
        for ep in tqdm(range(first + len(eps), first + int(cfg.episodes)),
                       desc=f"control {name} {cfg.n_objects}obj", disable=not progress):
            vd = os.path.join(out, "videos") if ep < int(cfg.num_videos) else None
            eps.append(run_episode(cfg, ep, model, vd))
            res["episodes"][name] = eps
            res["aggregate"][name] = _aggregate(eps)
            write_json_atomic(os.path.join(out, "results.json"), res, sort_keys=False)   # after every episode: a killed run keeps them
    res["complete"] = True
    write_json_atomic(os.path.join(out, "results.json"), res, sort_keys=False)
    return res


def merge_results(parts: list[dict], out: str) -> dict:
    """Merge results.json dicts of disjoint episode ranges (shards of one setting, run as separate
    processes with `first_episode`) into one, episodes sorted, aggregates recomputed over all of them;
    video paths are rewritten relative to `out`; each episode keeps its shard's `checkpoint` (shards may
    run different seeds of a model), listed once in `checkpoints`. Raises ValueError on mixed settings or
    repeated episodes."""
    if not parts:
        raise ValueError("merge_results: nothing to merge")
    n_obj = {(p["n_objects"], p.get("setting", "")) for p in parts}
    if len(n_obj) != 1:
        raise ValueError(f"merge_results: shards of different settings (n_objects, setting {sorted(n_obj)})")
    labels = {json.dumps(p["labels"], sort_keys=True) for p in parts if p.get("labels")}   # runs before labels: none
    if len(labels) > 1:   # e.g. a perceived and a gt-state shard, or 1 and 3 views, of one model
        raise ValueError(f"merge_results: shards of different settings (models {' vs '.join(sorted(labels))})")
    res = dict(parts[0], out=os.path.abspath(out), episodes={}, aggregate={},
               labels=json.loads(labels.pop()) if labels else {},
               shards=[p.get("out") for p in parts], complete=all(p.get("complete", True) for p in parts),
               checkpoints=sorted({p["checkpoint"] for p in parts if p.get("checkpoint")}))
    for p in parts:
        for name, eps in p["episodes"].items():
            for e in eps:
                e = dict(e)
                if p.get("checkpoint"):
                    e.setdefault("checkpoint", p["checkpoint"])
                for k in ("video", "paths_png"):
                    if k in e:
                        e[k] = os.path.relpath(os.path.join(p.get("out", "."), e[k]), res["out"])
                res["episodes"].setdefault(name, []).append(e)
    for name, eps in res["episodes"].items():
        eps.sort(key=lambda e: e["episode"])
        ids = [e["episode"] for e in eps]
        if len(set(ids)) != len(ids):
            raise ValueError(f"merge_results: model {name} has repeated episodes {sorted(ids)}")
        res["aggregate"][name] = _aggregate(eps)
    return res


def main(argv=None):
    cfg, extra = cli.parse_args(argv if argv is not None else [], {"out": None, "checkpoint": None, "merge": None,
                                                                   "no_progress": False})
    argv = list(argv if argv is not None else [])
    explicit = any(a == "--config.model" or a.startswith("--config.model=") for a in argv)
    names = resolve_models(cfg, extra["checkpoint"], explicit)
    out = extra["out"] or os.path.join("runs", f"control_{cfg.n_objects}obj")
    src = f"learned: {extra['checkpoint']}" if extra["checkpoint"] else "reference, no --checkpoint"
    print(f"control: models {', '.join(names)} ({src}); {cfg.episodes} episodes, {cfg.n_objects} object(s); "
          f"writing to {os.path.abspath(out)}", flush=True)
    res = run(cfg, out, extra["checkpoint"], progress=not extra["no_progress"])
    results = [res]
    for d in (extra["merge"] or "").split(","):
        if d.strip():
            p = os.path.join(d.strip(), "results.json")
            if not os.path.isfile(p):
                raise cli.ConfigError(f"--merge: {p} not found")
            with open(p) as f:
                results.append(json.load(f))
    print(write_table4(os.path.join(out, "table4.md"), results))
    for name, a in res["aggregate"].items():
        print(f"{res['labels'].get(name, name)}: success {a['successes']}/{a['episodes']} = {a['success_rate']:.2f} "
              f"[{a['wilson95'][0]:.2f}, {a['wilson95'][1]:.2f}], final dist {a['mean_final_dist'] * 100:.1f} cm, "
              f"plan {a['plan_s_median'] * 1e3:.1f} ms/step")
    print(f"control: wrote {os.path.join(os.path.abspath(out), 'results.json')} and table4.md")


if __name__ == "__main__":
    import sys
    cli.run_main(main, sys.argv[1:])
