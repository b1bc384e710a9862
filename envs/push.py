"""Push actions and 5-step push trajectories (MuJoCo C physics, rendered views, ground truth).

Action parametrisation (the authoritative definition; docs/ARCHITECTURE.md points here)
-------------------------------------------------------------------------------------
``action = (x0, y0, x1, y1)``, float32[4], world frame, metres: the effector tip (site
``iiwa/tip``, the bottom centre of the effector) moves in a straight line at the fixed height
``PushConfig.push_height`` above the table (z = push_height) from the start (x0, y0) to the end
(x1, y1) at the constant speed ``PushConfig.speed``. Before the line the tip is teleported to the
start (which is outside every object footprint, so nothing collides); after it the arm holds the
end point until the objects come to rest, lifts the tip straight up to ``lift_height`` and is
teleported back to its home position (``ArmController.home_tip``), clear of everything.

Sampling (``sample_action``): the direction angle is uniform in [-pi, pi); the start lies on the
"ring" just outside the target's footprint: its rotated-rectangle support along the push direction
plus the effector radius plus ``start_margin``, with a lateral offset uniform within
``lateral_fraction`` of the footprint's half width; the length is the distance to first contact
with the footprint rectangle plus a travel uniform in ``travel_range`` (4-12 cm by default) past
it. Actions whose path the arm cannot reach, whose start is too close to another object, or that
would push the target out of the workspace are redrawn (``max_tries``). ``toward=`` aims the push
at another object (the interaction pushes of 2-object scenes).

One step (``execute_push``) returns a :class:`PushResult` with the action, the tip path resampled
to ``path_points`` points in time along the line, object poses before/after, the relative motion of
every object (``dp = p1 - p0``, ``dq = q1 * conj(q0)`` with ``w >= 0``, docs/ARCHITECTURE.md),
whether the effector touched the target and whether the target touched another object. Physics
sanity failures raise :class:`Rejected` with one of ``REJECT_REASONS``: ``left_workspace``
(|x| or |y| > 0.3 + workspace_margin), ``tipped`` (object z axis more than max_tilt_deg from
vertical), ``penetration`` (a contact involving an object deeper than max_penetration),
``too_fast`` (object speed > max_speed, or NaN state), ``arm_tracking`` (tip error > max_track_err
while tracking, or at the teleport), ``no_action`` (no reachable action found).

``simulate_trajectory(cfg, seed)`` builds a scene from ``np.random.default_rng(seed)``, settles it,
renders every view and the ground truth at t = 0 and after each of the ``n_steps`` pushes (arm at
home) and returns a dict of arrays in the on-disk layout of ``envs/dataset.py``.
"""

from __future__ import annotations

from envs import gl as _gl

_gl.configure_gl()

import dataclasses  # noqa: E402
import math  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs import arm as _arm  # noqa: E402
from envs import objects as _objects  # noqa: E402
from envs import scene as _scene  # noqa: E402

__all__ = [
    "PushConfig", "PushResult", "Rejected", "REJECT_REASONS", "EFFECTOR_RADIUS", "sample_action",
    "execute_push", "simulate_trajectory", "relative_motion", "quat_mul", "quat_conj",
    "scene_config_from", "push_config_from", "footprint", "object_set_from",
]

REJECT_REASONS = ("left_workspace", "tipped", "penetration", "too_fast", "arm_tracking", "no_action")

# Radius (m) of each effector's cross-section (circumscribed circle), from envs/arm.py's designs.
EFFECTOR_RADIUS = {"rod": 0.005, "circle": 0.015, "hexagon": 0.015, "square": 0.0125 * math.sqrt(2),
                   "triangle": 0.017, "ellipse": 0.02}


