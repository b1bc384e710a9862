"""Geometry tests against independent references: SciPy, explicit NumPy loops, closed forms."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

import gphys_jax.geometry as g
from benchmarks import flops
from test_geometry_helpers import (intrinsics, look_at, np_bilinear_clamped, np_project, np_trilinear_point,
                                   py_greedy_nms)


def wxyz(xyzw):
    return np.asarray(xyzw)[..., [3, 0, 1, 2]]


def xyzw(wxyz_):
    return np.asarray(wxyz_)[..., [1, 2, 3, 0]]


def rand_quats(rng, n):
    return wxyz(Rotation.random(n, random_state=rng).as_quat())


# ----------------------------------------------------------------------------- quaternions
def test_quaternions_match_scipy():
    rng = np.random.default_rng(0)
    a, b = rand_quats(rng, 50), rand_quats(rng, 50)
    v = rng.normal(size=(50, 3))
    ra, rb = Rotation.from_quat(xyzw(a)), Rotation.from_quat(xyzw(b))
    tol = dict(atol=2e-5)
    np.testing.assert_allclose(g.quat_rotate(a, v), ra.apply(v), **tol)
    np.testing.assert_allclose(g.quat_to_mat(a), ra.as_matrix(), **tol)
    # a * b applies b first, then a
    ab = np.asarray(g.quat_mul(a, b))
    np.testing.assert_allclose(Rotation.from_quat(xyzw(ab)).as_matrix(), (ra * rb).as_matrix(), **tol)
    np.testing.assert_allclose(g.quat_rotate(g.quat_conj(a), v), ra.inv().apply(v), **tol)
    q = np.asarray(g.mat_to_quat(ra.as_matrix()))
    ref = wxyz(ra.as_quat(canonical=True))
    np.testing.assert_allclose(np.abs(np.sum(q * ref, -1)), 1.0, atol=1e-5)
    assert (q[:, 0] >= 0).all()
    axis = rng.normal(size=(50, 3))
    ang = rng.uniform(-np.pi, np.pi, 50)
    rv = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * ang[:, None]
    np.testing.assert_allclose(g.quat_to_mat(g.quat_from_axis_angle(axis, ang)),
                               Rotation.from_rotvec(rv).as_matrix(), **tol)
    np.testing.assert_allclose(g.quat_to_mat(g.quat_from_yaw(ang)),
                               Rotation.from_euler("z", ang[:, None]).as_matrix(), **tol)
    rel = np.asarray(g.quat_relative(a, b))  # q1 * conj(q0)
    np.testing.assert_allclose(Rotation.from_quat(xyzw(rel)).as_matrix(), (rb * ra.inv()).as_matrix(), **tol)
    ang_ref = np.degrees((rb * ra.inv()).magnitude())
    np.testing.assert_allclose(g.quat_angle_deg(a, b), ang_ref, atol=5e-3)
    np.testing.assert_allclose(g.quat_angle_deg(a, -b), ang_ref, atol=5e-3)  # sign-invariant
    assert np.all(np.isfinite(jax.grad(lambda q: g.quat_angle_deg(q, a[0]))(jnp.asarray(a[0]))))
    c = np.asarray(g.quat_canonical(-a))
    assert (c[:, 0] >= 0).all() and np.allclose(np.abs(np.sum(c * a, -1)), 1, atol=1e-6)
    np.testing.assert_allclose(g.quat_normalize(3.0 * a), a, atol=1e-6)


def test_compose_motion_matches_architecture_contract():
    rng = np.random.default_rng(1)
    q0, q1 = rand_quats(rng, 10), rand_quats(rng, 10)
    p0, p1 = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    dq = g.quat_canonical(g.quat_relative(q0, q1))
    p, q = g.compose_motion(p0, q0, p1 - p0, dq)
    np.testing.assert_allclose(p, p1, atol=1e-6)
    np.testing.assert_allclose(g.quat_angle_deg(q, q1), 0.0, atol=0.05)
    pb, qb = g.inverse_motion(p, q, p1 - p0, dq)
    np.testing.assert_allclose(pb, p0, atol=1e-6)
    np.testing.assert_allclose(g.quat_angle_deg(qb, q0), 0.0, atol=0.05)


def test_checked_mode_raises_one_line_errors():
    good = np.array([1.0, 0, 0, 0])
    g.check_quat(good)
    for bad, word in ((np.array([1.0, 1.0, 0, 0]), "norm"), (np.array([np.nan, 0, 0, 1.0]), "non-finite")):
        with pytest.raises(ValueError, match=word) as e:
            g.check_quat(bad)
        assert "\n" not in str(e.value)
        with g.checked_quats(), pytest.raises(ValueError, match=word):
            g.quat_mul(good, bad)
        with g.checked_quats(), pytest.raises(ValueError, match=word):
            g.transform_grid(jnp.zeros((4, 4, 4, 1)), bad, jnp.zeros(3))
    g.quat_mul(good, np.array([1.0, 1.0, 0, 0]))  # unchecked outside the context
    with g.checked_quats():  # traced values are not checked (and do not raise)
        jax.jit(g.quat_mul)(good, np.array([2.0, 0, 0, 0]))


# ----------------------------------------------------------------------------- trilinear
def test_trilinear_matches_scipy_grid_constant():
    rng = np.random.default_rng(2)
    vol = rng.normal(size=(5, 6, 4, 3)).astype(np.float32)
    pts = rng.uniform([-1.5, -1.5, -1.5], [6.5, 7.5, 5.5], size=(400, 3)).astype(np.float32)
    pts[:20] = np.round(pts[:20])  # exact voxel centres and integer boundaries
    out = np.asarray(g.trilinear(vol, pts.reshape(20, 20, 3))).reshape(400, 3)
    for c in range(3):
        ref = map_coordinates(vol[..., c].astype(np.float64), pts.T.astype(np.float64), order=1,
                              mode="grid-constant", cval=0.0)
        np.testing.assert_allclose(out[:, c], ref, atol=1e-5)
    # inside [0, n-1] SciPy's 'constant' mode agrees too
    inside = np.all((pts >= 0) & (pts <= np.array(vol.shape[:3]) - 1), axis=1)
    ref = map_coordinates(vol[..., 0], pts[inside].T, order=1, mode="constant", cval=0.0)
    np.testing.assert_allclose(out[inside, 0], ref, atol=1e-5)
    assert np.all(np.asarray(g.trilinear(vol, jnp.array([[np.nan, 0, 0], [1e9, 0, 0]]))) == 0)


def test_trilinear_bf16_close_to_f32():
    rng = np.random.default_rng(3)
    vol = rng.normal(size=(6, 6, 6, 4)).astype(np.float32)
    pts = rng.uniform(-1, 6, size=(100, 3)).astype(np.float32)
    out = g.trilinear(jnp.asarray(vol, jnp.bfloat16), pts)
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out, np.float32), g.trilinear(vol, pts), atol=5e-2)



def _lattice(origin, step, shape):
    o, st = np.asarray(origin, np.float64), np.broadcast_to(np.asarray(step, np.float64), (3,))
    return np.stack(np.meshgrid(*[o[a] + st[a] * np.arange(shape[a]) for a in range(3)], indexing="ij"), -1)


@pytest.mark.parametrize("origin, step, shape", [
    ((-1.3, 0.2, -0.7), 1.5, (4, 5, 6)),              # a crop's scale, over the lower edges
    ((2.1, 3.3, 1.4), (0.7, 1.2, 0.5), (3, 3, 3)),     # a different spacing per axis
    ((3.6, 4.9, 2.8), 0.9, (3, 2, 4)),                 # over the upper edges
    ((1.0, 2.0, 0.0), 1.0, (2, 3, 2)),                 # exactly on voxel centres
    ((40.0, -30.0, 0.0), 1.5, (2, 2, 2)),              # far outside: zero
])
def test_trilinear_lattice_matches_scipy_and_trilinear(origin, step, shape):
    """`trilinear_lattice` is trilinear sampling (zero outside) at the lattice's points: scipy's
    map_coordinates in 'grid-constant' mode per channel, and `trilinear` at the same points."""
    rng = np.random.default_rng(5)
    vol = rng.normal(size=(6, 7, 5, 3)).astype(np.float32)
    pts = _lattice(origin, step, shape)
    out = np.asarray(g.trilinear_lattice(vol, np.asarray(origin, np.float32), step, shape))
    assert out.shape == shape + (3,)
    for c in range(3):
        ref = map_coordinates(vol[..., c].astype(np.float64), pts.reshape(-1, 3).T, order=1, mode="grid-constant", cval=0.0)
        np.testing.assert_allclose(out[..., c].reshape(-1), ref, atol=1e-5)
    np.testing.assert_allclose(out, g.trilinear(vol, pts.astype(np.float32)), atol=1e-5)
    assert np.all(np.asarray(g.trilinear_lattice(vol, np.array([np.nan, 0, 0], np.float32), step, shape)) == 0)


def test_trilinear_lattice_gradients_and_bf16():
    """Its gradient in the volume equals `trilinear`'s at the same points; a bf16 volume gives a bf16
    result close to f32's, with the same f32-accumulated gradient rule as `trilinear` (`_rows`)."""
    rng = np.random.default_rng(6)
    vol = rng.normal(size=(6, 6, 5, 4)).astype(np.float32)
    w = rng.normal(size=(4, 5, 3, 4)).astype(np.float32)
    origin, step, shape = np.array([-0.8, 0.3, -1.1], np.float32), 1.5, (4, 5, 3)
    pts = jnp.asarray(_lattice(origin, step, shape), jnp.float32)
    ga = jax.grad(lambda v: jnp.sum(w * g.trilinear_lattice(v, origin, step, shape)))(vol)
    gb = jax.grad(lambda v: jnp.sum(w * g.trilinear(v, pts)))(vol)
    np.testing.assert_allclose(ga, gb, atol=1e-5)
    check_grads(lambda v: g.trilinear_lattice(v, origin, step, shape), (vol,), order=1, modes=("rev",), atol=1e-2)
    vb = jnp.asarray(vol, jnp.bfloat16)
    out = g.trilinear_lattice(vb, origin, step, shape)
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out, np.float32), g.trilinear(vb, pts).astype(jnp.float32), atol=3e-2)
    gbf = jax.grad(lambda v: jnp.sum(w * g.trilinear_lattice(v, origin, step, shape).astype(jnp.float32)))(vb)
    gbt = jax.grad(lambda v: jnp.sum(w * g.trilinear(v, pts).astype(jnp.float32)))(vb)
    assert gbf.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(gbf, np.float32), np.asarray(gbt, np.float32), atol=3e-2)


