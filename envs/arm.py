"""A Kuka-LBR-iiwa-14-like 7-DoF arm built with `mujoco.MjSpec`, swappable end-effectors, and the
controller (damped-least-squares IK + joint position servos) that makes its tool tip follow a push.

Kinematics (iiwa 14 R820, published): joint axes z, y, z, y, z, y, z; base-to-shoulder 0.36 m
(0.1575 + 0.2025), shoulder-to-elbow 0.42 (0.2045 + 0.2155), elbow-to-wrist 0.40 (0.1845 + 0.2155),
wrist-to-flange 0.126 (0.081 + 0.045); limits +-170, +-120, +-170, +-120, +-170, +-120, +-175 deg.
At q = 0 the arm points straight up. The arm stands on a cylindrical pedestal of height
`PEDESTAL_HEIGHT` (0.30 m) whose foot is the `base` body origin (placed at `ARM_BASE_POS`, on the table
plane z = 0, at the table's negative-x edge). Why the pedestal: with the iiwa's +-120 deg elbow, the
shoulder-to-wrist distance is limited to [0.41, 0.82] m; with the tool held vertical the wrist sits
0.238 m (flange 0.126 + mount 0.012 + tool 0.10) above the tip. Without a pedestal the tip cannot get closer to the base than
~0.39 m horizontally (x > -0.05 at y = 0: a third of the workspace unreachable); with 0.30 m the
whole central 0.4 m x 0.4 m square and ~89% of the 0.6 m x 0.6 m workspace is reachable
(a higher pedestal buys the near edge at the cost of the far edge). Measured by IK on a 2.5 cm grid
(residual < 1 mm, tool within 2 deg of vertical), what is NOT reachable:
  tip z = 0.01-0.02: the far edge, x > 0.275 for |y| <= 0.15, x > 0.2 at the far corners (|y| = 0.3);
  tip z = 0.05: the same far edge (one grid step less), and x = -0.3 for |y| <= 0.175.
Fractions of the grid reached: 0.88 (z = 0.01), 0.89 (0.02), 0.91 (0.05). `tip_reachable` is a
conservative closed-form test (3 deg elbow margin, 99.5% stretch) for samplers; the elbow stays
above z = 0.45 over the reachable workspace.

End-effectors (`EFFECTORS`): vertical prisms `EFFECTOR_LENGTH` (0.10 m) long hanging from the
flange along the flange's +z, which points down (-z world) while pushing. rod: capsule 1 cm in
diameter; circle (3 cm), hexagon (3 cm across corners), square (2.5 cm side), triangle (3.4 cm
circumscribed circle), ellipse (4 x 2 cm): convex prism meshes (MJX collides meshes through their
convex hulls; no cylinders, which MJX cannot collide with boxes). A site `tip` sits at the bottom
centre of the effector; the tool frame is the `tip` site frame (its z axis points along the tool,
away from the flange). Only effector geoms collide (contype = conaffinity = 1, friction 0.5); every
other arm geom has contype = conaffinity = 0. Every arm geom is in geom group 1 (the effector
too); their names are `link*`, `effector*` (after attaching, prefixed).

Attaching (the arm spec holds no options: the scene must use the implicitfast integrator; an arm
went NaN under Euler here):

    arm = build_arm('rod')
    frame = scene.worldbody.add_frame(pos=ARM_BASE_POS)
    frame.attach_body(arm.body('base'), 'iiwa/', '')
    scene.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST

Joints, actuators, site, meshes come along, named 'iiwa/j1'..'iiwa/j7', 'iiwa/a1'..'iiwa/a7',
'iiwa/tip'. A spec can be attached once; build a fresh one per scene.

Control: position actuators on the 7 joints (kp per joint, `dampratio` 1 => critically damped
joint servos, joint armature as a stand-in for reflected rotor inertia, `gravcomp` on all arm bodies).
`ArmController.set_target(model, data, p)` solves IK for the tip at `p` with the tool vertical and a
fixed world yaw (tool x axis along world -x, y along +y, z down), seeded at the current
command, and writes the joint targets into `data.ctrl`. Call it every control step (e.g. 10 ms)
along the push path. Measured (test_arm.py, timestep 2 ms, control every 10 ms): the tip follows a
22 cm line at 0.1 m/s with max error 2.7 mm (at the start, where the commanded velocity steps from
0; 0.6 mm mean, velocity feed-forward removes the steady lag) and holds still to 3 um over 1 s;
pushing a 0.5 kg box (friction 0.5) the error while in contact is ~1.2 mm (4.7 mm for 1 kg at
friction 1). Stable at timesteps 1-5 ms. set_target costs ~0.4 ms of CPU.
"""
from __future__ import annotations