class Rejected(Exception):
    """A trajectory failed a physics sanity check; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclasses.dataclass(frozen=True)
class PushConfig:
    push_height: float = 0.02          # tip height above the table during the line, m
    speed: float = 0.1                 # tip speed along the line, m/s
    control_dt: float = 0.01           # set_target period, s
    path_points: int = 16              # tip path resampled to this many points
    start_margin: float = 0.02         # gap between effector and footprint at the start, m
    lateral_fraction: float = 0.8      # lateral offset within this fraction of the half width
    travel_range: tuple = (0.04, 0.12)  # travel past first contact, m
    interact_travel: tuple = (0.03, 0.07)  # extra travel past the gap to the other object, m
    interact_angle_std_deg: float = 8.0
    max_tries: int = 200
    settle_max_s: float = 2.0          # hold at the end until rest, at most this long
    rest_lin: float = 1e-3             # m/s
    rest_ang: float = 0.01             # rad/s
    lift_height: float = 0.15          # retract: lift the tip to this height, then teleport home
    lift_speed: float = 0.3
    post_settle_s: float = 0.2         # physics after the arm is home, before the next picture
    workspace_margin: float = 0.05
    keep_inside: float = 0.02          # predicted end centre must stay within WORKSPACE - this
    max_tilt_deg: float = 20.0
    max_penetration: float = 0.005
    max_speed: float = 2.0
    max_track_err: float = 0.01


@dataclasses.dataclass
class PushResult:
    action: np.ndarray        # f32[4]
    tip_path: np.ndarray      # f32[P, 3]
    pos0: np.ndarray          # f64[O, 3]
    quat0: np.ndarray         # f64[O, 4]
    pos1: np.ndarray
    quat1: np.ndarray
    dp: np.ndarray            # f32[O, 3]
    dq: np.ndarray            # f32[O, 4], w >= 0
    contact: bool             # effector touched the target
    touched_other: bool       # target touched another object
    target: int


# --------------------------------------------------------------------------------------------
# quaternions (w, x, y, z)
# --------------------------------------------------------------------------------------------

def quat_mul(a, b) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                     w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
                     w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def quat_conj(q) -> np.ndarray:
    q = np.asarray(q, float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def relative_motion(pos0, quat0, pos1, quat1):
    """(dp f32[..., 3], dq f32[..., 4]) with dp = p1 - p0, dq = q1 * conj(q0), w >= 0."""
    dp = np.asarray(pos1, float) - np.asarray(pos0, float)
    q0 = np.asarray(quat0, float)
    q1 = np.asarray(quat1, float)
    q0 = q0 / np.linalg.norm(q0, axis=-1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    dq = quat_mul(q1, quat_conj(q0))
    dq = np.where(dq[..., :1] < 0, -dq, dq)
    dq = dq / np.linalg.norm(dq, axis=-1, keepdims=True)
    return dp.astype(np.float32), dq.astype(np.float32)


def _yaw(q) -> float:
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _tilt_deg(q) -> np.ndarray:
    """Angle between each object's z axis and world z (degrees); q [O, 4]."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    zz = 1 - 2 * (x * x + y * y)   # R[2, 2]
    return np.degrees(np.arccos(np.clip(zz, -1, 1)))


# --------------------------------------------------------------------------------------------
# action sampling
# --------------------------------------------------------------------------------------------

def footprint(scene, i):
    """(centre xy f64[2], half extents xy f64[2], yaw) of object i's footprint rectangle now."""
    pos, quat = scene.object_poses()
    half = np.asarray(scene.object_assets[i].half_extents, float)[:2]
    return pos[i, :2].copy(), half, _yaw(quat[i])


def _support(half, yaw, ang):
    """Half extent of the rotated rectangle along direction ang, and across it."""
    a = ang - yaw
    along = abs(half[0] * math.cos(a)) + abs(half[1] * math.sin(a))
    across = abs(half[0] * math.sin(a)) + abs(half[1] * math.cos(a))
    return along, across


def _ray_rect(p, u, c, half, yaw):
    """Distance along unit u from p to the rectangle (c, half, yaw); None if the ray misses."""
    cs, sn = math.cos(yaw), math.sin(yaw)
    R = np.array([[cs, sn], [-sn, cs]])   # world -> object
    po = R @ (np.asarray(p) - c)
    uo = R @ np.asarray(u)
    tmin, tmax = -np.inf, np.inf
    for k in range(2):
        if abs(uo[k]) < 1e-12:
            if abs(po[k]) > half[k]:
                return None
            continue
        t1, t2 = (-half[k] - po[k]) / uo[k], (half[k] - po[k]) / uo[k]
        tmin, tmax = max(tmin, min(t1, t2)), min(tmax, max(t1, t2))
    if tmax < max(tmin, 0.0):
        return None
    return max(tmin, 0.0)


