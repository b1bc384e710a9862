"""Tests of envs/arm.py: building/attaching, kinematics against the closed form, IK over the
workspace, servo tracking, collisions, and a push with mirror symmetry."""
import numpy as np
import mujoco
import pytest

from envs import arm as A
from envs.arm import ARM_BASE_POS, EFFECTORS, ArmController, build_arm, tip_reachable

DT = 0.002
CONTROL_EVERY = 5   # 10 ms control period


def make_scene(effector='rod', box=None):
    """A plane table at z = 0 with the arm attached the documented way; optional box
    (size, mass, pos)."""
    s = mujoco.MjSpec()
    s.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    s.option.timestep = DT
    s.worldbody.add_geom(name='table', type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1],
                         friction=[0.5, 0.005, 0.0001])
    if box is not None:
        size, mass, pos = box
        b = s.worldbody.add_body(name='box', pos=pos)
        b.add_freejoint(name='box_free')
        b.add_geom(name='box_geom', type=mujoco.mjtGeom.mjGEOM_BOX, size=[size / 2] * 3,
                   mass=mass, friction=[0.5, 0.005, 0.0001])
    arm = build_arm(effector)
    s.worldbody.add_frame(pos=ARM_BASE_POS).attach_body(arm.body('base'), 'iiwa/', '')
    m = s.compile()
    return m, mujoco.MjData(m)


@pytest.fixture(scope='module')
def rod():
    m, d = make_scene('rod')
    return m, d, ArmController(m)


@pytest.mark.parametrize('effector', EFFECTORS)
def test_every_effector_builds_attaches_compiles(effector):
    m, d = make_scene(effector)
    assert m.nu == 7 and m.njnt == 7
    for i in range(1, 8):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f'iiwa/j{i}') >= 0
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f'iiwa/a{i}') >= 0
    c = ArmController(m)
    # q = 0: tip straight above the base, at the closed-form height (effector top 12 mm below
    # the flange: mounting plate).
    mujoco.mj_forward(m, d)
    h = A.PEDESTAL_HEIGHT + 0.36 + 0.42 + 0.40 + 0.126 + 0.012 + A.EFFECTOR_LENGTH
    np.testing.assert_allclose(c.tip_pos(d), ARM_BASE_POS + [0, 0, h], atol=1e-3)
    # Effector geometry: the collision geom spans [tip, tip + length] along the tool axis.
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, 'iiwa/effector_geom')
    assert m.geom_contype[gid] == 1 and m.geom_conaffinity[gid] == 1
    assert m.geom_friction[gid][0] == pytest.approx(0.5)
    # At a push pose the effector's lowest point is the tip (tool points down).
    assert c.teleport(m, d, np.array([0.0, 0.0, 0.02])) < 1e-4
    if m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = m.geom_dataid[gid]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        w = d.geom_xpos[gid] + v @ d.geom_xmat[gid].reshape(3, 3).T
        assert w[:, 2].min() == pytest.approx(0.02, abs=1e-6)
        assert w[:, 2].max() == pytest.approx(0.02 + A.EFFECTOR_LENGTH, abs=1e-6)
        width = np.ptp(w[:, :2], axis=0).max()
        assert 0.01 <= width <= 0.045
    else:
        assert m.geom_type[gid] == mujoco.mjtGeom.mjGEOM_CAPSULE
        assert m.geom_size[gid][0] == pytest.approx(0.005)
        assert d.geom_xpos[gid][2] - (m.geom_size[gid][1] + m.geom_size[gid][0]) \
            == pytest.approx(0.02, abs=1e-6)


def test_attach_via_spec_attach():
    s = mujoco.MjSpec()
    s.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    s.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    frame = s.worldbody.add_frame(pos=ARM_BASE_POS)
    s.attach(build_arm('hexagon'), prefix='iiwa/', frame=frame)
    m = s.compile()
    c = ArmController(m)
    d = mujoco.MjData(m)
    assert c.teleport(m, d, [0.1, -0.1, 0.02]) < 1e-4


def test_unknown_effector():
    with pytest.raises(ValueError, match='spoon') as e:
        build_arm('spoon')
    assert 'rod' in str(e.value) and 'triangle' in str(e.value)


def test_controller_needs_arm():
    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody/></mujoco>')
    with pytest.raises(ValueError, match='prefix'):
        ArmController(m)


