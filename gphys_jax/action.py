"""The push action as voxel fields (Figure 1 D): a gripper occupancy mask and a 3D flow field.

An action `(x0, y0, x1, y1)` (world metres, ARCHITECTURE.md) moves the effector tip in a straight
line at a fixed height h. Its swept volume is a capsule of the effector radius around the segment
(x0, y0, h) -> (x1, y1, h), stretched upwards by the effector's length (the rod is vertical, so it
sweeps a slab from h to h + length; length 0 gives the plain capsule); the flow inside is the
displacement (x1 - x0, y1 - y0, 0), zero outside.
The mask is soft (a sigmoid of the signed distance to the capsule surface) so thin effectors still
light up voxels much larger than them and the field is smooth in the action (useful to gradient- or
sample-based planners). Pure and jit/vmap-able.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array

__all__ = ["capsule_distance", "action_fields", "crop_points"]


def capsule_distance(points: Array, action: Array, height: float, length: float = 0.0) -> Array:
    """Distance (metres) from points to the swept effector axis: the set of segments from
    (x, y, h) to (x, y, h + length) for (x, y) on the push line (x0, y0) -> (x1, y1).

    points f32[..., 3] (world), action f32[4] -> f32[...]. A zero-length push is a point.
    """
    a = action[0:2]
    ab = action[2:4] - a
    pxy = points[..., :2]
    t = jnp.sum((pxy - a) * ab, axis=-1) / jnp.maximum(jnp.sum(ab * ab), 1e-12)
    t = jnp.clip(t, 0.0, 1.0)
    dxy2 = jnp.sum((pxy - (a + t[..., None] * ab)) ** 2, axis=-1)
    z = points[..., 2]
    dz = jnp.maximum(jnp.maximum(height - z, z - (height + length)), 0.0)
    return jnp.sqrt(dxy2 + dz * dz + 1e-12)


def action_fields(points: Array, action: Array, radius: float, height: float,
                  softness: float, flow_scale: float = 1.0, length: float = 0.0) -> Array:
    """Gripper mask + flow at world points: f32[..., 3], f32[4] -> f32[..., 4] (mask, fx, fy, fz).

    mask = sigmoid((radius - dist) / softness) in (0, 1) (0.5 on the capsule surface; `softness`
    in metres, about half a voxel is a good value); flow = flow_scale * (x1 - x0, y1 - y0, 0) * mask
    (flow_scale turns metres into O(1) numbers: 10 means decimetres).
    """
    action = jnp.asarray(action)
    points = jnp.asarray(points, action.dtype)
    d = capsule_distance(points, action, height, length)
    mask = jax.nn.sigmoid((radius - d) / softness)
    disp = jnp.stack([action[2] - action[0], action[3] - action[1], jnp.zeros((), action.dtype)])
    flow = flow_scale * mask[..., None] * disp
    return jnp.concatenate([mask[..., None], flow], axis=-1)


def crop_points(center: Array, size: int, voxel_size, scale: float = 1.0) -> Array:
    """World centres of an axis-aligned `size`^3 crop centred at `center`.

    center f32[3], voxel_size (3,) metres of the scene grid, scale: crop voxel = scale * scene voxel
    -> f32[size, size, size, 3]. Crop voxel k sits at center + (k - (size - 1)/2) * voxel_size * scale,
    the same placement as `geometry.crop` when scale = 1.
    """
    center = jnp.asarray(center)
    k = jnp.arange(size, dtype=center.dtype) - (size - 1) / 2.0
    g = jnp.stack(jnp.meshgrid(k, k, k, indexing="ij"), axis=-1)
    return center + g * (jnp.asarray(voxel_size, center.dtype) * scale)
