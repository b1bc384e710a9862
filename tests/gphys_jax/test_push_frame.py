"""The push frame (every kind's `*_push_frame`) and the world-aligned memory's grid symmetries.

- A push along +x is already in its push frame: the push-frame head and the world-frame head with the
  same weights see the same crop content and predict the same motion; along +y they do not.
- 2d-multiview in its push frame: turning the whole scene (cameras, object, push) about the object's
  vertical axis turns its prediction by the same angle; in the world frame it does not. (Its camera
  poses keep their absolute position: about another axis the turn also moves them.)
- The memory is world-aligned: turning every camera pose by a quarter turn about the grid's vertical
  centre line gives the quarter-turned unprojection, exactly (the symmetry an augmentation may use:
  turn T_wc, not the pixels).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from gphys_jax import geometry as geo
from gphys_jax import model as M
from gphys_jax.kinds.frames import TURN_IMPLS

from test_model import _predict, observation, tiny_cfg  # noqa: E402 (tests/gphys_jax is on sys.path under pytest)


@pytest.fixture(scope="module")
def ds(tiny_model_data):
    from envs.dataset import Dataset
    return Dataset(tiny_model_data, "train")


def _loud(p):
    """The dynamics head's output layer x 300, so an untrained head predicts cm-scale motions."""
    v = jax.tree.map(lambda x: x, p.variables)
    v["params"]["dynamics"]["head"] = jax.tree.map(lambda x: 300.0 * x, v["params"]["dynamics"]["head"])
    return M.Params(v, p.config)


def test_push_along_x_is_its_own_push_frame(ds):
    pf = _loud(M.init_params(tiny_cfg(ds, dyn_push_frame=True), 0))
    world = pf.with_config(dyn_push_frame=False)
    obs, _ = observation(ds, [0, 1])
    st = M.perceive(pf, obs)
    c = np.asarray(st.pos[0, :2])
    along_x = np.array([c[0] - 0.06, c[1] + 0.01, c[0] + 0.03, c[1] + 0.01], np.float32)
    dp_pf, dq_pf = _predict(pf, st, along_x)
    dp_w, dq_w = _predict(world, st, along_x)
    assert float(jnp.abs(dp_pf).max()) > 1e-3
    np.testing.assert_allclose(dp_pf, dp_w, atol=1e-5 * float(jnp.abs(dp_w).max()) + 1e-7)
    np.testing.assert_allclose(dq_pf, dq_w, atol=1e-5)
    along_y = np.array([c[0] + 0.01, c[1] - 0.06, c[0] + 0.01, c[1] + 0.03], np.float32)
    d = float(jnp.abs(_predict(pf, st, along_y)[0] - _predict(world, st, along_y)[0]).max())
    assert d > 0.05 * float(jnp.abs(_predict(world, st, along_y)[0]).max())


def test_turned_crops_match_scipy_for_every_impl():
    """`turn_crops` against scipy: every z slice of the crop rotated by -yaw about its centre, bilinear
    with zero outside (`map_coordinates(order=1, mode='grid-constant')`), for every impl, with
    anisotropic voxels; the turns move content out of the crop and in from outside (zero)."""
    from scipy import ndimage
    rng = np.random.default_rng(0)
    N, S0, S1, S2, C = 3, 8, 6, 4, 2
    crops = rng.normal(size=(N, S0, S1, S2, C)).astype(np.float32)
    yaw = np.float32([0.3, -2.0, np.pi / 2])
    voxel = np.float32([0.01, 0.015, 0.02])
    c0, c1 = (S0 - 1) / 2, (S1 - 1) / 2
    i, j = np.meshgrid(np.arange(S0), np.arange(S1), indexing="ij")
    assert TURN_IMPLS == ("gather", "matmul", "columns")
    for impl in TURN_IMPLS:
        out = np.asarray(M.turn_crops(jnp.asarray(crops), jnp.asarray(yaw), jnp.asarray(voxel), impl))
        for n in range(N):
            ct, st = np.cos(-yaw[n]), np.sin(-yaw[n])               # R(-yaw); source = c + R^T (x - c), metric
            ox, oy = (i - c0) * voxel[0], (j - c1) * voxel[1]
            sx, sy = (ct * ox + st * oy) / voxel[0] + c0, (-st * ox + ct * oy) / voxel[1] + c1
            ref = np.stack([np.stack([ndimage.map_coordinates(crops[n, :, :, z, k], [sx, sy], order=1,
                                                              mode="grid-constant", cval=0.0)
                                      for k in range(C)], -1) for z in range(S2)], 2)
            np.testing.assert_allclose(out[n], ref, atol=2e-5, err_msg=f"{impl}, crop {n}")
    with pytest.raises(ValueError, match="impl must be one of"):
        M.turn_crops(jnp.asarray(crops), jnp.asarray(yaw), jnp.asarray(voxel), "fft")


