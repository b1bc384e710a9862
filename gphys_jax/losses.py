"""Losses and metrics: eq. 1 motion loss, rotation/translation errors, detection and view losses.

All functions are pure and jit-able and return f32 scalars (means over valid entries), unless
`reduce=False` where offered. `valid` masks are bool or {0, 1} floats broadcastable to the leading
(per-object / per-voxel / per-pixel) shape; an all-invalid batch gives 0, not NaN.
Quaternions are (w, x, y, z); q and -q are the same rotation and every rotation term is sign-invariant.
"""
from __future__ import annotations

from typing import Optional, Sequence

import jax
import jax.numpy as jnp

from . import geometry as geo

Array = jax.Array

__all__ = [
    "motion_terms", "motion_loss", "translation_error_mm", "rotation_error_deg", "heatmap_focal_loss",
    "heatmap_bce_loss", "masked_l1_loss", "mask_bce_loss", "mask_dice_loss", "detection_targets",
    "detection_loss", "view_loss",
]


def _masked_mean(x: Array, valid: Optional[Array]) -> Array:
    """Mean of x over entries where valid (broadcast to x.shape); 0 when nothing is valid."""
    if valid is None:
        return jnp.mean(x)
    w = jnp.broadcast_to(jnp.asarray(valid, x.dtype), x.shape)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def _reduce(x: Array, valid: Optional[Array], reduce: bool) -> Array:
    return _masked_mean(x, valid) if reduce else x


def _safe_norm(x: Array, axis: int = -1) -> Array:
    """||x|| with a finite gradient (0) at x = 0."""
    n2 = jnp.sum(x * x, axis=axis)
    pos = n2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


# ----------------------------------------------------------------------------------------------
# motion


TRANSLATION_LOSSES = ("l1", "l2")   # motion_loss's `translation`: eq. 1's L1, or squared (not in the paper)
L2_TRANSLATION_SCALE = 50.0   # 1/m: 50 |d|^2 has gradient 1 per coordinate at d = 1 cm, like the L1 term
ROTATION_LOSSES = ("paper", "sin")  # motion_loss's `rotation`: eq. 1's 1 - <dq, dq*>^2, or its square root
SIN_EPS = 1e-6                # sqrt(1 - c^2 + eps) - sqrt(eps): finite gradient at zero error; smooth below
                              # sin(theta / 2) = sqrt(eps), i.e. theta of about 0.1 degrees


def motion_terms(dp_pred: Array, dq_pred: Array, dp_true: Array, dq_true: Array,
                 translation: str = "l1", rotation: str = "paper") -> tuple[Array, Array]:
    """Eq. 1's two terms per object, unreduced -> (translation f32[...], rotation f32[...]).

    dp_* f32[..., 3] (metres), dq_* f32[..., 4] (unit quaternions). translation: 'l1' = eq. 1's
    ||dp - dp*||_1; 'l2' (not in the paper) = L2_TRANSLATION_SCALE * ||dp - dp*||_2^2, whose
    minimiser is the mean motion rather than the per-coordinate median (docs/RESULTS.md: L1-trained
    models under-predict pushes at quickstart scale). rotation: 'paper' = eq. 1's 1 - <dq, dq*>^2 =
    sin^2(theta / 2) for an error of angle theta, whose slope sin(theta) / 2 per radian vanishes as
    theta -> 0; 'sin' (not in the paper) = its square root |sin(theta / 2)| (made smooth at 0 by
    SIN_EPS), slope cos(theta / 2) / 2 per radian at every angle, as the L1 translation term's is 1
    per metre whatever the error.
    """
    d = dp_pred - dp_true
    if translation == "l1":
        trans = jnp.sum(jnp.abs(d), axis=-1)
    elif translation == "l2":
        trans = L2_TRANSLATION_SCALE * jnp.sum(d * d, axis=-1)
    else:
        raise ValueError(f"motion_loss translation must be one of {TRANSLATION_LOSSES}, got {translation!r}")
    s2 = 1.0 - jnp.sum(dq_pred * dq_true, axis=-1) ** 2       # sin^2(theta / 2), sign-invariant
    if rotation == "paper":
        rot = s2
    elif rotation == "sin":
        rot = jnp.sqrt(jnp.maximum(s2, 0.0) + SIN_EPS) - jnp.sqrt(SIN_EPS)
    else:
        raise ValueError(f"motion_loss rotation must be one of {ROTATION_LOSSES}, got {rotation!r}")
    return trans, rot


