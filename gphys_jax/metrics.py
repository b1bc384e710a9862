"""Evaluation metrics (numpy, float64): per-example pose errors, summaries with 95% CIs, multi-step errors.

    e_mm  = translation_error_mm(p_pred, p_true)        # Euclidean, millimetres, per example
    e_deg = rotation_error_deg(q_pred, q_true)          # geodesic angle, degrees, sign-invariant
    e = single_step_errors(dp, dq, dp_true, dq_true, valid)   # one batch, model and zero motion
    s     = summarize(e_mm[valid])                      # {'mean', 'std', 'ci95', 'median', 'n'}
    per_step = multistep_errors(pos_pred, quat_pred, pos_true, quat_true, valid)
    g     = displacement_gain(dp_pred[valid], dp_true[valid])   # how far along the true motion
    d     = detection_metrics(boxes, scores, valid_det, gt_boxes, gt_valid)   # box AP, mask IoU

These run on host arrays after a jitted evaluation step (the errors are cheap; float64 keeps a
5-degree rotation at 5.000 degrees where float32 acos near 1 would not).
"""
from __future__ import annotations

import math

import numpy as np

from .geometry import quat_angle_deg

__all__ = ["translation_error_mm", "rotation_error_deg", "single_step_errors", "SINGLE_STEP_ERRORS", "summarize",
           "mean_std_ci", "multistep_errors", "displacement_gain", "format_cell", "detection_metrics"]

_IDENT = np.array([1.0, 0.0, 0.0, 0.0])


def translation_error_mm(p_pred, p_true) -> np.ndarray:
    """Euclidean distance in millimetres: f[..., 3] (metres) x2 -> f64[...]."""
    d = np.asarray(p_pred, np.float64) - np.asarray(p_true, np.float64)
    return 1000.0 * np.sqrt(np.sum(d * d, axis=-1))


def rotation_error_deg(q_pred, q_true) -> np.ndarray:
    """Geodesic angle between rotations in degrees, in [0, 180]; q and -q are the same rotation.

    f[..., 4] (wxyz, normalised here) x2 -> f64[...]: `geometry.quat_angle_deg(q_true, q_pred)` in float64,
    the angle of r = q_true^-1 q_pred as 2 atan2(|r_xyz|, |r_w|), accurate for small angles.
    """
    return quat_angle_deg(np.asarray(q_true, np.float64), np.asarray(q_pred, np.float64))


SINGLE_STEP_ERRORS = ("trans_mm", "rot_deg", "zero_trans_mm", "zero_rot_deg")   # `single_step_errors`' keys


def single_step_errors(dp_pred, dq_pred, dp_true, dq_true, valid) -> dict:
    """The single-step errors of one batch, of the model and of zero motion (dp = 0, dq = identity), for
    its valid objects: what training's validation and `experiments.evaluate` both report.

    dp_* f[B, O, 3] (metres), dq_* f[B, O, 4] (wxyz), valid bool[B, O] -> {'trans_mm', 'rot_deg',
    'zero_trans_mm', 'zero_rot_deg'}: f64[n] each, the n valid objects in row-major order.
    """
    v = np.asarray(valid, bool)
    dp_true, dq_true = np.asarray(dp_true), np.asarray(dq_true)
    return {"trans_mm": translation_error_mm(dp_pred, dp_true)[v],
            "rot_deg": rotation_error_deg(dq_pred, dq_true)[v],
            "zero_trans_mm": translation_error_mm(np.zeros_like(dp_true), dp_true)[v],
            "zero_rot_deg": rotation_error_deg(np.broadcast_to(_IDENT, dq_true.shape), dq_true)[v]}


def mean_std_ci(x) -> tuple[float, float, float]:
    """(mean, sample std (ddof=1; 0 for n = 1), half-width of the normal 95% CI of the mean 1.96 std / sqrt n)."""
    x = np.asarray(x, np.float64).ravel()
    n = x.size
    if n == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(np.mean(x))
    s = float(np.std(x, ddof=1)) if n > 1 else 0.0
    return m, s, 1.96 * s / math.sqrt(n)


