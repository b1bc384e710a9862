"""Tests for gphys_jax.unroll (the rollout): zero motion keeps poses exactly, a known motion accumulates exactly,
vmap == loop, the skip-connection warp (90-degree yaw == numpy.rot90 of the initial crop), the fused
eqs. 3-4 against a literal DRAW-then-CROP, and skip vs no-skip blur."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import geometry as geo
from gphys_jax import model as M
from gphys_jax import unroll as R
from gphys_jax.kinds.core import crop_scaled, mask_invalid

_next_crops = jax.jit(R.next_crops, static_argnames="shift_impl")

GRID = geo.GridSpec((-0.32, -0.32, -0.02), (0.32, 0.32, 0.14), (16, 16, 4))   # 4 cm voxels
S, F, O = 6, 2, 2


# A test-only model kind: dp, dq from the action, the crop's features and two parameters, so the
# rollout's bookkeeping can be checked against a closed form.
def _fake_init(cfg, key):
    return {"params": {"gain": jnp.asarray(0.5), "yaw": jnp.asarray(0.3)}}


def _fake_predict(variables, cfg, state, action):
    p = variables["params"]
    B, Ob = state.pos.shape[:2]
    d = action[:, 2:] - action[:, :2]                                       # [B, 2]
    feat = jnp.mean(state.crops, axis=(2, 3, 4, 5))                           # [B, O]
    dp = jnp.concatenate([p["gain"] * d[:, None, :] + 0.01 * feat[..., None], jnp.zeros((B, Ob, 1))], -1)
    dq = geo.quat_from_yaw(p["yaw"] * action[:, None, 0] + 0.0 * feat)
    return mask_invalid(dp, dq, state.valid)


def _const_predict(variables, cfg, state, action):
    p = variables["params"]
    B, Ob = state.pos.shape[:2]
    return (jnp.broadcast_to(p["dp"], (B, Ob, 3)), jnp.broadcast_to(p["dq"], (B, Ob, 4)))


_none = lambda *a, **k: (_ for _ in ()).throw(NotImplementedError)
M.register_kind("_test_fake", M.ModelKind(_fake_init, _none, _fake_predict, lambda *a: {}, (), rollout_mode="features"))
M.register_kind("_test_const", M.ModelKind(_fake_init, _none, _const_predict, lambda *a: {}, (), rollout_mode="features"))
M.register_kind("_test_const_pose", M.ModelKind(_fake_init, _none, _const_predict, lambda *a: {}, (), rollout_mode="poses"))
_TEST_KINDS = ("_test_fake", "_test_const", "_test_const_pose")


def teardown_module():
    """Leave the registry as other test modules expect it."""
    for k in _TEST_KINDS:
        M.MODEL_KINDS.pop(k, None)


def _state(seed=0, valid=(True, True)):
    rng = np.random.default_rng(seed)
    pos = np.array([[-0.1, 0.05, 0.04], [0.12, -0.08, 0.03]], np.float32)
    quat = np.asarray(geo.quat_from_yaw(jnp.array([0.2, -1.0])), np.float32)
    crops = rng.random((O, S, S, S, F), np.float32)
    masks = np.zeros((O, S, S, S), np.float32)
    masks[:, 1:-1, 1:-1, 1:-1] = 1.0
    return M.SceneState(jnp.zeros((1, 1, 1, 1)), jnp.asarray(pos), jnp.asarray(quat), jnp.asarray(valid),
                        jnp.asarray(crops), jnp.asarray(masks), GRID, 1.0)


def _params(kind, **p):
    cfg = M.ModelConfig(kind=kind, grid=GRID, image_hw=(64, 64), num_objects=O, crop_size=S)
    return M.Params({"params": {k: jnp.asarray(v, jnp.float32) for k, v in p.items()}}, cfg)


ACTIONS = jnp.asarray([[0.0, 0.0, 0.05, 0.02], [0.1, -0.1, 0.05, -0.02], [-0.2, 0.1, -0.1, 0.1],
                       [0.05, 0.05, 0.0, 0.0]], jnp.float32)


def _head_variables(cfg, seed=0):
    """Variables of `nets.DynamicsHead` for cfg, filled from numpy (kernels ~ N(0, 1/fan_in), biases 0):
    no flax init is compiled (XLA CPU compiles threefry over a network's initialisers slowly)."""
    from gphys_jax import nets
    head = nets.DynamicsHead(cfg.dyn_channels, cfg.dyn_strides, cfg.dyn_hidden, cfg.dp_scale)
    shapes = jax.eval_shape(head.init, jax.random.PRNGKey(0), jnp.zeros((1, S, S, S, cfg.feat)),
                            jnp.zeros((1, S, S, S, 4)))
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        if jax.tree_util.keystr(path).endswith("['kernel']"):
            return jnp.asarray(rng.normal(size=leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1])), leaf.dtype)
        return jnp.ones(leaf.shape, leaf.dtype) if jax.tree_util.keystr(path).endswith("['scale']") else \
            jnp.zeros(leaf.shape, leaf.dtype)
    return jax.tree_util.tree_map_with_path(fill, shapes)


