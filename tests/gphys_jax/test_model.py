"""Tests for gphys_jax.model and gphys_jax.action: perceive/predict API, input errors, action fields,
detector decoding, detection metrics against hand-computed values, and a geometry-consistency check
of the scene memory across camera subsets (untrained model: the geometry does the work)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import action as A
from gphys_jax import geometry as geo
from gphys_jax import model as M
from gphys_jax.kinds.core import crop_scaled
from gphys_jax.kinds.ours import GeometryAwareNet


# jitted: op by op, each 'ours' head compiles a hundred single-op programs
_predict = jax.jit(M.predict)


@pytest.fixture(scope="module")
def ds(tiny_model_data):
    from envs.dataset import Dataset
    return Dataset(tiny_model_data, "train")


def tiny_cfg(ds, **kw):
    c = ds.config
    lo, vs, sh = tuple(c["grid_lo"]), c["voxel_size"], tuple(c["grid_shape"])
    grid = geo.GridSpec(lo, tuple(l + s * vs for l, s in zip(lo, sh)), sh)
    base = dict(grid=grid, image_hw=tuple(c["image_size"]), num_objects=ds.n_objects,
                unet2d_features=(8, 16), feat2d=8, unet3d_channels=(8, 16), feat_view=8, feat=8, crop_size=8,
                det_features=8, dyn_channels=(16, 16, 32, 32), dyn_hidden=64, view_hw=(16, 16), view_planes=4,
                view_features=(16, 8))
    base.update(kw)
    return M.ModelConfig(**base)


def observation(ds, views, traj=0, t=0):
    a = ds.trajectory(traj)
    v = np.asarray(views)
    return {"rgb": np.asarray(a["rgb"][t, v]), "depth": np.asarray(a["depth"][t, v], np.float32) * 1e-3,
            "K": np.asarray(a["K"][v]), "T_wc": np.asarray(a["T_wc"][v]),
            "obj_pos": np.asarray(a["obj_pos"][t]), "obj_quat": np.asarray(a["obj_quat"][t]),
            "obj_valid": np.asarray(a["obj_valid"])}, a


@pytest.fixture(scope="module")
def params(ds):
    return M.init_params(tiny_cfg(ds), 0)


def filled_params(cfg, seed=0):
    """Params of cfg's shapes filled from numpy (kernels ~ N(0, 1/fan_in), norm scales 1, the rest 0):
    for a test that needs the shapes and some weights of a variant, not its initialisers (no init compile)."""
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = jax.tree_util.keystr(path)
        if name.endswith("['kernel']"):
            return jnp.asarray(rng.normal(size=leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1])), leaf.dtype)
        return jnp.ones(leaf.shape, leaf.dtype) if name.endswith("['scale']") else jnp.zeros(leaf.shape, leaf.dtype)
    return M.Params(jax.tree_util.tree_map_with_path(fill, jax.eval_shape(lambda: M.init_params(cfg, 0).variables)),
                    cfg)


def test_perceive_one_and_three_views_same_shapes(ds, params):
    cfg = params.config
    s1 = M.perceive(params, observation(ds, [1])[0])
    s3 = M.perceive(params, observation(ds, [0, 1, 3])[0])
    O, S, F = cfg.num_objects, cfg.crop_size, cfg.feat
    for s in (s1, s3):
        assert s.memory.shape == cfg.grid.shape + (F,)
        assert s.pos.shape == (O, 3) and s.quat.shape == (O, 4) and s.valid.shape == (O,)
        assert s.crops.shape == (O, S, S, S, F) and s.masks.shape == (O, S, S, S)
        assert all(bool(jnp.all(jnp.isfinite(x))) for x in (s.memory, s.crops, s.masks))
    assert jax.tree.map(jnp.shape, s1) == jax.tree.map(jnp.shape, s3)
    assert not np.allclose(s1.memory, s3.memory)  # more views, different memory


def test_predict_vmaps_over_actions_and_masks_invalid(ds, params):
    obs, _ = observation(ds, [0, 1])
    obs["obj_valid"] = np.array([True, False])
    st = M.perceive(params, obs)
    acts = jnp.array([[-0.1, 0.0, 0.0, 0.0], [0.0, -0.1, 0.0, 0.05], [0.1, 0.1, 0.0, 0.0]])
    dp, dq = jax.jit(jax.vmap(M.predict, in_axes=(None, None, 0)))(params, st, acts)
    assert dp.shape == (3, 2, 3) and dq.shape == (3, 2, 4)
    np.testing.assert_allclose(np.linalg.norm(dq, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(dp[:, 1], 0.0)
    np.testing.assert_array_equal(dq[:, 1], [[1, 0, 0, 0]] * 3)
    dp0, _ = _predict(params, st, acts[0])
    np.testing.assert_allclose(dp0, dp[0], atol=1e-6)


def test_with_config_changes_only_the_config(params):
    other = params.with_config(rollout_background=not params.config.rollout_background)
    assert other.config.rollout_background != params.config.rollout_background
    assert other.config.grid == params.config.grid and params.config.rollout_background is not None
    assert other.variables is params.variables
    with pytest.raises(TypeError):
        params.with_config(no_such_option=1)


def test_bad_observation_names_key_and_shape(ds, params):
    obs, _ = observation(ds, [0, 1])
    bad = dict(obs)
    del bad["depth"]
    with pytest.raises(ValueError, match="'depth'"):
        M.perceive(params, bad)
    bad = dict(obs, rgb=obs["rgb"][:, :32, :32])
    with pytest.raises(ValueError, match=r"'rgb'.*\(2, 32, 32, 3\)"):
        M.perceive(params, bad)
    bad = dict(obs, K=obs["K"][:1])
    with pytest.raises(ValueError, match="'K'.*views"):
        M.perceive(params, bad)
    bad = dict(obs, obj_pos=obs["obj_pos"][:1])
    with pytest.raises(ValueError, match="'obj_pos'"):
        M.perceive(params, bad)
    with pytest.raises(ValueError, match="missing key 'obj_pos'"):
        M.perceive(params, {k: v for k, v in obs.items() if not k.startswith("obj_")})
    # detected boxes need no gt objects
    pd = M.Params(params.variables, tiny_cfg(ds, boxes="detected"))
    s = M.perceive(pd, {k: v for k, v in obs.items() if not k.startswith("obj_")})
    assert s.pos.shape == (2, 3)


def test_xyz_kind_same_api(ds):
    p = M.init_params(tiny_cfg(ds, kind="xyz"), 1)
    obs, _ = observation(ds, [0])
    st = M.perceive(p, {k: obs[k] for k in ("obj_pos", "obj_quat", "obj_valid")})
    dp, dq = _predict(p, st, jnp.array([-0.1, 0.0, 0.0, 0.0]))
    assert dp.shape == (2, 3) and dq.shape == (2, 4)
    assert {"ours", "ours-depth", "xyz", "2d-multiview"} <= set(M.MODEL_KINDS)   # the paper's four, by name
    with pytest.raises(ValueError, match="missing key 'obj_quat'"):
        M.perceive(p, {"obj_pos": obs["obj_pos"], "obj_valid": obs["obj_valid"]})
    # no masks: the planner's footprint radii are the observation's gt radii, else its default
    from gphys_jax import mpc
    assert st.radius is None
    np.testing.assert_allclose(mpc.state_fields(st)[3], mpc.PlannerConfig().default_radius)
    st_r = M.perceive(p, {**{k: obs[k] for k in ("obj_pos", "obj_quat", "obj_valid")},
                          "obj_radius": np.array([0.07, 0.03], np.float32)})
    np.testing.assert_allclose(mpc.state_fields(st_r)[3], [0.07, 0.03])
    np.testing.assert_allclose(_predict(p, st_r, jnp.array([-0.1, 0.0, 0.0, 0.0]))[0], dp)   # same motion
    with pytest.raises(ValueError, match="obj_radius"):
        M.perceive(p, {**{k: obs[k] for k in ("obj_pos", "obj_quat", "obj_valid")}, "obj_radius": np.ones(3)})


def test_action_fields_capsule_and_flow():
    a = jnp.array([-0.1, 0.0, 0.1, 0.0])
    pts = jnp.array([[0.0, 0.0, 0.05],     # on the line, inside the rod's height span
                     [0.0, 0.005, 0.02],    # inside the radius
                     [0.0, 0.05, 0.02],     # 5 cm to the side
                     [0.2, 0.0, 0.02],      # beyond the end
                     [0.0, 0.0, 0.2]])      # above the effector
    f = A.action_fields(pts, a, radius=0.01, height=0.02, softness=0.002, flow_scale=10.0, length=0.1)
    mask = np.asarray(f[:, 0])
    assert mask[0] > 0.99 and mask[1] > 0.9 and mask[2] < 1e-6 and mask[3] < 1e-6 and mask[4] < 1e-6
    np.testing.assert_allclose(f[0, 1:], [2.0 * mask[0], 0.0, 0.0], atol=1e-5)  # (x1 - x0) * 10 dm * mask
    np.testing.assert_allclose(f[2, 1:], 0.0, atol=1e-6)
    # pure and vmappable over actions
    g = jax.jit(jax.vmap(lambda act: A.action_fields(pts, act, 0.01, 0.02, 0.002)))(jnp.stack([a, -a]))
    assert g.shape == (2, 5, 4)
    d = A.capsule_distance(jnp.array([[0.0, 0.03, 0.02]]), a, 0.02)
    np.testing.assert_allclose(d, [0.03], atol=1e-6)
    c = A.crop_points(jnp.zeros(3), 4, (0.01, 0.01, 0.01), 2.0)
    np.testing.assert_allclose(c[0, 0, 0], [-0.03, -0.03, -0.03], atol=1e-7)


def test_crop_scaled_matches_geometry_crop():
    grid = geo.GridSpec((-0.32, -0.32, -0.02), (0.32, 0.32, 0.14), (32, 32, 8))
    vol = jax.random.normal(jax.random.PRNGKey(0), (32, 32, 8, 3))
    c = jnp.array([0.013, -0.05, 0.04])
    a = crop_scaled(vol, grid, c, 6, 1.0)
    pts = A.crop_points(c, 6, grid.voxel_size, 1.0)
    b = geo.trilinear(vol, geo.world_to_voxel(grid, pts))
    np.testing.assert_allclose(a, b, atol=1e-5)
    s2 = crop_scaled(vol, grid, c, 4, 2.0)   # every other voxel of a size-7 crop at scale 1
    s1 = crop_scaled(vol, grid, c, 7, 1.0)
    np.testing.assert_allclose(s2, s1[::2, ::2, ::2], atol=1e-5)


def test_decode_detections_recovers_a_box():
    grid = geo.GridSpec((-0.32, -0.32, -0.02), (0.32, 0.32, 0.14), (16, 16, 4))
    cfg = M.ModelConfig(grid=grid, image_hw=(64, 64), num_objects=2, unet3d_channels=(8, 16))
    X, Y, Z = grid.shape
    heat = jnp.full((1, X, Y, Z), -8.0).at[0, 5, 9, 1].set(4.0).at[0, 6, 9, 1].set(2.0)
    size = jnp.zeros((1, X, Y, Z, 3)).at[0, 5, 9, 1].set(jnp.array([2.0, 3.0, 1.5]))
    off = jnp.zeros((1, X, Y, Z, 3)).at[0, 5, 9, 1].set(jnp.array([0.25, -0.25, 0.0]))
    boxes, scores, valid = M.decode_detections({"heatmap": heat, "size": size, "offset": off}, cfg)
    assert bool(valid[0, 0]) and not bool(valid[0, 1])  # the neighbour is not a local maximum
    ctr = geo.voxel_to_world(grid, jnp.array([5.25, 8.75, 1.0]))
    np.testing.assert_allclose(0.5 * (boxes[0, 0, 0] + boxes[0, 0, 1]), ctr, atol=1e-6)
    np.testing.assert_allclose(boxes[0, 0, 1] - boxes[0, 0, 0], jnp.array([2.0, 3.0, 1.5]) * 0.04, atol=1e-6)
    masks = M.instance_masks(jnp.where(heat > 0, 1.0, -1.0), boxes, valid, grid)
    assert masks.shape == (1, 2, X, Y, Z) and bool(masks[0, 0, 5, 9, 1]) and not bool(masks[0, 1].any())


def test_detection_metrics_hand_computed():
    unit = np.array([[0, 0, 0], [1, 1, 1]], float)
    gt = np.stack([unit, unit + 5])[None]                    # 2 gt boxes in one scene
    gv = np.array([[True, True]])
    # detections: exact match on gt0 (0.9), a false positive (0.8), half-overlap on gt1 (0.7)
    half = unit + np.array([5.0, 5.0, 5.5])                  # IoU with gt1 = 0.5 / 1.5 = 1/3
    pb = np.stack([unit, unit + 20, half])[None]
    ps = np.array([[0.9, 0.8, 0.7]])
    pv = np.ones((1, 3), bool)
    m = M.detection_metrics(pb, ps, pv, gt, gv)
    # IoU >= 0.25: TP, FP, TP -> precision 1, 1/2, 2/3 at recall .5, .5, 1: AP = .5*1 + .5*(2/3)
    assert m["ap@0.25"] == pytest.approx(0.5 + 0.5 * 2 / 3)
    # IoU >= 0.5: TP, FP, FP -> AP = 0.5
    assert m["ap@0.5"] == pytest.approx(0.5)
    perfect = M.detection_metrics(gt, np.array([[0.5, 0.4]]), gv, gt, gv)
    assert perfect["ap@0.5"] == pytest.approx(1.0)
    occ = np.zeros((1, 2, 4, 4, 4), bool)
    occ[0, 0, :2] = True
    occ[0, 1, 2:] = True
    pm = np.zeros((1, 3, 4, 4, 4), bool)
    pm[0, 0, :2] = True            # matches gt0 exactly
    pm[0, 2, 3:] = True            # half of gt1
    mi = M.detection_metrics(pb, ps, pv, gt, gv, pm, occ)["mask_iou"]
    assert mi == pytest.approx((1.0 + 0.5) / 2)



def test_mask_iou_two_overlapping_voxel_boxes_one_third():
    """Hand-made masks on a 6x6x4 grid: gt = voxels x in [0, 4), pred = x in [2, 6) (same y, z):
    intersection 2/6 of the union -> IoU 1/3, whatever encoding the gt occupancy comes in. The pred
    mask goes through `instance_masks` (logits + detected box), as in the evaluator."""
    grid = geo.GridSpec((0.0, 0.0, 0.0), (0.06, 0.06, 0.04), (6, 6, 4))     # 1 cm voxels
    occ = np.zeros((1, 1, 6, 6, 4), np.uint8)
    occ[0, 0, 0:4, 1:3, 0:2] = 255
    occ[0, 0, 4, 1:3, 0:2] = 1          # grazed (1/255 occupied): not occupied at the 0.5 threshold
    logits = np.full((1, 6, 6, 4), -5.0, np.float32)
    logits[0, 2:6, 1:3, 0:2] = 5.0
    box = jnp.asarray([[[[0.02, 0.01, 0.0], [0.06, 0.03, 0.02]]]], jnp.float32)   # pred's own box
    valid = jnp.ones((1, 1), bool)
    pm = np.asarray(M.instance_masks(jnp.asarray(logits), box, valid, grid))
    assert pm.sum() == 16                                                      # 4 x 2 x 2 voxels
    gtb = np.array([[[[0.0, 0.01, 0.0], [0.04, 0.03, 0.02]]]])
    for gt in (occ, occ >= 128, occ.astype(np.float32) / 255.0):
        m = M.detection_metrics(np.asarray(box), np.ones((1, 1)), np.ones((1, 1), bool), gtb,
                                np.ones((1, 1), bool), pm, gt)
        assert m["mask_iou"] == pytest.approx(1.0 / 3.0), gt.dtype
    with pytest.raises(ValueError, match="same scenes / grid"):
        M.detection_metrics(np.asarray(box), np.ones((1, 1)), np.ones((1, 1), bool), gtb,
                            np.ones((1, 1), bool), pm[:, :, :3], occ)


def test_mask_loss_pos_weight_known_value():
    """BCE with occupied voxels weighted `pos_weight`: known value; detection_loss passes it on, and by
    default balances occupied against empty voxels (plain BCE's optimum on a ~1%-occupied grid is the
    empty mask the quickstart's head predicted: mask IoU 0)."""
    from gphys_jax import losses as L
    v = L.mask_bce_loss(jnp.zeros((1, 2)), jnp.array([[1, 0]]), pos_weight=3.0)
    np.testing.assert_allclose(float(v), (3.0 + 1.0) / 2 * np.log(2.0), rtol=1e-5)
    z = jnp.zeros((1, 2))
    pred = {"heatmap": z, "size": jnp.zeros((1, 2, 3)), "offset": jnp.zeros((1, 2, 3)), "mask": z}
    tgt = {"heatmap": z, "center": z, "size": jnp.zeros((1, 2, 3)), "offset": jnp.zeros((1, 2, 3)),
           "mask": jnp.array([[1.0, 0.0]])}
    dice = float(L.mask_dice_loss(z, tgt["mask"]))
    got = float(L.detection_loss(pred, tgt, mask_pos_weight=3.0)[1]["mask"])
    np.testing.assert_allclose(got, 2.0 * np.log(2.0) + dice, rtol=1e-5)
    # default: classes balanced per batch (1 occupied, 1 empty voxel -> weight 1)
    bal = float(L.detection_loss(pred, tgt)[1]["mask"])
    np.testing.assert_allclose(bal, np.log(2.0) + dice, rtol=1e-5)


def _centered_cos(a, b, ma, mb):
    a, b = a - ma, b - mb
    return float(np.mean(np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) + 1e-9)))


