"""Tests for gphys_jax.nets: shapes at two sizes, depth-to-space vs a loop, init behaviour, learning."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from benchmarks import flops
from gphys_jax import nets as N
from gphys_jax import losses as L

KEY = jax.random.PRNGKey(0)
# XLA CPU compiles threefry slowly (tens of seconds for a small net on a busy 2-core box); init keys
# in these tests use the RngBitGenerator PRNG, and most tests skip flax init by filling eval_shape'd
# parameter shapes from numpy.
FAST_KEY = jax.random.key(0, impl="unsafe_rbg")


def rkey(n):
    """The RngBitGenerator PRNG key of seed n (inputs and init draws that are compiled)."""
    return jax.random.key(n, impl="unsafe_rbg")


def n_params(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def fake_params(m, *args, seed=0, **kw):
    """Variables of m's init structure, filled from numpy (kernels ~ N(0, 1/fan_in), biases 0)."""
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = getattr(path[-1], "key", str(path[-1]))
        if name == "kernel":
            fan_in = int(np.prod(leaf.shape[:-1]))
            return jnp.asarray(rng.normal(size=leaf.shape) / np.sqrt(fan_in), leaf.dtype)
        if name in ("scale", "var"):
            return jnp.ones(leaf.shape, leaf.dtype)
        return jnp.zeros(leaf.shape, leaf.dtype)

    shapes = jax.eval_shape(functools.partial(m.init, **kw), KEY, *args)
    return jax.tree_util.tree_map_with_path(fill, shapes)


def init_apply(m, *args, **kw):
    """(variables, m.apply(variables, *args)) with numpy-filled variables and a jitted apply."""
    p = fake_params(m, *args, **kw)
    return p, jax.jit(functools.partial(m.apply, **kw))(p, *args)


def shapes_of(m, *args, **kw):
    """(parameter count, output shape pytree) without compiling anything."""
    p = jax.eval_shape(functools.partial(m.init, **kw), KEY, *args)
    out = jax.eval_shape(functools.partial(m.apply, **kw), p, *args)
    return n_params(p["params"]), jax.tree_util.tree_map(lambda a: a.shape, out)


# ---------------------------------------------------------------------------- depth-to-space

def test_depth_to_space_3d_matches_loop():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 3, 2, 4, 2, 8 * 3)).astype(np.float32)  # two leading dims
    C = 3
    ref = np.zeros((2, 3, 4, 8, 4, C), np.float32)
    for i in range(2):
        for j in range(4):
            for k in range(2):
                for dx in range(2):
                    for dy in range(2):
                        for dz in range(2):
                            for c in range(C):
                                ref[:, :, 2 * i + dx, 2 * j + dy, 2 * k + dz, c] = \
                                    x[:, :, i, j, k, ((dx * 2 + dy) * 2 + dz) * C + c]
    np.testing.assert_array_equal(np.asarray(N.depth_to_space_3d(jnp.asarray(x))), ref)


def test_depth_to_space_2d_matches_loop():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 3, 5, 4 * 2)).astype(np.float32)
    C = 2
    ref = np.zeros((2, 6, 10, C), np.float32)
    for i in range(3):
        for j in range(5):
            for di in range(2):
                for dj in range(2):
                    for c in range(C):
                        ref[:, 2 * i + di, 2 * j + dj, c] = x[:, i, j, (di * 2 + dj) * C + c]
    np.testing.assert_array_equal(np.asarray(N.depth_to_space_2d(jnp.asarray(x))), ref)


def test_depth_to_space_bad_channels():
    with pytest.raises(ValueError, match="divisible by 8"):
        N.depth_to_space_3d(jnp.zeros((1, 2, 2, 2, 12)))
    with pytest.raises(ValueError, match="divisible by 4"):
        N.depth_to_space_2d(jnp.zeros((1, 2, 2, 6)))


def test_subpixel_up3d_shape():
    p, y = init_apply(N.SubpixelUp3D(5), jnp.zeros((2, 4, 3, 2, 7)))
    assert y.shape == (2, 8, 6, 4, 5)
    assert p["params"]["conv"]["kernel"].shape == (3, 3, 3, 7, 40)


# ---------------------------------------------------------------------------- norm

def test_group_count():
    assert [N.group_count(c) for c in (1, 3, 4, 6, 8, 12, 32, 36)] == [1, 3, 4, 6, 8, 6, 8, 6]


def test_norm_kinds():
    x = jax.random.normal(FAST_KEY, (4, 5, 12)) * 3 + 2
    _, y = init_apply(N.Norm("group"), x)
    assert y.shape == x.shape and abs(float(y.mean())) < 1e-3
    _, y = init_apply(N.Norm("none"), x)
    np.testing.assert_array_equal(y, x)
    m = N.Norm("batch")
    v = fake_params(m, x)
    y, upd = m.apply(v, x, train=True, mutable=["batch_stats"])
    assert abs(float(y.mean())) < 1e-3
    assert not np.allclose(upd["batch_stats"]["bn"]["mean"], v["batch_stats"]["bn"]["mean"])
    with pytest.raises(ValueError, match="Norm kind"):
        jax.eval_shape(N.Norm("layer").init, KEY, x)


# ---------------------------------------------------------------------------- shapes at two sizes

S = jax.ShapeDtypeStruct
F32 = jnp.float32

