"""envs.scene: layout, placement, determinism, validation, MJCF round trip."""

import mujoco
import numpy as np
import pytest
import shapely.geometry as sg

from envs import arm as arm_mod
from envs import objects
from envs.scene import (LOOK_AT, N_CAMERAS, WORKSPACE, SceneConfig, build_scene)


@pytest.fixture(scope="module")
def scene():
    return build_scene(SceneConfig(n_objects=2), np.random.default_rng(0))


def test_model_settings(scene):
    m = scene.model
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.timestep == pytest.approx(0.002)
    assert m.vis.quality.offsamples == 0
    assert m.nlight >= 1 and not np.any(m.light_castshadow)
    assert m.nmat >= 1                                   # mjx.ray needs one
    assert m.ncam == N_CAMERAS
    for c in range(N_CAMERAS):
        assert m.camera(c).name == f"cam{c:02d}"
    # table top at z = 0
    g = m.geom("table")
    assert m.geom_pos[g.id][2] + m.geom_size[g.id][2] == pytest.approx(0.0, abs=1e-12)
    # the arm is attached at ARM_BASE_POS
    d = scene.data
    np.testing.assert_allclose(d.xpos[m.body("iiwa/base").id], arm_mod.ARM_BASE_POS, atol=1e-9)


def test_camera_layout(scene):
    """Camera c = 9e + a: 1 m from (0,0,0.1), elevation 20/40/60, azimuth linspace(90,-90,9),
    looking at the look-at point with the image up towards +z."""
    m, d = scene.model, scene.data
    az = np.linspace(90, -90, 9)
    for c in range(N_CAMERAS):
        e, a = divmod(c, 9)
        p = d.cam_xpos[c]
        off = p - LOOK_AT
        assert np.linalg.norm(off) == pytest.approx(1.0, abs=1e-3)
        el = np.degrees(np.arcsin(off[2] / np.linalg.norm(off)))
        assert el == pytest.approx((20, 40, 60)[e], abs=1e-6)
        azm = np.degrees(np.arctan2(off[1], off[0]))
        assert azm == pytest.approx(az[a], abs=1e-6)
        R = d.cam_xmat[c].reshape(3, 3)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        fwd = -R[:, 2]
        np.testing.assert_allclose(fwd, -off / np.linalg.norm(off), atol=1e-9)
        assert R[2, 1] > 0                       # camera up has a +z component: image upright
        assert abs(R[2, 0]) < 1e-9               # no roll: right axis is horizontal


def test_extra_cameras():
    cfg = SceneConfig(n_objects=1, camera_ids=(0, 13), extra_cameras=((30.0, 50.0, 1.2), (-45.0, 10.0, 0.8)))
    s = build_scene(cfg, np.random.default_rng(1))
    assert s.camera_names == ("cam00", "cam13", "xcam0", "xcam1")
    assert s.model.ncam == N_CAMERAS + 2
    for k, (az, el, dist) in enumerate(cfg.extra_cameras):
        cid = s.model.camera(f"xcam{k}").id
        off = s.data.cam_xpos[cid] - LOOK_AT
        assert np.linalg.norm(off) == pytest.approx(dist, abs=1e-9)
        assert np.degrees(np.arctan2(off[1], off[0])) == pytest.approx(az, abs=1e-6)
        assert np.degrees(np.arcsin(off[2] / dist)) == pytest.approx(el, abs=1e-6)
        np.testing.assert_allclose(-s.data.cam_xmat[cid].reshape(3, 3)[:, 2], -off / dist, atol=1e-9)


def _footprint(pos, quat, half):
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    R = R.reshape(3, 3)
    corners = np.array([[sx * half[0], sy * half[1], 0] for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])
    return sg.Polygon((corners @ R.T + pos)[:, :2])


@pytest.mark.parametrize("seed", range(4))
def test_placement_constraints(seed):
    cfg = SceneConfig(n_objects=3, min_separation=0.04)
    s = build_scene(cfg, np.random.default_rng(seed))
    pos, quat = s.object_poses()
    polys = []
    for i, a in enumerate(s.object_assets):
        assert pos[i][2] == pytest.approx(a.half_extents[2] + 1e-3)          # resting at height / 2
        assert abs(quat[i][1]) < 1e-12 and abs(quat[i][2]) < 1e-12           # yaw only
        p = _footprint(pos[i], quat[i], a.half_extents)
        lo_x, lo_y, hi_x, hi_y = p.bounds
        assert -WORKSPACE <= lo_x and hi_x <= WORKSPACE and -WORKSPACE <= lo_y and hi_y <= WORKSPACE
        assert arm_mod.tip_reachable(np.array([pos[i][0], pos[i][1], cfg.reach_height]))
        polys.append(p)
    for i in range(len(polys)):
        for j in range(i + 1, len(polys)):
            assert polys[i].distance(polys[j]) >= cfg.min_separation - 1e-9
    # colours: distinct from table, arm and each other
    m = s.model
    arm_rgb = [m.geom_rgba[g, :3] for g in range(m.ngeom)
               if m.body(m.body_rootid[m.geom_bodyid[g]]).name.startswith("iiwa/")]
    assert len(arm_rgb) > 5
    for i in range(s.n_objects):
        for c in arm_rgb:
            assert np.linalg.norm(s.object_rgba[i, :3] - c) >= cfg.min_color_distance
        assert np.linalg.norm(s.object_rgba[i, :3] - np.array([0.62, 0.62, 0.60])) >= cfg.min_color_distance
        for j in range(i + 1, s.n_objects):
            assert np.linalg.norm(s.object_rgba[i, :3] - s.object_rgba[j, :3]) >= cfg.min_color_distance
        vis = s.model.geom(f"obj{i}_vis").id
        np.testing.assert_allclose(s.model.geom_rgba[vis], s.object_rgba[i], atol=1e-6)