def test_memory_is_consistent_across_camera_subsets(ds, params):
    """Same scene, disjoint camera pairs (0, 1) vs (2, 3): M's features at the occupied voxels agree
    across the two subsets better than a per-view 2D representation's features of the same voxels
    (the 2D feature map of the subset's first view at each voxel's projection). Untrained model: the
    agreement comes from unprojection into the world grid, not from learning. Measured: 0.55 vs 0.41
    (mean centred cosine). Note: 2D features at the objects' *centre* pixels, averaged over each
    subset's views, agree more (0.74): object colour is view-invariant at the centre pixel."""
    cfg = params.config
    obsA, a = observation(ds, [0, 1])
    obsB, _ = observation(ds, [2, 3])
    mA = np.asarray(M.perceive(params, obsA).memory)
    mB = np.asarray(M.perceive(params, obsB).memory)
    occ = np.asarray(a["obj_occ"][0]).max(0) > 0   # any part of a voxel occupied (4 cm voxels)
    assert occ.sum() >= 2
    ours = _centered_cos(mA[occ], mB[occ], mA.reshape(-1, cfg.feat).mean(0), mB.reshape(-1, cfg.feat).mean(0))

    net = GeometryAwareNet(cfg)
    H, W = cfg.image_hw

    pts = np.asarray(cfg.grid.centres())[occ]                                # occupied voxel centres

    def feats2d(obs):
        """A 2D model's features of the occupied voxels: the subset's first view's 2D feature map at
        each voxel's projected pixel (what a per-view 2D representation knows about that 3D point)."""
        x = np.concatenate([obs["rgb"] / 255.0, obs["depth"][..., None]], -1).astype(np.float32)
        f = np.asarray(net.apply(params.variables, jnp.asarray(x), method=lambda m, x: m.unet2d(x)))
        h, w = f.shape[1:3]
        k = geo.strided_intrinsics(jnp.asarray(obs["K"][0]), (H, W), (h, w))   # the conv tower's grid
        uv, _ = geo.project(k, jnp.asarray(obs["T_wc"][0]), jnp.asarray(pts))
        return np.asarray(geo.bilinear_image(jnp.asarray(f[0]), uv)), f[0].reshape(-1, f.shape[-1]).mean(0)

    fA, gA = feats2d(obsA)
    fB, gB = feats2d(obsB)
    base = _centered_cos(fA, fB, gA, gB)
    print(f"mean centred cosine similarity across camera subsets: memory {ours:.3f} vs 2D features {base:.3f}")
    assert ours > base
    assert ours > 0.3