def test_joint_limits_and_axes(rod):
    m, d, c = rod
    np.testing.assert_allclose(np.degrees(m.jnt_range[c.joint_ids]),
                               np.c_[-A.JOINT_LIMITS_DEG, A.JOINT_LIMITS_DEG], atol=1e-9)
    np.testing.assert_allclose(A.JOINT_LIMITS_DEG, [170, 120, 170, 120, 170, 120, 175])
    axes = m.jnt_axis[c.joint_ids]
    expect = [[0, 0, 1] if a == 'z' else [0, 1, 0] for a in 'zyzyzyz']
    np.testing.assert_allclose(axes, expect)
    assert np.all(m.jnt_limited[c.joint_ids])


def test_fk_closed_form_planar(rod):
    """Tip position against the planar closed form for random q with q3 = q5 = 0."""
    m, d, c = rod
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(c.lo, c.hi)
        q[[2, 4]] = 0
        d.qpos[c.qadr] = q
        mujoco.mj_kinematics(m, d)
        q1, q2, q4, q6 = q[0], q[1], q[3], q[5]
        L = A.WRIST_TO_FLANGE + 0.012 + A.EFFECTOR_LENGTH
        r = 0.42 * np.sin(q2) + 0.40 * np.sin(q2 + q4) + L * np.sin(q2 + q4 + q6)
        z = 0.42 * np.cos(q2) + 0.40 * np.cos(q2 + q4) + L * np.cos(q2 + q4 + q6)
        expect = ARM_BASE_POS + [r * np.cos(q1), r * np.sin(q1), A.SHOULDER_HEIGHT + z]
        np.testing.assert_allclose(c.tip_pos(d), expect, atol=1e-9)


def test_only_effector_collides(rod):
    m, d, c = rod
    arm_root = c.base_id
    for g in range(m.ngeom):
        b = m.geom_bodyid[g]
        # is the geom on the arm (a descendant of the arm base)?
        on_arm = False
        while b > 0:
            if b == arm_root:
                on_arm = True
                break
            b = m.body_parentid[b]
        if not on_arm:
            continue
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        if name == 'iiwa/effector_geom':
            assert m.geom_contype[g] == 1 and m.geom_conaffinity[g] == 1
        else:
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0, name


def test_ik_workspace(rod):
    """IK over the workspace grid: wherever the closed-form check says reachable, the residual
    is < 1 mm, the tool is vertical within 2 degrees and the joints are within limits. Report
    of the grid (5 cm) at tip heights 0.01 and 0.05: see REACH_REPORT in the assertion below."""
    m, d, c = rod
    xs = np.linspace(-0.3, 0.3, 13)
    reached, total, predicted = 0, 0, 0
    unreached = []
    for z in (0.01, 0.05):
        for x in xs:
            for y in xs:
                p = np.array([x, y, z])
                q = c.solve_ik(d, p)
                err, tilt = c.tip_error(q, p)
                ok = err < 1e-3 and tilt < 2.0
                assert np.all(q >= c.lo - 1e-9) and np.all(q <= c.hi + 1e-9)
                if ok:   # elbow up, every link well above the table
                    d.qpos[c.qadr] = q
                    mujoco.mj_kinematics(m, d)
                    for i in (2, 3, 4, 5):
                        assert d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY,
                                                        f'iiwa/link{i}')][2] > 0.3
                total += 1
                reached += ok
                if tip_reachable(p):
                    predicted += 1
                    assert ok, (p, err, tilt)
                if not ok:
                    unreached.append((round(x, 2), round(y, 2), z))
                    # predicted-unreachable points really are unreachable (the check is
                    # conservative by its margin only)
                    assert not tip_reachable(p, margin_deg=0.0, max_stretch=1.0) or err < 2e-2
    frac = reached / total
    # Measured: 0.89 of the grid. Unreachable: only the far edge (x > 0.25, x > 0.2 at the
    # far corners) and, at z = 0.05, the near edge x = -0.3 around y = 0.
    print(f'IK reached {reached}/{total} = {frac:.3f}; unreachable: {unreached}')
    assert frac > 0.85, frac
    for x, y, z in unreached:
        assert x > 0.2 - 1e-9 or (x < -0.3 + 1e-9 and z > 0.04), (x, y, z)
    # a few high points
    for p in ([0.0, 0.0, 0.15], [0.2, 0.1, 0.10], [-0.1, -0.2, 0.12], c.home_tip):
        q = c.solve_ik(d, p)
        err, tilt = c.tip_error(q, p)
        assert err < 1e-3 and tilt < 2.0, (p, err, tilt)


