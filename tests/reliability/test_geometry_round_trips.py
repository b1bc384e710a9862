"""Property tests (hypothesis) on the geometry core: what tests/gphys_jax/test_geometry_properties.py
does not already cover.

Covered there: random grids world -> voxel -> world, q -> matrix -> q, compose/inverse motion, camera
round trip with random poses (one fixed K), CROP -> DRAW and transform_grid on linear fields, IoU.
Added here: random intrinsics (size, fov) with random poses, pixel-centre/depth consistency and
intrinsics rescaling; transform_grid followed by its inverse on smooth (non-linear) fields and
rotation composition; greedy 3D NMS invariants (suppression, order, padding, permutation, thresholds).
"""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, strategies as st
from scipy.spatial.transform import Rotation

import gphys_jax.geometry as g
from tests.strategies import derandomized, floats, unit_quats, vec3

SETTINGS = derandomized(25)


@st.composite
def cameras(draw):
    """(K, T_wc, H, W): random image size and vertical fov, random orientation, any position."""
    H, W = draw(st.integers(8, 256)), draw(st.integers(8, 256))
    fovy = draw(floats(20.0, 100.0))
    K = np.asarray(g.intrinsics_from_fovy(H, W, fovy), np.float64)
    R = Rotation.from_quat(draw(unit_quats())[[1, 2, 3, 0]].astype(float)).as_matrix()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, draw(vec3(-2.0, 2.0))
    return K.astype(np.float32), T.astype(np.float32), H, W


# fixed array shapes (image sizes only enter through K's values), so each compiles once
_rt = jax.jit(lambda K, T, uv, d: g.project(K, T, g.backproject(K, T, uv, d)) + (g.backproject(K, T, uv, d),))
FH, FW = 12, 16


@jax.jit
def _dp(K, T, Kf, depth):
    pts = g.depth_to_points(jnp.full((FH, FW), depth, jnp.float32), Kf, T)
    return g.project(Kf, T, pts) + g.project(K, T, pts)


