"""envs.mjx_push: MJX push physics against MuJoCo C (the reference), batching, direction, model checks.

MJX on CPU is slow to compile (~20-40 s for the push scan here) but runs this small world at a few
thousand steps/s, so the MJX tests share one module-scoped pusher: rect1 (9 x 9 x 5 cm), rod effector,
dt 0.005 s, pushes <= 8 cm at 0.1 m/s + 0.3 s settle = 220 steps. Tolerances (MJX float32 vs MuJoCo C
float64, same schedule): final position within 3 mm, yaw within 3 degrees, on face pushes (a push aimed
at a corner is ill-conditioned: which side the pusher slips to can flip, in either simulator).
"""

import numpy as np
import pytest

from envs import arm as _arm
from envs import objects as _objects
from envs.mjx_push import (MJXPusher, PushSchedule, build_push_model, mujoco_push, PARK_POS)

DT = 0.005
KW = dict(push_speed=0.1, push_height=0.02, settle_time=0.3, max_push_length=0.08)
POS_TOL = 3e-3      # m
YAW_TOL = 3.0       # degrees
H = float(_objects.get_object("rect1").half_extents[2])


def _yaw_deg(q):
    q = np.asarray(q, np.float64)
    return np.degrees(2 * np.arctan2(q[..., 3], q[..., 0]))


def _wrap(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


def _cases():
    """(obj_pos [3, 1, 3], obj_quat [3, 1, 4], actions [3, 4]): a centre push along +x, an off-centre
    push (turns the box), and an oblique push on a face of a box yawed by 20 degrees."""
    yaw = np.radians([0.0, 0.0, 20.0])
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)[:, None]
    pos = np.tile([[[0.0, 0.0, H]]], (3, 1, 1))
    pos[2, 0, :2] = (0.02, -0.01)
    actions = np.array([
        [-0.07, 0.0, 0.0, 0.0],
        [-0.07, 0.025, 0.0, 0.025],
        [-0.06, -0.04, 0.0, -0.01],
    ])
    return pos, quat, actions


@pytest.fixture(scope="module")
def world():
    model = build_push_model(["rect1"], "rod", timestep=DT)
    return model, MJXPusher(model, **KW)


@pytest.fixture(scope="module")
def batch_result(world):
    _, sim = world
    pos, quat, actions = _cases()
    p, q = sim.push_batch(pos, quat, actions)
    return np.asarray(p), np.asarray(q)


def test_mjx_agrees_with_mujoco(world, batch_result):
    model, _ = world
    pos, quat, actions = _cases()
    p, q = batch_result
    for i in range(len(actions)):
        ref_p, ref_q = mujoco_push(model, pos[i], quat[i], actions[i], **KW)
        moved = np.linalg.norm(ref_p[0, :2] - pos[i, 0, :2])
        assert moved > 0.02, f"case {i}: reference barely moved ({moved * 1000:.1f} mm)"
        err = np.linalg.norm(p[i] - ref_p)
        yaw_err = abs(_wrap(_yaw_deg(q[i, 0]) - _yaw_deg(ref_q[0])))
        assert err < POS_TOL, f"case {i}: MJX vs MuJoCo position error {err * 1000:.2f} mm"
        assert yaw_err < YAW_TOL, f"case {i}: MJX vs MuJoCo yaw error {yaw_err:.2f} deg"
        np.testing.assert_allclose(np.linalg.norm(q[i, 0]), 1.0, atol=1e-4)


def test_push_batch_equals_single_push(world, batch_result):
    _, sim = world
    pos, quat, actions = _cases()
    p, q = batch_result
    for i in (0, 1):
        d = sim.push_jit(sim.init_state(pos[i], quat[i]), actions[i])
        sp, sq = sim.object_poses(d)
        np.testing.assert_allclose(np.asarray(sp), p[i], atol=2e-5)
        np.testing.assert_allclose(np.asarray(sq), q[i], atol=2e-4)
        # the pusher is parked afterwards, the object at rest
        np.testing.assert_allclose(np.asarray(d.qpos)[sim.layout.p_qadr], PARK_POS, atol=1e-6)
        assert np.abs(np.asarray(d.qvel)[sim.layout.obj_dadr[0]:sim.layout.obj_dadr[0] + 6]).max() < 0.02


def test_object_moves_in_push_direction(batch_result):
    pos, _, actions = _cases()
    p, q = batch_result
    for i in range(len(actions)):
        u = actions[i, 2:] - actions[i, :2]
        u /= np.linalg.norm(u)
        disp = p[i, 0, :2] - pos[i, 0, :2]
        assert disp @ u > 0.8 * np.linalg.norm(disp) and disp @ u > 0.02, (i, disp, u)
        assert abs(p[i, 0, 2] - H) < 2e-3  # still resting on the table
    # centre push: no turn, no sideways drift; the box ends touching the rod's final position
    assert abs(_yaw_deg(q[0, 0])) < 0.5 and abs(p[0, 0, 1]) < 1e-3
    assert abs(p[0, 0, 0] - (0.0 + 0.005 + 0.045)) < 2e-3
    # pushing the +y half towards +x turns the box clockwise (negative yaw)
    assert _yaw_deg(q[1, 0]) < -5.0


