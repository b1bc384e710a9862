"""2D <-> 3D feature transforms of the GRNN (paper section 3) and the object-centric warps of eqs. 2-4.

- `unproject`: multi-view feature maps -> world-aligned voxel features (ray shooting); `frustum_mask`:
  where it samples each view.
- `depth_occupancy`: depth maps -> per-voxel occupied / free encoding.
- `project_to_view`: voxel features -> features along a target camera's rays at D depth planes.
- `transform_grid`: 3D spatial transformer (rigid resampling in voxel coordinates), `R` of eqs. 2-4.
- `crop` / `draw` / `paste` / `draw_objects`: CROP and DRAW of eqs. 3-4.

All are pure and jit/vmap compatible; a `GridSpec` and image sizes are static arguments.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from . import cameras
from .grids import GridSpec, world_to_voxel
from .quaternions import _maybe_check, quat_to_mat
from .sampling import bilinear_image, nearest_image, trilinear

__all__ = ["unproject", "frustum_mask", "depth_occupancy", "project_to_view", "transform_grid", "crop", "paste",
           "draw", "draw_objects", "crop_and_transform", "rotate_crop", "OBJECT_CROP"]

OBJECT_CROP = (16, 16, 16)


def _expect(name, x, shape):
    """Raise a one-line ValueError unless x.shape matches `shape` (None = any size)."""
    xs = tuple(jnp.shape(x))
    if len(xs) != len(shape) or any(e is not None and e != a for e, a in zip(shape, xs)):
        want = "[" + ", ".join("*" if e is None else str(e) for e in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(xs)}")


def _feature_K(K, feat_hw, image_hw):
    if image_hw is None or tuple(image_hw) == tuple(feat_hw):
        return K
    return cameras.scale_intrinsics(K, tuple(image_hw), tuple(feat_hw))


ORDERS = ("grid", "blocks")   # the voxel order of `unproject`, `frustum_mask` and `depth_occupancy`'s outputs


def voxel_points(grid: GridSpec, order: str = "grid", dtype=jnp.float32):
    """The voxel centres in world coordinates in `order`: 'grid' f32[X, Y, Z, 3]; 'blocks' f32[X / 2, Y / 2,
    Z / 2, 8, 3], voxel (2i + dx, 2j + dy, 2k + dz) at [i, j, k, (dx * 2 + dy) * 2 + dz] (X, Y, Z even): the
    voxel order of `nets.space_to_depth_3d`'s 'blocks' layout, so a sampled [..., 8, C] reshaped to
    [..., 8C] is that layout without a transpose."""
    if order not in ORDERS:
        raise ValueError(f"voxel order must be one of {ORDERS}, got {order!r}")
    pts = grid.centres(dtype)
    if order == "grid":
        return pts
    X, Y, Z = grid.shape
    if X % 2 or Y % 2 or Z % 2:
        raise ValueError(f"voxel order 'blocks' wants an even grid shape, got {tuple(grid.shape)}")
    pts = pts.reshape(X // 2, 2, Y // 2, 2, Z // 2, 2, 3).transpose(0, 2, 4, 1, 3, 5, 6)
    return pts.reshape(X // 2, Y // 2, Z // 2, 8, 3)


def voxel_axes(grid: GridSpec, order: str = "grid") -> tuple:
    """The voxel axes of a grid tensor in `order` (`voxel_points`): (X, Y, Z) or (X / 2, Y / 2, Z / 2, 8)."""
    return tuple(grid.shape) if order == "grid" else tuple(n // 2 for n in grid.shape) + (8,)


def _view_samples(K, T_wc, grid: GridSpec, feat_hw, image_hw, order: str = "grid"):
    """Where each voxel centre falls in each view's feature map: K f32[V, 3, 3], T_wc f32[V, 4, 4], feat_hw
    (h, w) -> (uv f32[V, N, 2] in feature-map pixels, inside bool[V, N]: in front of the camera and inside the
    image rectangle), N = X * Y * Z in `order` (`voxel_points`); `unproject`'s rule, shared with `frustum_mask`."""
    h, w = feat_hw
    sy, sx = (1, 1) if image_hw is None else cameras.tower_stride(image_hw, (h, w))
    pts = voxel_points(grid, order, jnp.promote_types(K.dtype, jnp.float32))
    # The image rectangle [0, W] x [0, H] in feature-map coordinates: shifted by (s - 1) / 2s against the
    # feature map's own [0, w] x [0, h] (its last pixel is centred on the image's last pixel).
    lo = jnp.array([-(sx - 1) / (2.0 * sx), -(sy - 1) / (2.0 * sy)], pts.dtype)
    hi = jnp.array([w, h], pts.dtype) + lo

    def one(k, t):
        if image_hw is not None:
            k = cameras.strided_intrinsics(k, tuple(image_hw), (h, w))
        uv, z = cameras.project(k, t, pts)
        inside = (z > cameras.MIN_DEPTH) & jnp.all((uv >= lo) & (uv <= hi), axis=-1)
        return uv.reshape(-1, 2), inside.reshape(-1)

    return jax.vmap(one)(K, T_wc)