def motion_loss(dp_pred: Array, dq_pred: Array, dp_true: Array, dq_true: Array,
                valid: Optional[Array] = None, reduce: bool = True, translation: str = "l1",
                rotation: str = "paper") -> Array:
    """Eq. 1 per object, mean over valid objects: L = ||dp - dp*||_1 + (1 - <dq, dq*>^2).

    dp_* f32[..., 3] (metres), dq_* f32[..., 4] (unit quaternions), valid bool[...] or None.
    Returns f32[] (or f32[...] with reduce=False). translation, rotation: each term's form
    (`motion_terms`; the defaults are eq. 1's).
    """
    trans, rot = motion_terms(dp_pred, dq_pred, dp_true, dq_true, translation, rotation)
    return _reduce(trans + rot, valid, reduce)


def translation_error_mm(dp_pred: Array, dp_true: Array, valid: Optional[Array] = None,
                         reduce: bool = True) -> Array:
    """Euclidean translation error in millimetres: 1000 * ||dp - dp*||_2. f32[..., 3] -> f32[] (mean)."""
    return _reduce(1000.0 * _safe_norm(dp_pred - dp_true), valid, reduce)


def rotation_error_deg(q_pred: Array, q_true: Array, valid: Optional[Array] = None,
                       reduce: bool = True) -> Array:
    """Sign-invariant angle between rotations in degrees (`geometry.quat_angle_deg`, traced: finite
    gradients), mean over valid entries. f32[..., 4] x2 -> f32[] (f32[...] with reduce=False)."""
    return _reduce(geo.quat_angle_deg(jnp.asarray(q_true), jnp.asarray(q_pred)), valid, reduce)


# ----------------------------------------------------------------------------------------------
# detection


def heatmap_focal_loss(logits: Array, target: Array, valid: Optional[Array] = None,
                       alpha: float = 2.0, beta: float = 4.0) -> Array:
    """CenterNet penalty-reduced focal loss on objectness logits, normalised by the number of centres.

    logits, target f32[B, X, Y, Z] (target in [0, 1], exactly 1 at object centre voxels, a Gaussian
    around them); valid: per-voxel or per-example weights broadcastable to [B, X, Y, Z] (e.g.
    `valid[:, None, None, None]`), or None.
    """
    logp = jax.nn.log_sigmoid(logits)
    log1mp = jax.nn.log_sigmoid(-logits)
    p = jnp.exp(logp)
    pos = (target >= 1.0 - 1e-4).astype(logits.dtype)
    pos_loss = -((1.0 - p) ** alpha) * logp * pos
    neg_loss = -((1.0 - target) ** beta) * (p ** alpha) * log1mp * (1.0 - pos)
    w = jnp.ones_like(logits) if valid is None else jnp.broadcast_to(jnp.asarray(valid, logits.dtype), logits.shape)
    return jnp.sum((pos_loss + neg_loss) * w) / jnp.maximum(jnp.sum(pos * w), 1.0)


def heatmap_bce_loss(logits: Array, target: Array, valid: Optional[Array] = None,
                     pos_weight: float = 1.0) -> Array:
    """Binary cross-entropy on logits against a soft target in [0, 1], mean over valid voxels."""
    per = -(pos_weight * target * jax.nn.log_sigmoid(logits) + (1.0 - target) * jax.nn.log_sigmoid(-logits))
    return _masked_mean(per, valid)


def masked_l1_loss(pred: Array, target: Array, mask: Array) -> Array:
    """L1 over the last axis (summed), mean over voxels where mask; 0 if none.

    For the detector's size and offset heads: pred, target f32[B, X, Y, Z, 3], mask f32/bool[B, X, Y, Z]
    (1 at object centre voxels, `detection_targets(...)['center']`).
    """
    return _masked_mean(jnp.sum(jnp.abs(pred - target), axis=-1), mask)