# ---- MuJoCo-only checks (fast) -------------------------------------------------------------------

@pytest.mark.parametrize("effector", _arm.EFFECTORS)
def test_every_effector_pushes(effector):
    model = build_push_model(["rect1"], effector, timestep=DT)
    p, q = mujoco_push(model, [[0, 0, H]], [[1, 0, 0, 0]], [-0.08, 0.0, 0.0, 0.0], **KW)
    assert p[0, 0] > 0.02, (effector, p)
    if effector != "triangle":   # the triangle's slanted leading faces push the box sideways
        assert abs(p[0, 1]) < 2e-3 and abs(_yaw_deg(q[0])) < 1.0, (effector, p, q)


def test_model_structure():
    m = build_push_model(["mug0", "rect1"], "rod")
    n_pieces = len(_objects.get_object("mug0").collision) + 1
    assert m.ngeom == 1 + n_pieces + 1 and m.nu == 6 and m.nq == 7 + 7 + 3
    mh = build_push_model(["mug0", "rect1"], "hexagon", collision="hull")
    assert mh.ngeom == 1 + 2 + 1
    np.testing.assert_allclose(m.body_mass[1], _objects.get_object("mug0").mass)


def test_bad_inputs():
    with pytest.raises(ValueError, match="unknown effector"):
        build_push_model(["rect1"], "spoon")
    with pytest.raises(ValueError, match="unknown object"):
        build_push_model(["rect9"])
    with pytest.raises(ValueError, match="collision"):
        build_push_model(["rect1"], collision="boxes")
    m = build_push_model(["rect1"])
    with pytest.raises(ValueError, match="max_push_length"):
        mujoco_push(m, [[0, 0, H]], [[1, 0, 0, 0]], [-0.1, 0, 0.1, 0], **KW)
    with pytest.raises(ValueError, match="obj_pos"):
        mujoco_push(m, [[0, 0, H], [0, 0, H]], [[1, 0, 0, 0]], [-0.1, 0, 0.0, 0], **KW)


def test_schedule():
    s = PushSchedule(DT, 0.1, 0.02, 0.3, 0.08, lift_height=0.05)
    assert (s.n_path, s.n_settle, s.n_steps) == (160, 60, 220)
    a = np.array([0.0, 0.0, 0.03, 0.04])   # 5 cm push: ends at step 99
    p, v = s.target(a, 0.0)
    np.testing.assert_allclose(p, [0.0005 * 0.6, 0.0005 * 0.8, 0.02], atol=1e-12)
    np.testing.assert_allclose(v, [0.06, 0.08, 0.0])
    p, v = s.target(a, 150.0)
    np.testing.assert_allclose(p, [0.03, 0.04, 0.02]) and np.testing.assert_allclose(v, 0.0)
    p, v = s.target(a, float(s.n_steps - 1))      # lifted by the end of the settle phase
    np.testing.assert_allclose(p, [0.03, 0.04, 0.07]) and np.testing.assert_allclose(v, 0.0)


@pytest.mark.slow
def test_mjx_two_objects_hexagon():
    """Two objects, the hexagon (mesh) effector: the pushed box hits a second box; MJX vs MuJoCo.

    Where the second box ends up across the push (y) is ill-conditioned: an edge-on box-box hit.
    Measured 2026-12-17 (AMD EPYC, 2 cores): moving the first box by -2..+2 mm in y moves the second
    box's final y between 12 and 24 mm in MJX and between 20 and 27 mm in MuJoCo C; for the same
    input MJX gives 20.0 mm alone and 24.0 mm in a batch of 5 (batched float32, presumably another
    order of the same arithmetic); the two simulators differed by 3.3-8.1 mm over those offsets.
    So: the pushed box, and the second box's travel along the push, within POS_TOL; the second
    box's position across the push within 1 cm (an earlier machine saw 3.4 mm here)."""
    hb = float(_objects.get_object("rect3").half_extents[2])
    model = build_push_model(["rect1", "rect3"], "hexagon", timestep=DT)
    sim = MJXPusher(model, **KW)
    pos = np.array([[[0.0, 0.0, H], [0.115, 0.01, hb]]])
    quat = np.array([[[1.0, 0, 0, 0], [1.0, 0, 0, 0]]])
    action = np.array([[-0.08, 0.0, 0.0, 0.0]])
    p, q = sim.push_batch(pos, quat, action)
    ref_p, ref_q = mujoco_push(model, pos[0], quat[0], action[0], **KW)
    assert ref_p[1, 0] - pos[0, 1, 0] > 0.01   # the second box was pushed by the first
    got = np.asarray(p[0])
    np.testing.assert_allclose(got[0], ref_p[0], atol=POS_TOL)               # the pushed box
    np.testing.assert_allclose(got[1, [0, 2]], ref_p[1, [0, 2]], atol=POS_TOL)  # the hit box, along the push
    np.testing.assert_allclose(got[1, 1], ref_p[1, 1], atol=0.01)            # ... and across it
    assert np.all(abs(_wrap(_yaw_deg(np.asarray(q[0])) - _yaw_deg(ref_q))) < YAW_TOL)