@pytest.mark.parametrize("which", ["trilinear", "bilinear_image"])
def test_bf16_sampling_gradient_accumulates_in_f32(which):
    """A bf16 table's gradient comes from float32 scatter-adds (16-bit atomics are a GPU slow path)
    and equals the float32 gradient (of the bf16-rounded table) rounded to bf16: each table entry
    sums many weighted contributions, which in bf16 would lose low bits at every add."""
    rng = np.random.default_rng(4)
    if which == "trilinear":
        table = rng.normal(size=(5, 5, 5, 3)).astype(np.float32)
        pts = rng.uniform(-0.5, 4.5, size=(2000, 3)).astype(np.float32)      # ~16 samples per voxel
    else:
        table = rng.normal(size=(6, 8, 3)).astype(np.float32)
        pts = rng.uniform(0, 1, size=(2000, 2)).astype(np.float32) * np.array([8, 6], np.float32)
    fn = getattr(g, which)
    cot = rng.normal(size=(2000, 3)).astype(np.float32)
    loss = lambda t: jnp.sum(fn(t, pts).astype(jnp.float32) * cot)       # noqa: E731
    tb = jnp.asarray(table, jnp.bfloat16)
    dtypes = [e.invars[0].aval.dtype for e, _ in flops.equations(jax.make_jaxpr(jax.grad(loss))(tb))
              if e.primitive.name == "scatter-add"]
    assert dtypes and all(d == jnp.float32 for d in dtypes), dtypes
    gb = jax.grad(loss)(tb)
    assert gb.dtype == jnp.bfloat16
    # reference: float32 throughout, from the same bf16-rounded table and cotangent (the bf16 output's
    # cotangent is bf16), so the only difference left is the final rounding of each entry to bf16
    cot_b = np.asarray(jnp.asarray(cot, jnp.bfloat16), np.float32)
    ref = np.asarray(jax.grad(lambda t: jnp.sum(fn(t, pts) * cot_b))(jnp.asarray(tb, jnp.float32)))
    np.testing.assert_allclose(np.asarray(gb, np.float32), ref, rtol=2 ** -8, atol=1e-6 * np.abs(ref).max())