def mask_bce_loss(logits: Array, target: Array, valid: Optional[Array] = None,
                  pos_weight: float = 1.0) -> Array:
    """Per-voxel occupancy BCE on logits, f32[B, X, Y, Z] vs {0, 1} target, mean over valid voxels.

    `pos_weight` > 1 up-weights occupied voxels (objects fill ~1% of a scene grid: unweighted, the
    BCE optimum is an all-empty mask)."""
    return heatmap_bce_loss(logits, target.astype(logits.dtype), valid, pos_weight)


def mask_dice_loss(logits: Array, target: Array, valid: Optional[Array] = None,
                   eps: float = 1.0) -> Array:
    """Soft Dice loss 1 - (2|P.T| + eps)/(|P| + |T| + eps) per example, mean over examples.

    logits, target f32[B, ...]; valid broadcastable to logits' shape (voxel weights) or None.
    """
    p = jax.nn.sigmoid(logits)
    t = target.astype(logits.dtype)
    w = jnp.ones_like(p) if valid is None else jnp.broadcast_to(jnp.asarray(valid, p.dtype), p.shape)
    axes = tuple(range(1, p.ndim))
    inter = jnp.sum(p * t * w, axis=axes)
    denom = jnp.sum(p * w, axis=axes) + jnp.sum(t * w, axis=axes)
    return jnp.mean(1.0 - (2.0 * inter + eps) / (denom + eps))


def detection_targets(obj_box: Array, obj_valid: Array, lo: Sequence[float], voxel_size: Sequence[float],
                      shape: Sequence[int], obj_occ: Optional[Array] = None, sigma: float = 1.0) -> dict:
    """Builds the targets `Detector3D` is trained on, from ground-truth boxes.

    obj_box f32[B, O, 2, 3] (world lo, hi), obj_valid bool[B, O], grid `lo` (3,) metres,
    `voxel_size` (3,) metres, `shape` (X, Y, Z) static; obj_occ u8/bool[B, O, X, Y, Z] or None.
    Continuous centre index c = (centre - lo) / voxel_size - 0.5 (ARCHITECTURE.md); centre voxel
    v = round(c), clipped to the grid. Returns
      'heatmap' f32[B, X, Y, Z]     max over objects of exp(-|ijk - v|^2 / (2 sigma^2)), 1 at v
      'center'  f32[B, X, Y, Z]     1 at valid objects' centre voxels
      'size'    f32[B, X, Y, Z, 3]  (hi - lo) / voxel_size at centre voxels, 0 elsewhere
      'offset'  f32[B, X, Y, Z, 3]  c - v at centre voxels, 0 elsewhere
      'mask'    f32[B, X, Y, Z]     union of valid objects' occupancy (only if obj_occ is given)
    Two objects sharing a centre voxel keep one of them.
    """
    X, Y, Z = (int(s) for s in shape)
    B, O = obj_box.shape[:2]
    lo = jnp.asarray(lo, jnp.float32)
    vs = jnp.asarray(voxel_size, jnp.float32)
    valid = jnp.asarray(obj_valid, bool)
    centre = 0.5 * (obj_box[:, :, 0] + obj_box[:, :, 1])
    c = (centre - lo) / vs - 0.5                                      # [B, O, 3]
    v = jnp.clip(jnp.round(c), 0, jnp.array([X - 1, Y - 1, Z - 1], jnp.float32))
    size = (obj_box[:, :, 1] - obj_box[:, :, 0]) / vs
    ijk = jnp.stack(jnp.meshgrid(jnp.arange(X), jnp.arange(Y), jnp.arange(Z), indexing="ij"), -1)
    d2 = jnp.sum((ijk[None, None].astype(jnp.float32) - v[:, :, None, None, None, :]) ** 2, -1)
    g = jnp.exp(-d2 / (2.0 * sigma ** 2)) * valid[:, :, None, None, None]
    heatmap = jnp.max(g, axis=1)                                      # [B, X, Y, Z]
    vi = v.astype(jnp.int32)
    flat = (vi[..., 0] * Y + vi[..., 1]) * Z + vi[..., 2]             # [B, O]
    flat = jnp.where(valid, flat, X * Y * Z)                          # out of range -> dropped
    bidx = jnp.broadcast_to(jnp.arange(B)[:, None], (B, O))
    n = X * Y * Z
    center = jnp.zeros((B, n), jnp.float32).at[bidx, flat].set(1.0, mode="drop")
    size_t = jnp.zeros((B, n, 3), jnp.float32).at[bidx, flat].set(size, mode="drop")
    off_t = jnp.zeros((B, n, 3), jnp.float32).at[bidx, flat].set(c - v, mode="drop")
    out = {
        "heatmap": heatmap, "center": center.reshape(B, X, Y, Z),
        "size": size_t.reshape(B, X, Y, Z, 3), "offset": off_t.reshape(B, X, Y, Z, 3),
    }
    if obj_occ is not None:
        occ = jnp.asarray(obj_occ).astype(jnp.float32) * valid[:, :, None, None, None]
        out["mask"] = jnp.max(occ, axis=1)
    return out


