"""Batched push physics with MJX: a table, 1-2 (or more) objects and the end-effector alone as a pusher.

Why the effector alone: in the full scene (``envs.scene``) only the effector geom of the arm collides
(every link has contype = conaffinity = 0), so for the objects' motion the arm is a device that moves
the effector. Here the effector is a body on three slide joints (x, y, z) driven by position + velocity
actuators that track the push line (a stiff, critically damped servo with velocity feed-forward: tracking
error well under a millimetre in free motion, ~1 mm under a few newtons of contact load; the real arm's
IK servo follows within a few mm, see ``envs.arm``). The pusher is a dynamic body (not mocap) so that
contact friction sees the true relative velocity of the two surfaces.

World (conventions of docs/ARCHITECTURE.md): table top = plane z = 0 (sliding friction 1.0, MuJoCo's
default, as ``envs.scene``'s table box), objects ``obj0 .. obj{O-1}`` (free joints, mass and inertia as
``envs.objects.add_object``), pusher body ``pusher`` whose origin is the effector tip (bottom centre of
the effector); the effector geometry hangs *up* from the tip for ``envs.arm.EFFECTOR_LENGTH`` (0.10 m):

* ``rod``: capsule of radius 5 mm (1 cm diameter), as ``envs.arm``;
* ``hexagon``, ``circle``, ``square``, ``triangle``, ``ellipse``: the same convex prism meshes as
  ``envs.arm`` (polygon from ``envs.arm._prism_polygon``, mapped to the world by the tool frame
  ``envs.arm.TOOL_ROT``: tool x = world -x, tool y = world +y).

Friction and contact filtering: effector 0.5, objects ``asset.friction`` (0.5), table 1.0; MuJoCo takes
the max of the two geoms, as in the scene. The pusher never collides with the table (contype bits), all
other pairs collide. Integrator ``implicitfast``, as the scene (the scene's timestep is 0.002 s; here it is
an argument, 0.005 s is still stable and 2.5x cheaper).

Which object geometries MJX handles: MJX (and MuJoCo C) collide a mesh through its convex hull, and MJX
has no cylinder-box pair. Every collision piece from ``envs.objects`` is convex by construction, so each
piece's hull *is* the piece and the decomposition is exact: all 31 objects work. Non-convex objects
(butter, mug, bowl, camera, bed) collide as the union of their convex pieces (mug cavity open, etc.).
Were a piece non-convex, it would silently collide as its hull in both MJX and MuJoCo C (no error).
No primitive other than capsule (rod) and plane (table) is used, so the missing MJX pairs never arise.

Speed option ``collision='hull'``: MJX tests every candidate geom pair every step (no sparse broad
phase), so cost grows with pieces(obj_i) x pieces(obj_j); ``'hull'`` replaces each object's pieces by
one geom, the convex hull of all its pieces (exact for the convex MIT objects; a mug becomes a solid
cylinder with a fin, a bowl a solid cup). ``'pieces'`` (default) keeps the decomposition.

A push (``action = (x0, y0, x1, y1)``, world metres, as ``envs.push``): the pusher is placed at
(x0, y0, push_height) at rest, moves along the straight line at ``push_speed`` to (x1, y1), stops there,
optionally lifts by ``lift_height`` during the first half of the settle phase, and the world runs for
``settle_time`` more. For a fixed-size ``lax.scan`` the path phase always lasts
``ceil(max_push_length / (push_speed * dt))`` steps; a shorter push simply waits at its end longer (so the
object settles longer); a longer push is cut at ``max_push_length`` (``push_batch`` and ``mujoco_push``
raise instead). ``mujoco_push`` runs the identical schedule with MuJoCo C (float64), the reference.
Between pushes the pusher is parked at ``PARK_POS`` (0, 0, 0.5), far above everything.

Usage::

    m = build_push_model(['rect1'], effector='rod', timestep=0.005)
    sim = MJXPusher(m, push_speed=0.1, push_height=0.02, settle_time=0.5, max_push_length=0.2)
    pos, quat = sim.push_batch(obj_pos[B, 1, 3], obj_quat[B, 1, 4], actions[B, 4])   # jit(vmap)
    ref_pos, ref_quat = mujoco_push(m, obj_pos[0], obj_quat[0], actions[0], push_speed=0.1, ...)

Measured (dt 0.005, rod, 8 cm pushes + 0.3 s settle, 2-core CPU): MJX (float32) vs MuJoCo C (float64)
final poses: a centre push on rect1 0.002 mm / 0.00 deg, an off-centre push 0.8 mm / 0.04 deg; 8 random
pushes on a randomly yawed rect1: 0.0-2.8 mm (median ~0.9), yaw 0.0-4.3 deg; 4 random 2-object
(rect1 + rect3) pushes of benchmarks/bench_mjx.py --small: median 0.11 mm, max 3.4 mm, yaw max 1.3 deg.
Pushes aimed at a corner can diverge by centimetres (which side the pusher slips to is ill-conditioned).
tests/envs/test_mjx_push.py asserts 3 mm / 3 deg on face pushes.
"""