@pytest.mark.parametrize("which", ["trilinear", "bilinear_image"])
def test_bf16_sampling_gathers_bf16_rows(which):
    """A bf16 table is gathered at bf16 (half the bytes of widening the table first) and the rows are
    widened after the gather: the gathers' operands are bf16, and the f32 result of the sampling's sums
    equals that of sampling the widened table exactly (widening commutes with gathering)."""
    rng = np.random.default_rng(5)
    if which == "trilinear":
        table = rng.normal(size=(5, 5, 5, 3)).astype(np.float32)
        pts = rng.uniform(-0.5, 4.5, size=(300, 3)).astype(np.float32)
    else:
        table = rng.normal(size=(6, 8, 3)).astype(np.float32)
        pts = rng.uniform(0, 1, size=(300, 2)).astype(np.float32) * np.array([8, 6], np.float32)
    fn = getattr(g, which)
    tb = jnp.asarray(table, jnp.bfloat16)
    eqs = [e for e, _ in flops.equations(jax.make_jaxpr(lambda t: fn(t, pts))(tb))]
    gathers = [e.invars[0].aval.dtype for e in eqs if e.primitive.name == "gather"]
    assert gathers and all(d == jnp.bfloat16 for d in gathers), gathers
    # no float32 copy of the table: nothing converts a table-shaped array to float32
    n = int(np.prod(table.shape))
    widened = [e for e in eqs if e.primitive.name == "convert_element_type"
               and e.outvars[0].aval.dtype == jnp.float32 and e.outvars[0].aval.size == n]
    assert not widened
    # the sums in float32 are the same: compare the widened-table path through the f32 function
    wide = jnp.asarray(tb, jnp.float32)
    ref = np.asarray(jnp.asarray(fn(wide, pts), jnp.bfloat16), np.float32)
    np.testing.assert_array_equal(np.asarray(fn(tb, pts), np.float32), ref)


