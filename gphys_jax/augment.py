"""Exact data augmentation by the symmetries of the world grid (not in the paper).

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

The other four symmetries of the square grid are reflections, `mirror` (about the vertical plane
y = the grid's centre line, then the quarter turns: `symmetry`). A mirrored world is a world of
mirrored objects, whose rigid-body and contact physics (isotropic friction) is the mirror image of
the original's, so it is a valid example too; but a mirrored camera is not a camera (its frame is
left-handed), so here the pixels must move: each image is flipped left to right and its camera's
x axis flipped with it (T_wc -> M T_wc diag(-1, 1, 1, 1), cx -> W - cx), which is exact (pixel
centres map onto pixel centres; the camera sees the mirrored world at u -> W - u). What mirrors:

  rgb u8[B, V, H, W, 3], depth f32[B, V, H, W],     flipped along W
  view_rgb u8[B, H, W, 3]
  K f32[B, V, 3, 3], view_K f32[B, 3, 3]            cx -> W - cx
  T_wc, view_T_wc                                   M @ T @ diag(-1, 1, 1, 1)
  obj_pos, unroll_pos, action, unroll_action        y -> 2 c_y - y
  dp, unroll_dp                                     dy -> -dy
  obj_quat, unroll_quat, dq, unroll_dq              (w, x, y, z) -> (w, -x, y, -z) (R -> S R S)
  obj_box                                           y mirrored, re-sorted
  obj_occ                                           flipped along Y
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry as geo

Array = jax.Array

__all__ = ["AUGMENTS", "check_square_grid", "quarter_turn", "mirror", "symmetry", "random_quarter_turn",
           "random_symmetry"]

AUGMENTS = ("none", "quarter_turns", "dihedral")   # `TrainConfig.augment`'s values: 1, 4 or 8 symmetries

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


def _sorted_box(t: Array) -> Array:
    """Two moved corners f32[..., 2, 3] -> the box (lo, hi) they span."""
    return jnp.stack([jnp.minimum(t[..., 0, :], t[..., 1, :]), jnp.maximum(t[..., 0, :], t[..., 1, :])], -2)


def _apply(batch: Mapping[str, Array], fns: Mapping, raw: tuple = ()) -> dict:
    """Each key of `fns` in the batch through its function, in f32 and cast back to its dtype (the keys
    in `raw`, e.g. images and occupancy, in their own dtype); every other key passes unchanged."""
    out = {}
    for key, v in batch.items():
        if key not in fns:
            out[key] = v
        elif key in raw:
            out[key] = fns[key](jnp.asarray(v))
        else:
            x = jnp.asarray(v)
            out[key] = fns[key](x.astype(jnp.float32)).astype(x.dtype)
    return out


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
        return _sorted_box(pts(b))                                               # both corners turned

    def occ(o):                                                                  # [..., X, Y, Z]
        return jax.lax.switch(k, [lambda v, j=j: jnp.rot90(v, j, axes=(-3, -2)) for j in range(4)], o)

    fns = {"T_wc": pose, "view_T_wc": pose, "obj_pos": pts, "unroll_pos": pts, "obj_quat": quat,
           "unroll_quat": quat, "dq": rel_quat, "unroll_dq": rel_quat, "dp": vec, "unroll_dp": vec,
           "action": action, "unroll_action": action, "obj_box": box, "obj_occ": occ}
    return _apply(batch, fns, raw=("obj_occ",))


def random_quarter_turn(batch: Mapping[str, Array], key: Array, grid: geo.GridSpec) -> dict:
    """`quarter_turn` by a turn drawn uniformly from {0, 90, 180, 270} degrees with `key`."""
    return quarter_turn(batch, jax.random.randint(key, (), 0, 4), grid)


def mirror(batch: Mapping[str, Array], grid: geo.GridSpec) -> dict:
    """The batch mirrored in the vertical plane y = c_y through the grid's centre (module docstring).

    batch: loader keys (any subset; the images' widths come from `rgb` / `view_rgb`), grid: the scene
    grid -> dict of the same keys, shapes and dtypes. Needs no square grid; mirroring twice is the identity.
    """
    lo, hi = grid.lo, grid.hi
    cy = 0.5 * (lo[1] + hi[1])
    M = np.diag([1.0, -1.0, 1.0, 1.0]).astype(np.float32)
    M[1, 3] = 2.0 * cy
    C = np.diag([-1.0, 1.0, 1.0, 1.0]).astype(np.float32)        # the camera's own x axis
    SQ = np.array([1.0, -1.0, 1.0, -1.0], np.float32)            # (w, x, y, z) of S R S

    def ys(p, i):                                                # y -> 2 c_y - y at index i of the last axis
        return p.at[..., i].set(2.0 * cy - p[..., i])

    def cx(images):                                              # cx -> W - cx, W of those images
        width = batch[images].shape[-2]
        return lambda k: k.at[..., 0, 2].set(width - k[..., 0, 2])

    def pose(T):
        return jnp.einsum("ij,...jk,kl->...il", M, T, C)

    def pts(p):
        return ys(p, 1)

    def quat(q):
        return q * SQ

    def action(a):                                               # (x0, y0, x1, y1)
        return ys(ys(a, 1), 3)

    def vec(v):
        return v.at[..., 1].multiply(-1.0)

    fns = {"rgb": lambda x: jnp.flip(x, -2), "view_rgb": lambda x: jnp.flip(x, -2),   # along W
           "depth": lambda x: jnp.flip(x, -1), "obj_occ": lambda o: jnp.flip(o, -2),  # along W; along Y
           "T_wc": pose, "view_T_wc": pose, "obj_pos": pts, "unroll_pos": pts, "obj_quat": quat,
           "unroll_quat": quat, "dq": quat, "unroll_dq": quat, "dp": vec, "unroll_dp": vec,
           "action": action, "unroll_action": action, "obj_box": lambda b: _sorted_box(ys(b, 1))}
    if "K" in batch:
        fns["K"] = cx("rgb")
    if "view_K" in batch:
        fns["view_K"] = cx("view_rgb")
    return _apply(batch, fns, raw=("rgb", "view_rgb", "depth", "obj_occ"))


def symmetry(batch: Mapping[str, Array], s: Array, grid: geo.GridSpec) -> dict:
    """The batch under symmetry s i32[] of the square grid's 8: s = 4 m + k is `mirror` if m, then
    `quarter_turn` by k (s in 0..3: the turns alone). -> dict of the same keys, shapes and dtypes."""
    s = jnp.mod(jnp.asarray(s, jnp.int32), 8)
    b = {k: jnp.asarray(v) for k, v in batch.items()}
    b = jax.lax.cond(s >= 4, lambda x: mirror(x, grid), lambda x: dict(x), b)
    return quarter_turn(b, s % 4, grid)


def random_symmetry(batch: Mapping[str, Array], key: Array, grid: geo.GridSpec, augment: str) -> dict:
    """The batch under a symmetry drawn uniformly with `key` from the group `augment` names
    (AUGMENTS: 'none' the identity, 'quarter_turns' the 4 turns, 'dihedral' all 8)."""
    if augment not in AUGMENTS:
        raise ValueError(f"augment must be one of {AUGMENTS}, got {augment!r}")
    if augment == "none":
        return dict(batch)
    if augment == "quarter_turns":
        return random_quarter_turn(batch, key, grid)
    return symmetry(batch, jax.random.randint(key, (), 0, 8), grid)