def test_determinism():
    cfg = SceneConfig(n_objects=2)
    a = build_scene(cfg, np.random.default_rng(7))
    b = build_scene(cfg, np.random.default_rng(7))
    c = build_scene(cfg, np.random.default_rng(8))
    assert a.object_names == b.object_names
    for x, y in zip(a.object_poses(), b.object_poses()):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.object_rgba, b.object_rgba)
    assert a.spec.to_xml() == b.spec.to_xml()
    assert not np.array_equal(a.object_poses()[0], c.object_poses()[0])
    assert not np.array_equal(a.object_rgba, c.object_rgba)


def test_object_pool_and_names():
    s = build_scene(SceneConfig(n_objects=2, object_names=("rect1", "mug0"), mit_height=0.07),
                    np.random.default_rng(0))
    assert s.object_names == ("rect1", "mug0")
    assert s.object_assets[0].half_extents[2] == pytest.approx(0.035)
    s = build_scene(SceneConfig(n_objects=1, object_pool=objects.NOVEL_OBJECTS), np.random.default_rng(0))
    assert s.object_names[0] in objects.NOVEL_OBJECTS


@pytest.mark.parametrize("kwargs, needle", [
    (dict(object_names=("rect1", "no_such_thing")), "no_such_thing"),
    (dict(object_pool=("rect1", "teapot_x")), "teapot_x"),
    (dict(effector="spoon"), "spoon"),
    (dict(camera_ids=(0, 27)), "27"),
    (dict(camera_ids=(-1,)), "-1"),
    (dict(image_size=(0, 128)), "(0, 128)"),
    (dict(image_size=(128, -5)), "-5"),
    (dict(n_objects=0), "0"),
    (dict(n_objects=9), "9"),
    (dict(extra_cameras=((0.0, 30.0, -1.0),)), "-1.0"),
    (dict(n_objects=2, object_names=("bed0", "bed1"), min_separation=0.55, max_tries=50),
     "could not place object"),
])
def test_bad_input(kwargs, needle):
    with pytest.raises(ValueError) as e:
        build_scene(SceneConfig(**kwargs), np.random.default_rng(0))
    assert needle in str(e.value)


def test_bad_rng():
    with pytest.raises(ValueError, match="Generator"):
        build_scene(SceneConfig(), 0)


def test_settle_keeps_objects_resting(scene):
    s = build_scene(SceneConfig(n_objects=2), np.random.default_rng(3))
    p0, _ = s.object_poses()
    s.settle(0.5)
    p1, q1 = s.object_poses()
    assert np.all(np.isfinite(p1))
    np.testing.assert_allclose(p1[:, :2], p0[:, :2], atol=5e-3)
    for i, a in enumerate(s.object_assets):
        assert p1[i, 2] == pytest.approx(a.half_extents[2], abs=3e-3)
    with pytest.raises(ValueError, match="-1"):
        s.settle(-1)


def test_save_xml_roundtrip(tmp_path):
    s = build_scene(SceneConfig(n_objects=2, effector="hexagon"), np.random.default_rng(5))
    s.settle(0.2)
    path = s.save_xml(tmp_path / "scene.xml")
    m2 = mujoco.MjModel.from_xml_path(str(path))
    assert (m2.nbody, m2.ngeom, m2.njnt, m2.nu, m2.ncam, m2.nmesh) == (
        s.model.nbody, s.model.ngeom, s.model.njnt, s.model.nu, s.model.ncam, s.model.nmesh)
    d2 = mujoco.MjData(m2)
    mujoco.mj_forward(m2, d2)
    pos, quat = s.object_poses()
    for i, b in enumerate(s.object_bodies):
        bid = m2.body(b).id
        np.testing.assert_allclose(d2.xpos[bid], pos[i], atol=1e-6)   # MJCF keeps 6 digits
        q = d2.xquat[bid]
        assert min(np.abs(q - quat[i]).max(), np.abs(q + quat[i]).max()) < 1e-5
    np.testing.assert_allclose(d2.cam_xpos, s.data.cam_xpos, atol=1e-6)
    mujoco.mj_resetDataKeyframe(m2, d2, m2.key("saved").id)
    np.testing.assert_allclose(d2.qpos, s.data.qpos, atol=1e-5)
    assert m2.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
