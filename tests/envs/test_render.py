"""envs.render against independent references: the ARCHITECTURE.md pinhole formula written here in
numpy, mujoco.mj_ray, mujoco.Renderer, the scene's known geometry (table top z = 0, object tops)."""

import mujoco
import numpy as np
import pytest

from envs import arm as arm_mod
from envs.render import MultiViewRenderer, camera_intrinsics, camera_pose, ground_truth
from envs.scene import LOOK_AT, N_CAMERAS, SceneConfig, build_scene

H = W = 128
# oblique (20 deg) and steep (60 deg) views, side and far-side azimuths
VIEWS = (0, 2, 4, 8, 9, 13, 18, 22, 26)


def backproject(depth, K, T_wc):
    """World points f64[H, W, 3] of every pixel (ARCHITECTURE.md, written independently of envs)."""
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    D = depth.astype(np.float64)
    X = np.stack([(u - cx) / fx * D, -(v - cy) / fy * D, -D, np.ones_like(D)], -1)
    return (X @ T_wc.astype(np.float64).T)[..., :3]


def project(p, K, T_wc):
    """(u, v, planar depth) of world point p."""
    Xc = np.linalg.inv(T_wc.astype(np.float64)) @ np.append(p, 1.0)
    D = -Xc[2]
    return K[0, 0] * Xc[0] / D + K[0, 2], -K[1, 1] * Xc[1] / D + K[1, 2], D


def posed_vertices(asset, pos, quat):
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, quat)
    return np.asarray(asset.visual.vertices) @ R.reshape(3, 3).T + pos


@pytest.fixture(scope="module")
def scene():
    # two flat-topped MIT prisms, so their top faces are known planes
    s = build_scene(SceneConfig(n_objects=2, object_names=("rect3", "tri2"), image_size=(H, W)),
                    np.random.default_rng(11))
    s.settle(0.3)
    return s


@pytest.fixture(scope="module")
def renderer(scene):
    r = MultiViewRenderer(scene.model, H, W)
    yield r
    r.close()


@pytest.fixture(scope="module")
def views(scene, renderer):
    return renderer.render(scene.data, np.arange(N_CAMERAS), geom_ids=True)


def test_shapes_and_dtypes(views):
    assert views["rgb"].shape == (N_CAMERAS, H, W, 3) and views["rgb"].dtype == np.uint8
    assert views["depth"].shape == (N_CAMERAS, H, W) and views["depth"].dtype == np.float32
    assert views["seg"].shape == (N_CAMERAS, H, W) and views["seg"].dtype == np.int16
    assert views["K"].shape == (N_CAMERAS, 3, 3) and views["K"].dtype == np.float32
    assert views["T_wc"].shape == (N_CAMERAS, 4, 4) and views["T_wc"].dtype == np.float32
    assert set(np.unique(views["seg"])) <= {-1, 0, 1, 2, 3}
    # depth 0 exactly where nothing was hit (sky above the horizon in the low views)
    np.testing.assert_array_equal(views["depth"] == 0, views["seg"] == -1)
    assert (views["seg"][:9] == -1).any()


def test_intrinsics_closed_form(scene):
    fovy = np.deg2rad(scene.model.cam_fovy[0])
    K = camera_intrinsics(scene.model, 0, 96, 160)
    f = 48 / np.tan(fovy / 2)
    np.testing.assert_allclose(K, [[f, 0, 80], [0, f, 48], [0, 0, 1]], rtol=1e-6)
    T = camera_pose(scene.data, 3)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


def test_lookat_projects_to_image_centre(views):
    for c in range(N_CAMERAS):
        u, v, D = project(LOOK_AT, views["K"][c], views["T_wc"][c])
        assert abs(u - W / 2) < 1e-3 and abs(v - H / 2) < 1e-3
        assert D == pytest.approx(1.0, abs=1e-3)


def test_backprojected_table_is_plane_z0(scene, views):
    table = scene.model.geom("table").id
    errs = []
    for c in VIEWS:
        m = views["geom"][c] == table
        assert m.sum() > 500
        assert np.all(views["seg"][c][m] == 0)
        P = backproject(views["depth"][c], views["K"][c], views["T_wc"][c])[m]
        errs.append(np.abs(P[:, 2]))
        assert np.all(np.abs(P[:, :2]) <= 0.75 + 0.01)          # inside the table top
    e = np.concatenate(errs) * 1e3
    print(f"table z error over {len(VIEWS)} views, {len(e)} px: median {np.median(e):.2e} mm, max {e.max():.2e} mm")
    assert np.median(e) < 0.5 and e.max() < 3.0


