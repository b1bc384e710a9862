"""`gphys_jax.augment.quarter_turn`: a turned example is the same example seen turned.

Checked against independent facts, not the function itself: the turned cameras see the turned objects
at the same pixels (pinhole projection); the push-frame 'xyz' model, whose inputs are relative to the
object and its push, has the same loss on the turned batch and predicts the turned motion; the
detector's targets (built by `losses.detection_targets` from boxes and occupancy) are the rot90 of the
original ones; four quarter turns are the identity.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as Rot

from gphys_jax import augment as A
from gphys_jax import geometry as geo
from gphys_jax import losses as L
from gphys_jax import model as M
from gphys_jax.train import model_batch
from test_model import tiny_cfg  # noqa: E402 (tests/gphys_jax is on sys.path under pytest)


@pytest.fixture(scope="module")
def ds(tiny_model_data):
    from envs.dataset import Dataset
    return Dataset(tiny_model_data, "train")


@pytest.fixture(scope="module")
def batch(ds):
    return model_batch(ds.make_batch(np.arange(4), 2, np.random.default_rng(0), with_view=True))


def test_turned_cameras_see_turned_objects_at_the_same_pixels(ds, batch):
    cfg = tiny_cfg(ds)
    for k in (1, 2, 3):
        t = A.quarter_turn(batch, k, cfg.grid)
        for b in range(2):
            for v in range(batch["T_wc"].shape[1]):
                uv0, z0 = geo.project(batch["K"][b, v], batch["T_wc"][b, v], batch["obj_pos"][b])
                uv1, z1 = geo.project(t["K"][b, v], t["T_wc"][b, v], t["obj_pos"][b])
                np.testing.assert_allclose(uv1, uv0, atol=2e-3)
                np.testing.assert_allclose(z1, z0, atol=1e-5)
        # the turn is a real one: positions moved by the turn about the grid centre (0, 0 for tiny)
        R = Rot.from_euler("z", 90 * k, degrees=True)
        np.testing.assert_allclose(t["obj_pos"], R.apply(np.asarray(batch["obj_pos"]).reshape(-1, 3)).reshape(
            batch["obj_pos"].shape) + np.r_[np.asarray(A.check_square_grid(cfg.grid)) * 0, 0], atol=1e-5)


def test_push_frame_xyz_loss_and_motion_are_invariant(ds, batch):
    p = M.init_params(tiny_cfg(ds, kind="xyz", xyz_push_frame=True), 0)
    v = jax.tree.map(lambda x: 300.0 * x if x.ndim == 2 and x.shape[-1] == 7 else x, p.variables)
    p = M.Params(v, p.config)                                   # cm-scale motions, so the test is not trivial
    parts0, _ = M.model_losses(p, batch)
    st0 = M.perceive(p, {k: batch[k][0] for k in ("obj_pos", "obj_quat", "obj_valid")})
    dp0, _ = M.predict(p, st0, batch["action"][0])
    for k in (1, 3):
        t = A.quarter_turn(batch, k, p.config.grid)
        parts1, _ = M.model_losses(p, t)
        np.testing.assert_allclose(parts1["motion"], parts0["motion"], rtol=1e-4)
        st1 = M.perceive(p, {kk: t[kk][0] for kk in ("obj_pos", "obj_quat", "obj_valid")})
        dp1, _ = M.predict(p, st1, t["action"][0])
        R = Rot.from_euler("z", 90 * k, degrees=True)
        assert np.abs(dp0).max() > 1e-3
        np.testing.assert_allclose(dp1, R.apply(np.asarray(dp0)), atol=1e-5)
    # and the world-frame xyz is not invariant (the check can fail)
    pw = p.with_config(xyz_push_frame=False)
    w0, _ = M.model_losses(pw, batch)
    w1, _ = M.model_losses(pw, A.quarter_turn(batch, 1, p.config.grid))
    assert abs(float(w1["motion"]) - float(w0["motion"])) > 1e-4 * abs(float(w0["motion"]))


def _targets(b, g):
    """The detector's training targets of batch b on grid g (`losses.detection_targets`)."""
    return L.detection_targets(jnp.asarray(b["obj_box"], jnp.float32), jnp.asarray(b["obj_valid"]), g.lo,
                               g.voxel_size, g.shape, jnp.asarray(b["obj_occ"]) >= 128)