def test_push_vector_option_enters_only_the_dense_layer(ds, params):
    """`dyn_push_vector`: the head's dense layer gets 4 more inputs, 10 * (push - object xy) in dm; with
    those 4 kernel rows zeroed the model is exactly the default one with the same other weights."""
    pos = jnp.array([[[0.1, -0.05, 0.03], [0.0, 0.2, 0.04]]])
    a = jnp.array([[0.05, -0.05, 0.15, 0.0]])
    np.testing.assert_allclose(M.push_vector(pos, a)[0], [[-0.5, 0.0, 0.5, 0.5], [0.5, -2.5, 1.5, -2.0]], atol=1e-6)
    pv = filled_params(tiny_cfg(ds, dyn_push_vector=True))
    k0 = params.variables["params"]["dynamics"]["fc"]["kernel"]
    k1 = pv.variables["params"]["dynamics"]["fc"]["kernel"]
    assert k1.shape == (k0.shape[0] + 4, k0.shape[1])
    v = jax.tree.map(lambda x: x, params.variables)                      # default weights, fc widened
    v["params"]["dynamics"]["fc"]["kernel"] = jnp.concatenate([k0, jnp.zeros((4, k0.shape[1]))], 0)
    zero = M.Params(v, pv.config)
    obs, _ = observation(ds, [0, 1])
    st = M.perceive(params, obs)
    acts = jnp.array([[-0.1, 0.0, 0.0, 0.0], [0.0, -0.1, 0.0, 0.05]])
    for act in acts:
        np.testing.assert_allclose(_predict(zero, st, act)[0], _predict(params, st, act)[0], atol=1e-6)
    v["params"]["dynamics"]["fc"]["kernel"] = k1.at[:-4].set(k0)        # now the push rows count
    moved = M.Params(v, pv.config)
    assert not np.allclose(_predict(moved, st, acts[0])[0], _predict(params, st, acts[0])[0], atol=1e-6)