def _top_face_pixels(scene, views, c, i, margin=0.004):
    """Pixels of view c whose back-projected point should lie on object i's top face: seg == 2+i and
    the pixel centre projects inside the top face's outline shrunk by `margin` (convex prism)."""
    import shapely.geometry as sg
    pos, quat = scene.object_poses()
    verts = posed_vertices(scene.object_assets[i], pos[i], quat[i])
    z_top = verts[:, 2].max()
    top = verts[np.abs(verts[:, 2] - z_top) < 1e-6]
    poly = sg.MultiPoint([tuple(p[:2]) for p in top]).convex_hull.buffer(-margin)
    P = backproject(views["depth"][c], views["K"][c], views["T_wc"][c])
    # intersect each pixel ray with the plane z = z_top (independent of depth), keep those inside
    K, T = views["K"][c].astype(np.float64), views["T_wc"][c].astype(np.float64)
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    d = np.stack([(u - K[0, 2]) / K[0, 0], -(v - K[1, 2]) / K[1, 1], -np.ones_like(u)], -1) @ T[:3, :3].T
    t = (z_top - T[2, 3]) / d[..., 2]
    hit = T[:3, 3] + t[..., None] * d
    import shapely
    inside = shapely.contains_xy(poly, hit[..., 0], hit[..., 1])
    sel = inside & (views["seg"][c] == 2 + i)
    return P[sel], z_top, inside.sum()


def test_backprojected_object_tops_at_known_height(scene, views):
    errs = []
    for c in VIEWS:
        for i in range(scene.n_objects):
            P, z_top, n_inside = _top_face_pixels(scene, views, c, i)
            if n_inside == 0:
                continue
            assert len(P) >= 0.8 * n_inside        # top faces are mostly unoccluded
            errs.append(np.abs(P[:, 2] - z_top))
    e = np.concatenate(errs) * 1e3
    assert len(e) > 200
    print(f"object-top z error: {len(e)} px, median {np.median(e):.2e} mm, max {e.max():.2e} mm")
    assert np.median(e) < 0.5 and e.max() < 3.0


def test_projected_top_centre_hits_object_and_matches_mj_ray(scene, views):
    pos, quat = scene.object_poses()
    hits, ray_err = 0, []
    for i in range(scene.n_objects):
        import shapely.geometry as sg
        verts = posed_vertices(scene.object_assets[i], pos[i], quat[i])
        z_top = verts[:, 2].max()
        top = verts[np.abs(verts[:, 2] - z_top) < 1e-6]
        cen = sg.MultiPoint([tuple(q[:2]) for q in top]).convex_hull.centroid   # inside the top face
        top_c = np.array([cen.x, cen.y, z_top])
        for c in range(N_CAMERAS):
            K, T = views["K"][c], views["T_wc"][c]
            u, v, D = project(top_c, K, T)
            row, col = int(np.floor(v)), int(np.floor(u))
            assert 0 <= row < H and 0 <= col < W
            if views["seg"][c, row, col] == 2 + i:
                hits += 1
            # mj_ray from the camera through that pixel's centre vs the back-projected pixel
            R, p = T[:3, :3].astype(np.float64), T[:3, 3].astype(np.float64)
            uc, vc = col + 0.5, row + 0.5
            ray = R @ np.array([(uc - K[0, 2]) / K[0, 0], -(vc - K[1, 2]) / K[1, 1], -1.0])
            ray /= np.linalg.norm(ray)
            gid = np.zeros(1, np.int32)
            dist = mujoco.mj_ray(scene.model, scene.data, p, ray, np.array([1, 1, 1, 0, 0, 0], np.uint8), 1, -1, gid)
            assert dist > 0
            X = backproject(views["depth"][c], K, T)[row, col]
            ray_err.append(np.linalg.norm(X - (p + dist * ray)))
            assert ray_err[-1] < 2e-3
            assert gid[0] == views["geom"][c, row, col]
    print(f"top-centre projections on the object: {hits}/{2 * N_CAMERAS}; back-projection vs mj_ray: "
          f"max {max(ray_err) * 1e3:.2e} mm")
    assert hits >= 2 * N_CAMERAS - 2          # occlusion by the other object in a low view at most


def test_ground_truth_boxes_contain_object_points(scene, views):
    gt = ground_truth(scene, (-0.32, -0.32, -0.02), 0.01, (64, 64, 16))
    assert gt["obj_pos"].shape == (2, 3) and gt["obj_quat"].shape == (2, 4)
    assert gt["obj_box"].shape == (2, 2, 3) and gt["obj_occ"].shape == (2, 64, 64, 16)
    pos, quat = scene.object_poses()
    np.testing.assert_allclose(gt["obj_pos"], pos, atol=1e-6)
    for c in VIEWS:
        P = backproject(views["depth"][c], views["K"][c], views["T_wc"][c])
        for i in range(2):
            pts = P[views["seg"][c] == 2 + i]
            assert len(pts) > 10
            lo, hi = gt["obj_box"][i]
            assert np.all(pts >= lo - 2e-3) and np.all(pts <= hi + 2e-3)
            # and the box is tight: the points span most of it
            assert np.all(pts.max(0)[:2] - pts.min(0)[:2] > 0.5 * (hi - lo)[:2])
    for i in range(2):
        occ = gt["obj_occ"][i]
        assert occ.sum() > 0
        # occupied voxel centres lie inside the (voxel-dilated) box
        ijk = np.argwhere(occ > 0.5)
        centres = np.array([-0.32, -0.32, -0.02]) + (ijk + 0.5) * 0.01
        lo, hi = gt["obj_box"][i]
        assert np.all(centres >= lo - 0.01) and np.all(centres <= hi + 0.01)


