"""envs.push: action parametrisation, contact, relative motion, sanity rejection."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs import push
from envs.scene import SceneConfig, build_scene


def _scene(seed, n=1, names=None):
    cfg = SceneConfig(n_objects=n, object_names=names, image_size=(32, 32), camera_ids=(0, 1))
    s = build_scene(cfg, np.random.default_rng(seed))
    s.settle(0.2)
    return s


def test_sample_action_starts_outside_and_points_at_object():
    rng = np.random.default_rng(0)
    pc = push.PushConfig()
    n_ok = 0
    for seed in range(4):
        s = _scene(seed, n=2)
        for target in range(2):
            c, half, yaw = push.footprint(s, target)
            for _ in range(10):
                try:
                    a = push.sample_action(s, rng, target, pc)
                except push.Rejected as e:   # object out of the arm's reach (far edge)
                    assert e.reason == "no_action"
                    break
                n_ok += 1
                assert a.dtype == np.float32 and a.shape == (4,)
                start, end = a[:2].astype(float), a[2:].astype(float)
                u = (end - start) / np.linalg.norm(end - start)
                # start outside the footprint by at least the effector radius
                assert push._point_rect_dist(start, c, half, yaw) >= push.EFFECTOR_RADIUS["rod"] + pc.start_margin - 1e-6
                # heading toward the object, and the line crosses its footprint
                assert np.dot(c - start, u) > 0
                hit = push._ray_rect(start, u, c, half, yaw)
                assert hit is not None and hit < np.linalg.norm(end - start)
                # travels 4-12 cm past first contact with the footprint
                past = np.linalg.norm(end - start) - (hit - push.EFFECTOR_RADIUS["rod"])
                assert pc.travel_range[0] - 1e-6 <= past <= pc.travel_range[1] + 1e-6
    assert n_ok >= 50


def test_pushes_make_contact_and_move_target_along_push():
    rng = np.random.default_rng(1)
    results = []
    for seed in range(4):
        s = _scene(10 + seed, names=("rect1",))
        a = push.sample_action(s, rng, 0)
        r = push.execute_push(s, a, target=0)
        results.append(r)
        assert r.tip_path.shape == (16, 3) and r.tip_path.dtype == np.float32
        np.testing.assert_allclose(r.tip_path[:, 2], 0.02, atol=0.005)   # along the line at push height
        np.testing.assert_allclose(r.tip_path[-1, :2], a[2:], atol=0.01)
        np.testing.assert_allclose(r.tip_path[0, :2], a[:2], atol=0.01)
        # the arm is home and the object at rest afterwards
        np.testing.assert_allclose(s.arm.tip_pos(s.data), s.arm.home_tip, atol=0.01)
    contact = np.mean([r.contact for r in results])
    assert contact >= 0.75, contact
    for r in results:
        if not r.contact:
            continue
        u = r.action[2:] - r.action[:2]
        u = u / np.linalg.norm(u)
        d = r.dp[0, :2]
        assert np.linalg.norm(d) > 0.01, d
        cosang = float(np.dot(d, u) / np.linalg.norm(d))
        assert cosang > math.cos(math.radians(60)), (d, u)


def test_relative_motion_matches_scipy():
    rng = np.random.default_rng(2)
    q0 = Rotation.random(20, random_state=3).as_quat()[:, [3, 0, 1, 2]]
    q1 = Rotation.random(20, random_state=4).as_quat()[:, [3, 0, 1, 2]]
    p0, p1 = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    dp, dq = push.relative_motion(p0, q0, p1, -q1)   # sign of q must not matter
    assert np.all(dq[:, 0] >= 0)
    np.testing.assert_allclose(dp, p1 - p0, atol=1e-6)
    R0 = Rotation.from_quat(q0[:, [1, 2, 3, 0]])
    R1 = Rotation.from_quat(q1[:, [1, 2, 3, 0]])
    Rd = Rotation.from_quat(dq[:, [1, 2, 3, 0]].astype(float))
    np.testing.assert_allclose((Rd * R0).as_matrix(), R1.as_matrix(), atol=1e-5)


def test_push_result_dp_dq_equal_pose_difference():
    s = _scene(5, names=("ellip2",))
    a = push.sample_action(s, np.random.default_rng(5), 0)
    r = push.execute_push(s, a, target=0)
    np.testing.assert_allclose(r.dp, r.pos1 - r.pos0, atol=1e-6)
    Rd = Rotation.from_quat(r.dq[:, [1, 2, 3, 0]].astype(float))
    R0 = Rotation.from_quat(r.quat0[:, [1, 2, 3, 0]])
    R1 = Rotation.from_quat(r.quat1[:, [1, 2, 3, 0]])
    assert np.all((Rd * R0 * R1.inv()).magnitude() < 1e-5)


def test_sanity_failure_rejects_with_reason():
    s = _scene(6, names=("rect1",))
    a = push.sample_action(s, np.random.default_rng(6), 0)
    bad = push.PushConfig(workspace_margin=-0.3)    # nothing is inside a zero-size workspace
    with pytest.raises(push.Rejected) as ei:
        push.execute_push(s, a, bad, target=0)
    assert ei.value.reason == "left_workspace"
    assert ei.value.reason in push.REJECT_REASONS


def test_physics_only_trajectory_equals_the_rendered_one():
    """render=False (studies.ceiling) must give the very trajectory envs.generate stores: the same
    scene, pushes and motions, bit for bit, only without the image keys."""
    from envs.cli import load_config_file

    cfg, _ = load_config_file("envs/configs/tiny.py")
    cfg.n_objects = 1
    for attempt in range(10):
        try:
            full = push.simulate_trajectory(cfg, (0, 0, attempt))
            break
        except push.Rejected:
            continue
    phys = push.simulate_trajectory(cfg, (0, 0, attempt), render=False)
    assert set(full) - set(phys) == {"rgb", "depth", "K", "T_wc", "obj_box", "obj_occ", "seg"}
    for k, v in phys.items():
        np.testing.assert_array_equal(v, full[k], err_msg=k)
    assert phys["obj_pos"].shape == (cfg.n_steps + 1, 1, 3)
