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

__all__ = ["push_vector", "push_frame", "turn_crops", "from_push_frame"]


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


def turn_crops(crops: Array, yaw: Array, voxel: Array) -> Array:
    """Object crops into the push frame: each turned by minus its push's yaw about its centre
    (`geometry.rotate_crop`). crops f32[N, S, S, S, C], yaw f32[N], voxel f32[3] -> f32[N, S, S, S, C]."""
    return jax.vmap(lambda v, q: geo.rotate_crop(v, q, voxel))(crops, geo.quat_from_yaw(-yaw))


def from_push_frame(dp: Array, dq: Array, yaw: Array):
    """Motion predicted in the push frame -> world frame: dp f32[..., 3], dq f32[..., 4], yaw f32[...]
    (broadcast against dp[..., 0]) -> (R_z(yaw) dp, q_z(yaw) dq q_z(yaw)^-1)."""
    q = geo.quat_from_yaw(jnp.broadcast_to(yaw, dp.shape[:-1]))
    return geo.quat_rotate(q, dp), geo.quat_mul(geo.quat_mul(q, dq), geo.quat_conj(q))

