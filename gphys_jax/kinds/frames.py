"""The push's frame: each object's frame turned about +z so that its push runs along +x.

Physics on a level table is the same under any yaw, so a kind can predict in this frame and turn the
motion back (`ModelConfig.dyn_push_frame`, `xyz_push_frame`, `mv_push_frame`; not in the paper):

    yaw, a = push_frame(pos, action)            # the yaw of each push, the push in the object's frame
    crops = turn_crops(crops, yaw, voxel)       # 3D crops into that frame
    dp, dq = from_push_frame(dp, dq, yaw)       # motion predicted there, back in the world frame
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import geometry as geo

Array = jax.Array

__all__ = ["push_vector", "push_frame", "turn_crops", "from_push_frame", "TURN_IMPLS"]


def push_vector(pos: Array, action: Array) -> Array:
    """The push relative to each object, as 'xyz' encodes it: pos f32[B, O, 3], action f32[B, 4]
    (x0, y0, x1, y1 in metres) or f32[B, O, 4] (one per object) -> f32[B, O, 4], start and end minus
    the object's xy, in decimetres."""
    a = action.astype(jnp.float32)
    a = a if a.ndim == 3 else a[:, None, :]
    return 10.0 * (a - jnp.concatenate([pos[..., :2], pos[..., :2]], -1))


def push_frame(pos: Array, action: Array):
    """The push frame of each object: yaw about +z that turns the push direction into +x, and the push
    rotated by minus that yaw about the object's centre. pos f32[B, O, 3], action f32[B, 4] (x0, y0,
    x1, y1) -> (yaw f32[B], action f32[B, O, 4]). Physics on a level table is the same under any yaw,
    so a head fed crops rotated by -yaw (`turn_crops`) and these actions sees every push along
    +x; `from_push_frame` turns its prediction back into the world frame."""
    action = action.astype(jnp.float32)
    d = action[:, 2:] - action[:, :2]
    yaw = jnp.arctan2(d[:, 1], d[:, 0])
    c, s = jnp.cos(-yaw)[:, None], jnp.sin(-yaw)[:, None]
    ctr = pos[..., :2]

    def rot(v):                                                  # v f32[B, O, 2] about the centres
        r = v - ctr
        return ctr + jnp.stack([c * r[..., 0] - s * r[..., 1], s * r[..., 0] + c * r[..., 1]], -1)

    return yaw, jnp.concatenate([rot(jnp.broadcast_to(action[:, None, :2], ctr.shape)),
                                 rot(jnp.broadcast_to(action[:, None, 2:], ctr.shape))], -1)


TURN_IMPLS = ("gather", "matmul", "columns")   # `ModelConfig.turn_impl`'s values: how `turn_crops` samples


def turn_crops(crops: Array, yaw: Array, voxel: Array, impl: str = "columns") -> Array:
    """Object crops into the push frame: each turned by minus its push's yaw about its centre
    (`geometry.rotate_crop`: trilinear, zero outside). crops f32[N, S, S, S, C], yaw f32[N], voxel f32[3]
    -> f32[N, S, S, S, C].

    impl 'columns' (`ModelConfig.turn_impl`'s default): the sampling as 4 gathers of whole (z, C)
    columns per output column (`_turn_columns`). 'gather': `geometry.rotate_crop` per crop (8 gathers
    per output voxel), the reference. 'matmul': the same sampling as one batched matrix product per crop
    (`_turn_matmul`), no gathers; on an accelerator the product runs at the matmul precision the model's
    convs use."""
    if impl == "matmul":
        return _turn_matmul(crops, yaw, voxel)
    if impl == "columns":
        return _turn_columns(crops, yaw, voxel)
    if impl != "gather":
        raise ValueError(f"turn_crops: impl must be one of {TURN_IMPLS}, got {impl!r}")
    return jax.vmap(lambda v, q: geo.rotate_crop(v, q, voxel))(crops, geo.quat_from_yaw(-yaw))


def _source_xy(shape, yaw: Array, voxel: Array):
    """Where each output (x, y) voxel of a crop turned by -yaw about its centre samples its source, in
    voxel coordinates (row form of R^T off, as in `geometry.rotate_crop`): shape (S0, S1), yaw f32[N],
    voxel f32[3] -> (sx, sy) f32[N, S0, S1]."""
    S0, S1 = shape
    v = jnp.asarray(voxel, jnp.float32)
    R = geo.quat_to_mat(geo.quat_from_yaw(-jnp.asarray(yaw, jnp.float32)))            # f32[N, 3, 3]
    c0, c1 = (S0 - 1) / 2.0, (S1 - 1) / 2.0
    ox = ((jnp.arange(S0, dtype=jnp.float32) - c0) * v[0])[:, None]                      # f32[S0, 1]
    oy = ((jnp.arange(S1, dtype=jnp.float32) - c1) * v[1])[None, :]                      # f32[1, S1]
    sx = (ox * R[:, None, None, 0, 0] + oy * R[:, None, None, 1, 0]) / v[0] + c0
    sy = (ox * R[:, None, None, 0, 1] + oy * R[:, None, None, 1, 1]) / v[1] + c1
    return sx, sy