@pytest.fixture(scope="module")
def ours_zero():
    """A real 'ours' kind (tiny) whose dynamics head's final dense layer is zeroed: (dp, dq) = (0, 1).
    Only the dynamics head's parameters are built: `predict` uses nothing else."""
    cfg = M.ModelConfig(kind="ours", grid=GRID, image_hw=(32, 32), num_objects=O, crop_size=S, feat=F,
                        dyn_channels=(4, 4, 8, 8), dyn_hidden=16, view_prediction=False)
    v = jax.tree_util.tree_map_with_path(
        lambda path, x: jnp.zeros_like(x) if "raw" in jax.tree_util.keystr(path) else x, _head_variables(cfg))
    return M.Params({"params": {"dynamics": v["params"]}}, cfg)


def test_zero_motion_returns_initial_poses_exactly(ours_zero):
    st = _state()
    for skip in (True, False):
        out = jax.jit(functools.partial(R.rollout, skip=skip))(ours_zero, st, ACTIONS)
        T = ACTIONS.shape[0]
        assert out["pos"].shape == (T, O, 3) and out["quat"].shape == (T, O, 4)
        np.testing.assert_array_equal(np.asarray(out["pos"]), np.broadcast_to(np.asarray(st.pos), (T, O, 3)))
        np.testing.assert_array_equal(np.asarray(out["quat"]), np.broadcast_to(np.asarray(st.quat), (T, O, 4)))
        np.testing.assert_array_equal(np.asarray(out["dp"]), 0.0)


@pytest.mark.parametrize("kind", ["_test_const", "_test_const_pose"])
def test_constant_motion_accumulates_exactly(kind):
    dq = np.asarray(geo.quat_from_axis_angle(jnp.array([0.3, -0.2, 1.0]), jnp.asarray(0.4)))
    dp = np.array([0.011, -0.007, 0.001], np.float32)
    params = _params(kind, dp=dp, dq=dq)
    st = _state()
    out = jax.jit(R.rollout)(params, st, ACTIONS)
    p, q = st.pos, st.quat
    for t in range(ACTIONS.shape[0]):
        p, q = geo.compose_motion(p, q, jnp.broadcast_to(dp, (O, 3)), jnp.broadcast_to(dq, (O, 4)))
        np.testing.assert_allclose(out["pos"][t], p, rtol=0, atol=1e-7)
        np.testing.assert_allclose(out["quat"][t], q, rtol=0, atol=1e-7)
    np.testing.assert_allclose(out["dq"], np.broadcast_to(dq, (ACTIONS.shape[0], O, 4)), atol=1e-7)


@pytest.mark.parametrize("skip", [True, False])
def test_vmap_over_candidates_equals_loop(skip):
    params = _params("_test_fake", gain=0.5, yaw=0.3)
    st = _state(1)
    cands = jnp.stack([ACTIONS, ACTIONS[::-1], 0.5 * ACTIONS])
    f = jax.jit(jax.vmap(functools.partial(R.rollout, skip=skip), in_axes=(None, None, 0)))
    vm = f(params, st, cands)
    single = jax.jit(R.rollout, static_argnames="skip")
    for i in range(cands.shape[0]):
        one = single(params, st, cands[i], skip=skip)
        for k in ("pos", "quat", "dp", "dq"):
            np.testing.assert_allclose(vm[k][i], one[k], rtol=1e-5, atol=1e-6)
    # the features feed back: the crops seen at later steps differ between skip modes
    other = single(params, st, cands[0], skip=not skip)
    assert not np.allclose(other["dp"][1:], vm["dp"][0, 1:], atol=1e-7)


def test_invalid_objects_stay_put():
    params = _params("_test_fake", gain=0.5, yaw=0.3)
    st = _state(2, valid=(True, False))
    out = jax.jit(R.rollout)(params, st, ACTIONS)
    np.testing.assert_array_equal(np.asarray(out["pos"][:, 1]), np.broadcast_to(np.asarray(st.pos[1]), (4, 3)))
    assert np.all(np.abs(np.asarray(out["pos"][-1, 0, :2] - st.pos[0, :2])) > 0)


