"""The 'blocks' voxel layout (`ModelConfig.scene_blocks`): each 2^3 block of the grid as one voxel of 8C
channels, in the order of `nets.space_to_depth_3d`. Checked against the grid-order functions they replace:
the voxel order, the geometry's outputs, and the 3D tower (values and gradients, same params)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import geometry as geo
from gphys_jax import nets

GRID = geo.GridSpec((-0.16, -0.16, -0.02), (0.16, 0.16, 0.14), (16, 16, 16))


def test_space_to_depth_inverts_depth_to_space_and_orders_voxels_as_voxel_points():
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 4, 6, 8, 3))
    s = nets.space_to_depth_3d(x)
    assert s.shape == (2, 2, 3, 4, 24)
    np.testing.assert_array_equal(nets.depth_to_space_3d(s), x)
    # block (i, j, k), sub-voxel d = (dx * 2 + dy) * 2 + dz is voxel (2i + dx, 2j + dy, 2k + dz): by index
    i, j, k, dx, dy, dz = 1, 2, 3, 1, 0, 1
    d = (dx * 2 + dy) * 2 + dz
    np.testing.assert_array_equal(s[1, i, j, k, 3 * d:3 * d + 3], x[1, 2 * i + dx, 2 * j + dy, 2 * k + dz])
    pts = geo.voxel_points(GRID, "blocks")
    assert pts.shape == (8, 8, 8, 8, 3)
    np.testing.assert_array_equal(pts.reshape(8, 8, 8, 24), nets.space_to_depth_3d(GRID.centres()))
    with pytest.raises(ValueError, match="voxel order must be one of"):
        geo.voxel_points(GRID, "zorder")


def test_geometry_in_blocks_order_is_the_grid_outputs_as_blocks():
    rng = np.random.default_rng(0)
    V, H, W = 2, 32, 32
    K = np.tile(np.asarray(geo.intrinsics_from_fovy(H, W, 45.0))[None], (V, 1, 1)).astype(np.float32)
    T = np.tile(np.eye(4, dtype=np.float32)[None], (V, 1, 1))
    c, s = np.cos(np.deg2rad(40)), np.sin(np.deg2rad(40))
    T[:, :3, :3] = np.array([[1, 0, 0], [0, s, -c], [0, c, s]], np.float32)   # looks at the table from -y
    T[0, :3, 3], T[1, :3, 3] = [0.0, -0.6, 0.5], [0.05, -0.55, 0.6]
    feats = rng.normal(size=(V, 16, 16, 5)).astype(np.float32)
    depth = rng.uniform(0.5, 1.0, (V, H, W)).astype(np.float32)
    g = geo.unproject(feats, K, T, GRID, image_hw=(H, W))
    assert float(jnp.abs(g).max()) > 0   # the views see the grid
    np.testing.assert_allclose(geo.unproject(feats, K, T, GRID, image_hw=(H, W), order="blocks"),
                               nets.space_to_depth_3d(g), rtol=1e-6, atol=1e-6)
    fm = geo.frustum_mask(K, T, GRID, (16, 16), image_hw=(H, W))
    fb = geo.frustum_mask(K, T, GRID, (16, 16), image_hw=(H, W), order="blocks")
    np.testing.assert_array_equal(fb.reshape(V, 8, 8, 8, 8), nets.space_to_depth_3d(fm[..., None]))
    o = geo.depth_occupancy(depth, K, T, GRID)
    assert float(o.sum()) > 0
    np.testing.assert_array_equal(geo.depth_occupancy(depth, K, T, GRID, order="blocks"), nets.space_to_depth_3d(o))


@pytest.mark.parametrize("norm", ["group", "batch"])
def test_unet3d_on_blocks_is_the_spatial_tower_as_blocks(norm):
    """The same params give, up to summation order, the same output and the same gradients in the params and
    in the input as the spatial tower whose first conv is space-to-depth (`conv_stride2='s2d'`)."""
    x = jax.random.normal(jax.random.PRNGKey(1), (2, 8, 8, 4, 6))
    spatial = nets.UNet3D((8, 16), 5, norm, conv=nets.ConvImpl(stride2="s2d"))
    blocks = nets.UNet3D((8, 16), 5, norm, conv=nets.ConvImpl(stride2="s2d"), blocks=True)
    v = spatial.init(jax.random.PRNGKey(2), x)
    vb = blocks.init(jax.random.PRNGKey(2), nets.space_to_depth_3d(x))
    assert jax.tree.map(jnp.shape, v) == jax.tree.map(jnp.shape, vb)   # one set of params for both
    t = jax.random.normal(jax.random.PRNGKey(3), (2, 8, 8, 4, 5))
    kw = {"mutable": ["batch_stats"]} if norm == "batch" else {}

    def loss_s(v, x):
        y = spatial.apply(v, x, train=norm == "batch", **kw)
        return jnp.sum((y[0] if kw else y) * t)

    def loss_b(v, x):
        y = blocks.apply(v, nets.space_to_depth_3d(x), train=norm == "batch", **kw)
        return jnp.sum(nets.depth_to_space_3d(y[0] if kw else y) * t)

    (ls, gs), (lb, gb) = [jax.jit(jax.value_and_grad(f, argnums=(0, 1)))(v, x) for f in (loss_s, loss_b)]
    np.testing.assert_allclose(lb, ls, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(gs), jax.tree.leaves(gb)):
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=1e-4 * float(jnp.abs(a).max()))