@functools.partial(jax.jit, static_argnames=("grid", "image_hw", "order"))
def unproject(feats, K, T_wc, grid: GridSpec, image_hw: tuple[int, int] | None = None, order: str = "grid"):
    """Unproject (ray-shoot) per-view 2D features into the world grid.

    feats f32[V, h, w, C], K f32[V, 3, 3], T_wc f32[V, 4, 4] -> f32[V, X, Y, Z, C] (`order` 'blocks':
    f32[V, X / 2, Y / 2, Z / 2, 8C], the 'blocks' layout of `nets.space_to_depth_3d`; `voxel_points`).
    Every voxel centre is projected into each view and that view's feature map is bilinearly sampled
    there (`bilinear_image`: edge-clamped); voxels that project outside the image rectangle or lie
    behind the camera (z <= 1e-6 m) get zero (`frustum_mask` is where they do not). `K` is for an image
    of size `image_hw` (H, W), and feats is what a tower of stride-2 'SAME' convs (`nets.UNet2D` at output
    stride s = H / h, a power of 2) made of that image: K is rescaled to the convs' sampling grid with `strided_intrinsics`
    (feature pixel i centred on image pixel s*i + s - 1). `image_hw=None` means K is already for (h, w).
    Differentiable in feats (and in K, T_wc almost everywhere).
    """
    feats = jnp.asarray(feats)
    _expect("unproject feats", feats, (None, None, None, None))
    V, h, w, _ = feats.shape
    _expect("unproject K", K, (V, 3, 3))
    _expect("unproject T_wc", T_wc, (V, 4, 4))
    uv, inside = _view_samples(K, T_wc, grid, (h, w), image_hw, order)

    def one(f, uv, inside):
        out = bilinear_image(f, jnp.clip(uv, 0.0, jnp.array([w, h], uv.dtype)))
        return jnp.where(inside[..., None], out, jnp.zeros((), out.dtype))

    out = jax.vmap(one)(feats, uv, inside)
    if order == "grid":
        return out.reshape((V,) + tuple(grid.shape) + feats.shape[-1:])
    return out.reshape((V,) + voxel_axes(grid, order)[:3] + (8 * feats.shape[-1],))


@functools.partial(jax.jit, static_argnames=("grid", "feat_hw", "image_hw", "order"))
def frustum_mask(K, T_wc, grid: GridSpec, feat_hw: tuple[int, int], image_hw: tuple[int, int] | None = None,
                 order: str = "grid"):
    """Where `unproject` samples each view: K f32[V, 3, 3], T_wc f32[V, 4, 4] -> bool[V, X, Y, Z] (`order`
    'blocks': bool[V, X / 2, Y / 2, Z / 2, 8]), true for a voxel centre in front of the camera whose
    projection is inside the image rectangle (feat_hw (h, w): the feature map's size; K and image_hw as
    `unproject`'s). It is `unproject` of a map of ones, whose bilinear weights sum to one there, without
    the sampling."""
    _expect("frustum_mask K", K, (None, 3, 3))
    _expect("frustum_mask T_wc", T_wc, (K.shape[0], 4, 4))
    _, inside = _view_samples(K, T_wc, grid, tuple(feat_hw), image_hw, order)
    return inside.reshape((K.shape[0],) + voxel_axes(grid, order))