def test_skip_warp_90_degree_yaw_is_rot90_of_initial_crop():
    rng = np.random.default_rng(3)
    base = rng.random((1, S, S, S, F), np.float32)
    mask = np.ones((1, S, S, S), np.float32)
    q90 = geo.quat_from_yaw(jnp.asarray([np.pi / 2]))
    vox = jnp.asarray(GRID.voxel_size, jnp.float32)
    crops, w = _next_crops(jnp.asarray(base), jnp.asarray(mask), q90, jnp.zeros((1, 3)), jnp.ones((1,), bool), vox)
    np.testing.assert_allclose(np.asarray(crops[0]), np.rot90(base[0], 1, axes=(0, 1)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(w[0]), 1.0, atol=1e-5)
    # the same warp is the geometry package's 3D spatial transformer for cubic voxels
    np.testing.assert_allclose(R.rotate_crop(jnp.asarray(base[0]), q90[0], vox),
                               geo.transform_grid(jnp.asarray(base[0]), q90[0], jnp.zeros(3)), atol=1e-5)


def test_skip_connections_avoid_accumulated_blur():
    """Three 30-degree steps: warping the initial crop by the cumulative 90 degrees stays rot90-exact,
    warping the last crop by each step's 30 degrees blurs it (the naive ablation)."""
    rng = np.random.default_rng(4)
    base = jnp.asarray(rng.random((1, S, S, S, F), np.float32))
    mask = jnp.ones((1, S, S, S), jnp.float32)
    q30 = geo.quat_from_yaw(jnp.asarray([np.pi / 6]))
    vox = jnp.asarray(GRID.voxel_size, jnp.float32)
    one = jnp.ones((1,), bool)
    cum = geo.quat_identity()[None]
    c_naive, m_naive = base, mask
    for _ in range(3):
        cum = geo.quat_mul(q30, cum)
        c_skip, _ = _next_crops(base, mask, cum, jnp.zeros((1, 3)), one, vox)
        c_naive, m_naive = _next_crops(c_naive, m_naive, q30, jnp.zeros((1, 3)), one, vox)
    want = np.rot90(np.asarray(base[0]), 1, axes=(0, 1))
    inner = (slice(1, -1),) * 2
    e_skip = np.abs(np.asarray(c_skip[0]) - want)[inner].mean()
    e_naive = np.abs(np.asarray(c_naive[0]) - want)[inner].mean()
    assert e_skip < 1e-4 < 0.05 < e_naive


def test_fused_eq4_equals_literal_draw_then_crop():
    """Eq. 4's context term via the fused shift equals CROP(DRAW(other object)) on the scene grid
    (crop_scale 1, whole-voxel offsets, away from the grid border)."""
    grid = geo.GridSpec((-0.32, -0.32, -0.32), (0.32, 0.32, 0.32), (16, 16, 16))
    rng = np.random.default_rng(5)
    base = jnp.asarray(rng.random((2, S, S, S, F), np.float32))
    masks = jnp.asarray((rng.random((2, S, S, S)) > 0.4).astype(np.float32))
    rot = geo.quat_from_yaw(jnp.asarray([0.7, -0.4]))
    vs = np.asarray(grid.voxel_size)
    c0 = np.asarray(grid.lo) + np.array([7, 7, 8]) * vs      # S even: crop starts on whole voxels
    pos = jnp.asarray(np.stack([c0, c0 + np.array([2, 1, 0]) * vs]), jnp.float32)
    crops, w = _next_crops(base, masks, rot, pos, jnp.ones((2,), bool), jnp.asarray(vs, jnp.float32))
    W = jax.vmap(lambda v, q: R.rotate_crop(v, q, jnp.asarray(vs, jnp.float32)))(base, rot)
    for i in range(2):
        j = 1 - i
        scene_j = geo.draw(jnp.zeros(grid.shape + (F,)), w[j][..., None] * W[j], grid, pos[j])
        ctx = geo.crop(scene_j, grid, pos[i], (S, S, S))
        want = w[i][..., None] * W[i] + (1 - w[i][..., None]) * ctx
        np.testing.assert_allclose(crops[i], want, atol=1e-5)
    # eq. 3 composes the same objects into one scene memory
    M3 = R.compose_scene(base, masks, rot, pos, jnp.ones((2,), bool), grid)
    np.testing.assert_allclose(geo.crop(M3, grid, pos[0], (S, S, S)),
                               w[0][..., None] * W[0] + geo.crop(
                                   geo.draw(jnp.zeros(grid.shape + (F,)), w[1][..., None] * W[1], grid, pos[1]),
                                   grid, pos[0], (S, S, S)), atol=1e-5)



def test_background_fills_where_neither_object_is_literal_draw_then_crop():
    """With the rollout background, object i's crop is eq. 4's plus the background weighted by what
    neither object covers there: clip(1 - w_i - CROP(DRAW(w_j, p_j), p_i)); soft masks, so the
    neighbour's mask term shows (with 0/1 masks the background's own hole hides it)."""
    grid = geo.GridSpec((-0.32, -0.32, -0.32), (0.32, 0.32, 0.32), (16, 16, 16))
    rng = np.random.default_rng(7)
    vs = np.asarray(grid.voxel_size)
    vox = jnp.asarray(vs, jnp.float32)
    base = jnp.asarray(rng.random((2, S, S, S, F), np.float32))
    masks = jnp.asarray(rng.random((2, S, S, S), np.float32))
    bg = jnp.asarray(rng.random((2, S, S, S, F), np.float32))
    rot = geo.quat_from_yaw(jnp.asarray([0.7, -0.4]))
    c0 = np.asarray(grid.lo) + np.array([7, 7, 8]) * vs
    pos = jnp.asarray(np.stack([c0, c0 + np.array([2, 1, 0]) * vs]), jnp.float32)
    crops, w = _next_crops(base, masks, rot, pos, jnp.ones((2,), bool), vox, background=bg)
    W = jax.vmap(lambda v, q: R.rotate_crop(v, q, vox))(base, rot)
    for i in range(2):
        j = 1 - i
        ctx = geo.crop(geo.draw(jnp.zeros(grid.shape + (F,)), w[j][..., None] * W[j], grid, pos[j]), grid, pos[i], (S, S, S))
        ctx_w = geo.crop(geo.draw(jnp.zeros(grid.shape + (1,)), w[j][..., None], grid, pos[j]), grid, pos[i], (S, S, S))
        free = np.clip(1 - w[i] - ctx_w[..., 0], 0, 1)
        assert 0.05 < float(np.mean((ctx_w[..., 0] > 0.05) & (free < 1 - w[i] - 0.05)))   # the term matters here
        want = w[i][..., None] * W[i] + (1 - w[i][..., None]) * ctx + free[..., None] * bg[i]
        np.testing.assert_allclose(crops[i], want, atol=1e-5)


def test_fused_eq4_three_objects_one_invalid_and_one_alone():
    """With 3 objects (the neighbours of each are the other two, an invalid one drawn nowhere) and with 1
    (no neighbour: the crop is the object alone), next_crops equals the literal DRAW-then-CROP sum."""
    grid = geo.GridSpec((-0.32, -0.32, -0.32), (0.32, 0.32, 0.32), (16, 16, 16))
    rng = np.random.default_rng(6)
    vs = np.asarray(grid.voxel_size)
    vox = jnp.asarray(vs, jnp.float32)
    c0 = np.asarray(grid.lo) + np.array([7, 7, 8]) * vs
    base = jnp.asarray(rng.random((3, S, S, S, F), np.float32))
    masks = jnp.asarray((rng.random((3, S, S, S)) > 0.4).astype(np.float32))
    rot = geo.quat_from_yaw(jnp.asarray([0.7, -0.4, 1.1]))
    pos = jnp.asarray(np.stack([c0, c0 + np.array([2, 1, 0]) * vs, c0 + np.array([-1, -2, 0]) * vs]), jnp.float32)
    valid = jnp.asarray([True, True, False])
    crops, w = _next_crops(base, masks, rot, pos, valid, vox)
    W = jax.vmap(lambda v, q: R.rotate_crop(v, q, vox))(base, rot)
    assert float(jnp.abs(w[2]).max()) == 0.0
    for i in range(3):
        scene = jnp.zeros(grid.shape + (F,))
        for j in range(3):
            if j != i and bool(valid[j]):
                scene = geo.draw(scene, w[j][..., None] * W[j], grid, pos[j])
        ctx = geo.crop(scene, grid, pos[i], (S, S, S))
        want = w[i][..., None] * W[i] + (1 - w[i][..., None]) * ctx
        np.testing.assert_allclose(crops[i], want, atol=1e-5)
    one, w1 = _next_crops(base[:1], masks[:1], rot[:1], pos[:1], valid[:1], vox)
    np.testing.assert_allclose(one[0], w1[0][..., None] * W[0], atol=1e-6)


def test_bad_actions_shape_is_a_clear_error():
    params = _params("_test_fake", gain=0.5, yaw=0.3)
    with pytest.raises(ValueError, match="actions"):
        R.rollout(params, _state(), jnp.zeros((4, 3)))


@pytest.mark.parametrize("kind,background", [("_test_fake", False), ("_test_fake", True), ("_test_const_pose", False)])
def test_teacher_forced_on_the_rollouts_own_poses_is_the_rollout(kind, background):
    """teacher_forced given the poses a skip-connection rollout reached predicts what the rollout
    predicted at those steps (same warped crops, same composition, with or without the rollout
    background), for a batch of two scenes."""
    params = (_params(kind, gain=0.5, yaw=0.3) if kind == "_test_fake" else
              _params(kind, dp=np.array([0.01, 0.0, 0.0]), dq=np.array([1.0, 0.0, 0.0, 0.0])))
    if background:
        params = params.with_config(rollout_background=True)
    mem = lambda s: s.replace(memory=jnp.asarray(np.random.default_rng(s.pos.size).random((16, 16, 4, F)), jnp.float32))
    st = jax.tree.map(lambda a, b: jnp.stack([a, b]), mem(_state(1)), mem(_state(2, valid=(True, False))))
    acts = jnp.stack([ACTIONS, ACTIONS[::-1]])                                    # [B, T, 4]
    out = jax.jit(R.rollout_batch)(params, st, acts)
    # the poses before push k (k = 1..T-1) are the rollout's poses after push k-1
    dp, dq = jax.jit(R.teacher_forced)(params, st, acts[:, 1:], out["pos"][:, :-1], out["quat"][:, :-1])
    assert dp.shape == (2, ACTIONS.shape[0] - 1, O, 3) and dq.shape == (2, ACTIONS.shape[0] - 1, O, 4)
    np.testing.assert_allclose(dp, out["dp"][:, 1:], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dq, out["dq"][:, 1:], rtol=1e-5, atol=1e-6)


def test_teacher_forced_crops_follow_the_given_poses():
    """Other true poses -> other warped crops -> another prediction (the crops feed '_test_fake')."""
    params = _params("_test_fake", gain=0.5, yaw=0.3)
    st = jax.tree.map(lambda x: x[None], _state(1))
    a = ACTIONS[None, :1]
    q1 = geo.quat_mul(geo.quat_from_yaw(jnp.array([0.7, 0.0])), st.quat)          # object 0 turned 0.7 rad
    p0, p1 = st.pos[:, None], st.pos.at[:, 0, 0].add(0.1)[:, None]               # object 0 nearer object 1
    tf = jax.jit(R.teacher_forced)
    base = tf(params, st, a, p0, st.quat[:, None])[0]
    assert not np.allclose(tf(params, st, a, p0, q1[:, None])[0], base, atol=1e-6)
    assert not np.allclose(tf(params, st, a, p1, st.quat[:, None])[0], base, atol=1e-6)
    # which equals next_crops of the initial crops by the true cumulative rotation, read by the model
    crops, masks = _next_crops(st.crops[0], st.masks[0], geo.quat_mul(q1[0], geo.quat_conj(st.quat[0])),
                               st.pos[0], st.valid[0], jnp.asarray(GRID.voxel_size, jnp.float32))
    want = M.predict_batch(params, st.replace(quat=q1, crops=crops[None], masks=masks[None]), a[:, 0])[0]
    np.testing.assert_allclose(tf(params, st, a, p0, q1[:, None])[0][:, 0], want, rtol=1e-5, atol=1e-6)


def _cube_grid():
    return geo.GridSpec((-0.32, -0.32, -0.32), (0.32, 0.32, 0.32), (16, 16, 16))


def test_background_at_zero_motion_gives_back_the_perceived_crops():
    """With the static scene filled in (`rollout_background`), objects that have not moved are
    re-composed into exactly the crops perceived from the memory (binary masks, whole-voxel
    positions, overlapping crops); eq. 4 alone leaves zeros wherever no object is."""
    grid = _cube_grid()
    vs = np.asarray(grid.voxel_size)
    rng = np.random.default_rng(3)
    memory = jnp.asarray(rng.random(grid.shape + (F,), np.float32))
    c0 = np.asarray(grid.lo) + np.array([7, 7, 8]) * vs
    pos = jnp.asarray(np.stack([c0, c0 + np.array([3, 1, 0]) * vs]), jnp.float32)   # crops overlap
    crops = jax.vmap(lambda p: geo.crop(memory, grid, p, (S, S, S)))(pos)
    masks = np.zeros((2, S, S, S), np.float32)
    masks[0, 1:3, 2:4, 1:5] = 1.0                                   # object 0 left of object 1
    masks[1, 3:5, 2:4, 1:5] = 1.0
    masks = jnp.asarray(masks)
    valid = jnp.ones((2,), bool)
    ident = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), (2, 4))
    bg = R.background_crops(memory, masks, pos, pos, valid, grid, 1.0)
    vox = jnp.asarray(vs, jnp.float32)
    got, w = _next_crops(crops, masks, ident, pos, valid, vox, background=bg)
    np.testing.assert_allclose(got, crops, atol=1e-5)
    plain, _ = _next_crops(crops, masks, ident, pos, valid, vox)
    assert float(jnp.abs(plain - crops).max()) > 0.1


