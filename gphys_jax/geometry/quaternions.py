"""Quaternions (w, x, y, z) and rigid-motion helpers, MuJoCo's convention (ARCHITECTURE.md).

All functions broadcast over leading axes (`f32[..., 4]`) and are jit/vmap/grad compatible.
`check_quat` and the `checked_quats()` context validate concrete inputs (never under jit).
"""
from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "quat_mul", "quat_conj", "quat_rotate", "quat_to_mat", "mat_to_quat", "quat_from_axis_angle",
    "quat_from_yaw", "quat_relative", "quat_angle_deg", "quat_normalize", "quat_canonical",
    "compose_motion", "inverse_motion", "check_quat", "checked_quats", "quat_identity",
]

_STATE = threading.local()


def _checking() -> bool:
    return getattr(_STATE, "checked", False)


@contextlib.contextmanager
def checked_quats(atol: float = 1e-3):
    """Context in which quaternion functions validate concrete inputs with `check_quat`.

    Example: `with checked_quats(): quat_mul(q0, q1)` raises ValueError on a NaN or non-unit q.
    Traced values (inside jit/vmap/grad) are never checked.
    """
    prev = (getattr(_STATE, "checked", False), getattr(_STATE, "atol", 1e-3))
    _STATE.checked, _STATE.atol = True, atol
    try:
        yield
    finally:
        _STATE.checked, _STATE.atol = prev


def check_quat(q, name: str = "q", atol: float = 1e-3):
    """Raise ValueError (one-line cause) if concrete `q` f32[..., 4] is NaN/inf or not unit norm.

    Returns `q` unchanged. Under tracing (jit/vmap/grad) it is a no-op, as values are unknown.
    """
    if isinstance(q, jax.core.Tracer):
        return q
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"{name}: expected a quaternion array of shape [..., 4], got {a.shape}")
    bad = ~np.isfinite(a).all(axis=-1)
    if bad.any():
        i = tuple(int(x) for x in np.argwhere(bad)[0])
        raise ValueError(f"{name}: non-finite quaternion {a[i].tolist()} at index {i}")
    n = np.linalg.norm(a, axis=-1)
    off = np.abs(n - 1.0) > atol
    if off.any():
        i = tuple(int(x) for x in np.argwhere(off)[0])
        raise ValueError(f"{name}: quaternion at index {i} has norm {n[i]:.6g}, expected 1 +- {atol:g}"
                         " (normalize it, e.g. quat_normalize)")
    return q


def _maybe_check(*qs):
    if _checking():
        for k, q in enumerate(qs):
            check_quat(q, name=f"quaternion argument {k}", atol=getattr(_STATE, "atol", 1e-3))


def quat_identity(dtype=jnp.float32):
    """f32[4]: the identity rotation (1, 0, 0, 0)."""
    return jnp.array([1.0, 0.0, 0.0, 0.0], dtype)


def quat_mul(a, b):
    """Hamilton product a * b (apply b, then a). a, b: f32[..., 4] -> f32[..., 4]."""
    _maybe_check(a, b)
    a, b = jnp.asarray(a), jnp.asarray(b)
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conj(q):
    """Conjugate (= inverse for unit q). f32[..., 4] -> f32[..., 4]."""
    q = jnp.asarray(q)
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype)


def quat_normalize(q, eps: float = 1e-12):
    """Unit-normalise. f32[..., 4] -> f32[..., 4]."""
    q = jnp.asarray(q)
    return q / jnp.sqrt(jnp.maximum(jnp.sum(q * q, axis=-1, keepdims=True), eps))


def quat_canonical(q):
    """Representative with w >= 0 (q and -q are the same rotation). f32[..., 4] -> f32[..., 4]."""
    q = jnp.asarray(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def quat_rotate(q, v):
    """Rotate vectors v by unit q: R(q) v. q: f32[..., 4], v: f32[..., 3] -> f32[..., 3] (broadcast)."""
    _maybe_check(q)
    q, v = jnp.asarray(q), jnp.asarray(v)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_to_mat(q):
    """Rotation matrix of unit q. f32[..., 4] -> f32[..., 3, 3] (R @ v == quat_rotate(q, v))."""
    _maybe_check(q)
    q = jnp.asarray(q)
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    r = jnp.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=-1)
    return r.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(m):
    """Unit quaternion (w >= 0) of a rotation matrix. f32[..., 3, 3] -> f32[..., 4].

    Shepperd's method: picks the numerically largest of 4w^2, 4x^2, 4y^2, 4z^2 per matrix.
    """
    m = jnp.asarray(m)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack([
        jnp.stack([1 + tr, m21 - m12, m02 - m20, m10 - m01], -1),
        jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
        jnp.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
        jnp.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
    ], -2)  # [..., 4, 4]; row k is 4*q_k*q, so its k-th entry is 4 q_k^2
    diag = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = jnp.argmax(diag, axis=-1)
    q = jnp.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(quat_normalize(q))