from __future__ import annotations

import math
from typing import Sequence

import mujoco
import numpy as np
import trimesh

from envs import arm as _arm
from envs import objects as _objects

__all__ = [
    "TABLE_FRICTION", "PARK_POS", "PUSHER_MASS", "PUSHER_KP", "COLLISION_MODES",
    "build_push_model", "PushSchedule", "MJXPusher", "mujoco_push",
]

TABLE_FRICTION = 1.0          # MuJoCo's default, as envs.scene's table box
PARK_POS = (0.0, 0.0, 0.5)    # where the pusher waits between pushes (tip position, world)
PUSHER_MASS = 1.0             # kg; large against the effector's 0.05 kg, like the arm's reflected inertia
PUSHER_KP = 5000.0            # N/m per axis; kv = 2 sqrt(kp m) (critical damping)
COLLISION_MODES = ("pieces", "hull")
_OBJ_BITS = 3                 # objects collide with the table (2) and the pusher (1)
_TABLE_BITS = 2
_PUSHER_BITS = 1


def _object_geoms(asset, collision: str) -> list[trimesh.Trimesh]:
    if collision == "pieces":
        return list(asset.collision)
    verts = np.concatenate([np.asarray(p.vertices) for p in asset.collision])
    return [trimesh.convex.convex_hull(verts)]