# ----------------------------------------------------------------------------- cameras
def test_project_closed_form_and_round_trip():
    K = intrinsics(48, 64, 45.0)
    f = K[0, 0]
    T = np.eye(4)  # camera at origin looking along world -z
    uv, z = g.project(K, T, np.array([0.1, 0.2, -2.0]))
    np.testing.assert_allclose(uv, [32 + f * 0.05, 24 - f * 0.1], rtol=1e-6)
    np.testing.assert_allclose(z, 2.0, rtol=1e-6)
    _, zb = g.project(K, T, np.array([0.0, 0.0, 1.0]))
    assert zb < 0  # behind
    # the look-at target projects to the principal point
    T = look_at([0.7, -0.4, 0.6], [0.0, 0.05, 0.1])
    uv, z = g.project(K, T, np.array([0.0, 0.05, 0.1]))
    np.testing.assert_allclose(uv, [32, 24], atol=1e-4)
    np.testing.assert_allclose(z, np.linalg.norm([0.7, -0.45, 0.5]), rtol=1e-5)
    rng = np.random.default_rng(4)
    pts = rng.uniform(-0.3, 0.3, size=(100, 3))
    uv, z = g.project(K, T, pts)
    np.testing.assert_allclose(g.backproject(K, T, uv, z), pts, atol=1e-5)
    ref = np.array([np_project(K, T, p) for p in pts])
    np.testing.assert_allclose(uv, ref[:, :2], rtol=1e-5, atol=1e-3)


def test_depth_to_points_and_pixel_grid():
    K = intrinsics(4, 6, 60.0)
    T = look_at([0.0, -1.0, 0.5], [0, 0, 0.1])
    depth = np.random.default_rng(5).uniform(0.5, 1.5, size=(4, 6)).astype(np.float32)
    pg = np.asarray(g.pixel_grid(4, 6))
    assert pg.shape == (4, 6, 2) and tuple(pg[2, 5]) == (5.5, 2.5)
    pts = np.asarray(g.depth_to_points(depth, K, T))
    for i in range(4):
        for j in range(6):
            D = depth[i, j]
            xc = np.array([(j + 0.5 - K[0, 2]) / K[0, 0] * D, -(i + 0.5 - K[1, 2]) / K[1, 1] * D, -D, 1])
            np.testing.assert_allclose(pts[i, j], (T @ xc)[:3], atol=1e-5)


# ----------------------------------------------------------------------------- unprojection
TINY = g.GridSpec(lo=(-0.2, -0.15, 0.0), hi=(0.2, 0.15, 0.1), shape=(4, 3, 2))


def tiny_views():
    K = np.stack([intrinsics(6, 5, 50.0)] * 2)
    T = np.stack([look_at([0.6, 0.2, 0.4], [0, 0, 0.05]), look_at([-0.1, -0.5, 0.6], [0.25, 0.1, 0])])
    return K.astype(np.float32), T.astype(np.float32)


def test_unproject_matches_numpy_loop():
    rng = np.random.default_rng(6)
    K, T = tiny_views()
    feats = rng.normal(size=(2, 6, 5, 3)).astype(np.float32)
    out = np.asarray(g.unproject(feats, K, T, TINY))
    centres = np.asarray(TINY.centres())
    ref = np.zeros((2, 4, 3, 2, 3))
    for v in range(2):
        for idx in np.ndindex(4, 3, 2):
            u, vv, z = np_project(K[v], T[v], centres[idx])
            if z > 0:
                ref[(v,) + idx] = np_bilinear_clamped(feats[v], u, vv)
    assert np.abs(ref).sum() > 0 and (ref == 0).any()  # some voxels in view, some out
    np.testing.assert_allclose(out, ref, atol=1e-4)
    # half-resolution features of a stride-2 'SAME' conv (feature pixel i centred on image pixel 2i + 1),
    # with K for the full 12x10 image: masked by the image's rectangle, sampled at ((u - 0.5) / 2, (v - 0.5) / 2)
    Kf = K.copy()
    Kf[:, :2] *= 2.0
    Kf[:, 0, 2] += 1.0
    Kf[:, 1, 2] -= 0.5
    out2 = np.asarray(g.unproject(feats, Kf, T, TINY, image_hw=(12, 10)))
    ref2 = np.zeros_like(ref)
    for v in range(2):
        for idx in np.ndindex(4, 3, 2):
            u, vv, z = np_project(Kf[v], T[v], centres[idx])
            if z > 0 and 0 <= u <= 10 and 0 <= vv <= 12:
                ref2[(v,) + idx] = np_bilinear_clamped(feats[v], np.clip((u - 0.5) / 2, 0, 5),
                                                       np.clip((vv - 0.5) / 2, 0, 6))
    assert np.abs(ref2).sum() > 0 and (ref2 == 0).any() and not np.allclose(ref2, ref, atol=1e-2)
    np.testing.assert_allclose(out2, ref2, atol=1e-4)
    # a camera looking away from the grid sees nothing (no wrap-around from behind the camera)
    away = np.stack([look_at([0.6, 0.2, 0.4], [1.2, 0.4, 0.7])] * 2).astype(np.float32)
    assert np.all(np.asarray(g.unproject(feats, K, away, TINY)) == 0)


