"""Hypothesis property tests for gphys_jax.geometry (random poses, grids, centres). Shapes are fixed
per test so jit compiles once; hypothesis varies the values."""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

import gphys_jax.geometry as g
from test_geometry_helpers import look_at
from tests.strategies import derandomized, floats, unit_quats, vec3

SETTINGS = derandomized(30)


@st.composite
def grids(draw):
    lo = np.array(draw(vec3(-1.0, 1.0)))
    ext = np.array(draw(vec3(0.05, 2.0)))
    shape = draw(st.tuples(*[st.integers(1, 80)] * 3))
    return g.GridSpec(tuple(lo), tuple(lo + ext), shape)


@SETTINGS
@given(grids(), st.lists(vec3(-3.0, 3.0), min_size=1, max_size=8))
def test_world_voxel_world(grid, pts):
    p = np.array(pts, np.float32)
    back = g.voxel_to_world(grid, g.world_to_voxel(grid, p))
    np.testing.assert_allclose(back, p, atol=2e-5 * (1 + max(grid.shape)))
    # voxel centres are integer voxel coordinates
    idx = np.array([s - 1 for s in grid.shape], np.float32)
    np.testing.assert_allclose(g.world_to_voxel(grid, g.voxel_to_world(grid, idx)), idx, atol=1e-3)
    last = np.array(grid.lo) + (idx + 0.5) * np.array(grid.voxel_size)  # ARCHITECTURE.md formula
    np.testing.assert_allclose(g.voxel_to_world(grid, idx), last, atol=1e-5)


@SETTINGS
@given(unit_quats())
def test_quat_matrix_quat(q):
    R = np.asarray(g.quat_to_mat(q))
    np.testing.assert_allclose(R, Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(), atol=1e-5)
    q2 = np.asarray(g.mat_to_quat(R))
    assert q2[0] >= 0
    np.testing.assert_allclose(abs(np.dot(q, q2)), 1.0, atol=1e-5)
    if abs(q[0]) > 1e-3:  # w == 0 has two canonical representatives
        np.testing.assert_allclose(g.quat_canonical(q), q2, atol=5e-4)


@SETTINGS
@given(unit_quats(), unit_quats(), vec3(-0.3, 0.3), vec3(-0.1, 0.1))
def test_compose_motion_then_inverse(q, dq, p, dp):
    p1, q1 = g.compose_motion(np.array(p), q, np.array(dp), dq)
    np.testing.assert_allclose(g.quat_relative(q, q1) * np.sign(np.dot(g.quat_relative(q, q1), dq)), dq, atol=1e-5)
    p0, q0 = g.inverse_motion(p1, q1, np.array(dp), dq)
    np.testing.assert_allclose(p0, p, atol=1e-6)
    assert float(g.quat_angle_deg(q0, q)) < 0.05


@SETTINGS
@given(vec3(-1.0, 1.0), vec3(-0.15, 0.15), st.lists(vec3(-0.2, 0.2), min_size=4, max_size=4))
def test_camera_round_trip_random_pose(eye_dir, target, pts):
    e = np.array(eye_dir)
    if np.linalg.norm(e[:2]) < 0.2:
        e[:2] = [0.5, 0.3]
    eye = np.array(target) + 1.0 * e / np.linalg.norm(e)
    T = look_at(eye, target).astype(np.float32)
    K = g.intrinsics_from_fovy(64, 80, 45.0)
    p = np.array(pts, np.float32)
    uv, z = g.project(K, T, p)
    assert np.all(np.asarray(z) > 0.3)
    np.testing.assert_allclose(g.backproject(K, T, uv, z), p, atol=2e-5)
    uvc, _ = g.project(K, T, np.array(target, np.float32))
    np.testing.assert_allclose(uvc, [40, 32], atol=1e-3)


GRID = g.GridSpec(lo=(-0.16, -0.16, -0.02), hi=(0.16, 0.16, 0.14), shape=(32, 32, 16))
_crop = jax.jit(lambda s, c: g.crop(s, GRID, c))
_paste = jax.jit(lambda o, c: g.paste(o, GRID, c))


@SETTINGS
@given(vec3(-0.12, 0.12), st.lists(floats(-2.0, 2.0), min_size=4, max_size=4))
def test_crop_then_draw_reproduces_linear_field(center, coef):
    """Trilinear interpolation is exact on linear fields, so CROP -> DRAW is the identity in the interior."""
    A = np.array(coef[:3], np.float32)
    vidx = np.asarray(GRID.voxel_centres())
    scene = (vidx @ A + coef[3])[..., None].astype(np.float32)
    cw = np.array(center, np.float32)
    obj = _crop(scene, cw)
    back = np.asarray(_paste(obj, cw))
    start = np.asarray(g.world_to_voxel(GRID, cw)) - 7.5
    cc = vidx - start
    sel = (np.all((cc >= 1) & (cc <= 14), -1)
           & np.all((vidx >= 1) & (vidx <= np.array(GRID.shape) - 2), -1) & np.all(cc + start - start >= 0, -1))
    # crop corners of interior voxels must themselves lie inside the scene
    sel &= np.all((np.floor(cc) + start >= 0) & (np.floor(cc) + 1 + start <= np.array(GRID.shape) - 1), -1)
    np.testing.assert_allclose(back[sel], scene[sel], atol=2e-4 * (1 + np.abs(A).sum()))
    outside = np.any((cc < -1) | (cc > 16), -1)
    assert np.all(back[outside] == 0)


_tg = jax.jit(g.transform_grid)


@SETTINGS
@given(unit_quats(), vec3(-2.0, 2.0), st.lists(floats(-1.0, 1.0), min_size=3, max_size=3))
def test_transform_grid_moves_linear_field(q, t, coef):
    """output(x) = input(R^T (x - c - t) + c), checked on a linear field at voxels whose source is inside."""
    A = np.array(coef, np.float32)
    n = 10
    x = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).astype(np.float32)
    vol = (x @ A)[..., None]
    out = np.asarray(_tg(vol, q, np.array(t, np.float32)))
    c = (n - 1) / 2.0
    R = Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()
    src = (x - c - np.array(t)) @ R + c
    ok = np.all((src >= 0) & (src <= n - 1), -1)
    np.testing.assert_allclose(out[ok, 0], src[ok] @ A, atol=1e-3)
    assert np.all(out[np.any((src < -1) | (src > n), -1)] == 0)


@SETTINGS
@given(st.lists(st.tuples(vec3(0.0, 1.0), vec3(0.01, 0.5)), min_size=2, max_size=2))
def test_box_iou_properties(bs):
    a, b = [np.stack([np.array(lo), np.array(lo) + np.array(sz)]).astype(np.float32) for lo, sz in bs]
    iou = float(g.box_iou_3d(a, b))
    assert 0.0 <= iou <= 1.0 + 1e-6
    assert abs(iou - float(g.box_iou_3d(b, a))) < 1e-6
    assert abs(float(g.box_iou_3d(a, a)) - 1.0) < 1e-5