import numpy as np
import mujoco

EFFECTORS: tuple[str, ...] = ('rod', 'hexagon', 'circle', 'ellipse', 'square', 'triangle')
ARM_BASE_POS = np.array([-0.45, 0.0, 0.0])
PEDESTAL_HEIGHT = 0.30
PEDESTAL_RADIUS = 0.10
EFFECTOR_LENGTH = 0.10
# Link offsets along the chain (z of each body in its parent), iiwa 14.
_D_BASE = 0.1575          # base (link0 top) -> j1
_D_SHOULDER = 0.2025      # j1 -> j2
_D_UPPER = (0.2045, 0.2155)   # j2 -> j3 -> j4
_D_FORE = (0.1845, 0.2155)    # j4 -> j5 -> j6
_D_WRIST = (0.081, 0.045)     # j6 -> j7 -> flange
UPPER_ARM = sum(_D_UPPER)      # 0.42
FOREARM = sum(_D_FORE)         # 0.40
WRIST_TO_FLANGE = sum(_D_WRIST)  # 0.126
SHOULDER_HEIGHT = PEDESTAL_HEIGHT + _D_BASE + _D_SHOULDER  # above the base origin
JOINT_LIMITS_DEG = np.array([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
JOINT_AXES = ('z', 'y', 'z', 'y', 'z', 'y', 'z')
TORQUE_LIMITS = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])
_KP = np.array([6000.0, 6000.0, 4000.0, 4000.0, 2500.0, 2500.0, 1500.0])
_ARMATURE = np.array([0.5, 0.5, 0.3, 0.3, 0.2, 0.2, 0.1])
_LINK_MASS = np.array([4.0, 4.0, 3.5, 3.0, 2.5, 1.8, 0.6])
# Tool orientation held while pushing: columns = tool x, y, z in world.
TOOL_ROT = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])

_GREY = (0.78, 0.79, 0.80, 1.0)
_ORANGE = (1.0, 0.42, 0.05, 1.0)
_DARK = (0.22, 0.22, 0.24, 1.0)
_EFF_RGBA = (0.15, 0.35, 0.85, 1.0)
_ARM_GROUP = 1
_EFF_FRICTION = (0.5, 0.005, 0.0001)


def _prism_polygon(effector: str) -> np.ndarray:
    """(n, 2) polygon vertices (counter-clockwise, in the tool xy plane) of a prism effector."""
    def regular(n, radius, phase=0.0):
        a = phase + 2 * np.pi * np.arange(n) / n
        return np.stack([radius * np.cos(a), radius * np.sin(a)], 1)
    if effector == 'circle':
        return regular(32, 0.015)
    if effector == 'hexagon':
        return regular(6, 0.015)
    if effector == 'square':
        return regular(4, 0.0125 * np.sqrt(2), np.pi / 4)
    if effector == 'triangle':
        return regular(3, 0.017, np.pi / 2)
    if effector == 'ellipse':
        a = 2 * np.pi * np.arange(32) / 32
        return np.stack([0.02 * np.cos(a), 0.01 * np.sin(a)], 1)
    raise ValueError(effector)


def _add_effector(spec: mujoco.MjSpec, flange: mujoco.MjsBody, effector: str) -> None:
    body = flange.add_body(name='effector', pos=[0, 0, _D_WRIST[1]])
    body.gravcomp = 1.0
    # Mounting plate (visual only) on the flange.
    body.add_geom(name='effector_mount', type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.03, 0.006, 0],
                  pos=[0, 0, 0.006], rgba=_DARK, contype=0, conaffinity=0, group=_ARM_GROUP,
                  mass=0.1)
    top = 0.012   # the effector prism spans z in [top, top + EFFECTOR_LENGTH] of this body
    common = dict(contype=1, conaffinity=1, condim=3, friction=_EFF_FRICTION, rgba=_EFF_RGBA,
                  group=_ARM_GROUP, mass=0.05)
    if effector == 'rod':
        r = 0.005
        body.add_geom(name='effector_geom', type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                      fromto=[0, 0, top + r, 0, 0, top + EFFECTOR_LENGTH - r], size=[r, 0, 0],
                      **common)
    else:
        poly = _prism_polygon(effector)
        verts = np.concatenate([np.c_[poly, np.zeros(len(poly))],
                                np.c_[poly, np.full(len(poly), EFFECTOR_LENGTH)]])
        spec.add_mesh(name=f'effector_{effector}', uservert=verts.ravel().tolist())
        body.add_geom(name='effector_geom', type=mujoco.mjtGeom.mjGEOM_MESH,
                      meshname=f'effector_{effector}', pos=[0, 0, top], **common)
    body.add_site(name='tip', pos=[0, 0, top + EFFECTOR_LENGTH], size=[0.003, 0, 0],
                  rgba=(1, 0, 0, 0), group=3)


