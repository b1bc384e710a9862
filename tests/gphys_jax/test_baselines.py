"""Tests for gphys_jax.kinds.multiview ('2d-multiview'): patch extraction centres the object's projected
pixel (checked against a numpy pinhole projection), view-slot filling, packing round trip, one train
step that changes the parameters, and that every kind is reachable from the training CLI's config."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import geometry as geo
from gphys_jax import model as M
from gphys_jax.kinds import multiview as B

GRID = geo.GridSpec((-0.32, -0.32, -0.02), (0.32, 0.32, 0.14), (16, 16, 4))
H = W = 64


def _camera(az_deg, el_deg, dist=1.0, target=(0.0, 0.0, 0.1)):
    """Look-at camera (MuJoCo convention: looks along -z, +y up) -> T_wc f64[4, 4]."""
    az, el = np.radians(az_deg), np.radians(el_deg)
    t = np.asarray(target)
    eye = t + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    back = (eye - t) / np.linalg.norm(eye - t)
    right = np.cross([0.0, 0.0, 1.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, up, back], 1)
    T[:3, 3] = eye
    return T


def _project_np(K, T, p):
    xc = np.linalg.inv(T) @ np.append(p, 1.0)
    z = -xc[2]
    return np.array([K[0, 0] * xc[0] / z + K[0, 2], K[1, 1] * (-xc[1]) / z + K[1, 2]])


def test_patch_is_centred_on_the_projected_centre():
    K = np.asarray(geo.intrinsics_from_fovy(H, W, 45.0), np.float64)
    T = _camera(30.0, 40.0)
    p = np.array([0.05, -0.03, 0.04])
    uv = _project_np(K, T, p)
    # an image whose channels are the pixel-centre coordinates: bilinear sampling reproduces them exactly
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5, indexing="xy")
    img = np.stack([jj, ii], -1).astype(np.float32)
    P = 16
    patch = np.asarray(B.extract_patches(jnp.asarray(img), jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32),
                                         jnp.asarray(p, jnp.float32), P))
    k = np.arange(P) - (P - 1) / 2
    np.testing.assert_allclose(patch[..., 0], np.broadcast_to(uv[0] + k[None, :], (P, P)), atol=2e-3)
    np.testing.assert_allclose(patch[..., 1], np.broadcast_to(uv[1] + k[:, None], (P, P)), atol=2e-3)
    # the patch centre (between the four middle pixels for even P) is the projected pixel
    np.testing.assert_allclose(patch[P // 2 - 1:P // 2 + 1, P // 2 - 1:P // 2 + 1].mean((0, 1)), uv, atol=2e-3)


def test_patch_of_a_rendered_blob_has_its_centroid_at_the_centre():
    K = np.asarray(geo.intrinsics_from_fovy(H, W, 45.0), np.float64)
    T = _camera(-45.0, 60.0)
    p = np.array([-0.08, 0.06, 0.03])
    uv = _project_np(K, T, p)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5, indexing="xy")
    blob = np.exp(-((jj - uv[0]) ** 2 + (ii - uv[1]) ** 2) / (2 * 1.5 ** 2)).astype(np.float32)[..., None]
    P = 16
    patch = np.asarray(B.extract_patches(jnp.asarray(blob), jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32),
                                         jnp.asarray(p, jnp.float32), P))[..., 0]
    c = np.arange(P)
    cy = (patch.sum(1) * c).sum() / patch.sum()
    cx = (patch.sum(0) * c).sum() / patch.sum()
    np.testing.assert_allclose([cx, cy], [(P - 1) / 2] * 2, atol=0.05)


def test_view_slots_fill_cyclically_and_skip_padding():
    np.testing.assert_array_equal(B.view_slots(jnp.array([True])), [0, 0, 0])
    np.testing.assert_array_equal(B.view_slots(jnp.array([True, True])), [0, 1, 0])
    np.testing.assert_array_equal(B.view_slots(jnp.array([False, True, True, True])), [1, 2, 3])
    np.testing.assert_array_equal(B.view_slots(jnp.array([True, False, True, True, True])), [0, 2, 3])


def test_pack_unpack_round_trip():
    rng = np.random.default_rng(0)
    rgb = rng.random((2, 3, 8, 8, 3), np.float32)
    depth = rng.random((2, 3, 8, 8), np.float32)
    K = rng.random((2, 3, 3, 3), np.float32)
    T = rng.random((2, 3, 4, 4), np.float32)
    vv = np.array([[True, False, True], [True, True, True]])
    rgbd, K2, T2, v2 = B.unpack_views(B.pack_views(rgb, depth, K, T, vv), (8, 8))
    np.testing.assert_array_equal(rgbd[..., :3], rgb)
    np.testing.assert_array_equal(rgbd[..., 3], depth)
    np.testing.assert_array_equal(K2, K)
    np.testing.assert_array_equal(T2, T)
    np.testing.assert_array_equal(v2, vv)


def _batch(B_=2, V=2, O=1, seed=0):
    rng = np.random.default_rng(seed)
    K = np.asarray(geo.intrinsics_from_fovy(H, W, 45.0), np.float32)
    Ts = np.stack([_camera(a, 40.0) for a in (20.0, -60.0, 80.0)[:V]]).astype(np.float32)
    return {"rgb": rng.integers(0, 255, (B_, V, H, W, 3), dtype=np.uint8),
            "depth": (0.8 + 0.4 * rng.random((B_, V, H, W))).astype(np.float32),
            "K": np.broadcast_to(K, (B_, V, 3, 3)).copy(), "T_wc": np.broadcast_to(Ts, (B_, V, 4, 4)).copy(),
            "obj_pos": np.tile(np.array([0.02, -0.03, 0.04], np.float32), (B_, O, 1)),
            "obj_quat": np.tile(np.array([1.0, 0, 0, 0], np.float32), (B_, O, 1)),
            "obj_valid": np.ones((B_, O), bool),
            "action": np.tile(np.array([-0.1, 0.0, 0.05, 0.0], np.float32), (B_, 1)),
            "dp": np.tile(np.array([0.03, 0.0, 0.0], np.float32), (B_, O, 1)),
            "dq": np.tile(np.asarray(geo.quat_from_yaw(jnp.asarray(0.1)), np.float32), (B_, O, 1))}


def test_2d_multiview_trains_one_step():
    from gphys_jax import train as T
    cfg = M.ModelConfig(kind="2d-multiview", grid=GRID, image_hw=(H, W), num_objects=1, dyn_hidden=32)
    assert B.patch_size(cfg) == 16 and B.patch_size(M.ModelConfig(kind="2d-multiview")) == 32
    tcfg = T.TrainConfig()
    state = jax.jit(lambda: T.create_train_state(cfg, tcfg, 0))()   # one compile, not op by op
    before = jax.tree.map(np.asarray, state.params.variables)
    step = T.make_train_step(tcfg)
    batch = _batch()
    state, m = step(state, batch)
    assert m["isfinite"] == 1.0 and np.isfinite(m["loss"]) and m["grad_norm"] > 0
    after = jax.tree.map(np.asarray, state.params.variables)
    changed = jax.tree.map(lambda a, b: not np.array_equal(a, b), before, after)
    assert all(jax.tree.leaves(changed))
    # public perceive/predict on one scene with 1 view (all slots filled from it)
    for V in (1,):
        b = _batch(1, V)
        obs = {k: b[k][0] for k in ("rgb", "depth", "K", "T_wc", "obj_pos", "obj_quat", "obj_valid")}
        st = M.perceive(state.params, obs)
        assert st.crops.shape == (1, B.MV_VIEWS, 16, 16, 4)
        dp, dq = M.predict(state.params, st, b["action"][0])
        assert dp.shape == (1, 3) and dq.shape == (1, 4) and np.all(np.isfinite(dp))


def test_all_kinds_reachable_from_the_training_config():
    from envs import cli
    from experiments.train import build_model_config
    for kind in ("xyz", "ours-depth", "2d-multiview", "ours"):
        cfg, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.model.kind={kind}"])
        assert build_model_config(cfg).kind == kind
    with pytest.raises(cli.ConfigError, match="2d-multiview"):
        cli.parse_args(["--config", "experiments/configs/tiny.py", "--config.model.kind=2d-multivew"])


def test_train_step_translation_and_rotation_loss_options():
    """TrainConfig.translation_loss and rotation_loss reach the step's loss: recomputed in numpy from
    the model's own predictions at the initial parameters (xyz kind: no detector or view loss)."""
    from gphys_jax import train as T
    cfg = M.ModelConfig(kind="xyz", grid=GRID, image_hw=(H, W), num_objects=1)
    batch = _batch()
    for tl, rl in (("l1", "paper"), ("l2", "paper"), ("l1", "sin")):
        tcfg = T.TrainConfig(translation_loss=tl, rotation_loss=rl)
        state = T.create_train_state(cfg, tcfg, 0)
        st, _, _ = M.perceive_batch(state.params, batch, False, "gt")
        dp, dq = (np.asarray(x, np.float64) for x in M.predict_batch(state.params, st, batch["action"]))
        d = dp - batch["dp"]
        trans = np.abs(d).sum(-1) if tl == "l1" else 50.0 * (d * d).sum(-1)
        s2 = 1.0 - np.sum(dq * batch["dq"], -1) ** 2
        rot = s2 if rl == "paper" else np.sqrt(s2 + 1e-6) - 1e-3
        _, m = T.make_train_step(tcfg)(state, batch)
        np.testing.assert_allclose(float(m["loss_motion"]), np.mean(trans + rot), rtol=1e-4)
    with pytest.raises(ValueError, match="translation_loss"):
        T.TrainConfig(translation_loss="huber")
    with pytest.raises(ValueError, match="rotation_loss"):
        T.TrainConfig(rotation_loss="geodesic")