def test_background_crop_of_a_moved_object_has_a_hole_where_it_was():
    """A constant table (feature c everywhere) and one box-shaped object moved 2 voxels along +x:
    the background crop at the new position is c except where the object stood (closed form: the
    mask shifted by 2 voxels), and the re-composed crop is the object there and c around it."""
    grid = _cube_grid()
    vs = np.asarray(grid.voxel_size)
    c = np.array([1.0, 2.0], np.float32)
    memory = jnp.broadcast_to(jnp.asarray(c), grid.shape + (F,))
    p0 = np.asarray(grid.lo) + np.array([7, 7, 8]) * vs
    p1 = p0 + np.array([2, 0, 0]) * vs
    m = np.zeros((1, S, S, S), np.float32)
    m[0, 2:4, 1:5, 1:4] = 1.0
    bg = R.background_crops(memory, jnp.asarray(m), jnp.asarray(p0[None], jnp.float32),
                            jnp.asarray(p1[None], jnp.float32), jnp.ones((1,), bool), grid, 1.0)
    hole = np.zeros((S, S, S), np.float32)
    hole[:S - 2] = m[0, 2:]                      # crop voxel k at p1 is voxel k + 2 of the crop at p0
    np.testing.assert_allclose(bg[0], (1.0 - hole)[..., None] * c, atol=1e-5)
    obj = jnp.asarray(np.random.default_rng(0).random((1, S, S, S, F), np.float32))
    got, w = _next_crops(obj, jnp.asarray(m), jnp.array([[1.0, 0.0, 0.0, 0.0]]), jnp.asarray(p1[None], jnp.float32),
                         jnp.ones((1,), bool), jnp.asarray(vs, jnp.float32), background=bg)
    want = m[0][..., None] * np.asarray(obj[0]) + (1.0 - m[0])[..., None] * np.asarray(bg[0])
    np.testing.assert_allclose(got[0], want, atol=1e-5)