def summarize(x) -> dict:
    """{'mean', 'std', 'ci95', 'median', 'n'} of a 1-D set of per-example errors (NaN-free input)."""
    x = np.asarray(x, np.float64).ravel()
    m, s, ci = mean_std_ci(x)
    return {"mean": m, "std": s, "ci95": ci, "median": float(np.median(x)) if x.size else float("nan"),
            "n": int(x.size)}


def multistep_errors(pos_pred, quat_pred, pos_true, quat_true, valid) -> dict:
    """Per unroll step errors of absolute poses.

    pos_pred/pos_true f[N, T, O, 3], quat_pred/quat_true f[N, T, O, 4] (poses after step 1..T),
    valid bool[N, O] -> {'trans_mm': [summary of step 1, ..., step T], 'rot_deg': [...],
    'trans_mm_all': f64[N, T, O], 'rot_deg_all': f64[N, T, O]} (summaries over valid objects).
    """
    et = translation_error_mm(pos_pred, pos_true)
    er = rotation_error_deg(quat_pred, quat_true)
    v = np.asarray(valid, bool)
    T = et.shape[1]
    return {"trans_mm": [summarize(et[:, t][v]) for t in range(T)],
            "rot_deg": [summarize(er[:, t][v]) for t in range(T)],
            "trans_mm_all": et, "rot_deg_all": er}


def displacement_gain(dp_pred, dp_true, min_mm: float = 2.0) -> dict:
    """How far a model moves objects along their true motion: the bias that a mean error hides.

    dp_pred, dp_true f[N, 3] (metres). Over the examples whose true translation exceeds `min_mm`,
    with u = dp_true / |dp_true|: along = <dp_pred, u>, across = |dp_pred - along u|. Returns
    {'gain': sum(along) / sum(|dp_true|) (1 = right on average, < 1 = motion under-predicted),
    'along_mm', 'across_mm', 'true_mm' (means, millimetres), 'n'}; NaNs (n = 0) when no object moved.
    """
    p = 1000.0 * np.asarray(dp_pred, np.float64).reshape(-1, 3)
    t = 1000.0 * np.asarray(dp_true, np.float64).reshape(-1, 3)
    norm = np.linalg.norm(t, axis=-1)
    m = norm > min_mm
    if not m.any():
        nan = float("nan")
        return {"gain": nan, "along_mm": nan, "across_mm": nan, "true_mm": nan, "n": 0}
    u = t[m] / norm[m, None]
    along = np.sum(p[m] * u, axis=-1)
    across = np.linalg.norm(p[m] - along[:, None] * u, axis=-1)
    return {"gain": float(along.sum() / norm[m].sum()), "along_mm": float(along.mean()),
            "across_mm": float(across.mean()), "true_mm": float(norm[m].mean()), "n": int(m.sum())}


def format_cell(s: dict | None, digits: int = 2, spread: str = "std") -> str:
    """'9.02 ± 4.10' (mean ± std, or ± ci95 with spread='ci95'); '—' for a missing summary."""
    if not s or s.get("n", 0) == 0 or not np.isfinite(s.get("mean", float("nan"))):
        return "—"
    return f"{s['mean']:.{digits}f} ± {s[spread]:.{digits}f}"


# ----------------------------------------------------------------------------------------------
# 3D detection: box AP and mask IoU