def build_arm(effector: str = 'rod') -> mujoco.MjSpec:
    """A standalone MjSpec of the arm with `effector`: root body 'base' (foot of the pedestal at its
    origin), hinge joints j1..j7, position actuators a1..a7, site 'tip' (see the module docstring
    for how to attach it). Unknown effector -> ValueError."""
    if effector not in EFFECTORS:
        raise ValueError(f'unknown effector {effector!r}; valid effectors: {", ".join(EFFECTORS)}')
    spec = mujoco.MjSpec()
    spec.modelname = f'iiwa14_{effector}'
    spec.compiler.degree = False   # joint ranges below are in radians
    base = spec.worldbody.add_body(name='base')
    no_contact = dict(contype=0, conaffinity=0, group=_ARM_GROUP)
    h = PEDESTAL_HEIGHT
    base.add_geom(name='link_pedestal', type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[PEDESTAL_RADIUS, h / 2, 0], pos=[0, 0, h / 2], rgba=_DARK, mass=20.0,
                  **no_contact)
    # link0: the iiwa's base casing.
    base.add_geom(name='link0_base', type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.075, 0.06, 0],
                  pos=[-0.01, 0, h + 0.06], rgba=_GREY, mass=3.0, **no_contact)
    base.add_geom(name='link0_ring', type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.068, 0.02, 0],
                  pos=[0, 0, h + 0.135], rgba=_ORANGE, mass=0.5, **no_contact)

    # (body offset, link capsule fromto within the body, joint housing (pos, axis) for visuals)
    offsets = [h + _D_BASE, _D_SHOULDER, _D_UPPER[0], _D_UPPER[1], _D_FORE[0], _D_FORE[1],
               _D_WRIST[0]]
    radii = [0.065, 0.065, 0.06, 0.06, 0.055, 0.05, 0.04]
    parent = base
    for i in range(7):
        b = parent.add_body(name=f'link{i + 1}', pos=[0, 0, offsets[i]])
        b.gravcomp = 1.0
        axis = [0, 0, 1] if JOINT_AXES[i] == 'z' else [0, 1, 0]
        lim = np.radians(JOINT_LIMITS_DEG[i])
        b.add_joint(name=f'j{i + 1}', type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis,
                    range=[-lim, lim], limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                    armature=_ARMATURE[i], damping=0.5, frictionloss=0.0)
        r = radii[i]
        nxt = offsets[i + 1] if i < 6 else _D_WRIST[1]
        # Link shell from this joint to the next one (grey), a housing at the next joint (orange
        # ring for y joints, which sit mid-link; a dark cap for z joints).
        b.add_geom(name=f'link{i + 1}_shell', type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                   fromto=[0, 0, 0.02, 0, 0, max(nxt - 0.02, 0.021)], size=[r, 0, 0],
                   rgba=_GREY, mass=_LINK_MASS[i], **no_contact)
        if i < 6 and JOINT_AXES[i + 1] == 'y':
            b.add_geom(name=f'link{i + 1}_joint', type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       size=[r * 1.02, r * 0.75, 0], pos=[0, 0, nxt],
                       quat=[np.sqrt(0.5), np.sqrt(0.5), 0, 0], rgba=_ORANGE, mass=0.2,
                       **no_contact)
        elif i < 6:
            b.add_geom(name=f'link{i + 1}_joint', type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       size=[r * 1.03, 0.012, 0], pos=[0, 0, nxt], rgba=_ORANGE, mass=0.1,
                       **no_contact)
        else:
            b.add_geom(name='link7_flange', type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                       size=[0.04, 0.006, 0], pos=[0, 0, nxt - 0.006], rgba=_DARK, mass=0.1,
                       **no_contact)
        parent = b
    _add_effector(spec, parent, effector)

    for i in range(7):
        a = spec.add_actuator(name=f'a{i + 1}', target=f'j{i + 1}',
                              trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=float(_KP[i]), dampratio=1.0, inheritrange=True)
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        a.forcerange = [-TORQUE_LIMITS[i], TORQUE_LIMITS[i]]
    return spec


def tool_height_above_tip() -> float:
    """Vertical distance from the tip to the wrist centre (j6 axis) when the tool points down."""
    return WRIST_TO_FLANGE + 0.012 + EFFECTOR_LENGTH