def test_push_frame_against_scipy():
    """push_frame turns the push into +x about each object's centre; from_push_frame maps a push-frame
    motion back to the world (checked with scipy's rotations, wxyz vs scipy's xyzw)."""
    from scipy.spatial.transform import Rotation as Rot

    pos = jnp.array([[[0.1, 0.0, 0.03], [0.0, 0.2, 0.05]]])
    a = jnp.array([[0.1, -0.05, 0.1, 0.05]])                            # from (0.1, -0.05) along +y, 10 cm
    yaw, act = M.push_frame(pos, a)
    np.testing.assert_allclose(yaw, [np.pi / 2], atol=1e-6)
    # about object 0 (0.1, 0): start (0, -0.05) -> (-0.05, 0); end (0, 0.05) -> (0.05, 0)
    np.testing.assert_allclose(act[0, 0], [0.05, 0.0, 0.15, 0.0], atol=1e-6)
    # about object 1 (0, 0.2): start (0.1, -0.25) -> (-0.25, -0.1)
    np.testing.assert_allclose(act[0, 1], [-0.25, 0.1, -0.15, 0.1], atol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(5):
        y = rng.uniform(-np.pi, np.pi)
        dp = rng.normal(size=3)
        r = Rot.from_rotvec(rng.normal(size=3) * 0.5)
        x, yy, z, w = r.as_quat()
        wp, wq = M.from_push_frame(jnp.asarray(dp, jnp.float32), jnp.array([w, x, yy, z], jnp.float32), jnp.float32(y))
        Rz = Rot.from_euler("z", y)
        np.testing.assert_allclose(wp, Rz.apply(dp), atol=1e-5)
        ref = (Rz * r * Rz.inv()).as_quat()
        got = np.array([wq[1], wq[2], wq[3], wq[0]])
        assert min(np.abs(got - ref).max(), np.abs(got + ref).max()) < 1e-5


def test_push_frame_model_is_equivariant_to_yaw(ds, params):
    """With `dyn_push_frame`, turning an object's crop and the push by 90 degrees about the object turns
    the predicted motion by the same 90 degrees (exactly: a lattice rotation); the default head is not."""
    from scipy.spatial.transform import Rotation as Rot

    from gphys_jax.unroll import rotate_crop

    obs, _ = observation(ds, [0, 1])
    st = M.perceive(params, obs)
    voxel = jnp.asarray(st.grid.voxel_size, jnp.float32) * st.crop_scale
    q90 = geo.quat_from_yaw(jnp.float32(np.pi / 2))
    st2 = st.replace(crops=st.crops.at[0].set(rotate_crop(st.crops[0], q90, voxel)))
    c = np.asarray(st.pos[0, :2])
    a = np.array([c[0] - 0.06, c[1] - 0.01, c[0] + 0.02, c[1] + 0.015], np.float32)
    r90 = lambda v: c + np.array([-(v[1] - c[1]), v[0] - c[0]])  # noqa: E731
    a2 = np.concatenate([r90(a[:2]), r90(a[2:])]).astype(np.float32)
    Rz = Rot.from_euler("z", 90, degrees=True)

    def turned(p):
        dp1, dq1 = _predict(p, st, a)
        dp2, dq2 = _predict(p, st2, a2)
        want_q = (Rz * Rot.from_quat(np.asarray(dq1[0])[[1, 2, 3, 0]]) * Rz.inv()).as_quat()
        got_q = np.asarray(dq2[0])[[1, 2, 3, 0]]
        return (np.abs(np.asarray(dp2[0]) - Rz.apply(np.asarray(dp1[0]))).max(),
                min(np.abs(got_q - want_q).max(), np.abs(got_q + want_q).max()), np.abs(np.asarray(dp1[0])).max())

    def loud(p):   # the output layer x 300, so an untrained head predicts cm-scale motions and turns
        v = jax.tree.map(lambda x: x, p.variables)
        v["params"]["dynamics"]["head"] = jax.tree.map(lambda x: 300.0 * x, v["params"]["dynamics"]["head"])
        return M.Params(v, p.config)

    pf = loud(M.init_params(tiny_cfg(ds, dyn_push_frame=True), 0))
    err_p, err_q, scale = turned(pf)
    assert scale > 1e-3 and err_p < 1e-4 * scale and err_q < 1e-4, (err_p, err_q, scale)
    # and it rolls out vmapped over candidates (the planner's call); step 1 is predict's motion
    from gphys_jax.unroll import rollout
    cands = jnp.stack([jnp.stack([a, a]), jnp.stack([a2, a])])
    out = jax.jit(jax.vmap(rollout, in_axes=(None, None, 0)))(pf, st, cands)
    assert out["dp"].shape == (2, 2, st.pos.shape[0], 3) and bool(jnp.all(jnp.isfinite(out["dp"])))
    np.testing.assert_allclose(out["dp"][0, 0], _predict(pf, st, a)[0], atol=1e-6)
    err_p0, _, scale0 = turned(loud(params))
    assert scale0 > 1e-3 and err_p0 > 0.05 * scale0, (err_p0, scale0)   # the world-frame head is not equivariant


def test_xyz_push_frame_is_equivariant_to_yaw(ds):
    """'xyz' with `xyz_push_frame`: turning the whole scene (both objects' poses and the push) by an
    arbitrary yaw about a point turns both predicted motions by that yaw; the world-frame MLP does not."""
    from scipy.spatial.transform import Rotation as Rot

    pos = np.array([[0.05, -0.02, 0.03], [0.16, 0.04, 0.04]], np.float32)
    quat = np.array([[np.cos(0.2), 0, 0, np.sin(0.2)], [np.cos(-0.5), 0, 0, np.sin(-0.5)]], np.float32)
    a = np.array([-0.04, -0.05, 0.1, 0.0], np.float32)
    th = 1.1
    Rz = Rot.from_euler("z", th)
    c = np.array([0.02, 0.01, 0.0])
    pos2 = (Rz.apply(pos - c) + c).astype(np.float32)
    quat2 = (Rz * Rot.from_quat(quat[:, [1, 2, 3, 0]])).as_quat()[:, [3, 0, 1, 2]].astype(np.float32)
    a2 = np.concatenate([Rz.apply([*a[:2] - c[:2], 0])[:2] + c[:2], Rz.apply([*a[2:] - c[:2], 0])[:2] + c[:2]])

    def err(push_frame):
        p = M.init_params(tiny_cfg(ds, kind="xyz", xyz_push_frame=push_frame), 1)
        v = jax.tree.map(lambda x: 300.0 * x if x.ndim == 2 and x.shape[-1] == 7 else x, p.variables)
        p = M.Params(v, p.config)                          # output layer x 300: cm-scale motions
        st = lambda P, Q: M.perceive(p, {"obj_pos": P, "obj_quat": Q, "obj_valid": np.array([True, True])})  # noqa: E731
        dp1, dq1 = _predict(p, st(pos, quat), a)
        dp2, dq2 = _predict(p, st(pos2, quat2), a2.astype(np.float32))
        want_q = (Rz * Rot.from_quat(np.asarray(dq1)[:, [1, 2, 3, 0]]) * Rz.inv()).as_quat()
        got_q = np.asarray(dq2)[:, [1, 2, 3, 0]]
        eq = np.minimum(np.abs(got_q - want_q).max(-1), np.abs(got_q + want_q).max(-1)).max()
        return np.abs(np.asarray(dp2) - Rz.apply(np.asarray(dp1))).max(), eq, np.abs(np.asarray(dp1)).max()

    e_p, e_q, scale = err(True)
    assert scale > 1e-3 and e_p < 1e-4 * scale + 1e-7 and e_q < 1e-4, (e_p, e_q, scale)
    e_p0, _, scale0 = err(False)
    assert e_p0 > 0.05 * scale0, (e_p0, scale0)


def test_mask_input_option_adds_the_detectors_mask_as_a_channel(ds, params):
    """`dyn_mask_input`: M gets one more channel, sigmoid of the detector's mask logits; the other F
    channels are the default model's (same tower weights); the head's first conv takes F + 1 + 4
    inputs; and no gradient of the predicted motion reaches the mask head through that channel."""
    mi = filled_params(tiny_cfg(ds, dyn_mask_input=True))
    F = params.config.feat
    k0 = params.variables["params"]["dynamics"]["conv0"]["kernel"]
    k1 = mi.variables["params"]["dynamics"]["conv0"]["kernel"]
    assert k1.shape[-2] == k0.shape[-2] + 1
    v = dict(mi.variables)
    v["params"] = {**params.variables["params"], "dynamics": mi.variables["params"]["dynamics"]}
    mi = M.Params(v, mi.config)                                          # default towers, widened head
    obs, _ = observation(ds, [0, 1])
    batch = {k: jnp.asarray(x)[None] for k, x in obs.items()}
    perceive = jax.jit(M.perceive_batch)        # jitted: op-by-op, this test took 2 min on 2 cores
    st0, _, _ = perceive(params, batch)
    st1, aux, _ = perceive(mi, batch)
    assert st1.memory.shape[-1] == F + 1 and st1.crops.shape[-1] == F + 1
    np.testing.assert_allclose(st1.memory[..., :F], st0.memory, atol=1e-6)
    np.testing.assert_allclose(st1.memory[..., F], jax.nn.sigmoid(aux["det"]["mask"]), atol=1e-6)
    act = jnp.array([[-0.1, 0.0, 0.0, 0.0]])

    def motion(sub):    # the gradient w.r.t. the detector and the aggregate tower only (compile 25 s -> 15 s)
        v = dict(mi.variables)
        v["params"] = {**mi.variables["params"], **sub}
        p = M.Params(v, mi.config)
        st, _, _ = M.perceive_batch(p, batch)
        return jnp.sum(M.predict_batch(p, st, act)[0])

    g = jax.jit(jax.grad(motion))({k: mi.variables["params"][k] for k in ("detector", "agg3d")})
    assert all(float(jnp.abs(x).max()) == 0.0 for x in jax.tree.leaves(g["detector"]))
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(g["agg3d"])) > 0.0   # M still learns from it
    dp = _predict(mi, jax.tree.map(lambda x: x[0], st1), act[0])[0]
    assert bool(jnp.all(jnp.isfinite(dp)))


