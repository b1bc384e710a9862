"""Tests for gphys_jax.losses on hand-made values with known answers (scipy as the rotation reference)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gphys_jax import losses as L

ID = jnp.array([1.0, 0.0, 0.0, 0.0])


def wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z], np.float32)


def test_motion_loss_eq1_translation():
    dp_t = jnp.array([[0.02, -0.01, 0.0]])
    got = L.motion_loss(dp_t + jnp.array([0.01, 0.0, 0.0]), ID[None], dp_t, ID[None])
    np.testing.assert_allclose(float(got), 0.01, rtol=1e-5)


def test_motion_loss_l2_translation_option():
    dp_t = jnp.array([[0.02, -0.01, 0.0], [0.0, 0.0, 0.05]])
    d = jnp.array([[0.01, 0.0, -0.02], [0.003, 0.004, 0.0]])
    got = L.motion_loss(dp_t + d, jnp.tile(ID, (2, 1)), dp_t, jnp.tile(ID, (2, 1)), translation="l2", reduce=False)
    np.testing.assert_allclose(np.asarray(got), [50.0 * (1e-4 + 4e-4), 50.0 * 25e-6], rtol=1e-5)
    # the gradient per coordinate at 1 cm is 1, the L1 term's
    g = jax.grad(lambda x: L.motion_loss(x, ID[None], jnp.zeros((1, 3)), ID[None], translation="l2"))(
        jnp.array([[0.01, 0.0, 0.0]]))
    np.testing.assert_allclose(np.asarray(g), [[1.0, 0.0, 0.0]], atol=1e-6)
    with pytest.raises(ValueError, match="'l1'.*'l2'"):
        L.motion_loss(dp_t, jnp.tile(ID, (2, 1)), dp_t, jnp.tile(ID, (2, 1)), translation="huber")


def test_motion_loss_sign_invariant_and_rotation_term():
    q = jnp.asarray(wxyz(Rotation.from_euler("xyz", [10, -20, 30], degrees=True)))[None]
    zero = jnp.zeros((1, 3))
    assert abs(float(L.motion_loss(zero, q, zero, -q))) < 1e-6
    assert float(L.rotation_error_deg(q, -q)) < 1e-3
    # 1 - cos^2(theta / 2) = sin^2(theta / 2) for a 90 degree rotation against identity
    q90 = jnp.asarray(wxyz(Rotation.from_euler("z", 90, degrees=True)))[None]
    np.testing.assert_allclose(float(L.motion_loss(zero, q90, zero, ID[None])), 0.5, atol=1e-6)


def test_motion_loss_sin_rotation_option_vs_scipy():
    """rotation='sin' is |sin(theta / 2)| of the angle scipy gives between the two rotations, sign-
    invariant, and its slope stays near 1/2 per radian at small errors where eq. 1's vanishes; its
    gradient is finite at zero error."""
    rng = np.random.default_rng(3)
    r_t, r_p = Rotation.random(6, random_state=rng), Rotation.random(6, random_state=rng)
    theta = (r_p * r_t.inv()).magnitude()
    qt, qp = jnp.asarray(np.stack([wxyz(r) for r in r_t])), jnp.asarray(np.stack([wxyz(r) for r in r_p]))
    z = jnp.zeros((6, 3))
    got = L.motion_loss(z, qp, z, qt, rotation="sin", reduce=False)
    np.testing.assert_allclose(np.asarray(got), np.abs(np.sin(theta / 2)), atol=2e-3)   # SIN_EPS offset
    np.testing.assert_allclose(np.asarray(L.motion_loss(z, -qp, z, qt, rotation="sin", reduce=False)), got, atol=1e-6)

    def term(t_rad, rotation):      # the loss at an error of t_rad about z
        q = jnp.array([jnp.cos(t_rad / 2), 0.0, 0.0, jnp.sin(t_rad / 2)])
        return L.motion_loss(jnp.zeros((1, 3)), q[None], jnp.zeros((1, 3)), ID[None], rotation=rotation)
    t = np.radians(2.0)
    assert abs(float(jax.grad(term)(t, "sin")) - np.cos(t / 2) / 2) < 0.01
    assert abs(float(jax.grad(term)(t, "paper")) - np.sin(t) / 2) < 1e-4            # 0.017: vanishing
    assert np.isfinite(float(jax.grad(term)(0.0, "sin"))) and float(term(0.0, "sin")) == 0.0
    with pytest.raises(ValueError, match="rotation"):
        L.motion_loss(z, qp, z, qt, rotation="geodesic")


def test_rotation_error_deg_vs_scipy():
    r0 = Rotation.from_euler("xyz", [5, 40, -70], degrees=True)
    r1 = Rotation.from_euler("z", 5, degrees=True) * r0  # 5 degree yaw difference
    got = float(L.rotation_error_deg(jnp.asarray(wxyz(r1)), jnp.asarray(wxyz(r0))))
    ref = np.degrees((r1 * r0.inv()).magnitude())
    np.testing.assert_allclose(ref, 5.0, atol=1e-9)
    np.testing.assert_allclose(got, 5.0, atol=1e-3)
    rng = np.random.default_rng(0)
    ra, rb = Rotation.random(64, random_state=1), Rotation.random(64, random_state=2)
    qa = np.stack([wxyz(r) for r in ra]) * np.where(rng.random((64, 1)) < 0.5, -1, 1)
    qb = np.stack([wxyz(r) for r in rb])
    got = np.asarray(L.rotation_error_deg(jnp.asarray(qa), jnp.asarray(qb), reduce=False))
    np.testing.assert_allclose(got, np.degrees((ra * rb.inv()).magnitude()), atol=2e-3)
    # tiny angles stay accurate (acos would lose them in f32) and gradients stay finite at 0
    tiny = jnp.asarray(wxyz(Rotation.from_euler("x", 0.01, degrees=True)))
    np.testing.assert_allclose(float(L.rotation_error_deg(tiny, ID)), 0.01, rtol=1e-3)
    g = jax.grad(lambda q: L.rotation_error_deg(q, ID))(ID)
    assert np.isfinite(np.asarray(g)).all()


def test_translation_error_mm():
    got = L.translation_error_mm(jnp.array([[0.006, 0.008, 0.0]]), jnp.zeros((1, 3)))
    np.testing.assert_allclose(float(got), 10.0, rtol=1e-5)
    g = jax.grad(lambda d: L.translation_error_mm(d, d))(jnp.ones((2, 3)))
    assert np.isfinite(np.asarray(g)).all()


def test_valid_mask_excludes_objects():
    dp_t = jnp.zeros((2, 3, 3))
    dp = dp_t.at[:, 2].set(1.0).at[0, 0, 0].set(0.01)  # object 2 is wildly wrong but invalid
    dq = jnp.tile(ID, (2, 3, 1))
    valid = jnp.array([[True, True, False], [True, True, False]])
    np.testing.assert_allclose(float(L.motion_loss(dp, dq, dp_t, dq, valid)), 0.01 / 4, rtol=1e-5)
    np.testing.assert_allclose(float(L.translation_error_mm(dp, dp_t, valid)), 10.0 / 4, rtol=1e-5)
    assert float(L.rotation_error_deg(dq, dq, valid)) == 0.0
    assert float(L.motion_loss(dp, dq, dp_t, dq, jnp.zeros((2, 3), bool))) == 0.0  # all invalid -> 0
    assert L.motion_loss(dp, dq, dp_t, dq, reduce=False).shape == (2, 3)


def test_detection_targets_and_losses():
    # grid: lo (0, 0, 0), 1 cm voxels, 8 x 8 x 4; a 3 x 2 x 2 cm box centred at (3.5, 2.3, 1.1) cm
    lo, vs, shape = (0.0, 0.0, 0.0), (0.01, 0.01, 0.01), (8, 8, 4)
    c = np.array([0.035, 0.023, 0.011])
    ext = np.array([0.03, 0.02, 0.02])
    box = np.zeros((1, 2, 2, 3), np.float32)
    box[0, 0] = [c - ext / 2, c + ext / 2]
    box[0, 1] = [[0.0, 0.0, 0.0], [0.08, 0.08, 0.04]]  # invalid object
    valid = np.array([[True, False]])
    occ = np.zeros((1, 2, 8, 8, 4), np.uint8)
    occ[0, 0, 2:5, 1:3, 0:2] = 1
    occ[0, 1] = 1
    t = L.detection_targets(jnp.asarray(box), jnp.asarray(valid), lo, vs, shape, jnp.asarray(occ))
    # continuous index = c / vs - 0.5 = (3.0, 1.8, 0.6) -> centre voxel (3, 2, 1), offset (0, -0.2, -0.4)
    assert float(t["center"].sum()) == 1.0 and float(t["center"][0, 3, 2, 1]) == 1.0
    np.testing.assert_allclose(t["offset"][0, 3, 2, 1], [0.0, -0.2, -0.4], atol=1e-5)
    np.testing.assert_allclose(t["size"][0, 3, 2, 1], [3.0, 2.0, 2.0], atol=1e-5)
    assert float(t["heatmap"][0, 3, 2, 1]) == 1.0
    np.testing.assert_allclose(float(t["heatmap"][0, 4, 2, 1]), np.exp(-0.5), rtol=1e-5)
    assert float(t["mask"].sum()) == 12.0  # only the valid object's voxels

    # a perfect prediction beats an uninformed one on every term; losses are finite scalars
    big = 20.0
    good = {"heatmap": jnp.where(t["center"] > 0, big, -big), "size": t["size"], "offset": t["offset"],
            "mask": jnp.where(t["mask"] > 0, big, -big)}
    bad = {"heatmap": jnp.zeros_like(t["heatmap"]), "size": jnp.zeros_like(t["size"]),
           "offset": jnp.zeros_like(t["offset"]), "mask": jnp.zeros_like(t["mask"])}
    tot_g, parts_g = jax.jit(L.detection_loss)(good, t)
    tot_b, parts_b = jax.jit(L.detection_loss)(bad, t)
    assert float(parts_g["size"]) == 0.0 and float(parts_g["offset"]) == 0.0
    np.testing.assert_allclose(float(parts_b["size"]), 7.0, rtol=1e-5)   # |3| + |2| + |2|
    np.testing.assert_allclose(float(parts_b["offset"]), 0.6, rtol=1e-5)
    for k in parts_g:
        assert float(parts_g[k]) < float(parts_b[k])
    assert float(tot_g) < 0.05 < float(tot_b)


def test_focal_and_mask_losses_known_values():
    # one positive voxel with p = 0.5: focal = -(0.5^2) log(0.5); negatives with target 1 -> weight 0
    logits = jnp.array([[0.0, 0.0]])
    target = jnp.array([[1.0, 1.0 - 1e-2]])
    pos_only = -(0.5 ** 2) * np.log(0.5)
    neg = -((1e-2) ** 4) * (0.5 ** 2) * np.log(0.5)
    np.testing.assert_allclose(float(L.heatmap_focal_loss(logits, target)), pos_only + neg, rtol=1e-4)
    np.testing.assert_allclose(float(L.mask_bce_loss(logits, jnp.array([[1, 0]]))), np.log(2.0), rtol=1e-5)
    # dice: p = 0.5 everywhere, target (1, 0): 1 - (2 * 0.5 + 1) / (1 + 1 + 1)
    np.testing.assert_allclose(float(L.mask_dice_loss(logits, jnp.array([[1, 0]]))), 1 / 3, rtol=1e-5)
    # valid weights remove voxels
    np.testing.assert_allclose(float(L.mask_bce_loss(jnp.array([[0.0, 30.0]]), jnp.array([[1, 0]]),
                                                     jnp.array([[1.0, 0.0]]))), np.log(2.0), rtol=1e-5)


def test_view_loss():
    a = jnp.zeros((1, 2, 2, 3))
    b = a.at[0, 0, 0].set(jnp.array([0.1, 0.2, 0.3]))
    np.testing.assert_allclose(float(L.view_loss(a, b)), 0.6 / 4, rtol=1e-5)
    np.testing.assert_allclose(float(L.view_loss(a, b, kind="l2")), 0.14 / 4, rtol=1e-5)
    valid = jnp.array([[[True, False], [False, False]]])
    np.testing.assert_allclose(float(L.view_loss(a, b, valid)), 0.6, rtol=1e-5)
    with pytest.raises(ValueError, match="kind"):
        L.view_loss(a, b, kind="ssim")


def test_all_jittable():
    q = jnp.tile(ID, (3, 1))
    d = jnp.zeros((3, 3))
    v = jnp.array([True, False, True])
    for f, args in [(L.motion_loss, (d, q, d, q, v)), (L.translation_error_mm, (d, d, v)),
                    (L.rotation_error_deg, (q, q, v))]:
        out = jax.jit(f)(*args)
        assert out.shape == () and float(out) == 0.0