@pytest.mark.parametrize("skip", [True, False])
def test_rollout_background_flag_changes_only_the_crops(skip):
    """`ModelConfig.rollout_background` feeds the rollout's head other crops (the fake head reads
    their mean), nothing else: with the flag off the result is the paper's eq. 4."""
    st = _state(4)
    st = st.replace(memory=jnp.ones((16, 16, 4, F)))
    off = _params("_test_fake", gain=0.5, yaw=0.3)
    on = off.with_config(rollout_background=True)
    a = jax.jit(functools.partial(R.rollout, skip=skip))(off, st, ACTIONS)
    b = jax.jit(functools.partial(R.rollout, skip=skip))(on, st, ACTIONS)
    np.testing.assert_array_equal(a["dp"][0], b["dp"][0])                       # the first push: perceived crops
    assert not np.allclose(a["dp"][1:], b["dp"][1:], atol=1e-6)


def test_crop_impl_columns_gives_the_same_crops_background_and_rollout(monkeypatch):
    """`crop_impl='columns'` (`ModelConfig.crop_impl`, `geometry.trilinear_lattice`): at crop_scale 1.5 an
    object's crop of the memory (`crop_scaled`, inside, over the grid's edge and outside it) and the rollout
    background equal the default trilinear 'gather', in value and in the gradient in the memory; the config
    field reaches a rollout, which is unchanged; bad values are errors."""
    rng = np.random.default_rng(11)
    memory = jnp.asarray(rng.normal(size=(16, 16, 4, F)), jnp.float32)
    for c in ([-0.1, 0.05, 0.04], [0.29, -0.31, 0.13], [0.5, 0.5, 0.3], [0.013, -0.021, -0.01]):
        c = jnp.asarray(c, jnp.float32)
        np.testing.assert_allclose(crop_scaled(memory, GRID, c, S, 1.5, "columns"), crop_scaled(memory, GRID, c, S, 1.5),
                                   atol=1e-5)
    masks0 = jnp.asarray(rng.random((O, S, S, S)), jnp.float32)
    pos0 = jnp.asarray([[-0.1, 0.05, 0.04], [0.12, -0.08, 0.03]], jnp.float32)
    pos = pos0 + jnp.asarray([[0.031, -0.017, 0.0], [-0.052, 0.009, 0.004]], jnp.float32)
    valid = jnp.ones((O,), bool)
    bg = lambda m, impl: R.background_crops(m, masks0, pos0, pos, valid, GRID, 1.5, crop_impl=impl)   # noqa: E731
    np.testing.assert_allclose(bg(memory, "columns"), bg(memory, "gather"), atol=1e-5)
    w = jnp.asarray(rng.normal(size=(O, S, S, S, F)), jnp.float32)
    grad = lambda impl: jax.grad(lambda m: jnp.sum(w * bg(m, impl)))(memory)   # noqa: E731
    np.testing.assert_allclose(grad("columns"), grad("gather"), atol=1e-4)
    st = _state(5).replace(memory=memory, crop_scale=1.5)
    p = _params("_test_fake", gain=0.5, yaw=0.3).with_config(rollout_background=True, crop_scale=1.5)
    ref = R.rollout(p, st, ACTIONS[:2])                          # two pushes: one composition, no scan
    calls = []
    lattice = geo.trilinear_lattice
    monkeypatch.setattr(geo, "trilinear_lattice", lambda *a: (calls.append(1), lattice(*a))[1])
    got = R.rollout(p.with_config(crop_impl="columns"), st, ACTIONS[:2])
    assert calls                                                    # the field reached the background's crops
    for k in ("pos", "quat"):
        np.testing.assert_allclose(got[k], ref[k], atol=1e-6)
    with pytest.raises(ValueError, match="crop_impl"):
        p.with_config(crop_impl="window")
    with pytest.raises(ValueError, match="impl must be one of"):
        crop_scaled(memory, GRID, pos0[0], S, 1.5, "window")