# (id, module, args, expected output shape, compute): compute=False cases are checked with
# eval_shape only (XLA CPU 3D convs are slow; one numeric run per module is enough).
SHAPE_CASES = [
    ("UNet2D_32", N.UNet2D(features=(8, 16, 32), out_features=6), (jnp.ones((2, 32, 32, 4)),), (2, 16, 16, 6), True),
    ("UNet2D_default_128", N.UNet2D(), (S((1, 128, 128, 4), F32),), (1, 64, 64, 32), False),
    ("UNet2D_depth_s4", N.UNet2D(out_stride=4), (S((1, 16, 24, 1), F32),), (1, 4, 6, 32), False),
    ("UNet2D_s1", N.UNet2D(features=(8, 16), out_features=3, out_stride=1), (jnp.ones((1, 8, 8, 4)),), (1, 8, 8, 3), True),
    ("UNet3D_32x32x16", N.UNet3D(out_features=8), (jnp.ones((1, 32, 32, 16, 4)),), (1, 32, 32, 16, 8), True),
    ("UNet3D_default_64x64x16", N.UNet3D(), (S((2, 64, 64, 16, 32), F32),), (2, 64, 64, 16, 32), False),
    ("UNet3D_crop16", N.UNet3D(out_features=8), (S((2, 16, 16, 16, 4), F32),), (2, 16, 16, 16, 8), False),
    ("Detector3D_16x8x4", N.Detector3D(features=8), (jnp.ones((2, 16, 8, 4, 3)),), (2, 16, 8, 4), True),
    ("Detector3D_default_64x64x16", N.Detector3D(), (S((1, 64, 64, 16, 32), F32),), (1, 64, 64, 16), False),
    ("ViewDecoder2D_16", N.ViewDecoder2D(features=(16, 8)), (jnp.ones((2, 16, 16, 4, 8)),), (2, 32, 32, 3), True),
    ("ViewDecoder2D_default_64", N.ViewDecoder2D(), (S((1, 64, 64, 16, 32), F32),), (1, 128, 128, 3), False),
    ("ViewDecoder2D_8x4_x4", N.ViewDecoder2D(features=(16, 8, 8)), (S((1, 8, 4, 2, 3), F32),), (1, 32, 16, 3), False),
]


@pytest.mark.parametrize("name,m,args,want,compute", SHAPE_CASES, ids=[c[0] for c in SHAPE_CASES])
def test_dense_output_shapes(name, m, args, want, compute):
    count, shape = shapes_of(m, *args)
    print(f"{name}: {count} params")
    if isinstance(shape, dict):
        assert shape == {"heatmap": want, "mask": want, "size": want + (3,), "offset": want + (3,)}
    else:
        assert shape == want
    if compute:
        _, y = init_apply(m, *args)
        assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(y))
        if name.startswith("ViewDecoder"):
            assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0


MOTION_CASES = [
    ("DynamicsHead_default_crop16", N.DynamicsHead(), (S((2, 16, 16, 16, 32), F32), S((2, 16, 16, 16, 4), F32)), False),
    ("DynamicsHead_crop8_concat", N.DynamicsHead(conv_channels=(8, 8, 16, 16), hidden=32),
     (jnp.ones((3, 8, 8, 8, 9)),), True),
    ("XYZMLP", N.XYZMLP(), (jnp.ones((2, 3)), jnp.ones((2, 4)), jnp.ones((2, 4))), True),
    ("XYZMLP_neighbour", N.XYZMLP(), (jnp.ones((3, 3)), jnp.ones((3, 4)), jnp.ones((3, 4)), jnp.ones((3, 7))), True),
    ("MultiView2DNet_default_V3_32", N.MultiView2DNet(),
     (S((2, 3, 32, 32, 4), F32), S((2, 4), F32), S((2, 3, 4, 4), F32)), False),
    ("MultiView2DNet_V2_64_3x4", N.MultiView2DNet(channels=(8, 8, 8, 8, 16, 16, 16), hidden=32),
     (jnp.ones((1, 2, 64, 64, 4)), jnp.ones((1, 4)), jnp.ones((1, 2, 3, 4))), True),
]


@pytest.mark.parametrize("name,m,args,compute", MOTION_CASES, ids=[c[0] for c in MOTION_CASES])
def test_motion_output_shapes(name, m, args, compute):
    count, (dp, dq) = shapes_of(m, *args)
    print(f"{name}: {count} params")
    B = args[0].shape[0]
    assert dp == (B, 3) and dq == (B, 4)
    if compute:
        _, (dp, dq) = init_apply(m, *args)
        assert np.isfinite(np.asarray(dp)).all()
        np.testing.assert_allclose(np.linalg.norm(dq, axis=-1), 1.0, atol=1e-5)


def _conv(k, nd, cin, cout, bias=True):
    """Parameters of a k^nd convolution (or, k = 1 and nd = 0, a dense layer)."""
    return k ** nd * cin * cout + (cout if bias else 0)


def _cnr(k, nd, cin, cout):
    """conv (no bias: a norm follows) + GroupNorm (scale and bias) + ReLU."""
    return _conv(k, nd, cin, cout, bias=False) + 2 * cout