def quat_from_axis_angle(axis, angle):
    """Rotation by `angle` radians about `axis` (normalised here). axis f32[..., 3], angle f32[...] -> f32[..., 4]."""
    axis, angle = jnp.asarray(axis), jnp.asarray(angle)
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    h = 0.5 * angle[..., None]
    return jnp.concatenate([jnp.cos(h), jnp.sin(h) * axis], axis=-1)


def quat_from_yaw(yaw):
    """Rotation by `yaw` radians about world +z (counter-clockwise seen from above). f32[...] -> f32[..., 4]."""
    yaw = jnp.asarray(yaw)
    h = 0.5 * yaw
    z = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), z, z, jnp.sin(h)], axis=-1)


def quat_relative(q0, q1):
    """World-frame relative rotation dq = q1 * conj(q0), so q1 = dq * q0. f32[..., 4] x2 -> f32[..., 4]."""
    _maybe_check(q0, q1)
    return quat_mul(q1, quat_conj(q0))


def quat_angle_deg(q0, q1):
    """The rotation error, the one function every rotation error of the project calls: the geodesic angle
    between rotations q0 and q1 in degrees, in [0, 180], sign-invariant (q and -q are one rotation).
    f[..., 4] x2 (wxyz, normalised here) -> f[...].

    The angle of r = conj(q0) q1 as 2 atan2(|r_xyz|, |r_w|): accurate near 0 and 180 degrees, with finite
    gradients at 0. NumPy arrays (or lists) are computed with NumPy in float64, the precision the reported
    errors keep (`gphys_jax.metrics.rotation_error_deg`); JAX arrays (also under jit, vmap and grad) with
    jax.numpy in their floating dtype (at least float32).
    """
    _maybe_check(q0, q1)
    if isinstance(q0, jax.Array) or isinstance(q1, jax.Array):
        xp = jnp
        b, a = (jnp.asarray(q, jnp.promote_types(jnp.asarray(q).dtype, jnp.float32)) for q in (q0, q1))
    else:
        xp = np
        b, a = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    a = a / xp.maximum(_norm(a, xp)[..., None], 1e-300)
    b = b / xp.maximum(_norm(b, xp)[..., None], 1e-300)
    bw, bv = b[..., :1], -b[..., 1:]                           # conj(q0)
    aw, av = a[..., :1], a[..., 1:]
    rw = bw * aw - xp.sum(bv * av, axis=-1, keepdims=True)
    rv = bw * av + aw * bv + xp.cross(bv, av)
    return xp.degrees(2.0 * xp.arctan2(_norm(rv, xp), xp.abs(rw[..., 0])))


def _norm(x, xp):
    """||x|| over the last axis, with a finite gradient (0) at x = 0 under jax.grad."""
    n2 = xp.sum(x * x, axis=-1)
    pos = n2 > 0
    return xp.where(pos, xp.sqrt(xp.where(pos, n2, 1.0)), 0.0)


def compose_motion(p, q, dp, dq):
    """Apply a relative motion (ARCHITECTURE.md): returns (p + dp, dq * q).

    p, dp: f32[..., 3] (world, metres); q, dq: f32[..., 4] -> (f32[..., 3], f32[..., 4]).
    """
    _maybe_check(q, dq)
    return jnp.asarray(p) + jnp.asarray(dp), quat_mul(dq, q)


def inverse_motion(p1, q1, dp, dq):
    """Undo `compose_motion`: returns (p1 - dp, conj(dq) * q1). Shapes as compose_motion."""
    _maybe_check(q1, dq)
    return jnp.asarray(p1) - jnp.asarray(dp), quat_mul(quat_conj(dq), q1)