def test_push_frame_head_predicts_the_same_with_every_turn(ds):
    pf = _loud(M.init_params(tiny_cfg(ds, dyn_push_frame=True), 0))
    obs, _ = observation(ds, [0, 1])
    st = M.perceive(pf, obs)
    c = np.asarray(st.pos[0, :2])
    push = np.array([c[0] + 0.02, c[1] - 0.06, c[0] - 0.01, c[1] + 0.03], np.float32)   # not along an axis
    dp_g, dq_g = _predict(pf.with_config(turn_impl="gather"), st, push)   # the reference: geometry.rotate_crop
    assert float(jnp.abs(dp_g).max()) > 1e-3
    for impl in ("matmul", "columns"):
        dp_m, dq_m = _predict(pf.with_config(turn_impl=impl), st, push)
        np.testing.assert_allclose(dp_m, dp_g, atol=1e-4 * float(jnp.abs(dp_g).max()), err_msg=impl)
        np.testing.assert_allclose(dq_m, dq_g, atol=1e-5, err_msg=impl)


def test_every_turn_has_the_same_gradient():
    """Training differentiates through the turn: d(sum(g * turned))/d crops is the same for every impl
    (the adjoint of the same bilinear sampling), and nonzero."""
    rng = np.random.default_rng(1)
    crops = jnp.asarray(rng.normal(size=(2, 6, 6, 3, 2)).astype(np.float32))
    g = jnp.asarray(rng.normal(size=crops.shape).astype(np.float32))
    yaw, voxel = jnp.float32([0.7, -2.4]), jnp.float32([0.01, 0.01, 0.02])
    grad = {impl: np.asarray(jax.grad(lambda c: jnp.sum(g * M.turn_crops(c, yaw, voxel, impl)))(crops))
            for impl in TURN_IMPLS}
    assert np.abs(grad["gather"]).max() > 0.1
    for impl in ("matmul", "columns"):
        np.testing.assert_allclose(grad[impl], grad["gather"], atol=2e-5, err_msg=impl)


def _turn_obs(obs, th, c):
    """The scene turned by `th` about the vertical axis through `c` (xy): camera poses, object poses."""
    Rz = Rot.from_euler("z", th)
    A = np.eye(4)
    A[:3, :3] = Rz.as_matrix()
    A[:2, 3] = c - Rz.as_matrix()[:2, :2] @ c
    out = dict(obs)
    out["T_wc"] = (A[None] @ np.asarray(obs["T_wc"], np.float64)).astype(np.float32)
    pos = np.asarray(obs["obj_pos"], np.float64)
    out["obj_pos"] = (pos @ A[:3, :3].T + A[:3, 3]).astype(np.float32)
    q = np.asarray(obs["obj_quat"], np.float64)
    out["obj_quat"] = (Rz * Rot.from_quat(q[:, [1, 2, 3, 0]])).as_quat()[:, [3, 0, 1, 2]].astype(np.float32)
    return out, Rz