def test_param_counts_match_the_documented_architectures():
    """Parameter counts at the defaults (via eval_shape: no compile) against closed forms written from each
    module's documented layers (and the appendix's widths), layer by layer: a missing, extra or resized layer
    breaks them."""
    def count(m, *shapes):
        args = [jax.ShapeDtypeStruct(s, jnp.float32) for s in shapes]
        return n_params(jax.eval_shape(m.init, KEY, *args)["params"])
    motion_out = _conv(1, 0, 256, 7)                                       # MotionOutput: Dense(7)
    # UNet2D, features (32, 64, 128), RGB-D in, output stride 2: one decoder level (sub-pixel 128 -> 4 x 64)
    unet2d = (_cnr(3, 2, 4, 32) + _cnr(3, 2, 32, 64) + _cnr(3, 2, 64, 64) + _cnr(3, 2, 64, 128) + _cnr(3, 2, 128, 128)
              + _conv(3, 2, 128, 4 * 64) + 2 * 64 + _cnr(3, 2, 64 + 64, 64) + _conv(1, 2, 64, 32))
    # UNet3D, channels (8, 16, 32, 64) at stride 2, sub-pixel ups to (32, 16, 8, 8) channels each concatenated
    # with the encoder level of its resolution (the last with the 32-channel input), then 1^3 to 32
    unet3d = (_cnr(3, 3, 32, 8) + _cnr(3, 3, 8, 16) + _cnr(3, 3, 16, 32) + _cnr(3, 3, 32, 64)
              + _conv(3, 3, 64, 8 * 32) + 2 * 32 + _conv(3, 3, 32 + 32, 8 * 16) + 2 * 16
              + _conv(3, 3, 16 + 16, 8 * 8) + 2 * 8 + _conv(3, 3, 8 + 8, 8 * 8) + 2 * 8 + _conv(1, 3, 8 + 32, 32))
    # DynamicsHead: four 3^3 convs (32, 32, 64, 64; with bias, no norm) on 32 + 4 channels, 16^3 -> 2^3 x 64
    head = (_conv(3, 3, 36, 32) + _conv(3, 3, 32, 32) + _conv(3, 3, 32, 64) + _conv(3, 3, 64, 64)
            + _conv(1, 0, 2 ** 3 * 64, 256) + motion_out)
    # Detector3D: two 3^3 conv + norm trunks, then 1^3 heads of 1 + 3 + 3 + 1 channels
    detector = 2 * _cnr(3, 3, 32, 32) + _conv(1, 3, 32, 1 + 3 + 3 + 1)
    # ViewDecoder2D, features (64, 32), D x C = 16 x 32 folded into channels
    decoder = _cnr(3, 2, 16 * 32, 64) + _conv(3, 2, 64, 4 * 32) + 2 * 32 + _cnr(3, 2, 32, 32) + _conv(1, 2, 32, 3)
    # XYZMLP: pos 3 + quat 4 + action 4 -> four Dense(32) -> Dense(7)
    xyz = _conv(1, 0, 11, 32) + 3 * _conv(1, 0, 32, 32) + _conv(1, 0, 32, 7)
    # MultiView2DNet: 7 conv + norm layers (channels 16 ... 128, kernels 3/5) on RGB-D 32^2 -> 2^2 x 128 per view,
    # + action 4 + T_wc's 3 x 4 per view, 3 views -> Dense(256) + LayerNorm -> Dense(7)
    ch, ks = (4, 16, 32, 32, 64, 64, 128, 128), (3, 5, 3, 5, 3, 5, 3)
    per_view = 2 * 2 * 128 + 4 + 12
    mv = (sum(_cnr(k, 2, ci, co) for k, ci, co in zip(ks, ch[:-1], ch[1:])) + _conv(1, 0, 3 * per_view, 256)
          + 2 * 256 + motion_out)
    got = {
        "UNet2D": count(N.UNet2D(), (1, 128, 128, 4)),
        "UNet3D": count(N.UNet3D(), (1, 64, 64, 16, 32)),
        "DynamicsHead": count(N.DynamicsHead(), (1, 16, 16, 16, 32), (1, 16, 16, 16, 4)),
        "Detector3D": count(N.Detector3D(), (1, 64, 64, 16, 32)),
        "ViewDecoder2D": count(N.ViewDecoder2D(), (1, 64, 64, 16, 32)),
        "XYZMLP": count(N.XYZMLP(), (1, 3), (1, 4), (1, 4)),
        "MultiView2DNet": count(N.MultiView2DNet(), (1, 3, 32, 32, 4), (1, 4), (1, 3, 4, 4)),
    }
    assert got == {"UNet2D": unet2d, "UNet3D": unet3d, "DynamicsHead": head, "Detector3D": detector,
                   "ViewDecoder2D": decoder, "XYZMLP": xyz, "MultiView2DNet": mv}


# ---------------------------------------------------------------------------- errors

@pytest.mark.parametrize("shape", [(1, 32, 32, 8, 4), (1, 24, 32, 16, 4), (1, 32, 32, 16)])
def test_unet3d_bad_shape_raises(shape):
    with pytest.raises(ValueError, match="UNet3D"):
        shapes_of(N.UNet3D(), jax.ShapeDtypeStruct(shape, jnp.float32))


def test_unet2d_bad_input_raises():
    with pytest.raises(ValueError, match="divisible by 4"):
        shapes_of(N.UNet2D(), jnp.zeros((1, 30, 32, 4)))
    with pytest.raises(ValueError, match="out_stride"):
        shapes_of(N.UNet2D(out_stride=8), jnp.zeros((1, 32, 32, 4)))