@functools.partial(jax.jit, static_argnames=("grid", "order"))
def depth_occupancy(depth, K, T_wc, grid: GridSpec, band=None, order: str = "grid"):
    """Depth-derived occupancy / visibility per view and voxel.

    depth f32[V, H, W] (metres, 0 = no return), K f32[V, 3, 3] (for H x W), T_wc f32[V, 4, 4]
    -> f32[V, X, Y, Z, 2] with values in {0, 1} (`order` 'blocks': f32[V, X / 2, Y / 2, Z / 2, 16], the
    'blocks' layout; `voxel_points`). For a voxel centre at planar depth z that falls in
    pixel p with depth d = depth[p] (nearest pixel: bilinear interpolation across a depth edge would
    invent surfaces between foreground and background, so depth is never interpolated):
      channel 0, occupied: d > 0 and |z - d| < band        (the voxel holds the visible surface)
      channel 1, free:     d > 0 and z <= d - band         (the ray passed through it)
      both 0, unknown:     behind the surface (z >= d + band), outside the image, behind the
                           camera, or no depth return (d == 0).
    band: scalar metres, default the voxel diagonal `grid.voxel_diag`.
    """
    depth = jnp.asarray(depth)
    _expect("depth_occupancy depth", depth, (None, None, None))
    _expect("depth_occupancy K", K, (depth.shape[0], 3, 3))
    _expect("depth_occupancy T_wc", T_wc, (depth.shape[0], 4, 4))
    band = grid.voxel_diag if band is None else band
    pts = voxel_points(grid, order, jnp.promote_types(depth.dtype, jnp.float32))

    def one(d, k, t):
        uv, z = cameras.project(k, t, pts)
        dv, inside = nearest_image(d[..., None], uv)
        dv = dv[..., 0]
        ok = inside & (z > cameras.MIN_DEPTH) & (dv > 0)
        occ = ok & (jnp.abs(z - dv) < band)
        free = ok & (z <= dv - band)
        return jnp.stack([occ, free], axis=-1).astype(depth.dtype)

    out = jax.vmap(one)(depth, K, T_wc)
    return out if order == "grid" else out.reshape(out.shape[:4] + (16,))


@functools.partial(jax.jit, static_argnames=("grid", "out_hw", "image_hw"))
def project_to_view(vox, K, T_wc, grid: GridSpec, out_hw: tuple[int, int], depths,
                    image_hw: tuple[int, int] | None = None):
    """Sample voxel features along a target camera's rays (GRNN projection for view prediction).

    vox f32[X, Y, Z, C], K f32[3, 3], T_wc f32[4, 4], depths f32[D] (planar depths, metres)
    -> f32[H', W', D, C] with (H', W') = out_hw. Output [i, j, k] is the trilinear sample
    (zero outside the grid) at the world point of pixel centre (j + 0.5, i + 0.5) at planar depth
    depths[k]. K is for `image_hw` (default: out_hw) and is rescaled to out_hw with `scale_intrinsics`
    (edges aligned): the grid of the view decoder's depth-to-space up-sampling and of its mean-pooled
    target, not that of a strided conv (`unproject`).
    """
    vox, depths = jnp.asarray(vox), jnp.asarray(depths)
    _expect("project_to_view vox", vox, tuple(grid.shape) + (None,))
    _expect("project_to_view K", K, (3, 3))
    _expect("project_to_view T_wc", T_wc, (4, 4))
    _expect("project_to_view depths", depths, (None,))
    k = _feature_K(K, out_hw, image_hw)
    uv = cameras.pixel_grid(*out_hw, jnp.promote_types(k.dtype, jnp.float32))
    uvd = jnp.broadcast_to(uv[:, :, None, :], out_hw + (depths.shape[0], 2))
    d = jnp.broadcast_to(depths.astype(uv.dtype), out_hw + (depths.shape[0],))
    pts = cameras.backproject(k, T_wc, uvd, d)
    return trilinear(vox, world_to_voxel(grid, pts))


def _default_center(shape, dtype):
    return (jnp.asarray(shape[:3], dtype) - 1.0) / 2.0