def _point_rect_dist(p, c, half, yaw):
    cs, sn = math.cos(yaw), math.sin(yaw)
    R = np.array([[cs, sn], [-sn, cs]])
    po = np.abs(R @ (np.asarray(p) - c))
    return float(np.linalg.norm(np.maximum(po - half, 0.0)))


def sample_action(scene, rng: np.random.Generator, target: int, pcfg: PushConfig = PushConfig(),
                  toward: int | None = None) -> np.ndarray:
    """A push action f32[4] aimed at object ``target`` (see the module docstring).

    ``toward``: aim so that the target travels toward object ``toward`` (direction from the
    target's centre to the other's, plus N(0, interact_angle_std_deg) noise, small lateral offset,
    travel long enough to close the gap). Raises Rejected('no_action') after max_tries draws.
    """
    eff_r = EFFECTOR_RADIUS.get(scene.config.effector, 0.02)
    c, half, yaw = footprint(scene, target)
    others = [footprint(scene, j) for j in range(scene.n_objects) if j != target]
    h = pcfg.push_height
    for _ in range(pcfg.max_tries):
        if toward is not None:
            co, ho, yo = footprint(scene, toward)
            d = co - c
            ang = math.atan2(d[1], d[0]) + math.radians(pcfg.interact_angle_std_deg) * rng.standard_normal()
            lat_frac = 0.25 * pcfg.lateral_fraction
        else:
            ang = rng.uniform(-math.pi, math.pi)
            lat_frac = pcfg.lateral_fraction
        u = np.array([math.cos(ang), math.sin(ang)])
        n = np.array([-u[1], u[0]])
        along, across = _support(half, yaw, ang)
        s = rng.uniform(-lat_frac, lat_frac) * across
        start = c - u * (along + eff_r + pcfg.start_margin) + n * s
        hit = _ray_rect(start, u, c, half, yaw)
        first = (hit if hit is not None else along + eff_r + pcfg.start_margin) - eff_r
        if toward is not None:
            dist = float(np.linalg.norm(co - c))
            a_o, _ = _support(ho, yo, ang)
            gap = max(dist - along - a_o, 0.0)
            travel = gap + rng.uniform(*pcfg.interact_travel)
        else:
            travel = rng.uniform(*pcfg.travel_range)
        length = max(first, 0.0) + travel
        end = start + u * length
        # predicted target centre at the end stays inside the workspace
        c_end = c + u * travel
        lim = _scene.WORKSPACE - pcfg.keep_inside
        if np.any(np.abs(c_end) > lim):
            continue
        # start clear of other objects (teleport must not collide)
        if any(_point_rect_dist(start, co_, ho_, yo_) < eff_r + pcfg.start_margin for co_, ho_, yo_ in others):
            continue
        pts = np.linspace(0, 1, 9)[:, None] * (end - start) + start
        pts3 = np.concatenate([pts, np.full((len(pts), 1), h)], 1)
        lift = np.array([[end[0], end[1], pcfg.lift_height]])
        if not np.all(_arm.tip_reachable(np.concatenate([pts3, lift]))):
            continue
        return np.array([start[0], start[1], end[0], end[1]], np.float32)
    raise Rejected("no_action", f"no reachable push of object {target} in {pcfg.max_tries} draws")


# --------------------------------------------------------------------------------------------
# execution
# --------------------------------------------------------------------------------------------

class _Geoms:
    """Geom -> role lookup of a scene: effector geoms, object index per geom."""

    def __init__(self, scene):
        m = scene.model
        self.obj_of_geom = np.full(m.ngeom, -1, np.int32)
        for i, b in enumerate(scene.object_body_ids):
            self.obj_of_geom[m.geom_bodyid == b] = i
        names = [m.geom(g).name for g in range(m.ngeom)]
        self.effector = np.array([n.startswith(_scene.ARM_PREFIX) and "effector" in n and m.geom_contype[g] != 0
                                  for g, n in enumerate(names)])
        obj_bodies = set(int(b) for b in scene.object_body_ids)
        self.obj_dof = []
        for b in scene.object_body_ids:
            j = m.body_jntadr[b]
            self.obj_dof.append(int(m.jnt_dofadr[j]))
        self.obj_dof = np.array(self.obj_dof)
        del obj_bodies