def test_unet3d_batchnorm_train():
    m = N.UNet3D(channels=(4, 8), out_features=3, norm="batch")
    x = jax.random.normal(FAST_KEY, (2, 8, 8, 4, 2))
    v = fake_params(m, x)
    y, upd = jax.jit(functools.partial(m.apply, train=True, mutable=["batch_stats"]))(v, x)
    assert y.shape == (2, 8, 8, 4, 3) and "batch_stats" in upd
    assert jax.eval_shape(m.apply, v, x).shape == y.shape  # eval mode: running averages, no mutation


# ---------------------------------------------------------------------------- behaviour

def test_dynamics_head_init_predicts_no_motion():
    rng = np.random.default_rng(0)
    crop = jnp.asarray(rng.normal(size=(4, 16, 16, 16, 4)), jnp.float32)
    action = jnp.asarray(np.concatenate([np.ones((4, 16, 16, 16, 1)),
                                         0.05 * rng.normal(size=(4, 16, 16, 16, 3))], -1), jnp.float32)
    m = N.DynamicsHead()
    (dp, dq), _ = jax.jit(m.init_with_output)(FAST_KEY, crop, action)  # the real initialisers
    assert float(jnp.max(jnp.abs(dp))) < 2e-3  # metres
    np.testing.assert_allclose(np.linalg.norm(dq, axis=-1), 1.0, atol=1e-5)
    assert float(L.rotation_error_deg(dq, jnp.array([1.0, 0, 0, 0]), reduce=False).max()) < 3.0


def test_motion_from_raw():
    dp, dq = N.motion_from_raw(jnp.array([[1.0, -2.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                                          [0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 1.0]]), 0.05)
    np.testing.assert_allclose(dp, [[0.05, -0.1, 0.0], [0.0, 0.0, 0.0]], atol=1e-7)
    np.testing.assert_allclose(dq, [[1, 0, 0, 0], [0, 0, 0, 1]], atol=1e-6)


def _yaw_quat(a):
    return jnp.stack([jnp.cos(a / 2), jnp.zeros_like(a), jnp.zeros_like(a), jnp.sin(a / 2)], -1)


def test_xyzmlp_overfits_linear_dynamics():
    rng = np.random.default_rng(0)
    n = 256
    pos = rng.uniform(-0.2, 0.2, (n, 3)).astype(np.float32)
    quat = np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1))
    action = rng.uniform(-0.2, 0.2, (n, 4)).astype(np.float32)
    W = rng.normal(size=(4, 3)).astype(np.float32) * 0.2
    dp_t = jnp.asarray(action @ W)                         # a few cm
    dq_t = _yaw_quat(jnp.asarray(action[:, 0] - action[:, 2]) * 3.0)  # up to ~70 degrees
    m = N.XYZMLP()
    params = jax.jit(m.init)(FAST_KEY, pos[:2], quat[:2], action[:2])
    opt = optax.adam(1e-3)

    def loss_fn(p):
        dp, dq = m.apply(p, pos, quat, action)
        return L.motion_loss(dp, dq, dp_t, dq_t)

    @jax.jit
    def step(p, s):
        l, g = jax.value_and_grad(loss_fn)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, l

    state = opt.init(params)
    for _ in range(300):
        params, state, _ = step(params, state)
    final = float(loss_fn(params))
    zero = float(L.motion_loss(jnp.zeros_like(dp_t), jnp.tile(jnp.array([1.0, 0, 0, 0]), (n, 1)), dp_t, dq_t))
    print(f"zero-motion loss {zero:.4f}, trained {final:.4f}")
    assert final < 0.3 * zero


def test_grads_finite_unet3d_dynamics():
    unet = N.UNet3D(channels=(4, 8, 8, 8), out_features=4)
    head = N.DynamicsHead(conv_channels=(4, 8, 8, 8), hidden=16)
    x = jax.random.normal(FAST_KEY, (1, 16, 16, 16, 2))
    act = jnp.ones((1, 16, 16, 16, 4))
    pu = fake_params(unet, x)
    ph = fake_params(head, jnp.zeros((1, 16, 16, 16, 4)), act)
    dp_t = jnp.array([[0.01, 0.0, 0.0]])
    dq_t = _yaw_quat(jnp.array([0.1]))

    def loss(pu, ph):
        dp, dq = head.apply(ph, unet.apply(pu, x), act)
        return L.motion_loss(dp, dq, dp_t, dq_t)

    gu, gh = jax.jit(jax.grad(loss, argnums=(0, 1)))(pu, ph)
    leaves = jax.tree_util.tree_leaves((gu, gh))
    assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
    assert sum(float(jnp.abs(g).sum()) for g in jax.tree_util.tree_leaves(gu)) > 0


@pytest.mark.parametrize("fc_norm", [True, False])
def test_multiview_dense_layer_survives_a_uniform_kernel_shift(fc_norm):
    """The failure seen on paper_1obj (all 256 dense units dead by step 100, a constant prediction):
    shift every dense weight by the same negative amount, as Adam's early sign-like steps did over
    the non-negative ReLU inputs. With the LayerNorm (the default) the output still depends on the
    input; without it (the paper's layout) every unit is dead and the output is constant."""
    net = N.MultiView2DNet(channels=(8, 8, 8, 8, 16, 16, 16), hidden=32, fc_norm=fc_norm)
    k = jax.random.split(FAST_KEY, 4)
    x = jax.random.uniform(k[0], (6, 3, 32, 32, 4))
    a = jax.random.normal(k[1], (6, 4))
    T = jnp.broadcast_to(jnp.eye(4), (6, 3, 4, 4))
    v = net.init(k[2], x, a, T)
    v["params"]["fc"]["kernel"] = v["params"]["fc"]["kernel"] - 0.5
    dp, _ = net.apply(v, x, a, T)
    spread = float(jnp.max(jnp.std(dp, axis=0)))
    if fc_norm:
        assert spread > 1e-6, spread
    else:
        assert spread < 1e-9, spread


