"""Shared NumPy reference helpers for the geometry tests (independent of gphys_jax.geometry; no tests here)."""
import numpy as np


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """T_wc (camera-to-world) of an OpenGL/MuJoCo camera at `eye` looking at `target` (-z forward, +y up)."""
    eye, target, up = (np.asarray(x, np.float64) for x in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, u, -f, eye
    return T


def intrinsics(h, w, fovy_deg):
    f = (h / 2.0) / np.tan(np.deg2rad(fovy_deg) / 2.0)
    return np.array([[f, 0, w / 2.0], [0, f, h / 2.0], [0, 0, 1.0]])


def np_project(K, T_wc, p):
    """One world point -> (u, v, z) with the ARCHITECTURE.md formulas, float64."""
    xc = np.linalg.inv(T_wc) @ np.append(p, 1.0)
    z = -xc[2]
    u = K[0, 0] * xc[0] / z + K[0, 2]
    v = -K[1, 1] * xc[1] / z + K[1, 2]
    return u, v, z


def np_bilinear_clamped(img, u, v):
    """Bilinear sample of img[H, W, C] at pixel coords (u, v): edge clamp inside [0,W]x[0,H], else 0."""
    H, W, C = img.shape
    if not (0 <= u <= W and 0 <= v <= H):
        return np.zeros(C)
    x, y = u - 0.5, v - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    ax, ay = x - x0, y - y0
    out = np.zeros(C)
    for dy, wy in ((0, 1 - ay), (1, ay)):
        for dx, wx in ((0, 1 - ax), (1, ax)):
            i = min(max(y0 + dy, 0), H - 1)
            j = min(max(x0 + dx, 0), W - 1)
            out += wx * wy * img[i, j]
    return out


def np_trilinear_point(vol, c):
    """Trilinear sample of vol[X, Y, Z, C] at one continuous voxel coordinate, zero-padded."""
    X, Y, Z, C = vol.shape
    f = np.floor(c).astype(int)
    a = c - f
    out = np.zeros(C)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                i, j, k = f[0] + dx, f[1] + dy, f[2] + dz
                if 0 <= i < X and 0 <= j < Y and 0 <= k < Z:
                    w = (a[0] if dx else 1 - a[0]) * (a[1] if dy else 1 - a[1]) * (a[2] if dz else 1 - a[2])
                    out += w * vol[i, j, k]
    return out


def py_greedy_nms(boxes, scores, thresh):
    """Plain-python greedy NMS over (lo, hi) boxes; returns kept indices in descending score."""
    def iou(a, b):
        lo, hi = np.maximum(a[0], b[0]), np.minimum(a[1], b[1])
        inter = np.prod(np.maximum(hi - lo, 0))
        u = np.prod(np.maximum(a[1] - a[0], 0)) + np.prod(np.maximum(b[1] - b[0], 0)) - inter
        return inter / u if u > 0 else 0.0
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    kept = []
    for i in order:
        if all(iou(boxes[i], boxes[k]) <= thresh for k in kept):
            kept.append(i)
    return kept