def test_detection_targets_turn_with_the_grid(ds, batch):
    g = tiny_cfg(ds).grid
    t0 = _targets(batch, g)
    assert float(t0["center"].sum()) > 0 and float(t0["mask"].sum()) > 0
    for k in (1, 2, 3):
        t1 = _targets(A.quarter_turn(batch, k, g), g)
        for key in ("heatmap", "center", "mask"):
            np.testing.assert_allclose(t1[key], np.rot90(np.asarray(t0[key]), k, axes=(1, 2)), atol=1e-5)


def test_four_quarter_turns_are_the_identity_and_bad_grids_are_refused(ds, batch):
    g = tiny_cfg(ds).grid
    t = batch
    for _ in range(4):
        t = A.quarter_turn(t, 1, g)
    for key in ("T_wc", "obj_pos", "dp", "dq", "action", "obj_box"):
        np.testing.assert_allclose(np.asarray(t[key], np.float32), np.asarray(batch[key], np.float32), atol=1e-5)
    q, q0 = np.asarray(t["obj_quat"]), np.asarray(batch["obj_quat"])     # a full turn: q -> -q, one rotation
    assert np.minimum(np.abs(q - q0).max(-1), np.abs(q + q0).max(-1)).max() < 1e-5
    np.testing.assert_array_equal(t["obj_occ"], batch["obj_occ"])
    assert not np.allclose(A.quarter_turn(batch, 1, g)["action"], batch["action"])
    with pytest.raises(ValueError, match="square"):
        A.quarter_turn(batch, 1, geo.GridSpec((-0.3, -0.2, 0), (0.3, 0.2, 0.1), (30, 20, 5)))


def test_train_step_with_quarter_turns_runs(ds, batch):
    from gphys_jax import train as TL
    tcfg = TL.TrainConfig(augment="quarter_turns")
    state = TL.create_train_state(tiny_cfg(ds, kind="xyz"), tcfg, 0)    # the step's augmentation is kind-blind
    state, m = TL.make_train_step(tcfg)(state, batch)
    assert bool(m["isfinite"]) and int(state.step) == 1
    with pytest.raises(ValueError, match="augment"):
        TL.TrainConfig(augment="flips")


def test_mirrored_cameras_see_mirrored_objects_at_mirrored_pixels(ds, batch):
    """The mirror flips each image left to right and its camera with it: a mirrored object projects to
    u -> W - u at the same row and depth, the camera frames stay proper rotations, and the flipped
    image holds at that pixel what the original held at u (no interpolation)."""
    g = tiny_cfg(ds).grid
    t = A.mirror(batch, g)
    W = batch["rgb"].shape[-2]
    cy = 0.5 * (g.lo[1] + g.hi[1])
    np.testing.assert_allclose(t["obj_pos"][..., 1], 2 * cy - np.asarray(batch["obj_pos"])[..., 1], atol=1e-6)
    for b in range(2):
        for v in range(batch["T_wc"].shape[1]):
            uv0, z0 = geo.project(batch["K"][b, v], batch["T_wc"][b, v], batch["obj_pos"][b])
            uv1, z1 = geo.project(t["K"][b, v], t["T_wc"][b, v], t["obj_pos"][b])
            np.testing.assert_allclose(uv1[:, 0], W - np.asarray(uv0)[:, 0], atol=2e-3)
            np.testing.assert_allclose(uv1[:, 1], uv0[:, 1], atol=2e-3)
            np.testing.assert_allclose(z1, z0, atol=1e-5)
            R = np.asarray(t["T_wc"][b, v, :3, :3], np.float64)
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
            assert np.linalg.det(R) > 0.999
            for (u, vv), z in zip(np.asarray(uv0), np.asarray(z0)):   # object centres inside the image
                if z > 0 and 0 <= u < W and 0 <= vv < batch["rgb"].shape[-3]:
                    j, i = int(u), int(vv)
                    np.testing.assert_array_equal(t["rgb"][b, v, i, W - 1 - j], batch["rgb"][b, v, i, j])
                    assert float(t["depth"][b, v, i, W - 1 - j]) == float(batch["depth"][b, v, i, j])
    # a principal point off the centre (the renderer's is at W / 2) moves to W - cx
    off = dict(batch, K=np.asarray(batch["K"]).copy())
    off["K"][..., 0, 2] += 3.25
    t = A.mirror(off, g)
    uv0, _ = geo.project(off["K"][0, 0], off["T_wc"][0, 0], off["obj_pos"][0])
    uv1, _ = geo.project(t["K"][0, 0], t["T_wc"][0, 0], t["obj_pos"][0])
    np.testing.assert_allclose(uv1[:, 0], W - np.asarray(uv0)[:, 0], atol=2e-3)