def _contacts(scene, geoms: _Geoms, target: int):
    """(effector touched target, target touched other object, min contact dist involving an object)."""
    d = scene.data
    n = d.ncon
    if n == 0:
        return False, False, np.inf
    g1 = d.contact.geom1[:n]
    g2 = d.contact.geom2[:n]
    dist = d.contact.dist[:n]
    o1, o2 = geoms.obj_of_geom[g1], geoms.obj_of_geom[g2]
    e1, e2 = geoms.effector[g1], geoms.effector[g2]
    eff_t = bool(np.any((e1 & (o2 == target)) | (e2 & (o1 == target))))
    t_o = bool(np.any(((o1 == target) & (o2 >= 0) & (o2 != target)) | ((o2 == target) & (o1 >= 0) & (o1 != target))))
    inv = (o1 >= 0) | (o2 >= 0)
    mind = float(dist[inv].min()) if np.any(inv) else np.inf
    return eff_t, t_o, mind


def _obj_vel(scene, geoms):
    qv = scene.data.qvel
    lin = np.stack([qv[a:a + 3] for a in geoms.obj_dof])
    ang = np.stack([qv[a + 3:a + 6] for a in geoms.obj_dof])
    return lin, ang


def _check(scene, geoms, pcfg: PushConfig, mind: float):
    pos, quat = scene.object_poses()
    lin, ang = _obj_vel(scene, geoms)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat)) and np.all(np.isfinite(lin))):
        raise Rejected("too_fast", "NaN in the object state")
    sp = np.linalg.norm(lin, axis=1)
    if np.any(sp > pcfg.max_speed):
        raise Rejected("too_fast", f"object speed {sp.max():.2f} m/s > {pcfg.max_speed}")
    lim = _scene.WORKSPACE + pcfg.workspace_margin
    if np.any(np.abs(pos[:, :2]) > lim):
        raise Rejected("left_workspace", f"object at {np.round(pos[:, :2], 3).tolist()} beyond +-{lim:.3f} m")
    tilt = _tilt_deg(quat)
    if np.any(tilt > pcfg.max_tilt_deg):
        raise Rejected("tipped", f"tilt {tilt.max():.1f} deg > {pcfg.max_tilt_deg}")
    if mind < -pcfg.max_penetration:
        raise Rejected("penetration", f"contact distance {mind * 1e3:.1f} mm")


def _resample(path: np.ndarray, n: int) -> np.ndarray:
    """Linear resampling of a [K, 3] time series to n points (uniform in time)."""
    k = len(path)
    if k == 1:
        return np.repeat(path, n, 0)
    s = np.linspace(0, k - 1, n)
    i0 = np.floor(s).astype(int).clip(0, k - 2)
    f = (s - i0)[:, None]
    return (1 - f) * path[i0] + f * path[i0 + 1]


