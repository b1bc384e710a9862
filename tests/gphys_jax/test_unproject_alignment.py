"""Unprojected 2D-tower features sit where the pixels they came from look (issue 46, item 8).

References are independent of the code under test: which input pixel a feature pixel came from is read
off the real `nets.UNet2D` (or `lax` convs) run on one-hot images, and where that pixel looks is the
pinhole model of docs/ARCHITECTURE.md written out in NumPy (`test_geometry_helpers`).
"""
import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gphys_jax.geometry as g
from gphys_jax import nets
from test_geometry_helpers import intrinsics, look_at, np_project

H, W = 24, 32                       # not square, so a swapped axis shows
FEATURES = (2, 2, 2)                # three levels: output strides 1, 2 and 4, all a 3-level tower allows
GRID = g.GridSpec(lo=(-0.1, -0.1, 0.0), hi=(0.1, 0.1, 0.1), shape=(10, 10, 5))
TARGET = (6, 3, 2)                  # the voxel every test camera's pixel looks at
DEPTH = 0.5                         # metres from the camera to the target voxel's centre, along the axis


def _delta_tower(out_stride):
    """The real UNet2D (no norm) with every conv a centre tap that carries channel 0, the decoder's
    up-sampling zeroed and the skip connection's channel 0 carried to the output: a linear map that moves a
    one-pixel feature through exactly the tower's strided convs and padding."""
    net = nets.UNet2D(FEATURES, out_features=1, out_stride=out_stride, norm="none")
    params = flax.traverse_util.flatten_dict(net.init(jax.random.PRNGKey(0), jnp.zeros((1, H, W, 1)))["params"])
    new = {}
    for path, v in params.items():
        v = np.zeros(v.shape, np.float32)
        name = path[0]
        if path[-1] == "kernel":
            if name.startswith("down"):
                v[1, 1, 0, 0] = 1.0
            elif name.endswith("_conv"):                   # up{l}_conv reads [up-sampled, skip l]
                v[1, 1, FEATURES[int(name[2:-5])], 0] = 1.0
            elif name == "out":
                v[0, 0, 0, 0] = 1.0
        new[path] = jnp.asarray(v)
    variables = {"params": flax.traverse_util.unflatten_dict(new)}
    return jax.jit(lambda x: net.apply(variables, x))