def build_push_model(object_names: Sequence[str], effector: str = "rod", timestep: float = 0.005,
                     collision: str = "pieces", object_height: float | None = None,
                     integrator: str = "implicitfast", iterations: int | None = None,
                     ls_iterations: int | None = None) -> mujoco.MjModel:
    """The push world as a compiled CPU ``MjModel`` (see the module docstring).

    object_names: 1.. names from ``envs.objects.OBJECT_NAMES``; bodies ``obj{i}`` in this order.
    effector: one of ``envs.arm.EFFECTORS``.
    collision: ``'pieces'`` (exact convex decomposition) or ``'hull'`` (one convex hull per object).
    object_height: passed to ``envs.objects.get_object``.
    iterations / ls_iterations: solver iterations (MuJoCo defaults 100 / 50 if None); MJX's cost per
    step grows with them on the GPU only when they are used, so the defaults are fine.
    """
    names = list(object_names)
    if not names:
        raise ValueError("object_names must name at least one object")
    if effector not in _arm.EFFECTORS:
        raise ValueError(f"unknown effector {effector!r}; valid effectors: {', '.join(_arm.EFFECTORS)}")
    if collision not in COLLISION_MODES:
        raise ValueError(f"collision must be one of {COLLISION_MODES}, got {collision!r}")
    if not (timestep > 0 and math.isfinite(timestep)):
        raise ValueError(f"timestep must be > 0, got {timestep!r}")
    integrators = {"implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
                   "euler": mujoco.mjtIntegrator.mjINT_EULER}
    if integrator not in integrators:
        raise ValueError(f"integrator must be one of {tuple(integrators)}, got {integrator!r}")

    spec = mujoco.MjSpec()
    spec.modelname = "gphys_mjx_push"
    spec.option.timestep = float(timestep)
    spec.option.integrator = integrators[integrator]
    if iterations is not None:
        spec.option.iterations = int(iterations)
    if ls_iterations is not None:
        spec.option.ls_iterations = int(ls_iterations)
    spec.add_material(name="table_mat", rgba=[0.62, 0.62, 0.60, 1.0])  # mjx.ray needs a material
    wb = spec.worldbody
    wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1.0, 1.0, 0.1], material="table_mat",
                friction=[TABLE_FRICTION, 0.005, 0.0001], contype=_TABLE_BITS, conaffinity=_TABLE_BITS)

    for i, name in enumerate(names):
        asset = _objects.get_object(name, height=object_height)
        body_name = f"{_objects_prefix()}{i}"
        body = wb.add_body(name=body_name, pos=[0.4 * i, 0.0, float(asset.half_extents[2])])
        body.add_freejoint(name=f"{body_name}_free")
        com, inertia, iquat = _objects._inertia(asset)  # identical to envs.objects.add_object
        body.explicitinertial = True
        body.mass = asset.mass
        body.ipos = com
        body.iquat = iquat
        body.inertia = inertia
        for k, piece in enumerate(_object_geoms(asset, collision)):
            mname = f"{body_name}_col{k}_mesh"
            spec.add_mesh(name=mname, uservert=np.asarray(piece.vertices, np.float64).ravel().tolist(),
                          userface=np.asarray(piece.faces, np.int32).ravel().tolist())
            body.add_geom(name=f"{body_name}_col{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mname,
                          friction=[asset.friction, 0.005, 0.0001], density=0.0,
                          contype=_OBJ_BITS, conaffinity=_OBJ_BITS, rgba=[0.8, 0.3, 0.2, 1.0])

    pusher = wb.add_body(name="pusher", pos=[0.0, 0.0, 0.0])
    pusher.gravcomp = 1.0
    pusher.explicitinertial = True
    pusher.mass = PUSHER_MASS
    pusher.inertia = [1e-3, 1e-3, 1e-3]
    pusher.ipos = [0.0, 0.0, 0.5 * _arm.EFFECTOR_LENGTH]
    for ax, axis in zip("xyz", np.eye(3)):
        pusher.add_joint(name=f"pusher_{ax}", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis.tolist())
    common = dict(contype=_PUSHER_BITS, conaffinity=_PUSHER_BITS, condim=3, friction=list(_arm._EFF_FRICTION),
                  rgba=[0.15, 0.35, 0.85, 1.0], density=0.0)
    L = _arm.EFFECTOR_LENGTH
    if effector == "rod":
        r = 0.005
        pusher.add_geom(name="effector_geom", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                        fromto=[0, 0, r, 0, 0, L - r], size=[r, 0, 0], **common)
    else:
        poly = _arm._prism_polygon(effector)                      # tool-frame xy
        world_xy = poly @ _arm.TOOL_ROT[:2, :2].T                 # tool x -> world -x, tool y -> +y
        verts = np.concatenate([np.c_[world_xy, np.zeros(len(poly))], np.c_[world_xy, np.full(len(poly), L)]])
        spec.add_mesh(name=f"effector_{effector}", uservert=verts.ravel().tolist())
        pusher.add_geom(name="effector_geom", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"effector_{effector}",
                        **common)
    kv = 2.0 * math.sqrt(PUSHER_KP * PUSHER_MASS)
    for ax in "xyz":
        a = spec.add_actuator(name=f"pusher_pos_{ax}", target=f"pusher_{ax}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=PUSHER_KP)
    for ax in "xyz":
        a = spec.add_actuator(name=f"pusher_vel_{ax}", target=f"pusher_{ax}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_velocity(kv=kv)
    return spec.compile()


def _objects_prefix() -> str:
    return "obj"  # envs.scene.OBJECT_PREFIX; not imported to keep this module free of GL setup


class _Layout:
    """Addresses in qpos / qvel / ctrl of the objects and the pusher of a build_push_model model."""

    def __init__(self, m: mujoco.MjModel):
        self.n_obj = 0
        while mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{_objects_prefix()}{self.n_obj}") >= 0:
            self.n_obj += 1
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"pusher_{a}") for a in "xyz"]
        if self.n_obj == 0 or min(jid) < 0:
            raise ValueError("model was not built by build_push_model (no obj0 / pusher joints)")
        self.obj_qadr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_free")]
                                  for i in range(self.n_obj)])
        self.obj_dadr = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"obj{i}_free")]
                                  for i in range(self.n_obj)])
        self.p_qadr = np.array([m.jnt_qposadr[j] for j in jid])
        self.p_dadr = np.array([m.jnt_dofadr[j] for j in jid])
        self.pos_act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"pusher_pos_{a}") for a in "xyz"])
        self.vel_act = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"pusher_vel_{a}") for a in "xyz"])
        self.obj_pos_idx = (self.obj_qadr[:, None] + np.arange(3)[None]).ravel()
        self.obj_quat_idx = (self.obj_qadr[:, None] + 3 + np.arange(4)[None]).ravel()