def test_frustum_mask_is_where_unproject_samples():
    """`frustum_mask`: in front of the camera and inside the image rectangle (a numpy loop over the voxel
    centres, full and half-resolution feature maps); it is unproject of a map of ones, which is 1 there up to
    rounding and 0 elsewhere."""
    K, T = tiny_views()
    Kf = K.copy()
    Kf[:, :2] *= 2.0
    Kf[:, 0, 2] += 1.0
    Kf[:, 1, 2] -= 0.5
    centres = np.asarray(TINY.centres())
    for k, image_hw, (H, W) in ((K, None, (6, 5)), (Kf, (12, 10), (12, 10))):
        mask = np.asarray(g.frustum_mask(k, T, TINY, (6, 5), image_hw=image_hw))
        ref = np.zeros((2, 4, 3, 2), bool)
        for v in range(2):
            for idx in np.ndindex(4, 3, 2):
                u, vv, z = np_project(k[v], T[v], centres[idx])
                ref[(v,) + idx] = z > 0 and 0 <= u <= W and 0 <= vv <= H
        assert mask.dtype == bool and ref.any() and not ref.all()
        np.testing.assert_array_equal(mask, ref)
        ones = np.asarray(g.unproject(np.ones((2, 6, 5, 1), np.float32), k, T, TINY, image_hw=image_hw))[..., 0]
        np.testing.assert_allclose(ones, mask.astype(np.float32), atol=1e-6)