def test_2d_multiview_push_frame_is_equivariant_to_yaw(ds):
    obs, _ = observation(ds, [0, 1, 3])
    c = np.asarray(obs["obj_pos"][0, :2], np.float64)
    th = 0.7
    obs2, Rz = _turn_obs(obs, th, c)
    p0 = np.asarray(obs["obj_pos"][0, :2])
    a = np.array([p0[0] - 0.06, p0[1] - 0.01, p0[0] + 0.02, p0[1] + 0.015])
    turn = lambda v: Rz.as_matrix()[:2, :2] @ (v - c) + c      # noqa: E731
    a2 = np.concatenate([turn(a[:2]), turn(a[2:])]).astype(np.float32)

    def err(push_frame):
        p = M.init_params(tiny_cfg(ds, kind="2d-multiview", mv_push_frame=push_frame), 2)
        v = jax.tree.map(lambda x: 300.0 * x if x.ndim == 2 and x.shape[-1] == 7 else x, p.variables)
        p = M.Params(v, p.config)
        dp1, dq1 = _predict(p, M.perceive(p, obs), a.astype(np.float32))
        dp2, dq2 = _predict(p, M.perceive(p, obs2), a2)
        dp1, dq1, dp2, dq2 = (np.asarray(x)[:1] for x in (dp1, dq1, dp2, dq2))   # object 0: the turn's axis
        want_q = (Rz * Rot.from_quat(dq1[:, [1, 2, 3, 0]]) * Rz.inv()).as_quat()
        got_q = dq2[:, [1, 2, 3, 0]]
        eq = np.minimum(np.abs(got_q - want_q).max(-1), np.abs(got_q + want_q).max(-1)).max()
        return np.abs(dp2 - Rz.apply(dp1)).max(), eq, np.abs(dp1).max()

    e_p, e_q, scale = err(True)
    assert scale > 1e-3 and e_p < 1e-4 * scale and e_q < 1e-3, (e_p, e_q, scale)
    e_p0, _, scale0 = err(False)
    assert e_p0 > 0.05 * scale0, (e_p0, scale0)


def test_quarter_turned_cameras_give_the_quarter_turned_memory():
    """unproject with every T_wc turned by 90 deg about the z axis through the grid's centre equals the
    unprojection of the original views with the X, Y axes of the grid turned (np.rot90), to float
    tolerance: a grid symmetry needs no interpolation when the cameras turn, not the pixels."""
    grid = geo.GridSpec((-0.16, -0.16, -0.02), (0.16, 0.16, 0.14), (16, 16, 8))
    H = W = 32
    K = np.asarray(geo.intrinsics_from_fovy(H, W, 45.0))
    rng = np.random.default_rng(0)
    feats = rng.normal(size=(2, H, W, 3)).astype(np.float32)
    T = []
    for az, el in ((0.4, 0.7), (2.1, 0.9)):            # cameras 1 m from (0, 0, 0.05), looking at it
        eye = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]) + [0, 0, 0.05]
        back = (eye - [0, 0, 0.05]) / np.linalg.norm(eye - [0, 0, 0.05])
        right = np.cross([0, 0, 1.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        t = np.eye(4)
        t[:3, :3] = np.stack([right, up, back], 1)     # columns: camera right, up, backward (MuJoCo)
        t[:3, 3] = eye
        T.append(t)
    T = np.asarray(T, np.float32)
    A = np.eye(4, dtype=np.float32)
    A[:3, :3] = Rot.from_euler("z", 90, degrees=True).as_matrix()   # the grid is centred on x = y = 0
    m0 = np.asarray(geo.unproject(feats, K[None].repeat(2, 0), T, grid))
    m1 = np.asarray(geo.unproject(feats, K[None].repeat(2, 0), A[None] @ T, grid))
    assert np.abs(m0).max() > 0.1 and (np.abs(m0) > 0).mean() > 0.2          # the views see the grid
    # voxel (i, j) of the turned memory holds what voxel (j, -1-i) of the original held: rot90 on (X, Y)
    np.testing.assert_allclose(m1, np.rot90(m0, 1, axes=(1, 2)), atol=2e-4)
    assert np.abs(m1 - m0).max() > 0.1                                         # and the turn is not identity
