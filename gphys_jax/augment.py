"""Exact data augmentation by the world grid's quarter turns (not in the paper).

The scene memory is world-aligned, so an example turned about the vertical axis through the grid's
centre is another valid example: turn every camera pose (`T_wc`; the pixels stay as they are, the
cameras turned with the world see the same images), the objects' poses, boxes and occupancy grids,
the push and the motion targets. Physics on a level table does not change under a turn about the
vertical. For quarter turns on a grid square in X and Y the voxel centres map onto voxel centres, so
the turned unprojection is the rotated array (no interpolation): `quarter_turn` is exact.
What is turned (every other key passes unchanged):

  T_wc f32[B, V, 4, 4], view_T_wc f32[B, 4, 4]      A @ T
  obj_pos f32[B, O, 3], unroll_pos f32[B, K, O, 3]  A p
  obj_quat, unroll_quat f32[..., 4]                 q_z * q
  dq, unroll_dq f32[..., 4]                         q_z * dq * q_z^-1
  dp, unroll_dp f32[..., 3]                         R dp
  action f32[B, 4], unroll_action f32[B, K, 4]      start and end points turned
  obj_box f32[B, O, 2, 3]                           corners turned, re-sorted into (lo, hi)
  obj_occ u8[B, O, X, Y, Z]                         rot90 on (X, Y)
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry as geo

Array = jax.Array

__all__ = ["AUGMENTS", "check_square_grid", "quarter_turn", "random_quarter_turn"]

AUGMENTS = ("none", "quarter_turns")   # `TrainConfig.augment`'s values

_COS = np.array([1.0, 0.0, -1.0, 0.0], np.float32)     # exact cos / sin of k * 90 degrees
_SIN = np.array([0.0, 1.0, 0.0, -1.0], np.float32)
_HALF = np.sqrt(0.5).astype(np.float32)
_QZ = np.array([[1.0, 0, 0, 0], [_HALF, 0, 0, _HALF], [0, 0, 0, 1.0], [_HALF, 0, 0, -_HALF]], np.float32)


def check_square_grid(grid: geo.GridSpec) -> tuple[float, float]:
    """The grid's centre (cx, cy) in metres; ValueError unless X and Y have the same size and extent
    (the condition for quarter turns to map voxel centres onto voxel centres)."""
    (x0, y0, _), (x1, y1, _) = grid.lo, grid.hi
    if grid.shape[0] != grid.shape[1] or not np.isclose(x1 - x0, y1 - y0):
        raise ValueError(f"quarter turns need a grid square in X and Y; got shape {grid.shape}, "
                         f"extent {x1 - x0:g} x {y1 - y0:g} m")
    return 0.5 * (x0 + x1), 0.5 * (y0 + y1)


def quarter_turn(batch: Mapping[str, Array], k: Array, grid: geo.GridSpec) -> dict:
    """The batch turned by k * 90 degrees about the vertical axis through the grid's centre.

    batch: loader keys (see the module docstring; any subset), k i32[] (one turn for the whole batch),
    grid: the scene grid (square in X, Y: `check_square_grid`) -> dict of the same keys and shapes.
    """
    cx, cy = check_square_grid(grid)
    k = jnp.mod(jnp.asarray(k, jnp.int32), 4)
    c, s = jnp.asarray(_COS)[k], jnp.asarray(_SIN)[k]
    qz = jnp.asarray(_QZ)[k]
    ctr = jnp.array([cx, cy], jnp.float32)
    R2 = jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])                      # f32[2, 2]
    A = jnp.eye(4, dtype=jnp.float32).at[:2, :2].set(R2).at[:2, 3].set(ctr - R2 @ ctr)

    def xy(p):                                                                   # points f32[..., 2]
        return (p - ctr) @ R2.T + ctr

    def pts(p):                                                                  # f32[..., 3]
        return jnp.concatenate([xy(p[..., :2]), p[..., 2:]], -1)

    def vec(v):                                                                  # directions f32[..., 3]
        return jnp.concatenate([v[..., :2] @ R2.T, v[..., 2:]], -1)

    def pose(T):
        return jnp.einsum("ij,...jk->...ik", A, T)

    def quat(q):
        return geo.quat_mul(jnp.broadcast_to(qz, q.shape), q)

    def rel_quat(q):
        qzb = jnp.broadcast_to(qz, q.shape)
        return geo.quat_mul(geo.quat_mul(qzb, q), geo.quat_conj(qzb))

    def action(a):
        return jnp.concatenate([xy(a[..., :2]), xy(a[..., 2:])], -1)

    def box(b):
        t = pts(b)                                                               # both corners turned
        return jnp.stack([jnp.minimum(t[..., 0, :], t[..., 1, :]), jnp.maximum(t[..., 0, :], t[..., 1, :])], -2)

    def occ(o):                                                                  # [..., X, Y, Z]
        return jax.lax.switch(k, [lambda v, j=j: jnp.rot90(v, j, axes=(-3, -2)) for j in range(4)], o)

    fns = {"T_wc": pose, "view_T_wc": pose, "obj_pos": pts, "unroll_pos": pts, "obj_quat": quat,
           "unroll_quat": quat, "dq": rel_quat, "unroll_dq": rel_quat, "dp": vec, "unroll_dp": vec,
           "action": action, "unroll_action": action, "obj_box": box, "obj_occ": occ}
    out = {}
    for key, v in batch.items():
        if key in fns:
            x = jnp.asarray(v)
            y = fns[key](x.astype(jnp.float32) if key != "obj_occ" else x)
            out[key] = y.astype(x.dtype) if key != "obj_occ" else y
        else:
            out[key] = v
    return out


def random_quarter_turn(batch: Mapping[str, Array], key: Array, grid: geo.GridSpec) -> dict:
    """`quarter_turn` by a turn drawn uniformly from {0, 90, 180, 270} degrees with `key`."""
    return quarter_turn(batch, jax.random.randint(key, (), 0, 4), grid)