def test_kinds_declare_what_they_have():
    """Each kind says what it has, and callers ask it instead of naming kinds. The table is the paper's
    models: ours and ours-depth unroll on 3D crops with a detector and view prediction, from RGB-D or depth;
    the two baselines feed poses back and read the objects' poses from the observation."""
    want = {"ours": ("features", True, True, False, "rgbd", "dyn_push_frame"),
            "ours-depth": ("features", True, True, False, "depth", "dyn_push_frame"),
            "xyz": ("poses", False, False, True, "poses", "xyz_push_frame"),
            "2d-multiview": ("poses", False, False, True, "rgbd", "mv_push_frame")}
    for name, w in want.items():
        k = M.kind_of(name)
        assert (k.rollout_mode, k.has_detector, k.has_view_prediction, k.needs_object_poses, k.input,
                k.push_frame_field) == w, name
        assert k.push_frame_field in {f.name for f in __import__("dataclasses").fields(M.ModelConfig)}
    assert M.kind_of(M.ModelConfig(kind="xyz")) is M.MODEL_KINDS["xyz"]
    with pytest.raises(ValueError, match="unknown model kind 'nope'"):
        M.kind_of("nope")
    with pytest.raises(ValueError, match="rollout_mode"):
        M.ModelKind(*[None] * 4, (), rollout_mode="pixels")