def _run_line(m, d, c, p0, p1, speed=0.1, settle=0.3, hold=0.0):
    """Teleport to p0, move the commanded tip along p0->p1 at `speed`; returns (max tracking
    error during the motion, trace of tip positions)."""
    assert c.teleport(m, d, p0) < 1e-4
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    T = np.linalg.norm(p1 - p0) / speed
    n = int(round((T + settle + hold) / DT))
    errs, trace = [], []
    for k in range(n):
        t = k * DT
        cmd = p0 + (p1 - p0) * min(t / T, 1.0)
        if k % CONTROL_EVERY == 0:
            c.set_target(m, d, cmd)
        mujoco.mj_step(m, d)
        tip = c.tip_pos(d)
        errs.append(np.linalg.norm(tip - (p0 + (p1 - p0) * min((t + DT) / T, 1.0))))
        trace.append(tip)
    return np.array(errs), np.array(trace)


def test_tracking_line_and_hold(rod):
    m, d, c = rod
    mujoco.mj_resetData(m, d)
    errs, trace = _run_line(m, d, c, [-0.1, -0.1, 0.02], [0.1, 0.0, 0.02], settle=0.5, hold=1.0)
    assert np.all(np.isfinite(trace))
    n_move = int(round(np.hypot(0.2, 0.1) / 0.1 / DT))
    # Measured: 3.4 mm max (at the start, a velocity step), 0.7 mm mean.
    assert errs[:n_move].max() < 5e-3, errs[:n_move].max()
    # Holding still for the last 1 s: no drift.
    hold = trace[-int(1.0 / DT):]
    assert np.ptp(hold, axis=0).max() < 2e-4
    assert np.linalg.norm(hold[-1] - [0.1, 0.0, 0.02]) < 1e-3


def _push(y_offset, effector='rod', mass=0.3):
    """Push a 6 cm box (`mass` kg) at the origin with the tip moving 10 cm along +x at z = 0.02,
    starting 4 cm behind the box face, `y_offset` off the box's centre line."""
    m, d = make_scene(effector, box=(0.06, mass, [0.0, 0.0, 0.03]))
    c = ArmController(m)
    bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, 'box')
    start = np.array([-0.03 - 0.005 - 0.04, y_offset, 0.02])
    # Contact begins 4 cm into the 14 cm path; the tip then advances 10 cm pushing the box.
    end = start + [0.14, 0, 0]
    mujoco.mj_forward(m, d)
    errs, trace = _run_line(m, d, c, start, end, settle=0.5)
    return d.xpos[bid].copy(), d.xquat[bid].copy(), d.xmat[bid].reshape(3, 3).copy(), errs


def test_push_box_and_mirror_symmetry():
    p, q, R, errs = _push(0.0)
    assert 0.05 < p[0] < 0.12, p
    assert abs(p[1]) < 5e-3 and abs(p[2] - 0.03) < 1e-3, p
    assert R[2, 2] > np.cos(np.radians(5))   # not tipped
    # Tracking error while pushing: a few mm (measured ~1-2 mm).
    assert errs.max() < 5e-3, errs.max()
    # Off-centre push and its mirror image: mirrored outcome (y and yaw flip sign).
    pa, qa, Ra, _ = _push(0.015)
    pb, qb, Rb, _ = _push(-0.015)
    assert 0.03 < pa[0] < 0.12
    assert Ra[2, 2] > np.cos(np.radians(5)) and Rb[2, 2] > np.cos(np.radians(5))
    np.testing.assert_allclose(pa[0], pb[0], atol=2e-3)
    np.testing.assert_allclose(pa[1], -pb[1], atol=2e-3)
    yaw_a = np.degrees(np.arctan2(Ra[1, 0], Ra[0, 0]))
    yaw_b = np.degrees(np.arctan2(Rb[1, 0], Rb[0, 0]))
    assert abs(yaw_a) > 3.0   # an off-centre push turns the box
    assert yaw_a == pytest.approx(-yaw_b, abs=2.0)


@pytest.mark.parametrize('effector', ['rod', 'square', 'ellipse'])
def test_push_half_kilo_firmly(effector):
    """0.5 kg box: the tip keeps within a few mm of the commanded path while pushing (measured
    ~1.2 mm in contact, 2.4 mm max over the path, at the velocity step at its start)."""
    p, q, R, errs = _push(0.0, effector, mass=0.5)
    assert np.all(np.isfinite(p))
    assert errs.max() < 4e-3, errs.max()
    assert 0.07 < p[0] < 0.13, p
    assert R[2, 2] > np.cos(np.radians(5))