def execute_push(scene, action, pcfg: PushConfig = PushConfig(), target: int = 0) -> PushResult:
    """Run one push (module docstring); raises Rejected on a physics sanity failure."""
    m, d, arm = scene.model, scene.data, scene.arm
    geoms = getattr(scene, "_push_geoms", None)
    if geoms is None:
        geoms = _Geoms(scene)
        scene._push_geoms = geoms
    action = np.asarray(action, np.float32)
    h = pcfg.push_height
    start = np.array([action[0], action[1], h], float)
    end = np.array([action[2], action[3], h], float)
    nsub = max(1, int(round(pcfg.control_dt / m.opt.timestep)))
    pos0, quat0 = scene.object_poses()
    contact = touched = False

    def ctrl_step(tip_target, track: bool):
        nonlocal contact, touched
        arm.set_target(m, d, tip_target)
        mind_all = np.inf
        for _ in range(nsub):
            mujoco.mj_step(m, d)
            e, t, mind = _contacts(scene, geoms, target)
            contact |= e
            touched |= t
            mind_all = min(mind_all, mind)
        _check(scene, geoms, pcfg, mind_all)
        if track:
            err = float(np.linalg.norm(arm.tip_pos(d) - tip_target))
            if err > pcfg.max_track_err:
                raise Rejected("arm_tracking", f"tip error {err * 1e3:.1f} mm")

    err = arm.teleport(m, d, start)
    if err > pcfg.max_track_err:
        raise Rejected("arm_tracking", f"teleport residual {err * 1e3:.1f} mm at {start.round(3).tolist()}")
    arm.set_target(m, d, start)
    for _ in range(5):   # let the servos take hold at the start
        ctrl_step(start, track=False)
    length = float(np.linalg.norm(end - start))
    nctrl = max(1, int(math.ceil(length / (pcfg.speed * pcfg.control_dt))))
    path = [arm.tip_pos(d)]
    for k in range(1, nctrl + 1):
        tgt = start + (end - start) * (k / nctrl)
        ctrl_step(tgt, track=True)
        path.append(arm.tip_pos(d))
    # hold until the objects rest
    for _ in range(int(round(pcfg.settle_max_s / pcfg.control_dt))):
        ctrl_step(end, track=False)
        lin, ang = _obj_vel(scene, geoms)
        if np.all(np.linalg.norm(lin, axis=1) < pcfg.rest_lin) and np.all(np.linalg.norm(ang, axis=1) < pcfg.rest_ang):
            break
    # retract: lift, then teleport home
    top = np.array([end[0], end[1], pcfg.lift_height])
    nlift = max(1, int(math.ceil((pcfg.lift_height - h) / (pcfg.lift_speed * pcfg.control_dt))))
    for k in range(1, nlift + 1):
        ctrl_step(end + (top - end) * (k / nlift), track=False)
    arm.teleport(m, d, arm.home_tip)
    arm.set_target(m, d, arm.home_tip)
    for _ in range(int(round(pcfg.post_settle_s / pcfg.control_dt))):
        ctrl_step(arm.home_tip, track=False)
    mujoco.mj_forward(m, d)
    _check(scene, geoms, pcfg, _contacts(scene, geoms, target)[2])
    pos1, quat1 = scene.object_poses()
    dp, dq = relative_motion(pos0, quat0, pos1, quat1)
    tip = _resample(np.asarray(path, float), pcfg.path_points).astype(np.float32)
    return PushResult(action=action, tip_path=tip, pos0=pos0, quat0=quat0, pos1=pos1, quat1=quat1,
                      dp=dp, dq=dq, contact=contact, touched_other=touched, target=target)


# --------------------------------------------------------------------------------------------
# trajectories
# --------------------------------------------------------------------------------------------

def push_config_from(cfg) -> PushConfig:
    """PushConfig from a generator config's ``push`` group (missing keys keep defaults)."""
    p = cfg.get("push", None)
    kw = {}
    if p is not None:
        for f in dataclasses.fields(PushConfig):
            if f.name in p:
                v = p[f.name]
                kw[f.name] = tuple(v) if isinstance(v, (list, tuple)) else v
    return PushConfig(**kw)


def object_set_from(cfg):
    """The ``envs.objects.ObjectSet`` of a generator config (its ``objects`` key; '' = built-in)."""
    return _objects.object_set(cfg.get("objects", ""))


def _object_pool(cfg, oset=None):
    oset = object_set_from(cfg) if oset is None else oset
    return oset.pool(str(cfg.get("object_pool", "train")))


def scene_config_from(cfg, effector: str) -> _scene.SceneConfig:
    """SceneConfig of a generator config, for one trajectory's effector."""
    oset = object_set_from(cfg)
    return _scene.SceneConfig(
        n_objects=int(cfg.n_objects), object_pool=_object_pool(cfg, oset), object_set=oset, effector=effector,
        image_size=tuple(int(x) for x in cfg.image_size), camera_ids=tuple(int(c) for c in cfg.camera_ids),
        extra_cameras=tuple(tuple(float(v) for v in c) for c in cfg.extra_cameras),
        max_objects=max(4, int(cfg.n_objects)))


def grid_of(cfg):
    lo = np.asarray(cfg.grid_lo, float)
    shape = tuple(int(s) for s in cfg.grid_shape)
    return lo, float(cfg.voxel_size), shape