def test_dynamics_head_fc_norm_adds_only_the_norm():
    """`fc_norm` (off by default, as in the paper) adds a LayerNorm's scale and bias per hidden unit."""
    x, a = (1, 16, 16, 16, 8), (1, 16, 16, 16, 4)
    shapes = lambda m: jax.eval_shape(m.init, FAST_KEY, jnp.zeros(x), jnp.zeros(a))
    off, on = shapes(N.DynamicsHead(hidden=32)), shapes(N.DynamicsHead(hidden=32, fc_norm=True))
    assert "fc_norm" not in off["params"] and n_params(on) - n_params(off) == 2 * 32


@pytest.mark.parametrize("shape,kernel,strides", [((2, 5, 7, 3, 4), 3, (1, 1, 1)), ((2, 5, 7, 3, 4), 3, (2, 2, 2)),
                                                  ((1, 9, 6, 4, 3), 3, (2, 1, 2)), ((2, 4, 4, 4, 3), 1, (1, 1, 1)),
                                                  ((1, 7, 6, 5, 2), 3, (2, 2, 1)), ((2, 6, 4, 4, 3), 1, (2, 1, 1))])
def test_conv3d_im2col_is_lax_conv(shape, kernel, strides):
    """`Conv3D` (im2col, xla and fold) against flax's own nn.Conv: same init draws, outputs and gradients."""
    import flax.linen as nn
    x = jax.random.normal(rkey(1), shape)
    ref = nn.Conv(6, (kernel,) * 3, strides=strides, padding="SAME")
    pr = ref.init(rkey(3), x)
    loss = lambda m: lambda p, x: jnp.sum(jnp.sin(m.apply(p, x)))  # noqa: E731
    g_ref = jax.grad(loss(ref), argnums=(0, 1))(pr, x)
    for impl in ("im2col", "xla", "fold"):
        m = N.Conv3D(6, (kernel,) * 3, strides=strides, impl=impl)
        pm = m.init(rkey(3), x)
        assert jax.tree.structure(pm) == jax.tree.structure(pr)
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(pm), jax.tree.leaves(pr)))
        np.testing.assert_allclose(m.apply(pr, x), ref.apply(pr, x), atol=1e-5, rtol=1e-5)
        for a, b in zip(jax.tree.leaves(jax.grad(loss(m), argnums=(0, 1))(pr, x)), jax.tree.leaves(g_ref)):
            np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="impl"):
        N.conv3d(x, pr["params"]["kernel"], strides, impl="fft")


@pytest.mark.parametrize("shape,strides", [((2, 8, 6, 5, 3), (2, 2, 2)), ((1, 6, 7, 4, 2), (2, 1, 1)),
                                           ((2, 16, 4, 4, 5), (2, 2, 1)), ((1, 7, 6, 5, 2), (2, 2, 1))])
def test_conv3d_fold_pair_is_lax_conv(monkeypatch, shape, strides):
    """`ConvImpl(fold_s2='pair')`: impl 'fold' with the stride-2 x axis as channel pairs gives lax's 3D conv and
    its gradients (an odd x length falls back to the stacked fold); a bad value is an error."""
    x = jax.random.normal(rkey(7), shape)
    k = jax.random.normal(rkey(8), (3, 3, 3, shape[-1], 4))
    ref = lambda x, k: jax.lax.conv_general_dilated(x, k, strides, "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    loss = lambda f: lambda x, k: jnp.sum(jnp.sin(f(x, k)))  # noqa: E731
    pair = N.ConvImpl(fold_s2="pair")
    seen = []
    orig = N._conv3d_fold_pair
    monkeypatch.setattr(N, "_conv3d_fold_pair", lambda *a: (seen.append(1), orig(*a))[1])
    got = N.conv3d(x, k, strides, impl="fold", rules=pair)
    assert bool(seen) == (shape[1] % 2 == 0)
    np.testing.assert_allclose(got, ref(x, k), atol=1e-4, rtol=1e-5)
    fold = lambda x, k: N.conv3d(x, k, strides, impl="fold", rules=pair)  # noqa: E731
    for a, b in zip(jax.grad(loss(fold), argnums=(0, 1))(x, k), jax.grad(loss(ref), argnums=(0, 1))(x, k)):
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=1e-4)
    monkeypatch.setattr(N.jax, "default_backend", lambda: "cpu")
    seen.clear()                                                # fold_s2 'auto' (the default): 'stack' on the CPU
    np.testing.assert_allclose(N.conv3d(x, k, strides, impl="fold"), ref(x, k), atol=1e-4, rtol=1e-5)
    assert not seen
    with pytest.raises(ValueError, match="fold_s2"):
        N.ConvImpl(fold_s2="pairs")