def test_stride2_as_space_to_depth_gives_the_same_losses(ds, params, monkeypatch):
    """`conv_stride2` 's2d' / 's2d-small' (the towers' and the head's stride-2 convs as space-to-depth and one
    matmul) change no training loss beyond summation order (their gradients: tests/gphys_jax/test_nets.py);
    's2d-small' takes fewer of the model's convs than 's2d'. In grid order: the blocks layout's first convs
    are `_conv3d_s2d_blocks` whatever `conv_stride2` says."""
    from gphys_jax import nets
    from gphys_jax.train import model_batch
    params = params.with_config(scene_blocks=False)
    batch = model_batch(ds.make_batch(np.arange(2), 2, np.random.default_rng(0), with_view=True))
    used = []
    orig = nets._conv3d_s2d
    monkeypatch.setattr(nets, "_conv3d_s2d", lambda x, k: (used.append(k.shape), orig(x, k))[1])

    def losses(p, run=True):
        fn = lambda: M.model_losses(p, batch, train=True)[0]    # noqa: E731
        return jax.jit(fn)() if run else jax.eval_shape(fn)      # eval_shape: trace only, which convs it takes

    parts0 = losses(params)
    assert not used
    parts = losses(params.with_config(conv_stride2="s2d"))
    n_all = len(used)
    for k in parts0:
        np.testing.assert_allclose(parts[k], parts0[k], rtol=1e-4, atol=1e-5, err_msg=k)
    used.clear()
    losses(params.with_config(conv_stride2="s2d-small"), run=False)
    assert 0 < len(used) < n_all