def test_bad_shapes_raise_clear_errors():
    K, T = tiny_views()
    with pytest.raises(ValueError, match="unproject K"):
        g.unproject(np.zeros((2, 6, 5, 3), np.float32), K[:1], T, TINY)
    with pytest.raises(ValueError, match="crop vol"):
        g.crop(np.zeros((4, 3, 3, 1), np.float32), TINY, np.zeros(3), (2, 2, 2))
    with pytest.raises(ValueError, match="trilinear"):
        g.trilinear(np.zeros((4, 3, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="GridSpec"):
        g.GridSpec((0, 0, 0), (1, -1, 1), (2, 2, 2))
    with pytest.raises(ValueError, match="mode"):
        g.draw(np.zeros((4, 3, 2, 1), np.float32), np.zeros((2, 2, 2, 1), np.float32), TINY, np.zeros(3), mode="max")


def test_depth_occupancy_numpy_loop():
    rng = np.random.default_rng(7)
    K, T = tiny_views()
    centres = np.asarray(TINY.centres())
    # depth near the voxel depths so all three classes occur
    depth = rng.uniform(0.45, 0.85, size=(2, 6, 5)).astype(np.float32)
    depth[0, 2, 2] = 0.0
    band = 0.05
    out = np.asarray(g.depth_occupancy(depth, K, T, TINY, band=band))
    ref = np.zeros((2, 4, 3, 2, 2))
    for v in range(2):
        for idx in np.ndindex(4, 3, 2):
            u, vv, z = np_project(K[v], T[v], centres[idx])
            j, i = int(np.floor(u)), int(np.floor(vv))
            if z > 0 and 0 <= i < 6 and 0 <= j < 5 and depth[v, i, j] > 0:
                d = depth[v, i, j]
                ref[(v,) + idx] = [abs(z - d) < band, z <= d - band]
    np.testing.assert_array_equal(out, ref)
    assert out[..., 0].any() and out[..., 1].any()
    assert not np.any(out[..., 0] * out[..., 1])


def test_project_to_view_matches_numpy_loop():
    rng = np.random.default_rng(8)
    vox = rng.normal(size=(4, 3, 2, 2)).astype(np.float32)
    K, T = tiny_views()
    depths = np.array([0.4, 0.55, 0.7], np.float32)
    out = np.asarray(g.project_to_view(vox, K[0], T[0], TINY, (6, 5), depths))
    assert out.shape == (6, 5, 3, 2)
    Ki = np.linalg.inv(K[0].astype(np.float64))
    ref = np.zeros_like(out, dtype=np.float64)
    lo, size = np.array(TINY.lo), np.array(TINY.voxel_size)
    for i, j, k in np.ndindex(6, 5, 3):
        a, b, _ = Ki @ np.array([j + 0.5, i + 0.5, 1.0])
        D = depths[k]
        pw = (T[0] @ np.array([a * D, -b * D, -D, 1.0]))[:3]
        ref[i, j, k] = np_trilinear_point(vox, (pw - lo) / size - 0.5)
    assert np.abs(ref).sum() > 0
    np.testing.assert_allclose(out, ref, atol=1e-4)
    out_half = g.project_to_view(vox, K[0], T[0], TINY, (3, 5), depths, image_hw=(6, 10))
    assert out_half.shape == (3, 5, 3, 2)


def test_unproject_then_occupancy_of_a_rendered_plane():
    """A camera looking straight down at the plane z = 0.05: voxels at that height are occupied."""
    grid = g.GridSpec(lo=(-0.1, -0.1, 0.0), hi=(0.1, 0.1, 0.1), shape=(10, 10, 10))
    K = intrinsics(32, 32, 60.0)[None].astype(np.float32)
    T = look_at([0, 0, 0.5], [0, 0, 0], up=(0, 1, 0))[None].astype(np.float32)
    depth = np.full((1, 32, 32), 0.445, np.float32)  # the plane z = 0.055 through voxel 5's centres
    occ = np.asarray(g.depth_occupancy(depth, K, T, grid, band=0.005))
    assert occ[0, :, :, 5, 0].all() and not occ[0, :, :, :5, 0].any() and not occ[0, :, :, 6:, 0].any()
    assert occ[0, :, :, 6:, 1].all() and not occ[0, :, :, :5, 1].any()  # above the surface is free


# ----------------------------------------------------------------------------- spatial transformer
def test_transform_identity_rot90_and_roll():
    rng = np.random.default_rng(9)
    vol = rng.normal(size=(8, 8, 8, 3)).astype(np.float32)
    np.testing.assert_array_equal(g.transform_grid(vol, g.quat_identity(), jnp.zeros(3)), vol)
    q = g.quat_from_axis_angle(jnp.array([0.0, 0, 1]), jnp.pi / 2)
    out = np.asarray(g.transform_grid(vol, q, jnp.zeros(3)))
    # a +90 degree (counter-clockwise from +z) rotation sends +x to +y: np.rot90 over axes (0, 1)
    np.testing.assert_allclose(out, np.rot90(vol, k=1, axes=(0, 1)), atol=1e-5)
    # a point mass at x = +3 from the centre moves to y = +3
    m = np.zeros((8, 8, 8, 1), np.float32)
    m[7, 4, 4] = 1
    np.testing.assert_allclose(np.asarray(g.transform_grid(m, q, jnp.zeros(3)))[3, 7, 4, 0], 1.0, atol=1e-5)
    t = np.array([2, -1, 3])
    out = np.asarray(g.transform_grid(vol, g.quat_identity(), jnp.asarray(t, jnp.float32)))
    ref = np.zeros_like(vol)
    ref[2:, :7, 3:] = vol[:6, 1:, :5]  # np.roll with zero fill
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(ref, _roll_zero(vol, t))


def _roll_zero(a, shift):
    out = a
    for ax, s in enumerate(shift):
        out = np.roll(out, s, axis=ax)
        sl = [slice(None)] * a.ndim
        sl[ax] = slice(0, s) if s >= 0 else slice(s, None)
        out[tuple(sl)] = 0
    return out


def test_transform_grid_matches_numpy_general_motion():
    rng = np.random.default_rng(10)
    vol = rng.normal(size=(6, 5, 7, 2)).astype(np.float32)
    q = rand_quats(rng, 1)[0].astype(np.float32)
    t = rng.normal(size=3).astype(np.float32)
    c = np.array([2.2, 1.7, 3.1], np.float32)
    out = np.asarray(g.transform_grid(vol, q, t, c))
    R = Rotation.from_quat(xyzw(q)).as_matrix()
    for idx in [(0, 0, 0), (3, 2, 3), (5, 4, 6), (2, 1, 5), (4, 3, 1)]:
        src = R.T @ (np.array(idx) - c - t) + c
        np.testing.assert_allclose(out[idx], np_trilinear_point(vol, src), atol=1e-4)


def test_mask_stays_in_unit_interval():
    rng = np.random.default_rng(11)
    m = (rng.uniform(size=(8, 8, 8, 1)) > 0.5).astype(np.float32)
    out = np.asarray(g.transform_grid(m, rand_quats(rng, 1)[0], rng.normal(size=3)))
    assert out.min() >= -1e-6 and out.max() <= 1 + 1e-6


# ----------------------------------------------------------------------------- crop / draw
GRID = g.GridSpec(lo=(-0.16, -0.16, -0.02), hi=(0.16, 0.16, 0.14), shape=(32, 32, 16))


def test_crop_then_draw_reproduces_object_region_integer_offset():
    rng = np.random.default_rng(12)
    scene = rng.normal(size=(32, 32, 16, 3)).astype(np.float32)
    # a centre half way between voxel centres -> the crop grid aligns with scene voxels
    c_idx = np.array([10.5, 20.5, 7.5])
    cw = np.asarray(g.voxel_to_world(GRID, c_idx))
    obj = np.asarray(g.crop(scene, GRID, cw))
    np.testing.assert_allclose(obj, scene[3:19, 13:29, 0:16], atol=1e-5)
    back = np.array(g.draw(np.zeros_like(scene), obj, GRID, cw))
    np.testing.assert_allclose(back[3:19, 13:29, 0:16], scene[3:19, 13:29, 0:16], atol=1e-5)
    back[3:19, 13:29, 0:16] = 0
    np.testing.assert_allclose(back, 0, atol=1e-5)
    # replace mode overwrites the footprint
    rep = np.asarray(g.draw(scene, np.zeros_like(obj), GRID, cw, mode="replace"))
    assert np.allclose(rep[3:19, 13:29, 0:16], 0, atol=1e-5)
    other = scene.copy()
    other[3:19, 13:29, 0:16] = 0
    np.testing.assert_allclose(rep, other, atol=1e-5)


def test_crop_is_sub_voxel_and_draw_of_zeros_is_noop():
    rng = np.random.default_rng(13)
    A = rng.normal(size=(3, 2))
    vidx = np.asarray(GRID.voxel_centres())
    scene = (vidx @ A + np.array([0.3, -1.0])).astype(np.float32)  # linear field: trilinear is exact
    cw = np.array([0.0123, -0.0311, 0.0547], np.float32)
    obj = np.asarray(g.crop(scene, GRID, cw))
    start = np.asarray(g.world_to_voxel(GRID, cw)) - 7.5
    kk = np.stack(np.meshgrid(*[np.arange(16)] * 3, indexing="ij"), -1)
    ref = (kk + start) @ A + np.array([0.3, -1.0])
    inside = np.all((kk + start >= 0) & (kk + start <= np.array(GRID.shape) - 1), -1)
    np.testing.assert_allclose(obj[inside], ref[inside], atol=1e-4)
    back = np.asarray(g.paste(obj, GRID, cw))
    # scene voxels whose crop coords lie inside [1, 14] (so the crop corners they use were in the scene)
    cc = vidx - start
    sel = np.all((cc >= 1) & (cc <= 14), -1) & np.all((vidx - 1 >= 0) & (vidx + 1 <= np.array(GRID.shape) - 1), -1)
    assert sel.sum() > 500
    np.testing.assert_allclose(back[sel], scene[sel], atol=1e-4)
    np.testing.assert_array_equal(g.draw(scene, np.zeros_like(obj), GRID, cw), scene)


def test_paste_equals_full_trilinear_reference():
    rng = np.random.default_rng(14)
    obj = rng.normal(size=(16, 16, 16, 2)).astype(np.float32)
    for cw in ([0.0123, -0.0311, 0.0547], [0.155, 0.15, 0.13], [-0.5, 0.0, 0.0], [-0.1505, 0.0, -0.02]):
        cw = np.array(cw, np.float32)
        start = np.asarray(g.world_to_voxel(GRID, cw)) - 7.5
        ref = g.trilinear(obj, GRID.voxel_centres() - start)
        np.testing.assert_allclose(g.paste(obj, GRID, cw), ref, atol=1e-5)


def test_draw_objects_is_sum_of_draws_and_crop_and_transform():
    rng = np.random.default_rng(15)
    objs = rng.normal(size=(3, 16, 16, 16, 2)).astype(np.float32)
    masks = (rng.uniform(size=(3, 16, 16, 16, 1)) > 0.3).astype(np.float32)
    cws = rng.uniform(-0.1, 0.1, size=(3, 3)).astype(np.float32)
    valid = np.array([True, False, True])
    out = g.draw_objects(objs, GRID, cws, masks=masks, valid=valid)
    ref = g.draw(g.draw(jnp.zeros((32, 32, 16, 2)), objs[0] * masks[0], GRID, cws[0]), objs[2] * masks[2], GRID, cws[2])
    np.testing.assert_allclose(out, ref, atol=1e-5)
    # crop_and_transform == transform_grid(crop) when the rotation maps voxels onto voxels
    scene = rng.normal(size=(32, 32, 16, 2)).astype(np.float32)
    cw = np.asarray(g.voxel_to_world(GRID, np.array([15.5, 14.5, 7.5])))
    q = g.quat_from_yaw(jnp.pi / 2)
    np.testing.assert_allclose(g.crop_and_transform(scene, GRID, cw, q),
                               g.transform_grid(g.crop(scene, GRID, cw), q, jnp.zeros(3)), atol=1e-4)


# ----------------------------------------------------------------------------- gradients
GRAD = dict(order=1, modes=("fwd", "rev"), atol=2e-2, rtol=2e-2, eps=1e-3)


def test_grads():
    rng = np.random.default_rng(16)
    vol = jnp.asarray(rng.normal(size=(5, 5, 4, 2)), jnp.float32)
    pts = jnp.asarray(rng.uniform(0.2, 3.0, size=(7, 3)) + 0.0, jnp.float32)
    pts = jnp.floor(pts) + 0.3 + 0.4 * jnp.asarray(rng.uniform(size=(7, 3)), jnp.float32)  # away from boundaries
    check_grads(jax.jit(g.trilinear), (vol, pts), **GRAD)
    K, T = tiny_views()
    feats = jnp.asarray(rng.normal(size=(2, 6, 5, 3)), jnp.float32)
    check_grads(jax.jit(lambda f: g.unproject(f, K, T, TINY)), (feats,), **GRAD)
    q = jnp.asarray(g.quat_from_axis_angle(jnp.array([0.3, -0.2, 1.0]), 0.37))
    t = jnp.array([0.31, -0.22, 0.17])
    check_grads(jax.jit(lambda v, q, t: g.transform_grid(v, q, t)), (vol, q, t), **GRAD)
    scene = jnp.asarray(rng.normal(size=(32, 32, 16, 2)), jnp.float32)
    # centre in voxel coords so that the 4^3 crop's sample points sit mid-cell (start = c - 1.5)
    c_vox = jnp.array([12.0, 17.0, 7.0])
    check_grads(jax.jit(lambda s, c: g.crop(s, GRID, g.voxel_to_world(GRID, c), (4, 4, 4))), (scene, c_vox),
                order=1, modes=("fwd", "rev"), atol=2e-2, rtol=2e-2, eps=1e-2)


# ----------------------------------------------------------------------------- vmap
def test_vmap_equals_loop():
    rng = np.random.default_rng(17)
    K, T = tiny_views()
    feats = rng.normal(size=(3, 2, 6, 5, 2)).astype(np.float32)
    Ks, Ts = np.stack([K] * 3), np.stack([T, T[::-1], T])
    out = jax.vmap(lambda f, k, t: g.unproject(f, k, t, TINY))(feats, Ks, Ts)
    for b in range(3):
        np.testing.assert_allclose(out[b], g.unproject(feats[b], Ks[b], Ts[b], TINY), atol=1e-6)
    vols = rng.normal(size=(4, 6, 6, 6, 2)).astype(np.float32)
    qs, ts = rand_quats(rng, 4).astype(np.float32), rng.normal(size=(4, 3)).astype(np.float32)
    out = jax.vmap(g.transform_grid)(vols, qs, ts)
    for b in range(4):
        np.testing.assert_allclose(out[b], g.transform_grid(vols[b], qs[b], ts[b]), atol=1e-6)
    # GridSpec is a static pytree: it can travel through jit
    f = jax.jit(lambda gr, p: g.world_to_voxel(gr, p))
    np.testing.assert_allclose(f(GRID, jnp.zeros(3)), g.world_to_voxel(GRID, jnp.zeros(3)))
    assert jax.tree_util.tree_leaves(GRID) == [] and hash(GRID) == hash(g.GridSpec(GRID.lo, GRID.hi, GRID.shape))


# ----------------------------------------------------------------------------- boxes
def test_box_iou_hand_values():
    a = np.array([[0, 0, 0], [2, 2, 2]], float)
    b = np.array([[1, 1, 1], [3, 3, 3]], float)
    np.testing.assert_allclose(g.box_iou_3d(a, b), 1 / 15)  # 1 / (8 + 8 - 1)
    np.testing.assert_allclose(g.box_iou_3d(a, a), 1.0)
    c = np.array([[0, 0, 0], [1, 2, 2]], float)  # half of a
    np.testing.assert_allclose(g.box_iou_3d(a, c), 0.5)
    far = np.array([[5, 5, 5], [6, 6, 6]], float)
    assert float(g.box_iou_3d(a, far)) == 0.0
    touching = np.array([[2, 0, 0], [3, 2, 2]], float)
    assert float(g.box_iou_3d(a, touching)) == 0.0
    assert float(g.box_iou_3d(np.zeros((2, 3)), np.zeros((2, 3)))) == 0.0
    m = np.asarray(g.box_iou_matrix(np.stack([a, b]), np.stack([a, c, far])))
    np.testing.assert_allclose(m, [[1, 0.5, 0], [1 / 15, 0, 0]], atol=1e-7)


def test_nms_matches_python_greedy():
    rng = np.random.default_rng(18)
    for trial in range(10):
        n = 30
        lo = rng.uniform(0, 1, size=(n, 3))
        boxes = np.stack([lo, lo + rng.uniform(0.2, 0.6, size=(n, 3))], 1).astype(np.float32)
        scores = rng.uniform(size=n).astype(np.float32)
        thr = [0.1, 0.3, 0.5][trial % 3]
        ref = py_greedy_nms(boxes.astype(np.float64), scores, thr)
        idx, valid = g.nms_3d(boxes, scores, thr, 40)
        idx, valid = np.asarray(idx), np.asarray(valid)
        assert valid.sum() == len(ref) and list(idx[valid]) == ref
        assert not valid[len(ref):].any() and (idx[~valid] == 0).all()
        idx5, valid5 = g.nms_3d(boxes, scores, thr, 5)
        assert list(np.asarray(idx5)[np.asarray(valid5)]) == ref[:5]
    # batched under vmap
    b = np.stack([boxes, boxes[::-1]])
    s = np.stack([scores, scores[::-1]])
    idx, valid = jax.vmap(lambda bb, ss: g.nms_3d(bb, ss, 0.3, 8))(b, s)
    assert idx.shape == (2, 8) and valid.dtype == bool