def _camera_through(K, pixel, target, eye=(0.42, -0.31, 0.38)):
    """T_wc f64[4, 4] of a camera turned as `look_at(eye, target)` and moved so that the centre of image pixel
    (row, col) = `pixel` sees `target` at planar depth DEPTH (the pinhole model, in NumPy)."""
    T = look_at(eye, target)
    r, c = pixel
    u, v = c + 0.5, r + 0.5
    x_cam = np.array([(u - K[0, 2]) / K[0, 0] * DEPTH, -(v - K[1, 2]) / K[1, 1] * DEPTH, -DEPTH])
    T[:3, 3] = target - T[:3, :3] @ x_cam
    return T


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_a_one_pixel_feature_lands_in_the_voxel_its_pixel_sees(stride):
    K = intrinsics(H, W, 50.0)
    h, w = H // stride, W // stride
    # one-hot images at every pixel of three s x s blocks (a corner, the middle, the opposite corner)
    blocks = [(0, 0), (h // 2, w // 3), (h - 1, w - 1)]
    pixels = [(stride * a + i, stride * b + j) for a, b in blocks for i in range(stride) for j in range(stride)]
    imgs = np.zeros((len(pixels), H, W, 1), np.float32)
    for n, (r, c) in enumerate(pixels):
        imgs[n, r, c, 0] = 1.0
    out = np.asarray(_delta_tower(stride)(jnp.asarray(imgs)))[..., 0]
    assert out.shape == (len(pixels), h, w)
    seen = [n for n in range(len(pixels)) if out[n].any()]
    # the tower samples one pixel of each s x s block, and passes it on as a one-pixel feature
    assert len(seen) == len(blocks), f"stride {stride}: pixels that reach the output {[pixels[n] for n in seen]}"
    feats = out[seen][..., None]
    for f in feats:
        assert np.isclose(f.max(), 1.0, atol=1e-6) and np.count_nonzero(f) == 1
    target = np.asarray(GRID.centres())[TARGET].astype(np.float64)
    Ts = np.stack([_camera_through(K, pixels[n], target) for n in seen])
    for T, n in zip(Ts, seen):                                  # the reference cameras do what they claim
        u, v, z = np_project(K, T, target)
        np.testing.assert_allclose([u, v, z], [pixels[n][1] + 0.5, pixels[n][0] + 0.5, DEPTH], atol=1e-9)
    Kv = np.broadcast_to(K, (len(seen), 3, 3)).astype(np.float32)
    vox = np.asarray(g.unproject(jnp.asarray(feats), Kv, Ts.astype(np.float32), GRID, image_hw=(H, W)))[..., 0]
    # the bilinear tent of a one-pixel feature is 1 only at that feature pixel's centre: 1e-3 below it means
    # the target's projection is within about 1e-3 feature pixels of where the pixel's content sits
    for k, n in enumerate(seen):
        assert vox[k][TARGET] == pytest.approx(1.0, abs=1e-3), \
            f"stride {stride}, pixel {pixels[n]}: the voxel it sees got {vox[k][TARGET]:.4f} of its feature"
        assert vox[k].max() <= 1.0 + 1e-5


@pytest.mark.parametrize("stride", [2, 4])
def test_strided_intrinsics_put_feature_centres_on_the_pixels_the_convs_read(stride):
    """The issue's check: a centre-tap stride-2 'SAME' conv of rows 0..7 reads rows 1, 3, 5, 7; after log2(s)
    such convs, feature pixel i holds image pixel s*i + s - 1 (read off `lax`); `strided_intrinsics` must map
    feature pixel centres to those image pixel centres, and `scale_intrinsics` does not."""
    rows = jnp.broadcast_to(jnp.arange(H, dtype=jnp.float32)[:, None], (H, W))
    cols = jnp.broadcast_to(jnp.arange(W, dtype=jnp.float32)[None, :], (H, W))
    x = jnp.stack([rows, cols], -1)[None]
    k = jnp.zeros((3, 3, 1, 1)).at[1, 1, 0, 0].set(1.0)
    dn = ("NHWC", "HWIO", "NHWC")
    for _ in range(stride.bit_length() - 1):
        x = jnp.concatenate([jax.lax.conv_general_dilated(x[..., c:c + 1], k, (2, 2), "SAME", dimension_numbers=dn)
                             for c in range(2)], -1)
    read = np.asarray(x[0])                                     # [h, w, (row, col)] of the pixel each one holds
    h, w = H // stride, W // stride
    np.testing.assert_array_equal(read[:, 0, 0], stride * np.arange(h) + stride - 1)
    K = intrinsics(H, W, 50.0)
    T = look_at([0.3, 0.4, 0.5], [0.0, 0.0, 0.05])
    uv_f = np.asarray(g.pixel_grid(h, w), np.float64).reshape(-1, 2)
    Kf = np.asarray(g.strided_intrinsics(K, (H, W), (h, w)), np.float64)
    pts = np.asarray(g.backproject(Kf, T, uv_f, np.full(len(uv_f), 0.7)), np.float64)
    uv = np.array([np_project(K, T, p)[:2] for p in pts])
    want = read.reshape(-1, 2)[:, ::-1] + 0.5                   # (u, v) = (col, row) + 0.5
    np.testing.assert_allclose(uv, want, atol=1e-4)
    Ke = np.asarray(g.scale_intrinsics(K, (H, W), (h, w)), np.float64)
    pts_e = np.asarray(g.backproject(Ke, T, uv_f, np.full(len(uv_f), 0.7)), np.float64)
    uv_e = np.array([np_project(K, T, p)[:2] for p in pts_e])
    np.testing.assert_allclose(uv_e - want, -(stride - 1) / 2.0, atol=1e-4)   # the edge-aligned grid is off
    np.testing.assert_allclose(g.strided_intrinsics(K, (H, W), (H, W)), K, atol=0)


def test_unproject_refuses_a_feature_map_no_conv_tower_makes():
    K = np.broadcast_to(intrinsics(H, W, 50.0), (1, 3, 3)).astype(np.float32)
    T = look_at([0.3, 0.4, 0.5], [0.0, 0.0, 0.05])[None].astype(np.float32)
    for hw in ((H // 3, W // 4), (H // 2 + 1, W // 2)):
        with pytest.raises(ValueError, match="power of 2"):
            g.unproject(np.zeros((1, *hw, 1), np.float32), K, T, GRID, image_hw=(H, W))