def test_scene_blocks_gives_the_same_losses_without_full_resolution_transposes(ds, params):
    """`scene_blocks` (the towers and their inputs as 2^3 blocks) changes no training loss beyond summation
    order, and it is what it is for: of the traced losses' full-resolution transposes (as large as the
    batch's grid at 8 channels or more), the blocks leave out the towers' four (each tower's space-to-depth
    into its first conv and depth-to-space out of its last up-sampling) and add one (M back to grid order)."""
    from benchmarks.flops import equations
    from gphys_jax.train import model_batch
    batch = model_batch(ds.make_batch(np.arange(2), 2, np.random.default_rng(0), with_view=True))
    fn = lambda p: M.model_losses(p, batch, train=True)[0]    # noqa: E731
    p0 = params.with_config(scene_blocks=False)                # grid order
    ps = p0.with_config(conv_stride2="s2d-small")              # the GPU's first convs, on the CPU too
    pb = ps.with_config(scene_blocks=True)
    parts0, parts = jax.jit(fn)(p0), jax.jit(fn)(pb)            # grid order against the blocks
    for k in parts0:
        np.testing.assert_allclose(parts[k], parts0[k], rtol=1e-4, atol=1e-5, err_msg=k)
    big = 2 * int(np.prod(params.config.grid.shape)) * 8

    def full_res_transposes(p):
        jaxpr = jax.make_jaxpr(fn)(p)
        return sum(e.primitive.name == "transpose" and e.invars[0].aval.size >= big for e, _ in equations(jaxpr))

    assert full_res_transposes(ps) - full_res_transposes(pb) == 3