@pytest.mark.parametrize("impl", ["fold", "xla"])
def test_first_push_crop_conv_is_shared_by_all_candidates(impl):
    """Under a vmap over N candidate action sequences (MPC), the head's first conv over the perceived crops
    (F input channels) runs once for the O objects, not N x O times; its action part (4 channels) per
    candidate. Only at the first push: later crops are warped per candidate. With the CPU's convs folded
    into 2D ones ('fold': batch x S, 3 x channels) and as XLA's 3D convs ('xla'; `ModelConfig.conv_impl_cpu`)."""
    from benchmarks.flops import equations
    cfg = M.ModelConfig(kind="ours", grid=GRID, image_hw=(32, 32), num_objects=O, crop_size=S, feat=F,
                        dyn_channels=(6, 4, 8, 8), dyn_hidden=16, view_prediction=False,   # 6: no other conv has it
                        conv_impl_cpu=impl)
    params = M.Params({"params": {"dynamics": _head_variables(cfg)["params"]}}, cfg)
    N, T = 6, 3
    cands = jnp.broadcast_to(ACTIONS[:T], (N, T, 4))
    jaxpr = jax.make_jaxpr(jax.vmap(R.rollout, in_axes=(None, None, 0)))(params, _state(), cands)
    nd, fold = (4, S) if impl == "fold" else (5, 1)                  # a folded conv: batch x S, 3 x channels
    convs = [(e.invars[0].aval.shape, mult) for e, mult in equations(jaxpr)
             if e.primitive.name == "conv_general_dilated" and e.invars[1].aval.ndim == nd
             and e.invars[1].aval.shape[:2] == (3, 3) and e.invars[1].aval.shape[-1] == cfg.dyn_channels[0]]
    def runs(c):                                                  # batch -> times run (scan bodies count T - 2)
        out = {}
        for s, m in convs:
            if s[-1] == c * (3 if impl == "fold" else 1):
                out[s[0] // fold] = out.get(s[0] // fold, 0) + m
        return out
    assert runs(F) == {O: 1, N * O: T - 1}, runs(F)               # first push: once; later pushes: per candidate
    assert runs(4) == {N * O: T}, runs(4)


def test_one_push_rollout_composes_no_next_crops(monkeypatch):
    """With one push (MPC's default horizon) the rollout is the first step alone: no scan, and none of
    `next_crops`' gathers (their crops would never be read); its output equals the first step of a
    longer rollout of the same push. After the last push of a longer rollout no crops are composed."""
    cfg = M.ModelConfig(kind="_test_fake", grid=GRID, image_hw=(32, 32), num_objects=O, crop_size=S, feat=F)
    params = M.Params(_fake_init(cfg, None), cfg)
    st = _state()
    from benchmarks.flops import equations       # every equation, nested ones (scan bodies, pjit) too
    prims = lambda T: {e.primitive.name for e, _ in equations(jax.make_jaxpr(R.rollout)(params, st, ACTIONS[:T]))}
    assert "scan" not in prims(1) and "gather" not in prims(1), prims(1)
    assert {"scan", "gather"} <= prims(3)
    # T pushes compose T - 1 sets of next crops (none after the last push): count next_crops' calls
    calls = []
    orig = R.next_crops
    monkeypatch.setattr(R, "next_crops", lambda *a, **k: (calls.append(1), orig(*a, **k))[1])
    for T in (1, 2, 3, 5):
        calls.clear()
        # a new function each time: the traces of T = 1 and 3 above are cached under R.rollout's own
        jax.make_jaxpr(lambda *a: R.rollout(*a))(params, st, jnp.resize(ACTIONS, (T, 4)))
        assert len(calls) == min(T - 1, 2), (T, len(calls))       # traced: after the first push, in the scan body
    monkeypatch.undo()
    one, three = R.rollout(params, st, ACTIONS[:1]), R.rollout(params, st, ACTIONS[:3])
    for k in one:
        assert one[k].shape[0] == 1
        np.testing.assert_allclose(one[k], three[k][:1], rtol=1e-6, atol=1e-7)


def test_compose_dtype_compute_composes_a_bf16_models_crops_in_bf16(monkeypatch):
    """`ModelConfig.rollout_compose_dtype='compute'`: a bf16 model's rollout composes (and its head reads) bf16
    crops, and its poses stay within bf16 rounding of the f32 composition; f32 models are untouched. Bad values
    are errors."""
    seen = []

    def spy(variables, cfg, state, action):
        seen.append(state.crops.dtype)
        return _fake_predict(variables, cfg, state, action)

    monkeypatch.setitem(M.MODEL_KINDS, "_test_spy", M.ModelKind(_fake_init, _none, spy, lambda *a: {}, (),
                                                                 rollout_mode="features"))
    p32 = _params("_test_spy", gain=0.5, yaw=0.3)
    p16 = p32.with_config(compute_dtype="bfloat16")
    st = _state(7)
    ref = R.rollout(p16, st, ACTIONS)
    assert set(seen) == {jnp.dtype(jnp.float32)}
    seen.clear()
    got = R.rollout(p16.with_config(rollout_compose_dtype="compute"), st, ACTIONS)
    assert set(seen) == {jnp.dtype(jnp.bfloat16)}
    np.testing.assert_allclose(got["pos"], ref["pos"], atol=2e-4)
    np.testing.assert_allclose(got["quat"], ref["quat"], atol=1e-5)
    assert float(jnp.abs(got["pos"] - ref["pos"]).max()) > 0.0      # the crops really were rounded
    seen.clear()
    f32 = R.rollout(p32.with_config(rollout_compose_dtype="compute"), st, ACTIONS)
    assert set(seen) == {jnp.dtype(jnp.float32)}
    np.testing.assert_array_equal(f32["pos"], R.rollout(p32, st, ACTIONS)["pos"])
    with pytest.raises(ValueError, match="rollout_compose_dtype"):
        p32.with_config(rollout_compose_dtype="bf16")


@pytest.mark.parametrize("shift", [(0.3, -1.6, 0.25), (-5.5, 6.9, 4.99), (2.0, 0.0, -3.0), (7.2, 0.0, 0.0),
                                   (-8.1, 0.5, 0.5), (100.0, -1e9, 3.0)])
def test_shifted_window_is_scipys_linear_sampling(shift):
    """`_shifted_window` (one dynamic window, three lerps) against scipy's order-1 `map_coordinates` with zero
    padding, per channel, for fractional, whole, beyond-the-crop and huge shifts; and against `_shifted`."""
    from scipy.ndimage import map_coordinates
    vol = np.random.default_rng(0).random((6, 7, 5, 3)).astype(np.float32)
    sh = np.asarray(shift, np.float32)
    got = np.asarray(R._shifted_window(jnp.asarray(vol), jnp.asarray(sh)))
    k = np.stack(np.meshgrid(*[np.arange(n) for n in vol.shape[:3]], indexing="ij"), -1) + sh.astype(np.float64)
    want = np.stack([map_coordinates(vol[..., c].astype(np.float64), k.reshape(-1, 3).T, order=1,
                                     mode="grid-constant", cval=0.0).reshape(vol.shape[:3]) for c in range(3)], -1)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(got, np.asarray(R._shifted(jnp.asarray(vol), jnp.asarray(sh))), atol=1e-6)


def test_shift_impl_window_gives_the_same_crops_and_rollout(monkeypatch):
    """`shift_impl='window'` (`ModelConfig.rollout_shift_impl`): next_crops (fractional offsets, 2 objects, with a
    background) and a rollout equal the default 'gather' form; the gradient in the crops too. Bad values are
    errors; a non-finite shift samples zero, as trilinear does."""
    rng = np.random.default_rng(9)
    base = jnp.asarray(rng.random((2, S, S, S, F), np.float32))
    masks = jnp.asarray(rng.random((2, S, S, S)), jnp.float32)
    bg = jnp.asarray(rng.random((2, S, S, S, F), np.float32))
    rot = geo.quat_from_yaw(jnp.asarray([0.4, -0.9]))
    pos = jnp.asarray([[0.013, -0.021, 0.04], [0.071, 0.018, 0.035]], jnp.float32)
    vox = jnp.asarray(GRID.voxel_size, jnp.float32)
    valid = jnp.ones((2,), bool)
    loss = lambda b, s: (R.next_crops(b, masks, rot, pos, valid, vox, background=bg, shift_impl=s)[0] ** 2).sum()
    ref, ref_w = R.next_crops(base, masks, rot, pos, valid, vox, background=bg)
    ref_g = jax.grad(loss)(base, "gather")
    p = _params("_test_fake", gain=0.5, yaw=0.3)
    ref_ro = R.rollout(p, _state(3), ACTIONS)
    got, got_w = R.next_crops(base, masks, rot, pos, valid, vox, background=bg, shift_impl="window")
    no_bg = R.next_crops(base, masks, rot, pos, valid, vox, shift_impl="window")[0]
    assert float(jnp.abs(got - no_bg).max()) > 0.01   # the background matters
    np.testing.assert_allclose(got, ref, atol=1e-5)
    np.testing.assert_array_equal(got_w, ref_w)
    np.testing.assert_allclose(jax.grad(loss)(base, "window"), ref_g, atol=1e-4)
    calls = []
    window = R._shifted_window
    monkeypatch.setattr(R, "_shifted_window", lambda *a: (calls.append(1), window(*a))[1])
    ro = R.rollout(p.with_config(rollout_shift_impl="window"), _state(3), ACTIONS)
    assert calls                                          # the config field reached the rollout's composition
    for k in ("pos", "quat"):
        np.testing.assert_allclose(ro[k], ref_ro[k], atol=1e-6)
    assert float(jnp.abs(R._shifted_window(base[0], jnp.asarray([jnp.nan, 0.0, 0.0]))).max()) == 0.0
    with pytest.raises(ValueError, match="shift impl"):
        R.next_crops(base, masks, rot, pos, valid, vox, shift_impl="dynamic")
    with pytest.raises(ValueError, match="rollout_shift_impl"):
        p.with_config(rollout_shift_impl="dynamic")