@pytest.mark.parametrize("shape,features", [((2, 8, 6, 4, 5), 7), ((1, 4, 4, 2, 3), 16), ((3, 2, 6, 8, 1), 2)])
def test_conv3d_s2d_is_lax_conv(shape, features):
    """impl 's2d' (space-to-depth, one matmul, shifted adds) gives lax's 3^3 stride-2 conv and its gradients,
    in f32, and in bf16 within bf16's rounding of the f32 conv."""
    x = jax.random.normal(rkey(11), shape)
    k = jax.random.normal(rkey(12), (3, 3, 3, shape[-1], features))
    ref = lambda x, k: jax.lax.conv_general_dilated(x, k, (2, 2, 2), "SAME", precision="highest",  # noqa: E731
                                                    dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    s2d = lambda x, k: N.conv3d(x, k, (2, 2, 2), impl="s2d")  # noqa: E731
    want = ref(x, k)
    assert want.shape == tuple([shape[0]] + [n // 2 for n in shape[1:4]] + [features])
    np.testing.assert_allclose(s2d(x, k), want, atol=1e-4, rtol=1e-5)
    loss = lambda f: lambda x, k: jnp.sum(jnp.sin(f(x, k)))  # noqa: E731
    for a, b in zip(jax.grad(loss(s2d), argnums=(0, 1))(x, k), jax.grad(loss(ref), argnums=(0, 1))(x, k)):
        np.testing.assert_allclose(a, b, atol=1e-3, rtol=1e-4)
    got = s2d(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16))
    assert got.dtype == jnp.bfloat16
    scale = float(jnp.sqrt(27 * shape[-1]))                      # the output's typical size
    assert float(jnp.max(jnp.abs(got.astype(jnp.float32) - want))) < 0.05 * scale


def test_conv3d_s2d_bf16_input_gradient_is_a_bf16_matmul():
    """In bf16, impl 's2d''s matmul gives its input gradient at bf16 (no f32 copy of the space-to-depth input's
    size), equal to the f32-accumulated gradient rounded once to bf16, and its kernel gradient accumulated in f32."""
    x = jax.random.normal(rkey(16), (2, 8, 6, 4, 5)).astype(jnp.bfloat16)
    k = jax.random.normal(rkey(17), (3, 3, 3, 5, 7)).astype(jnp.bfloat16)
    cot = jax.random.normal(rkey(18), (2, 4, 3, 2, 7)).astype(jnp.bfloat16)
    loss = lambda x, k: jnp.sum(N.conv3d(x, k, (2, 2, 2), impl="s2d").astype(jnp.float32) * cot)  # noqa: E731
    outs = [(e.outvars[0].aval.dtype, e.outvars[0].aval.shape[-1])
            for e, _ in flops.equations(jax.make_jaxpr(jax.grad(loss, argnums=(0, 1)))(x, k))
            if e.primitive.name == "dot_general"]
    assert (jnp.bfloat16, 8 * 5) in outs and (jnp.float32, 8 * 5) not in outs, outs   # 8C = 40 input columns
    dx, dk = jax.grad(loss, argnums=(0, 1))(x, k)
    assert dx.dtype == dk.dtype == jnp.bfloat16
    # reference: the same conv at f32 from the bf16 values, its gradients rounded to bf16 once
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    ref = jax.grad(lambda x, k: jnp.sum(N.conv3d(x, k, (2, 2, 2), impl="s2d") * f32(cot)), argnums=(0, 1))(f32(x), f32(k))
    for got, want in ((dx, ref[0]), (dk, ref[1])):
        np.testing.assert_allclose(f32(got), want, rtol=2 ** -7, atol=1e-2 * float(jnp.max(jnp.abs(want))))


def test_conv3d_stride2_rule_picks_s2d_where_it_fits(monkeypatch):
    """`ConvImpl(stride2=...)`: 's2d' takes every 3^3 stride-2 conv of even sizes, 's2d-small' only those with
    F < FOLD_MIN_FEATURES, 'default' none, 'auto' (the default) as 'default' on the CPU backend and as
    's2d-small' off it; other strides and odd sizes keep their rule; impl 's2d' where it does not fit, and a
    bad value, are errors."""
    seen = []
    orig = N._conv3d_s2d
    monkeypatch.setattr(N, "_conv3d_s2d", lambda x, k: (seen.append(k.shape[-1]), orig(x, k))[1])
    x = jax.random.normal(rkey(13), (1, 4, 4, 4, 3))
    small, big = N.FOLD_MIN_FEATURES - 1, N.FOLD_MIN_FEATURES
    for rule, want in (("default", []), ("s2d-small", [small]), ("s2d", [small, big])):
        seen.clear()
        for f in (small, big):
            k = jax.random.normal(rkey(14), (3, 3, 3, 3, f))
            ref = jax.lax.conv_general_dilated(x, k, (2, 2, 2), "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
            np.testing.assert_allclose(N.conv3d(x, k, (2, 2, 2), rules=N.ConvImpl(stride2=rule)), ref, atol=1e-4)
        assert seen == want, rule
    assert N.ConvImpl().stride2 == "auto"
    for backend, want in (("cpu", []), ("gpu", [small])):
        seen.clear()
        monkeypatch.setattr(N.jax, "default_backend", lambda b=backend: b)
        for f in (small, big):
            k = jax.random.normal(rkey(14), (3, 3, 3, 3, f))
            ref = jax.lax.conv_general_dilated(x, k, (2, 2, 2), "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
            np.testing.assert_allclose(N.conv3d(x, k, (2, 2, 2)), ref, atol=1e-4)
        assert seen == want, backend
    monkeypatch.undo()
    monkeypatch.setattr(N, "_conv3d_s2d", lambda x, k: (seen.append(k.shape[-1]), orig(x, k))[1])
    seen.clear()
    s2d = N.ConvImpl(stride2="s2d")
    k = jax.random.normal(rkey(15), (3, 3, 3, 3, 4))
    N.conv3d(x, k, (2, 2, 1), rules=s2d)                         # not stride 2 on every axis
    N.conv3d(jnp.zeros((1, 5, 4, 4, 3)), k, (2, 2, 2), rules=s2d)  # an odd size
    N.conv3d(x, k[:1], (2, 2, 2), rules=s2d)                     # not a 3^3 kernel
    assert not seen
    with pytest.raises(ValueError, match="s2d"):
        N.conv3d(jnp.zeros((1, 5, 4, 4, 3)), k, (2, 2, 2), impl="s2d")
    with pytest.raises(ValueError, match="stride2"):
        N.ConvImpl(stride2="space")


def test_conv3d_auto_folds_on_the_cpu():
    """On the CPU backend 'auto' runs a 3^3 kernel as `ConvImpl.cpu` says: 'fold' (default) one 2D convolution
    with kx * C input channels, 'xla' one 3D convolution; a bad value is an error."""
    convs = lambda r=N.DEFAULT_CONV: [(e.invars[0].aval.shape, e.invars[1].aval.shape) for e in jax.make_jaxpr(  # noqa: E731
        lambda x, k: N.conv3d(x, k, (2, 2, 2), rules=r))(jnp.zeros((1, 8, 8, 8, 4)), jnp.zeros((3, 3, 3, 4, 8))).eqns
        if e.primitive.name == "conv_general_dilated"]
    assert jax.default_backend() == "cpu" and N.DEFAULT_CONV.cpu == "fold"
    assert convs() == [((4, 8, 8, 12), (3, 3, 12, 8))]
    assert convs(N.ConvImpl(cpu="xla")) == [((1, 8, 8, 8, 4), (3, 3, 3, 4, 8))]
    with pytest.raises(ValueError, match="ConvImpl.cpu"):
        N.ConvImpl(cpu="im2col")


def test_conv3d_auto_follows_conv_impl_gpu_off_the_cpu(monkeypatch):
    """Off the CPU backend, 'auto' runs a 3^3 kernel as `ConvImpl.gpu` says: 'fold' (the default) one 2D
    convolution over (y, z) with kx * C input channels when F >= FOLD_MIN_FEATURES, else one 3D convolution;
    'fold-all' the 2D one at any F; 'xla' always the 3D one; a bad value is an error."""
    monkeypatch.setattr(N.jax, "default_backend", lambda: "gpu")
    convs = lambda F, r: [e for e in jax.make_jaxpr(lambda x, k: N.conv3d(x, k, (2, 1, 2), rules=r))(  # noqa: E731
        jnp.zeros((2, 8, 8, 8, 5)), jnp.zeros((3, 3, 3, 5, F))).eqns if e.primitive.name == "conv_general_dilated"]
    shapes = lambda F, r=N.DEFAULT_CONV: [(e.invars[0].aval.shape, e.invars[1].aval.shape) for e in convs(F, r)]  # noqa: E731
    assert (N.DEFAULT_CONV.gpu, N.DEFAULT_CONV.fold_s2, N.FOLD_MIN_FEATURES) == ("fold", "auto", 16)
    assert shapes(16) == [((8, 8, 8, 10), (3, 3, 10, 32))]      # off the CPU, x's pairs as channels (fold_s2)
    assert shapes(16, N.ConvImpl(fold_s2="stack")) == [((8, 8, 8, 15), (3, 3, 15, 16))]   # 3 strided slices stacked
    assert shapes(8) == [((2, 8, 8, 8, 5), (3, 3, 3, 5, 8))]
    assert shapes(8, N.ConvImpl(gpu="fold-all")) == [((8, 8, 8, 10), (3, 3, 10, 16))]
    assert shapes(16, N.ConvImpl(gpu="xla")) == [((2, 8, 8, 8, 5), (3, 3, 3, 5, 16))]
    with pytest.raises(ValueError, match="ConvImpl.gpu"):
        N.ConvImpl(gpu="cudnn")


def test_conv3d_auto_runs_a_pointwise_kernel_as_a_matmul_on_every_backend():
    """A 1^3 stride-1 kernel under 'auto' is a dot over channels (no convolution in the jaxpr), with the
    numbers and the gradients of XLA's convolution; a 1^3 kernel of stride 2 stays a convolution."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2, 8, 8, 4, 41)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 1, 1, 41, 32)) * 0.1, jnp.float32)
    jaxpr = str(jax.make_jaxpr(lambda a, b: N.conv3d(a, b))(x, k))
    assert "conv_general_dilated" not in jaxpr and "dot_general" in jaxpr
    np.testing.assert_allclose(N.conv3d(x, k), N.conv3d(x, k, impl="xla"), rtol=1e-5, atol=1e-5)
    loss = lambda impl: lambda a, b: jnp.sum(jnp.sin(N.conv3d(a, b, impl=impl)))
    for g, want in zip(jax.grad(loss("auto"), (0, 1))(x, k), jax.grad(loss("xla"), (0, 1))(x, k)):
        np.testing.assert_allclose(g, want, rtol=1e-4, atol=1e-4)
    assert "conv_general_dilated" in str(jax.make_jaxpr(lambda a, b: N.conv3d(a, b, (2, 2, 2)))(x, k))

def test_conv3d_channel_padding_is_the_same_conv():
    """`ConvImpl(pad_channels=8)`: the input and kernel zero-padded to a multiple of 8 channels give lax.conv's
    numbers and gradients (with respect to the unpadded input and kernel), and the padded conv is what runs."""
    x = jax.random.normal(rkey(1), (2, 6, 5, 4, 5))
    k = jax.random.normal(rkey(2), (3, 3, 3, 5, 7))
    ref = lambda x, k: jax.lax.conv_general_dilated(x, k, (2, 1, 2), "SAME",  # noqa: E731
                                                    dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    loss = lambda f: lambda x, k: jnp.sum(jnp.sin(f(x, k)))  # noqa: E731
    ours = lambda x, k: N.conv3d(x, k, (2, 1, 2), "xla", N.ConvImpl(pad_channels=8))  # noqa: E731
    conv = [e for e in jax.make_jaxpr(ours)(x, k).eqns if e.primitive.name == "conv_general_dilated"]
    assert [v.aval.shape[-1] for v in conv[0].invars] == [8, 7]                # C 5 -> 8; kernel [.., 8, 7]
    np.testing.assert_allclose(ours(x, k), ref(x, k), atol=1e-5, rtol=1e-5)
    for a, b in zip(jax.grad(loss(ours), argnums=(0, 1))(x, k), jax.grad(loss(ref), argnums=(0, 1))(x, k)):
        assert a.shape == b.shape                                               # float32 summation order
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=1e-4)


def test_conv3d_extra_input_is_the_concatenated_conv():
    """Conv3D(x, extra): the params of Conv3D(concat([x, extra])) (same names, shapes, init draws) and its
    outputs and gradients."""
    x = jax.random.normal(rkey(1), (2, 6, 6, 6, 5))
    e = jax.random.normal(rkey(2), (2, 6, 6, 6, 3))
    m = N.Conv3D(7, strides=(2, 2, 2), impl="xla")
    cat = jnp.concatenate([x, e], -1)
    p_cat, p_split = m.init(rkey(3), cat), m.init(rkey(3), x, e)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p_cat), jax.tree.leaves(p_split)))
    np.testing.assert_allclose(m.apply(p_cat, x, e), m.apply(p_cat, cat), atol=1e-5, rtol=1e-5)
    g1 = jax.grad(lambda p: jnp.sum(jnp.sin(m.apply(p, x, e))))(p_cat)
    g2 = jax.grad(lambda p: jnp.sum(jnp.sin(m.apply(p, cat))))(p_cat)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="extra"):
        m.apply(p_cat, x, e[:, :4])


def test_detector_heads_as_one_matmul_are_four_convs():
    """Detector3D runs its four 1^3 heads as one matmul with a custom bias gradient: the same param tree, init
    draws, outputs and gradients as four separate `Conv3D` heads (the layout before 2026-12-21), and the
    bias gradient is the plain sum over voxels (odd voxel counts too)."""
    import flax.linen as nn

    class FourHeads(nn.Module):
        @nn.compact
        def __call__(self, m):
            x = N._ConvNormRelu(6, (3, 3, 3), 1, "group", name="trunk0")(m)
            x = N._ConvNormRelu(6, (3, 3, 3), 1, "group", name="trunk1")(x)
            k1 = (1, 1, 1)
            return {"heatmap": N.Conv3D(1, k1, bias_init=nn.initializers.constant(-2.19), name="heatmap")(x)[..., 0],
                    "size": N.Conv3D(3, k1, name="size")(x), "offset": N.Conv3D(3, k1, name="offset")(x),
                    "mask": N.Conv3D(1, k1, name="mask")(x)[..., 0]}

    x = jax.random.normal(rkey(1), (2, 8, 8, 4, 5))
    ours, ref = N.Detector3D(features=6), FourHeads()
    p = ours.init(rkey(3), x)
    p_ref = ref.init(rkey(3), x)
    assert jax.tree.structure(p) == jax.tree.structure(p_ref)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(p_ref)))
    got, want = ours.apply(p, x), ref.apply(p, x)
    for k in want:
        np.testing.assert_allclose(got[k], want[k], rtol=1e-5, atol=1e-5)
    loss = lambda m: lambda p, x: sum(jnp.sum(jnp.sin(v) * (i + 1))  # noqa: E731
                                      for i, v in enumerate(jax.tree.leaves(m.apply(p, x))))
    g, g_ref = jax.grad(loss(ours), (0, 1))(p, x), jax.grad(loss(ref), (0, 1))(p, x)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(np.max(np.abs(b))))
    for shape in [(1, 3, 5, 3, 8), (2, 4, 4, 2, 3), (7, 8)]:       # 45, 32 and 7 rows: odd, power-of-2, 2D
        y = jax.random.normal(rkey(4), shape)
        b = jax.random.normal(rkey(5), shape[-1:])
        loss = lambda f: lambda y, b: jnp.sum(jnp.sin(f(y, b)) * jnp.arange(y.size).reshape(y.shape))  # noqa: E731
        for a, want in zip(jax.grad(loss(N._bias_add), (0, 1))(y, b), jax.grad(loss(jnp.add), (0, 1))(y, b)):
            np.testing.assert_allclose(a, want, rtol=1e-5, atol=1e-4)