def test_crop_impl_columns_gives_the_same_perceived_crops(ds, params):
    """`crop_impl='columns'` (`ModelConfig.crop_impl`) at crop_scale 1.5: the perceived crops of M and the
    objects' masks (of the true occupancy, one channel) equal the default trilinear 'gather''s."""
    obs, a = observation(ds, [1])
    obs = dict(obs, obj_occ=np.asarray(a["obj_occ"][0]))
    pg = params.with_config(crop_scale=1.5)
    ref, got = M.perceive(pg, obs), M.perceive(pg.with_config(crop_impl="columns"), obs)
    np.testing.assert_allclose(got.crops, ref.crops, atol=1e-5)
    np.testing.assert_allclose(got.masks, ref.masks, atol=1e-5)
    assert float(np.abs(np.asarray(ref.masks)).max()) > 0.1


def test_implementation_switches_are_config_fields(ds, params):
    """The conv implementation is a ModelConfig field: it reaches the networks (XLA's 3D convolutions in the
    perceive program with conv_impl_cpu='xla', only folded 2D ones with the default), it is part of the jit
    cache key (a second compile, not the first program again) and gives the same numbers up to summation
    order."""
    from benchmarks.flops import equations
    p = params
    obs, _ = observation(ds, [1])                  # one view, as test_perceive_one_and_three_views_same_shapes
    px = p.with_config(conv_impl_cpu="xla")

    def conv_ranks(params):
        jaxpr = jax.make_jaxpr(lambda o: M.perceive_batch(params, {k: v[None] for k, v in o.items()})[0])(obs)
        return {e.invars[1].aval.ndim for e, _ in equations(jaxpr) if e.primitive.name == "conv_general_dilated"}

    assert conv_ranks(p) == {4} and conv_ranks(px) == {4, 5}     # the 2D tower's convs are 2D in both
    a = M.perceive(p, obs)
    n0 = M._perceive_jit._cache_size()
    b = M.perceive(px, obs)
    assert M._perceive_jit._cache_size() == n0 + 1
    np.testing.assert_allclose(b.crops, a.crops, atol=1e-4)
    with pytest.raises(ValueError, match="conv_impl_gpu"):
        p.with_config(conv_impl_gpu="cudnn")