def simulate_trajectory(cfg, seed, render: bool = True) -> dict:
    """One trajectory as a dict of arrays (envs/dataset.py layout, no leading trajectory axis).

    ``seed``: anything ``np.random.default_rng`` accepts (the generator passes (seed, i, attempt)).
    Raises Rejected(reason). The result is a pure function of (cfg, seed).

    ``render=False``: physics only, for studies that need no pixels (``studies.ceiling``): the
    same scene, pushes and motions as with rendering (rendering draws no random numbers and leaves
    the physics state alone), without rgb, depth, K, T_wc, obj_box, obj_occ and seg; obj_pos f32[T+1, O, 3]
    and obj_quat f32[T+1, O, 4] are read from qpos.
    """
    from envs import render as _render

    rng = np.random.default_rng(seed)
    effs = tuple(cfg.effectors) if cfg.get("effectors") else (cfg.effector,)
    effector = effs[int(rng.integers(len(effs)))] if len(effs) > 1 else effs[0]
    scene = _scene.build_scene(scene_config_from(cfg, effector), rng)
    scene.settle(float(cfg.settle_s))
    pcfg = push_config_from(cfg)
    T, O = int(cfg.n_steps), scene.n_objects
    lo, vs, shape = grid_of(cfg)
    interact = O >= 2 and rng.random() < float(cfg.interact_fraction)
    target = int(rng.integers(O))
    other = (target + 1 + int(rng.integers(O - 1))) % O if O >= 2 else None
    H, W = (int(x) for x in cfg.image_size)
    rend = _render.MultiViewRenderer(scene.model, H, W) if render else None
    frames = []
    try:
        def observe():
            mujoco.mj_forward(scene.model, scene.data)
            if rend is None:
                pos, quat = scene.object_poses()
                frames.append((None, dict(obj_pos=pos, obj_quat=quat)))
                return
            r = rend.render(scene.data, scene.camera_ids, seg=bool(cfg.store_seg))
            g = _render.ground_truth(scene, lo, vs, shape)
            frames.append((r, g))

        observe()
        results = []
        for t in range(T):
            tgt = target if interact else int(rng.integers(O))
            toward = other if interact else None
            try:
                a = sample_action(scene, rng, tgt, pcfg, toward=toward)
            except Rejected:
                if toward is None:
                    raise
                a = sample_action(scene, rng, tgt, pcfg)   # no reachable aimed push: a free one
            results.append(execute_push(scene, a, pcfg, target=tgt))
            observe()
    finally:
        if rend is not None:
            rend.close()
    motion = dict(
        obj_pos=np.stack([f[1]["obj_pos"] for f in frames]).astype(np.float32),
        obj_quat=np.stack([f[1]["obj_quat"] for f in frames]).astype(np.float32),
        obj_valid=np.ones(O, bool),
        obj_id=np.array([_scene._object_set(scene.config).names.index(n) for n in scene.object_names], np.int16),
        action=np.stack([r.action for r in results]).astype(np.float32),
        tip_path=np.stack([r.tip_path for r in results]).astype(np.float32),
        dp=np.stack([r.dp for r in results]).astype(np.float32),
        dq=np.stack([r.dq for r in results]).astype(np.float32),
        contact=np.array([r.contact for r in results], bool),
        touched_other=np.array([r.touched_other for r in results], bool),
        target=np.array([r.target for r in results], np.int16),
        interact=np.array(interact, bool),
        effector=np.array(_arm.EFFECTORS.index(effector), np.int16),
    )
    if rend is None:
        return motion
    r0 = frames[0][0]
    depth = np.stack([f[0]["depth"] for f in frames])
    depth_mm = np.round(np.clip(depth, 0, 65.535) * 1000.0).astype(np.uint16)
    out = dict(
        motion,
        rgb=np.stack([f[0]["rgb"] for f in frames]),
        depth=depth_mm,
        K=r0["K"].astype(np.float32),
        T_wc=r0["T_wc"].astype(np.float32),
        obj_box=np.stack([f[1]["obj_box"] for f in frames]).astype(np.float32),
        obj_occ=np.round(np.clip(np.stack([f[1]["obj_occ"] for f in frames]), 0, 1) * 255).astype(np.uint8),
    )
    if cfg.store_seg:
        out["seg"] = np.stack([f[0]["seg"] for f in frames]).astype(np.int8)
    return out