def transform_grid(vol, quat, trans, center=None):
    """3D spatial transformer: resample a voxel grid under a rigid motion (the R(.) of eqs. 2-4).

    vol f32[X, Y, Z, C], quat f32[4] (wxyz, unit), trans f32[3] (voxel units), center f32[3] | None
    (continuous voxel coords; default the grid centre ((X-1)/2, (Y-1)/2, (Z-1)/2)) -> f32[X, Y, Z, C].
    The content is rotated by `quat` about `center`, then translated by `trans`:
        output(x) = input(R^T (x - c - t) + c)     (trilinear, zero outside the input).
    Rotation acts on voxel-index axes, i.e. is the world rotation for cubic voxels. Works for masks
    (values stay in [0, 1]). Differentiable in vol, quat, trans, center.
    """
    _maybe_check(quat)  # outside jit, so concrete inputs can be checked
    _expect("transform_grid vol", vol, (None, None, None, None))
    _expect("transform_grid quat", quat, (4,))
    _expect("transform_grid trans", trans, (3,))
    return _transform_grid(vol, quat, trans, center)


@jax.jit
def _transform_grid(vol, quat, trans, center):
    vol = jnp.asarray(vol)
    cdt = jnp.promote_types(jnp.asarray(quat).dtype, jnp.float32)
    c = _default_center(vol.shape, cdt) if center is None else jnp.asarray(center, cdt)
    R = quat_to_mat(jnp.asarray(quat, cdt))
    axes = [jnp.arange(n, dtype=cdt) for n in vol.shape[:3]]
    x = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)
    src = cameras.vecmat(x - c - jnp.asarray(trans, cdt), R) + c  # row-vector form of R^T v
    return trilinear(vol, src)


def _crop_start(grid, center_world, size):
    cw = jnp.asarray(center_world)
    cw = cw.astype(jnp.promote_types(cw.dtype, jnp.float32))
    return world_to_voxel(grid, cw) - (jnp.asarray(size, cw.dtype) - 1.0) / 2.0


@functools.partial(jax.jit, static_argnames=("grid", "size"))
def crop(vol, grid: GridSpec, center_world, size: tuple[int, int, int] = OBJECT_CROP):
    """CROP: an axis-aligned object grid centred at a world point, sub-voxel accurate.

    vol f32[X, Y, Z, C], center_world f32[3] -> f32[*size, C]. The crop's voxels have the scene's
    voxel size; crop voxel k has world centre `center_world + (k - (size - 1)/2) * voxel_size`, and
    its value is the trilinear sample of `vol` there (zero outside the scene grid).
    Differentiable in vol and center_world.
    """
    _expect("crop vol", vol, tuple(grid.shape) + (None,))
    _expect("crop center_world", center_world, (3,))
    start = _crop_start(grid, center_world, size)
    axes = [jnp.arange(n, dtype=start.dtype) for n in size]
    k = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)
    return trilinear(vol, k + start)


def crop_and_transform(vol, grid: GridSpec, center_world, quat, size: tuple[int, int, int] = OBJECT_CROP):
    """R(CROP(vol, p), q) in one interpolation: the crop centred at `center_world`, rotated by `quat`
    about its centre (world-frame rotation, correct for anisotropic voxels too).

    vol f32[X, Y, Z, C], center_world f32[3], quat f32[4] -> f32[*size, C]. For cubic voxels this is
    `transform_grid(crop(vol, grid, p, size), quat, 0)` without the second interpolation blur.
    """
    _maybe_check(quat)
    return _crop_and_transform(vol, grid, center_world, quat, tuple(size))


@functools.partial(jax.jit, static_argnames=("grid", "size"))
def _crop_and_transform(vol, grid, center_world, quat, size):
    cw = jnp.asarray(center_world)
    cdt = jnp.promote_types(cw.dtype, jnp.float32)
    vs = jnp.asarray(grid.voxel_size, cdt)
    axes = [jnp.arange(n, dtype=cdt) for n in size]
    k = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)
    off = (k - (jnp.asarray(size, cdt) - 1.0) / 2.0) * vs  # world offsets of the output voxels
    src = cw.astype(cdt) + cameras.vecmat(off, quat_to_mat(jnp.asarray(quat, cdt)))  # R^T off
    return trilinear(vol, world_to_voxel(grid, src))