def test_mirror_of_rotations_and_motions_vs_scipy(ds, batch):
    """Quaternions mirror as rotation matrices do, R -> S R S with S = diag(1, -1, 1); dp's y flips."""
    g = tiny_cfg(ds).grid
    t = A.mirror(batch, g)
    S = np.diag([1.0, -1.0, 1.0])
    for key in ("obj_quat", "dq"):
        q0 = np.asarray(batch[key], np.float64).reshape(-1, 4)
        q1 = np.asarray(t[key], np.float64).reshape(-1, 4)
        R0 = Rot.from_quat(q0[:, [1, 2, 3, 0]]).as_matrix()
        R1 = Rot.from_quat(q1[:, [1, 2, 3, 0]]).as_matrix()
        np.testing.assert_allclose(R1, S @ R0 @ S, atol=1e-5)
    np.testing.assert_allclose(t["dp"], np.asarray(batch["dp"]) * np.r_[1.0, -1.0, 1.0], atol=1e-7)
    a0, a1 = np.asarray(batch["action"]), np.asarray(t["action"])
    cy = 0.5 * (g.lo[1] + g.hi[1])
    np.testing.assert_allclose(a1[:, [0, 2]], a0[:, [0, 2]])
    np.testing.assert_allclose(a1[:, [1, 3]], 2 * cy - a0[:, [1, 3]], atol=1e-6)


def test_detection_targets_mirror_with_the_grid(ds, batch):
    g = tiny_cfg(ds).grid
    t0, t1 = _targets(batch, g), _targets(A.mirror(batch, g), g)
    for key in ("heatmap", "center", "mask"):
        np.testing.assert_allclose(t1[key], np.flip(np.asarray(t0[key]), 2), atol=1e-5)


def test_the_eight_symmetries_form_the_square_grids_group(ds, batch):
    """Mirroring twice is the identity; symmetry 0..3 are the quarter turns; all 8 move the objects to
    8 different places (the group has 8 elements); a mirror conjugates a turn to its inverse."""
    g = tiny_cfg(ds).grid
    twice = A.mirror(A.mirror(batch, g), g)
    for key in ("rgb", "depth", "K", "T_wc", "obj_pos", "obj_quat", "dp", "dq", "action", "obj_box", "obj_occ",
                "view_rgb", "view_K", "view_T_wc"):
        np.testing.assert_allclose(np.asarray(twice[key], np.float32), np.asarray(batch[key], np.float32),
                                   atol=1e-5, err_msg=key)
    for k in range(4):
        np.testing.assert_allclose(A.symmetry(batch, k, g)["obj_pos"], A.quarter_turn(batch, k, g)["obj_pos"],
                                   atol=1e-6)
    pos = [np.asarray(A.symmetry(batch, s, g)["obj_pos"]) for s in range(8)]
    assert min(np.abs(pos[i] - pos[j]).max() for i in range(8) for j in range(i)) > 1e-3
    mt = A.quarter_turn(A.mirror(batch, g), 1, g)                   # M T1 = T3 M (dihedral relation)
    tm = A.mirror(A.quarter_turn(batch, 3, g), g)
    for key in ("obj_pos", "T_wc", "action", "dp"):
        np.testing.assert_allclose(mt[key], tm[key], atol=1e-5, err_msg=key)


def test_dihedral_augmentation_in_the_train_step(ds, batch):
    """TrainConfig(augment='dihedral') trains (finite losses) and draws mirrored batches: over a few
    steps the step's rng picks both mirrored and unmirrored symmetries."""
    import jax.random as jr
    from gphys_jax import train as T
    g = tiny_cfg(ds).grid
    draws = {int(jr.randint(jr.fold_in(jr.fold_in(jr.PRNGKey(0), i), 1), (), 0, 8)) >= 4 for i in range(16)}
    assert draws == {True, False}
    out = A.random_symmetry(batch, jr.PRNGKey(3), g, "dihedral")
    assert set(out) == set(batch) and all(np.asarray(out[k]).shape == np.asarray(batch[k]).shape for k in batch)
    with pytest.raises(ValueError, match="augment"):
        A.random_symmetry(batch, jr.PRNGKey(3), g, "mirror")
    cfg = tiny_cfg(ds, kind="xyz")
    tcfg = T.TrainConfig(augment="dihedral")
    state = T.create_train_state(cfg, tcfg, 0)
    _, m = T.make_train_step(tcfg)(state, batch)
    assert bool(m["isfinite"]) and np.isfinite(float(m["loss"]))
