"""Axis-aligned 3D boxes `f32[..., 2, 3]` = (lo, hi) corners, world metres: IoU and fixed-size NMS."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["box_volume", "box_iou_3d", "box_iou_matrix", "nms_3d"]


def box_volume(b):
    """Volume of (lo, hi) boxes, 0 for inverted/empty boxes. f32[..., 2, 3] -> f32[...]."""
    b = jnp.asarray(b)
    return jnp.prod(jnp.maximum(b[..., 1, :] - b[..., 0, :], 0.0), axis=-1)


def box_iou_3d(a, b):
    """Intersection over union of axis-aligned boxes, broadcasting. a, b: f32[..., 2, 3] -> f32[...].

    Two empty boxes (union 0) have IoU 0.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    lo = jnp.maximum(a[..., 0, :], b[..., 0, :])
    hi = jnp.minimum(a[..., 1, :], b[..., 1, :])
    inter = jnp.prod(jnp.maximum(hi - lo, 0.0), axis=-1)
    union = box_volume(a) + box_volume(b) - inter
    return jnp.where(union > 0, inter / jnp.where(union > 0, union, 1.0), 0.0)


def box_iou_matrix(a, b):
    """Pairwise IoU. a f32[N, 2, 3], b f32[M, 2, 3] -> f32[N, M]."""
    return box_iou_3d(jnp.asarray(a)[:, None], jnp.asarray(b)[None, :])


@functools.partial(jax.jit, static_argnames=("max_out",))
def nms_3d(boxes, scores, iou_thresh, max_out: int, score_thresh=-jnp.inf):
    """Greedy 3D non-maximum suppression with a fixed output size (jit-able; vmap over a batch).

    boxes f32[N, 2, 3], scores f32[N], iou_thresh scalar, max_out static int
    -> (idx i32[max_out], valid bool[max_out]). Boxes are visited in descending score (ties: lower
    index first); a box is kept unless a kept box has IoU > iou_thresh with it; boxes with
    score <= score_thresh (or NaN) are never kept. idx lists kept boxes in descending score;
    entries past the number kept have valid False and idx 0 (safe to gather, mask with valid).
    """
    boxes, scores = jnp.asarray(boxes), jnp.asarray(scores)
    n = scores.shape[0]
    order = jnp.argsort(-scores, stable=True)
    sb = boxes[order]
    ss = scores[order]
    iou = box_iou_matrix(sb, sb)
    eligible = ss > score_thresh

    def body(i, state):
        keep, supp = state
        k = eligible[i] & ~supp[i]
        keep = keep.at[i].set(k)
        supp = supp | (k & (iou[i] > iou_thresh))
        return keep, supp

    keep, _ = jax.lax.fori_loop(0, n, body, (jnp.zeros(n, bool), jnp.zeros(n, bool)))
    rank = jnp.arange(n)
    pos = jnp.argsort(jnp.where(keep, rank, n + rank))  # kept (in score order) first
    if max_out > n:
        pos = jnp.concatenate([pos, jnp.zeros(max_out - n, pos.dtype)])
        ok = jnp.concatenate([keep[pos[:n]], jnp.zeros(max_out - n, bool)])
    else:
        pos = pos[:max_out]
        ok = keep[pos]
    idx = jnp.where(ok, order[pos], 0).astype(jnp.int32)
    return idx, ok