@functools.partial(jax.jit, static_argnames=("grid",))
def paste(obj, grid: GridSpec, center_world):
    """The scene-grid image of an object grid placed at `center_world` (zero elsewhere).

    obj f32[S0, S1, S2, C], center_world f32[3] -> f32[X, Y, Z, C]. Scene voxel x gets the trilinear
    sample of `obj` at crop coordinates `x - start` (start = scene coords of crop voxel 0), zero
    outside the crop: the adjoint placement of `crop`, so CROP then PASTE reproduces the scene
    inside the crop exactly when the offset is whole voxels (and for fields linear in space).
    Only the (S+1)^3 window the object can touch is computed.
    """
    obj = jnp.asarray(obj)
    _expect("paste obj", obj, (None, None, None, None))
    _expect("paste center_world", center_world, (3,))
    S = obj.shape[:3]
    X, Y, Z = grid.shape
    C = obj.shape[3]
    start = _crop_start(grid, center_world, S)
    o = jnp.floor(start)
    frac = start - o
    P = max(S) + 1  # padding so the window never needs clamping
    oi = o.astype(jnp.int32)
    lo_ok = jnp.all(oi >= -P)
    hi_ok = jnp.all(oi <= jnp.array(grid.shape))
    oi = jnp.clip(oi, -P, jnp.array(grid.shape))
    win = tuple(s + 1 for s in S)
    axes = [jnp.arange(n, dtype=start.dtype) for n in win]
    k = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)
    patch = trilinear(obj, k - frac)  # scene voxel o + k sits at crop coords k - frac
    patch = jnp.where(lo_ok & hi_ok, patch, jnp.zeros((), patch.dtype))
    canvas = jnp.zeros((X + 2 * P, Y + 2 * P, Z + 2 * P, C), patch.dtype)
    canvas = jax.lax.dynamic_update_slice(canvas, patch, (oi[0] + P, oi[1] + P, oi[2] + P, 0))
    return canvas[P:P + X, P:P + Y, P:P + Z]


@functools.partial(jax.jit, static_argnames=("grid", "mode"))
def draw(scene, obj, grid: GridSpec, center_world, mode: str = "add"):
    """DRAW: write an object grid back into the scene at `center_world` (inverse of `crop`).

    scene f32[X, Y, Z, C], obj f32[S0, S1, S2, C], center_world f32[3] -> f32[X, Y, Z, C].
    mode='add' (default): scene + paste(obj) — eq. 3 composes a scene as the sum of DRAWs of masked
    object features, so start from zeros (or use `draw_objects`). mode='replace': the crop's
    footprint w = paste(ones) is overwritten, scene * (1 - w) + paste(obj).
    """
    _expect("draw scene", scene, tuple(grid.shape) + (jnp.shape(obj)[-1],))
    p = paste(obj, grid, center_world)
    if mode == "add":
        return scene + p
    if mode == "replace":
        w = paste(jnp.ones(obj.shape[:3] + (1,), obj.dtype), grid, center_world)
        return scene * (1 - w) + p
    raise ValueError(f"draw: mode must be 'add' or 'replace', got {mode!r}")


@functools.partial(jax.jit, static_argnames=("grid",))
def draw_objects(objs, grid: GridSpec, centers_world, masks=None, valid=None):
    """Eq. 3: M = sum_o DRAW(m_o * F_o, p_o), over the objects of one scene.

    objs f32[O, S0, S1, S2, C], centers_world f32[O, 3], masks f32[O, S0, S1, S2, 1] | None,
    valid bool[O] | None (padding objects contribute nothing) -> f32[X, Y, Z, C].
    """
    objs = jnp.asarray(objs)
    if masks is not None:
        objs = objs * masks
    if valid is not None:
        objs = jnp.where(jnp.asarray(valid)[:, None, None, None, None], objs, jnp.zeros((), objs.dtype))
    return jnp.sum(jax.vmap(lambda o, c: paste(o, grid, c))(objs, centers_world), axis=0)


def rotate_crop(vol, quat, voxel):
    """R(vol, q): rotate an object crop by world rotation `quat` about its centre (trilinear, zero outside).

    vol f32[S, S, S, C], quat f32[4], voxel f32[3] (the crop's voxel size, metres) -> f32[S, S, S, C].
    output(x) = input(c + R^T (x - c)) in metric offsets from the centre c = (S - 1) / 2, so it is the
    world rotation for anisotropic voxels too; for cubic voxels it equals
    `transform_grid(vol, quat, 0)`.
    """
    S = vol.shape[:3]
    c = (jnp.asarray(S, jnp.float32) - 1.0) / 2.0
    axes = [jnp.arange(n, dtype=jnp.float32) for n in S]
    k = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)
    off = (k - c) * voxel
    src = (off @ quat_to_mat(quat)) / voxel + c                   # row form of R^T off
    return trilinear(vol, src)