def detection_loss(pred: dict, target: dict, w_heatmap: float = 1.0, w_size: float = 0.1,
                   w_offset: float = 1.0, w_mask: float = 1.0,
                   mask_pos_weight: Optional[float] = None) -> tuple[Array, dict]:
    """Weighted sum of the detector losses. pred: `Detector3D` output; target: `detection_targets`.

    Returns (total f32[], {'heatmap', 'size', 'offset', 'mask'} f32[] each). The mask term (BCE with
    occupied voxels weighted `mask_pos_weight`, + Dice) is included only when target has 'mask'.
    `mask_pos_weight=None` (default) balances the classes per batch: n_empty / n_occupied voxels
    (no gradient), so an uninformative head sits at logit 0 and any evidence crosses the 0.5 mask
    threshold. Unweighted (1.0) the quickstart's mask head predicted no voxel at all after 400 steps
    (logits -3.1..-0.4, mask IoU 0): ~0.6% of its grid is occupied, so plain BCE's optimum is empty;
    with a fixed weight 10 still none after 300 steps (logits -1.9..-0.5).
    """
    parts = {
        "heatmap": heatmap_focal_loss(pred["heatmap"], target["heatmap"]),
        "size": masked_l1_loss(pred["size"], target["size"], target["center"]),
        "offset": masked_l1_loss(pred["offset"], target["offset"], target["center"]),
    }
    total = w_heatmap * parts["heatmap"] + w_size * parts["size"] + w_offset * parts["offset"]
    if "mask" in target:
        pw = mask_pos_weight
        if pw is None:
            t = target["mask"].astype(jnp.float32)
            n_pos = jnp.sum(t)
            pw = jax.lax.stop_gradient(jnp.clip((t.size - n_pos) / jnp.maximum(n_pos, 1.0), 1.0, 1e4))
        parts["mask"] = (mask_bce_loss(pred["mask"], target["mask"], pos_weight=pw)
                         + mask_dice_loss(pred["mask"], target["mask"]))
        total = total + w_mask * parts["mask"]
    return total, parts


# ----------------------------------------------------------------------------------------------
# view prediction


def view_loss(rgb_pred: Array, rgb_true: Array, valid: Optional[Array] = None, kind: str = "l1") -> Array:
    """Photometric loss, f32[B, H, W, 3] in [0, 1]: per-pixel L1 (sum over RGB; default, as robust to
    the blur an L2 loss rewards) or 'l2' (squared error summed over RGB), mean over valid pixels.

    valid: bool[B, H, W] (e.g. pixels with a depth return) or None.
    """
    d = rgb_pred - rgb_true.astype(rgb_pred.dtype)
    if kind == "l1":
        per = jnp.sum(jnp.abs(d), axis=-1)
    elif kind == "l2":
        per = jnp.sum(d * d, axis=-1)
    else:
        raise ValueError(f"view_loss kind must be 'l1' or 'l2', got {kind!r}")
    return _masked_mean(per, valid)