@SETTINGS
@given(cameras(), st.lists(st.tuples(floats(0.0, 1.0), floats(0.0, 1.0), floats(0.2, 3.0)), min_size=5, max_size=5))
def test_random_camera_pixels_round_trip(cam, pix):
    K, T, H, W = cam
    p = np.array(pix, np.float32)
    uv = p[:, :2] * np.array([W, H], np.float32)
    d = p[:, 2]
    uv2, z, X = _rt(K, T, uv, d)
    np.testing.assert_allclose(z, d, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(uv2, uv, atol=2e-3 * (1 + max(H, W) / 64))
    # the camera centre is T_wc's translation; points lie at planar depth d along the view axis -z
    ray = np.asarray(X) - T[:3, 3]
    axis = -T[:3, 2]
    np.testing.assert_allclose(ray @ axis, d, rtol=1e-4, atol=1e-4)


@SETTINGS
@given(cameras(), floats(0.3, 2.0))
def test_depth_image_pixel_centres_and_rescaled_intrinsics(cam, depth):
    K, T, H, W = cam
    Kf = g.scale_intrinsics(K, (H, W), (FH, FW))   # a feature map of FH x FW over the H x W image
    uv, z, uvF, _ = _dp(K, T, Kf, depth)
    np.testing.assert_allclose(uv, g.pixel_grid(FH, FW), atol=2e-3)
    np.testing.assert_allclose(z, depth, rtol=1e-5)
    # the same world points seen with the full-resolution K land at scaled pixel coordinates
    np.testing.assert_allclose(uvF, np.asarray(uv) * np.array([W / FW, H / FH]), atol=5e-3 * (1 + max(H, W) / 64))


_tg = jax.jit(g.transform_grid)
N = 16
_x = np.stack(np.meshgrid(*[np.arange(N)] * 3, indexing="ij"), -1).astype(np.float64)
_c = (N - 1) / 2.0


def _smooth(coef):
    """A smooth, non-linear field: a sum of low-frequency sines (period >= 4 N voxels / 2pi)."""
    a = np.array(coef).reshape(3, 4)
    f = sum(a[i, 0] * np.sin(a[i, 1] * _x[..., 0] / N + a[i, 2] * _x[..., 1] / N + a[i, 3] * _x[..., 2] / N + i)
            for i in range(3))
    return f[..., None].astype(np.float32)


@SETTINGS
@given(unit_quats(), vec3(-2.0, 2.0), st.lists(floats(-1.5, 1.5), min_size=12, max_size=12))
def test_transform_grid_then_inverse_recovers_smooth_field(q, t, coef):
    vol = _smooth(coef)
    t = np.array(t, np.float32)
    R = Rotation.from_quat(q[[1, 2, 3, 0]].astype(float)).as_matrix()
    out = _tg(vol, q, t)
    q_inv = np.asarray(g.quat_conj(q))
    t_inv = (-(R.T @ t)).astype(np.float32)
    back = np.asarray(_tg(out, q_inv, t_inv))
    # voxels whose intermediate sample point and final source are well inside the grid
    mid = (_x - _c) @ R.T + t + _c            # where `back` samples `out`
    inside = lambda p, m: np.all((p >= m) & (p <= N - 1 - m), -1)  # noqa: E731
    # mid's 8 corners are grid voxels, and their sources (within sqrt(3) of x) lie inside `vol`
    ok = inside(mid, 0.0) & inside(_x, 2.0)
    if ok.sum() < 10:
        return
    err = np.abs(back[ok] - vol[ok]).max()
    scale = np.abs(np.array(coef).reshape(3, 4)[:, 0]).sum() + 1e-6
    assert err < 0.02 * scale, err


@SETTINGS
@given(unit_quats(), unit_quats(), st.lists(floats(-1.0, 1.0), min_size=3, max_size=3))
def test_transform_grid_composes_rotations(q1, q2, coef):
    """Rotating by q1 then q2 (about the centre) equals rotating by q2 * q1, on linear fields (exact)."""
    vol = (_x @ np.array(coef))[..., None].astype(np.float32)
    z = np.zeros(3, np.float32)
    two = np.asarray(_tg(_tg(vol, q1, z), q2, z))
    one = np.asarray(_tg(vol, np.asarray(g.quat_mul(q2, q1)), z))
    R1 = Rotation.from_quat(q1[[1, 2, 3, 0]].astype(float)).as_matrix()
    R2 = Rotation.from_quat(q2[[1, 2, 3, 0]].astype(float)).as_matrix()
    s1 = (_x - _c) @ R2 + _c                  # where the second pass samples the first output
    inb = lambda p: np.all((p >= 0) & (p <= N - 1), -1)  # noqa: E731
    ok = inb(s1)
    base = np.floor(s1)
    for off in np.stack(np.meshgrid(*[[0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3):
        k = np.minimum(base + off, N - 1)     # a corner the interpolation reads; its own source:
        ok &= inb((k - _c) @ R1 + _c)
    np.testing.assert_allclose(two[ok], one[ok], atol=2e-3 * (1 + np.abs(coef).sum() * N))


NB = 12


@st.composite
def box_sets(draw):
    lo = np.array(draw(st.lists(vec3(0.0, 1.0), min_size=NB, max_size=NB)))
    sz = np.array(draw(st.lists(vec3(0.05, 0.6), min_size=NB, max_size=NB)))
    perm = np.array(draw(st.permutations(list(range(NB)))))
    scores = (perm + np.array(draw(st.lists(floats(0.0, 0.5), min_size=NB, max_size=NB)))).astype(np.float32)
    scores[np.abs(scores) < np.finfo(np.float32).tiny] = 0.0   # float32 subnormals (see `floats`)
    return np.stack([lo, lo + sz], 1).astype(np.float32), scores


_iou_mat = jax.jit(g.box_iou_matrix)


@SETTINGS
@given(box_sets(), floats(0.05, 0.9), st.sampled_from([3, NB, NB + 2]), floats(-1.0, NB / 2.0))
def test_nms_invariants(bs, thr, max_out, score_thr):
    boxes, scores = bs
    idx, valid = (np.asarray(x) for x in g.nms_3d(boxes, scores, thr, max_out, score_thr))
    assert idx.shape == valid.shape == (max_out,)
    k = int(valid.sum())
    assert np.all(valid[:k]) and not np.any(valid[k:]) and np.all(idx[k:] == 0)   # valid prefix, zero padding
    kept = idx[:k]
    assert len(set(kept.tolist())) == k and np.all(np.diff(scores[kept]) < 0)      # unique, descending score
    assert np.all(scores[kept] > score_thr)
    iou = np.asarray(_iou_mat(boxes, boxes))
    for a in range(k):                                                             # no two kept overlap > thr
        for b in range(a + 1, k):
            assert iou[kept[a], kept[b]] <= thr + 1e-6
    # greedy is complete: an eligible box is dropped only if a higher-scoring kept box suppresses it
    # (or the output is full and every kept box outscores it)
    full = k == max_out
    for j in range(NB):
        if j in kept or scores[j] <= score_thr:
            continue
        sup = [i for i in kept if scores[i] > scores[j] and iou[i, j] > thr - 1e-6]
        assert sup or (full and np.all(scores[kept] > scores[j])), j
    # relabelling the boxes relabels the result
    perm = np.random.default_rng(int(scores.sum() * 1000) % 2**32).permutation(NB)
    idx2, valid2 = (np.asarray(x) for x in g.nms_3d(boxes[perm], scores[perm], thr, max_out, score_thr))
    assert int(valid2.sum()) == k and np.array_equal(perm[idx2[:k]], kept)


def test_nms_never_keeps_nan_scores():
    rng = np.random.default_rng(0)
    lo = rng.uniform(0, 1, (NB, 3))
    boxes = np.stack([lo, lo + 0.1], 1).astype(np.float32)
    scores = rng.uniform(0, 1, NB).astype(np.float32)
    scores[[1, 5]] = np.nan
    idx, valid = (np.asarray(x) for x in g.nms_3d(boxes, scores, 0.5, NB))
    kept = set(idx[valid].tolist())
    assert not kept & {1, 5} and len(kept) == NB - 2