class PushSchedule:
    """The pusher's reference trajectory, shared by MJX and MuJoCo C (numpy or jax.numpy via `xp`).

    Step k (0-based) integrates from time k dt to (k+1) dt with the reference taken at (k+1) dt:
    tip target = start + dir * min(s, length, max_push_length), s = push_speed (k+1) dt, at
    push_height (+ the lift during the settle phase), velocity target push_speed * dir while moving.
    """

    def __init__(self, dt: float, push_speed: float, push_height: float, settle_time: float,
                 max_push_length: float, lift_height: float = 0.0):
        for name, v in (("push_speed", push_speed), ("max_push_length", max_push_length)):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not (settle_time >= 0 and lift_height >= 0):
            raise ValueError("settle_time and lift_height must be >= 0")
        self.dt, self.speed, self.height = float(dt), float(push_speed), float(push_height)
        self.max_len, self.lift = float(max_push_length), float(lift_height)
        self.n_path = int(math.ceil(self.max_len / (self.speed * self.dt) - 1e-9))
        self.n_settle = int(math.ceil(float(settle_time) / self.dt - 1e-9))
        self.n_lift = max(self.n_settle // 2, 1)
        self.n_steps = self.n_path + self.n_settle

    def start(self, action, xp=np):
        return xp.stack([action[0], action[1], xp.asarray(self.height, dtype=action.dtype)])

    def target(self, action, k, xp=np):
        """(pos (..., 3), vel (..., 3)) tip target of step(s) k (k may be traced or an array)."""
        a = action
        d = xp.stack([a[2] - a[0], a[3] - a[1]])
        length = xp.sqrt(d[0] ** 2 + d[1] ** 2)
        u = d / xp.maximum(length, 1e-9)
        cap = xp.minimum(length, self.max_len)
        s = self.speed * self.dt * (k + 1)
        moving = s < cap
        s = xp.minimum(s, cap)
        j = k + 1 - self.n_path                              # steps into the settle phase
        lift_frac = xp.clip(j / self.n_lift, 0.0, 1.0)
        lifting = (j > 0) & (j <= self.n_lift) & (self.lift > 0)
        z = self.height + self.lift * lift_frac
        pos = xp.stack([a[0] + s * u[0], a[1] + s * u[1], z], axis=-1)
        vz = xp.where(lifting, self.lift / (self.n_lift * self.dt), 0.0 * z)
        vel = xp.stack([xp.where(moving, self.speed * u[0], 0.0 * z), xp.where(moving, self.speed * u[1], 0.0 * z),
                        vz], axis=-1)
        return pos, vel

    def check(self, actions) -> None:
        a = np.asarray(actions, np.float64).reshape(-1, 4)
        if not np.all(np.isfinite(a)):
            raise ValueError("actions must be finite")
        lengths = np.hypot(a[:, 2] - a[:, 0], a[:, 3] - a[:, 1])
        if np.any(lengths > self.max_len + 1e-6):
            raise ValueError(f"push length {lengths.max():.4f} m exceeds max_push_length {self.max_len} m; "
                             f"build the pusher with a larger max_push_length")


def _check_poses(obj_pos, obj_quat, n_obj: int, batch: bool):
    pos = np.asarray(obj_pos, np.float64)
    quat = np.asarray(obj_quat, np.float64)
    shape = (-1, n_obj) if batch else (n_obj,)
    if pos.shape[-2:] != (n_obj, 3) or quat.shape[-2:] != (n_obj, 4) or pos.ndim != len(shape) + 1 \
            or quat.ndim != len(shape) + 1:
        raise ValueError(f"expected obj_pos {'[B, ' if batch else '['}{n_obj}, 3] and obj_quat [.., {n_obj}, 4], "
                         f"got {pos.shape} and {quat.shape}")
    n = np.linalg.norm(quat, axis=-1, keepdims=True)
    if not (np.all(np.isfinite(pos)) and np.all(n > 0)):
        raise ValueError("object poses must be finite with non-zero quaternions")
    return pos, quat / n


class MJXPusher:
    """Pushes in MJX for a model from ``build_push_model`` (put on the default JAX device)."""

    def __init__(self, mj_model: mujoco.MjModel, push_speed: float = 0.1, push_height: float = 0.02,
                 settle_time: float = 0.5, max_push_length: float = 0.3, lift_height: float = 0.0):
        import jax
        from mujoco import mjx

        self._jax, self._mjx = jax, mjx
        self.mj_model = mj_model
        self.layout = _Layout(mj_model)
        self.schedule = PushSchedule(mj_model.opt.timestep, push_speed, push_height, settle_time,
                                     max_push_length, lift_height)
        self.model = mjx.put_model(mj_model)
        self._data0 = mjx.make_data(self.model)
        self.push_jit = jax.jit(self.push)
        self._batch = jax.jit(jax.vmap(self._push_poses))

    @property
    def n_objects(self) -> int:
        return self.layout.n_obj

    @property
    def n_steps(self) -> int:
        return self.schedule.n_steps

    def init_state(self, obj_pos, obj_quat):
        """mjx.Data with the objects at (obj_pos [O, 3], obj_quat [O, 4]) at rest, pusher parked.
        Pure (traceable); quaternions are normalised."""
        jnp = self._jax.numpy
        L = self.layout
        obj_pos = jnp.asarray(obj_pos, jnp.float32)
        obj_quat = jnp.asarray(obj_quat, jnp.float32)
        obj_quat = obj_quat / jnp.linalg.norm(obj_quat, axis=-1, keepdims=True)
        d = self._data0
        qpos = d.qpos.at[L.obj_pos_idx].set(obj_pos.reshape(-1)).at[L.obj_quat_idx].set(obj_quat.reshape(-1))
        qpos = qpos.at[L.p_qadr].set(jnp.asarray(PARK_POS, jnp.float32))
        ctrl = d.ctrl.at[L.pos_act].set(jnp.asarray(PARK_POS, jnp.float32))
        return d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), ctrl=ctrl)

    def push(self, data, action):
        """One push ``action = (x0, y0, x1, y1)`` from state `data`: pusher placed at the start at rest,
        the schedule run for ``n_steps`` steps (``lax.scan``), pusher parked again at the end (the
        objects keep their state). Pure and jit-able; pushes longer than max_push_length are cut."""
        jax, jnp, mjx = self._jax, self._jax.numpy, self._mjx
        L, S, m = self.layout, self.schedule, self.model
        action = jnp.asarray(action, jnp.float32)
        start = S.start(action, jnp)
        data = data.replace(qpos=data.qpos.at[L.p_qadr].set(start), qvel=data.qvel.at[L.p_dadr].set(0.0),
                            ctrl=data.ctrl.at[L.pos_act].set(start).at[L.vel_act].set(0.0))

        def body(d, k):
            pos, vel = S.target(action, k, jnp)
            d = d.replace(ctrl=d.ctrl.at[L.pos_act].set(pos).at[L.vel_act].set(vel))
            return mjx.step(m, d), None

        data, _ = jax.lax.scan(body, data, jnp.arange(S.n_steps, dtype=jnp.float32))
        park = jnp.asarray(PARK_POS, jnp.float32)
        return data.replace(qpos=data.qpos.at[L.p_qadr].set(park), qvel=data.qvel.at[L.p_dadr].set(0.0),
                            ctrl=data.ctrl.at[L.pos_act].set(park).at[L.vel_act].set(0.0))

    def object_poses(self, data):
        """(pos [O, 3], quat [O, 4]) of the objects in `data` (works batched too)."""
        L = self.layout
        qpos = data.qpos
        pos = qpos[..., L.obj_pos_idx].reshape(qpos.shape[:-1] + (L.n_obj, 3))
        quat = qpos[..., L.obj_quat_idx].reshape(qpos.shape[:-1] + (L.n_obj, 4))
        return pos, quat

    def _push_poses(self, obj_pos, obj_quat, action):
        return self.object_poses(self.push(self.init_state(obj_pos, obj_quat), action))

    def push_batch(self, obj_pos, obj_quat, actions):
        """Final (pos f32[B, O, 3], quat f32[B, O, 4]) after one push per element from rest
        (``jit(vmap)``; one compile per batch size). Inputs are checked on the host."""
        pos, quat = _check_poses(obj_pos, obj_quat, self.n_objects, batch=True)
        actions = np.asarray(actions, np.float64)
        if actions.shape != (pos.shape[0], 4):
            raise ValueError(f"actions must be [B={pos.shape[0]}, 4], got {actions.shape}")
        self.schedule.check(actions)
        f32 = lambda x: np.asarray(x, np.float32)
        return self._batch(f32(pos), f32(quat), f32(actions))