def tip_reachable(tip_pos, margin_deg: float = 3.0, max_stretch: float = 0.995) -> np.ndarray:
    """Closed-form reachability of world tip position(s) `tip_pos` [..., 3] with the tool vertical
    (arm base at ARM_BASE_POS): the shoulder-to-wrist distance must be achievable with the elbow
    within its limit less `margin_deg` and not more than `max_stretch` of full extension."""
    p = np.asarray(tip_pos, float)
    shoulder = ARM_BASE_POS + np.array([0, 0, SHOULDER_HEIGHT])
    wrist = p + np.array([0, 0, tool_height_above_tip()])
    d = np.linalg.norm(wrist - shoulder, axis=-1)
    c = (d ** 2 - UPPER_ARM ** 2 - FOREARM ** 2) / (2 * UPPER_ARM * FOREARM)
    lim = np.radians(JOINT_LIMITS_DEG[3] - margin_deg)
    dmax = max_stretch * (UPPER_ARM + FOREARM)
    return (c >= np.cos(lim)) & (d <= dmax)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class ArmController:
    """IK and joint-target control of an attached arm (see the module docstring)."""

    def __init__(self, model: mujoco.MjModel, prefix: str = 'iiwa/'):
        self.model = model
        self.prefix = prefix
        name = lambda kind, n: mujoco.mj_name2id(model, kind, prefix + n)
        self.joint_ids = np.array([name(mujoco.mjtObj.mjOBJ_JOINT, f'j{i}') for i in range(1, 8)])
        self.act_ids = np.array([name(mujoco.mjtObj.mjOBJ_ACTUATOR, f'a{i}') for i in range(1, 8)])
        self.site_id = name(mujoco.mjtObj.mjOBJ_SITE, 'tip')
        self.base_id = name(mujoco.mjtObj.mjOBJ_BODY, 'base')
        missing = [n for n, ids in (('joints j1..j7', self.joint_ids), ('actuators a1..a7', self.act_ids),
                                     ('site tip', [self.site_id]), ('body base', [self.base_id]))
                   if np.any(np.asarray(ids) < 0)]
        if missing:
            raise ValueError(f'model has no arm with prefix {prefix!r}: missing {missing}')
        self.qadr = model.jnt_qposadr[self.joint_ids]
        self.dadr = model.jnt_dofadr[self.joint_ids]
        self.lo = model.jnt_range[self.joint_ids, 0].copy()
        self.hi = model.jnt_range[self.joint_ids, 1].copy()
        self.tool_rot = TOOL_ROT.copy()
        self._d = mujoco.MjData(model)
        self._jp = np.zeros((3, model.nv))
        self._jr = np.zeros((3, model.nv))
        # Base placement from the compiled model (body_pos of the root arm body relative to world,
        # valid as the arm is attached to a static frame of the worldbody).
        mujoco.mj_kinematics(model, self._d)
        self.base_pos = self._d.xpos[self.base_id].copy()
        self.shoulder = self.base_pos + np.array([0, 0, SHOULDER_HEIGHT])
        self.home_tip = self.base_pos + np.array([0.20, 0.0, 0.80])
        self.q_home = self.analytic_ik(self.home_tip)
        kp = model.actuator_gainprm[self.act_ids, 0]
        kv = -model.actuator_biasprm[self.act_ids, 2]
        self._lead = kv / kp
        self._q_ref, self._t_ref = None, -np.inf

    # --- kinematics -------------------------------------------------------------------------
    def analytic_ik(self, tip_pos) -> np.ndarray:
        """Closed-form planar (q3 = q5 = 0), elbow-up solution with the tool along TOOL_ROT,
        clipped to the joint limits (exact where reachable). Used as the IK seed."""
        p = np.asarray(tip_pos, float)
        w = p + np.array([0, 0, tool_height_above_tip()]) - self.shoulder
        q1 = np.arctan2(w[1], w[0])
        r, vz = np.hypot(w[0], w[1]), w[2]
        a, b = UPPER_ARM, FOREARM
        d2 = r * r + vz * vz
        c4 = np.clip((d2 - a * a - b * b) / (2 * a * b), -1.0, 1.0)
        q4 = np.arccos(c4)
        q2 = np.arctan2(r, vz) - np.arctan2(b * np.sin(q4), a + b * np.cos(q4))
        q6 = np.pi - q2 - q4
        # tool x in world = Rz(q1) Ry(pi) Rz(q7) x: yaw angle q1 + pi - q7.
        yaw = np.arctan2(self.tool_rot[1, 0], self.tool_rot[0, 0])
        q7 = _wrap(q1 + np.pi - yaw)
        q = np.array([q1, q2, 0.0, q4, 0.0, _wrap(q6), q7])
        return np.clip(q, self.lo, self.hi)

    def _fk(self, q):
        d = self._d
        d.qpos[self.qadr] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        return d.site_xpos[self.site_id].copy(), d.site_xmat[self.site_id].reshape(3, 3).copy()

    def solve_ik(self, data: mujoco.MjData, tip_pos, q_init=None, iters: int = 100,
                 tol: float = 1e-5) -> np.ndarray:
        """(7,) joint angles putting the tip at world `tip_pos` with the tool frame at `tool_rot`
        (tool pointing down), within the joint limits. Damped least squares on the 6-D tip
        task, null space pulling q3, q5 to 0 (elbow up in the arm's vertical plane). Seeded at
        `q_init`, else at the closed-form solution. The rest of the state (other bodies) is taken
        from `data` but `data` is not modified. Unreachable targets give the best effort."""
        target = np.asarray(tip_pos, float)
        m, d = self.model, self._d
        d.qpos[:] = data.qpos
        q = self.analytic_ik(target) if q_init is None else np.clip(np.asarray(q_init, float),
                                                                  self.lo, self.hi)
        lam2 = 1e-4
        for _ in range(iters):
            pos, R = self._fk(q)
            e_p = target - pos
            # rotation error (world axis-angle of R_des R^T), small-angle form
            e_r = 0.5 * sum(np.cross(R[:, k], self.tool_rot[:, k]) for k in range(3))
            if np.linalg.norm(e_p) < tol and np.linalg.norm(e_r) < 1e-4:
                break
            mujoco.mj_jacSite(m, d, self._jp, self._jr, self.site_id)
            J = np.vstack([self._jp[:, self.dadr], 0.3 * self._jr[:, self.dadr]])
            e = np.concatenate([e_p, 0.3 * e_r])
            JJt = J @ J.T + lam2 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)
            # null-space posture term
            Jpinv = J.T @ np.linalg.inv(JJt)
            N = np.eye(7) - Jpinv @ J
            pull = np.zeros(7)
            pull[[2, 4]] = -q[[2, 4]]
            dq += N @ (0.2 * pull)
            n = np.abs(dq).max()
            if n > 0.3:
                dq *= 0.3 / n
            q = np.clip(q + dq, self.lo, self.hi)
        return q

    def tip_error(self, q, tip_pos) -> tuple[float, float]:
        """(position error in m, tool-axis tilt from vertical in degrees) of configuration q."""
        pos, R = self._fk(q)
        tilt = np.degrees(np.arccos(np.clip(-R[2, 2], -1, 1)))
        return float(np.linalg.norm(pos - np.asarray(tip_pos, float))), float(tilt)

    # --- state / control --------------------------------------------------------------------
    def tip_pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.site_xpos[self.site_id].copy()

    def teleport(self, model: mujoco.MjModel, data: mujoco.MjData, tip_pos) -> float:
        """Set the arm's qpos by IK (qvel = 0, ctrl = q) and mj_forward; returns the residual tip
        error (m)."""
        q = self.solve_ik(data, tip_pos)
        data.qpos[self.qadr] = q
        data.qvel[self.dadr] = 0.0
        data.ctrl[self.act_ids] = q
        self._q_ref, self._t_ref = q, float(data.time)
        mujoco.mj_forward(model, data)
        return float(np.linalg.norm(self.tip_pos(data) - np.asarray(tip_pos, float)))

    def set_target(self, model: mujoco.MjModel, data: mujoco.MjData, tip_pos) -> None:
        """Write joint targets into data.ctrl that put the tip at `tip_pos`. IK is seeded at the
        previous IK solution (continuous joint path). Velocity feed-forward: the servo torque is
        kp (ctrl - q) - kv qdot, so a target moving at qdot_ref lags by kv/kp qdot_ref; the
        command is led by that amount, with qdot_ref the finite difference of successive IK
        solutions over data.time (reset after a teleport, a time jump back or a gap > 0.1 s)."""
        t = float(data.time)
        fresh = (self._q_ref is None or t <= self._t_ref or t - self._t_ref > 0.1)
        # fresh start: closed-form seed (elbow up), else continue from the last solution
        q = self.solve_ik(data, tip_pos, q_init=None if fresh else self._q_ref,
                          iters=100 if fresh else 30)
        if fresh:
            lead = np.zeros(7)
        else:
            lead = self._lead * (q - self._q_ref) / (t - self._t_ref)
        self._q_ref, self._t_ref = q, t
        data.ctrl[self.act_ids] = np.clip(q + lead, self.lo, self.hi)