def _ap(tp: np.ndarray, scores: np.ndarray, n_gt: int) -> float:
    """Area under the interpolated precision-recall curve (all-point interpolation, VOC 2010+)."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(np.float64)
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def _iou_np(a, b):
    lo = np.maximum(a[:, None, 0], b[None, :, 0])
    hi = np.minimum(a[:, None, 1], b[None, :, 1])
    inter = np.prod(np.clip(hi - lo, 0, None), -1)
    va = np.prod(np.clip(a[:, 1] - a[:, 0], 0, None), -1)
    vb = np.prod(np.clip(b[:, 1] - b[:, 0], 0, None), -1)
    u = va[:, None] + vb[None] - inter
    return np.where(u > 0, inter / np.where(u > 0, u, 1), 0.0)


def _binary_occ(x) -> np.ndarray:
    """bool, u8 occupancy (fraction x 255, the dataset's encoding) or float fraction -> bool at >= 0.5.

    (`astype(bool)` would count any voxel an object grazes, u8 value 1, as occupied.)"""
    x = np.asarray(x)
    if x.dtype == bool:
        return x
    if x.dtype == np.uint8:
        return x >= 128
    return x >= 0.5


def detection_metrics(pred_boxes, pred_scores, pred_valid, gt_boxes, gt_valid, pred_masks=None,
                      gt_occ=None, thresholds=(0.25, 0.5)) -> dict:
    """Box AP at IoU thresholds and mean mask IoU over a set of scenes (numpy).

    pred_boxes f32[N, D, 2, 3], pred_scores f32[N, D], pred_valid bool[N, D]; gt_boxes f32[N, O, 2, 3],
    gt_valid bool[N, O]; optional pred_masks bool[N, D, X, Y, Z], gt_occ u8/bool/f32[N, O, X, Y, Z] on the
    same grid (u8 = fraction x 255 and float fractions are occupied at >= 0.5, as in training).
    AP: detections of all scenes sorted by score; each is a true positive if it has IoU >= t with a
    not-yet-matched gt box of its scene (greedy, highest IoU first), else a false positive; AP is
    the area under the interpolated precision-recall curve. Mask IoU: for every valid gt object, the
    voxel IoU with the mask of the valid detection of highest box IoU (0 if there is none).
    Returns {'ap@0.25': .., 'ap@0.5': .., 'mask_iou': .. (if masks given), 'num_gt': n}.
    """
    pb, ps, pv = np.asarray(pred_boxes), np.asarray(pred_scores), np.asarray(pred_valid, bool)
    gb, gv = np.asarray(gt_boxes), np.asarray(gt_valid, bool)
    n_gt = int(gv.sum())
    out = {"num_gt": n_gt}
    for t in thresholds:
        tps, scs = [], []
        for i in range(pb.shape[0]):
            d = np.where(pv[i])[0]
            g = np.where(gv[i])[0]
            d = d[np.argsort(-ps[i, d], kind="stable")]
            iou = _iou_np(pb[i, d], gb[i, g]) if len(d) and len(g) else np.zeros((len(d), len(g)))
            used = np.zeros(len(g), bool)
            for r in range(len(d)):
                cand = np.where(~used & (iou[r] >= t))[0] if len(g) else np.array([], int)
                if len(cand):
                    used[cand[np.argmax(iou[r, cand])]] = True
                    tps.append(1.0)
                else:
                    tps.append(0.0)
                scs.append(ps[i, d[r]])
        out[f"ap@{t:g}"] = _ap(np.asarray(tps), np.asarray(scs), n_gt)
    if pred_masks is not None and gt_occ is not None:
        pm, go = _binary_occ(pred_masks), _binary_occ(gt_occ)
        if pm.shape[0] != go.shape[0] or pm.shape[2:] != go.shape[2:]:
            raise ValueError(f"detection_metrics: pred_masks {pm.shape} and gt_occ {go.shape} are not on the "
                             "same scenes / grid ([N, D, X, Y, Z] vs [N, O, X, Y, Z])")
        ious = []
        for i in range(pb.shape[0]):
            d = np.where(pv[i])[0]
            for o in np.where(gv[i])[0]:
                if not len(d):
                    ious.append(0.0)
                    continue
                j = d[np.argmax(_iou_np(pb[i, d], gb[i, o][None])[:, 0])]
                inter = np.logical_and(pm[i, j], go[i, o]).sum()
                union = np.logical_or(pm[i, j], go[i, o]).sum()
                ious.append(inter / union if union else 0.0)
        out["mask_iou"] = float(np.mean(ious)) if ious else float("nan")
    return out