def mujoco_push(mj_model: mujoco.MjModel, obj_pos, obj_quat, action, push_speed: float = 0.1,
                push_height: float = 0.02, settle_time: float = 0.5, max_push_length: float = 0.3,
                lift_height: float = 0.0, data: mujoco.MjData | None = None):
    """The same push as ``MJXPusher.push`` (same schedule, same number of steps) with MuJoCo C:
    objects at (obj_pos [O, 3], obj_quat [O, 4]) at rest, returns final (pos [O, 3], quat [O, 4])
    float64. `data` (an MjData of `mj_model`) may be passed to reuse its memory."""
    L = _Layout(mj_model)
    pos, quat = _check_poses(obj_pos, obj_quat, L.n_obj, batch=False)
    S = PushSchedule(mj_model.opt.timestep, push_speed, push_height, settle_time, max_push_length, lift_height)
    a = np.asarray(action, np.float64)
    if a.shape != (4,):
        raise ValueError(f"action must be (4,), got {a.shape}")
    S.check(a)
    d = mujoco.MjData(mj_model) if data is None else data
    mujoco.mj_resetData(mj_model, d)
    d.qpos[L.obj_pos_idx] = pos.ravel()
    d.qpos[L.obj_quat_idx] = quat.ravel()
    start = S.start(a)
    d.qpos[L.p_qadr] = start
    d.ctrl[L.pos_act] = start
    p, v = S.target(a, np.arange(S.n_steps, dtype=np.float64))      # (n_steps, 3) each
    ctrl = np.zeros((S.n_steps, mj_model.nu))
    ctrl[:, L.pos_act] = p
    ctrl[:, L.vel_act] = v
    for k in range(S.n_steps):
        d.ctrl[:] = ctrl[k]
        mujoco.mj_step(mj_model, d)
    return d.qpos[L.obj_pos_idx].reshape(L.n_obj, 3).copy(), d.qpos[L.obj_quat_idx].reshape(L.n_obj, 4).copy()