def _turn_columns(crops: Array, yaw: Array, voxel: Array) -> Array:
    """`turn_crops` as column gathers: a turn about +z keeps every z slice in place, so each output
    column (i, j) is the bilinear blend of the 4 source columns around (sx, sy), each a contiguous
    row of S2 * C values of the crop laid out as f32[S0 * S1, S2 * C] (zero outside). Against
    'gather' (8 gathers of C values per output voxel) that is S2 * 2 times fewer gathers, of rows
    S2 times longer. crops f32[N, S0, S1, S2, C], yaw f32[N], voxel f32[3] -> same shape."""
    N, S0, S1, S2, C = crops.shape
    sx, sy = _source_xy((S0, S1), yaw, voxel)
    # far-away points stay far away but representable as int32 (they get zero weight), as in `trilinear`
    sx, sy = jnp.clip(sx, -4.0, S0 + 3.0), jnp.clip(sy, -4.0, S1 + 3.0)
    fx, fy = jnp.floor(sx), jnp.floor(sy)
    ix0, iy0 = fx.astype(jnp.int32), fy.astype(jnp.int32)
    flat = crops.reshape(N, S0 * S1, S2 * C).astype(jnp.float32)   # sampled in f32, as `trilinear` does
    rows = jax.vmap(lambda f, i: jnp.take(f, i, axis=0, mode="clip"))
    out = jnp.zeros((N, S0 * S1, S2 * C), jnp.float32)
    for dx in (0, 1):
        ix = ix0 + dx
        wx = sx - fx if dx else 1.0 - (sx - fx)
        for dy in (0, 1):
            iy = iy0 + dy
            wy = sy - fy if dy else 1.0 - (sy - fy)
            ok = (ix >= 0) & (ix < S0) & (iy >= 0) & (iy < S1)
            w = jnp.where(ok, wx * wy, 0.0).reshape(N, S0 * S1, 1)
            lin = (jnp.clip(ix, 0, S0 - 1) * S1 + jnp.clip(iy, 0, S1 - 1)).reshape(N, S0 * S1)
            out = out + rows(flat, lin) * w
    return out.astype(crops.dtype).reshape(crops.shape)


def _turn_matmul(crops: Array, yaw: Array, voxel: Array) -> Array:
    """`turn_crops` as matrices: a turn about +z keeps every z slice in place, so the trilinear sample is
    bilinear within each slice, and bilinear sampling with zero outside is the tent weights
    w(src, a) = max(0, 1 - |src - a|) over the source voxels a. With W[n, (i, j), (a, b)] =
    w(sx[n, i, j], a) w(sy[n, i, j], b), out[n] = W[n] @ crops[n] over the (x, y) voxels, the (z, C)
    values of a column carried along. crops f32[N, S0, S1, S2, C], yaw f32[N], voxel f32[3] -> same shape."""
    N, S0, S1, S2, C = crops.shape
    sx, sy = _source_xy((S0, S1), yaw, voxel)                                              # f32[N, S0, S1]
    wx = jnp.maximum(0.0, 1.0 - jnp.abs(sx[..., None] - jnp.arange(S0, dtype=jnp.float32)))  # f32[N, S0, S1, S0]
    wy = jnp.maximum(0.0, 1.0 - jnp.abs(sy[..., None] - jnp.arange(S1, dtype=jnp.float32)))  # f32[N, S0, S1, S1]
    W = (wx[..., :, None] * wy[..., None, :]).reshape(N, S0 * S1, S0 * S1)
    flat = crops.reshape(N, S0 * S1, S2 * C).astype(jnp.float32)   # sampled in f32, as `trilinear` does
    out = jnp.einsum("npq,nqk->npk", W, flat)
    return out.astype(crops.dtype).reshape(crops.shape)


def from_push_frame(dp: Array, dq: Array, yaw: Array):
    """Motion predicted in the push frame -> world frame: dp f32[..., 3], dq f32[..., 4], yaw f32[...]
    (broadcast against dp[..., 0]) -> (R_z(yaw) dp, q_z(yaw) dq q_z(yaw)^-1)."""
    q = geo.quat_from_yaw(jnp.broadcast_to(yaw, dp.shape[:-1]))
    return geo.quat_rotate(q, dp), geo.quat_mul(geo.quat_mul(q, dq), geo.quat_conj(q))