def test_matches_mujoco_renderer(scene, renderer):
    """Our one-scene-update multi-camera path equals mujoco.Renderer camera by camera."""
    cams = [0, 13, 26]
    ours = renderer.render(scene.data, cams)
    with mujoco.Renderer(scene.model, H, W) as ref:
        for k, c in enumerate(cams):
            ref.update_scene(scene.data, camera=c)
            ref.disable_depth_rendering()
            ref.disable_segmentation_rendering()
            rgb = ref.render()
            ref.enable_depth_rendering()
            depth = ref.render()
            ref.disable_depth_rendering()
            ref.enable_segmentation_rendering()
            seg = ref.render()
            assert np.abs(rgb.astype(int) - ours["rgb"][k]).max() <= 2
            d = np.where(depth >= 0.99 * scene.model.vis.map.zfar * scene.model.stat.extent, 0, depth)
            np.testing.assert_allclose(ours["depth"][k], d, rtol=1e-5, atol=1e-6)
            codes = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM),
                             renderer.seg_codes[np.maximum(seg[..., 0], 0)], -1)
            np.testing.assert_array_equal(ours["seg"][k], codes)


def test_arm_visible_and_occludes_for_every_effector():
    for eff in arm_mod.EFFECTORS:
        s = build_scene(SceneConfig(n_objects=1, object_names=("rect1",), effector=eff), np.random.default_rng(2))
        with MultiViewRenderer(s.model, H, W) as r:
            home = r.render(s.data, s.camera_ids)
            assert (home["seg"] == 1).any(axis=(1, 2)).sum() >= 9, eff
            # hover the effector 2 cm above the object's top: it must hide part of the object
            pos, _ = s.object_poses()
            err = s.arm.teleport(s.model, s.data, pos[0] + np.array([0, 0, s.object_assets[0].half_extents[2] + 0.02]))
            assert err < 5e-3, eff
            over = r.render(s.data, s.camera_ids)
        was_obj = home["seg"] == 2
        now_arm = over["seg"] == 1
        covered = was_obj & now_arm
        assert covered.sum() > 20, eff
        # the arm is in front: smaller depth than the object was
        assert np.all(over["depth"][covered] < home["depth"][covered]), eff


def test_determinism_byte_identical_images():
    cfg = SceneConfig(n_objects=2, camera_ids=(0, 13, 26))
    imgs = []
    for seed in (4, 4, 5):
        s = build_scene(cfg, np.random.default_rng(seed))
        with MultiViewRenderer(s.model, H, W) as r:
            imgs.append(r.render(s.data, s.camera_ids))
    for k in ("rgb", "depth", "seg"):
        assert imgs[0][k].tobytes() == imgs[1][k].tobytes()
    assert imgs[0]["rgb"].tobytes() != imgs[2]["rgb"].tobytes()


def test_render_options_and_bad_input(scene, renderer, views):
    out = renderer.render(scene.data, [5], rgb=False, seg=False)
    assert set(out) == {"depth", "K", "T_wc"}
    np.testing.assert_array_equal(out["depth"][0], views["depth"][5])
    # one-pass RGB-D (depth read with the colour pass) equals the two-pass result
    out = renderer.render(scene.data, [0, 9, 26], seg=False)
    assert set(out) == {"rgb", "depth", "K", "T_wc"}
    np.testing.assert_array_equal(out["rgb"], views["rgb"][[0, 9, 26]])
    np.testing.assert_allclose(out["depth"], views["depth"][[0, 9, 26]], rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="27"):
        renderer.render(scene.data, [0, 27])
    with pytest.raises(ValueError, match="-3"):
        renderer.render(scene.data, [-3])
    with pytest.raises(ValueError, match="cam_ids"):
        renderer.render(scene.data, [])
    with pytest.raises(ValueError, match="height=0"):
        MultiViewRenderer(scene.model, 0, 128)
    with pytest.raises(ValueError, match="-2"):
        MultiViewRenderer(scene.model, 64, -2)
    with pytest.raises(ValueError, match="4000"):
        MultiViewRenderer(scene.model, 4000, 128)
    with pytest.raises(ValueError, match="99"):
        camera_intrinsics(scene.model, 99, 64, 64)
    with pytest.raises(ValueError, match="voxel_size"):
        ground_truth(scene, (0, 0, 0), 0.0, (4, 4, 4))
    r = MultiViewRenderer(scene.model, 32, 32)
    r.close()
    with pytest.raises(RuntimeError, match="close"):
        r.render(scene.data, [0])


def test_gl_backend_choice():
    """envs.gl respects an explicit MUJOCO_GL, and otherwise picks one (egl where EGL loads)."""
    import os
    import subprocess
    import sys
    code = "import os, envs.gl; print(os.environ['MUJOCO_GL'], os.environ.get('PYOPENGL_PLATFORM'))"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    from envs.gl import detect_backend
    b = detect_backend()
    assert out.stdout.split() == [b, b]
    env["MUJOCO_GL"] = "osmesa"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["osmesa", "osmesa"]
