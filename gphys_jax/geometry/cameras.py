"""Pinhole cameras in MuJoCo/OpenGL convention (ARCHITECTURE.md, "Cameras and images").

`K` f32[3, 3] is in pixels; `T_wc` f32[4, 4] maps camera coordinates to world. The camera looks
along its -z axis with +y up and +x right, and image rows grow downwards, so a pixel (u, v) at planar
depth D is `X_cam = [(u - cx)/fx * D, -(v - cy)/fy * D, -D]`. Pixel (row i, column j) has its centre
at (u, v) = (j + 0.5, i + 0.5). One camera per call; vmap for several.
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["pixel_grid", "project", "backproject", "depth_to_points", "scale_intrinsics", "strided_intrinsics",
           "tower_stride", "intrinsics_from_fovy", "world_to_camera", "camera_to_world"]

# z <= this (metres, along the view axis) is treated as behind the camera by `project` callers.
MIN_DEPTH = 1e-6


def vecmat(v, M):
    """Row vectors times a small matrix, v @ M, as an exact-f32 elementwise sum. f32[..., n], f32[n, m] -> f32[..., m].

    A GPU matmul of f32 inputs may run in TF32 (10-bit mantissa): millimetre errors in camera
    geometry. The broadcast-sum also fuses with the gather that follows.
    """
    return jnp.sum(v[..., :, None] * M, axis=-2)


def _inv3(M):
    """Inverse of a 3x3 matrix by the adjugate (elementwise; no solver / TF32 on GPU). f32[3, 3] -> f32[3, 3]."""
    a, b, c = M[0, 0], M[0, 1], M[0, 2]
    d, e, f = M[1, 0], M[1, 1], M[1, 2]
    g, h, i = M[2, 0], M[2, 1], M[2, 2]
    adj = jnp.stack([jnp.stack([e * i - f * h, c * h - b * i, b * f - c * e]),
                     jnp.stack([f * g - d * i, a * i - c * g, c * d - a * f]),
                     jnp.stack([d * h - e * g, b * g - a * h, a * e - b * d])])
    return adj / (a * adj[0, 0] + b * adj[1, 0] + c * adj[2, 0])


def pixel_grid(h: int, w: int, dtype=jnp.float32):
    """f32[H, W, 2]: (u, v) = (column + 0.5, row + 0.5), the pixel centres."""
    v, u = jnp.meshgrid(jnp.arange(h, dtype=dtype) + 0.5, jnp.arange(w, dtype=dtype) + 0.5, indexing="ij")
    return jnp.stack([u, v], axis=-1)


def intrinsics_from_fovy(h: int, w: int, fovy_deg: float, dtype=jnp.float32):
    """f32[3, 3]: fx = fy = (H/2) / tan(fovy/2), cx = W/2, cy = H/2 (MuJoCo's pinhole)."""
    f = (h / 2.0) / jnp.tan(jnp.deg2rad(jnp.asarray(fovy_deg, jnp.float32)) / 2.0)
    z = jnp.zeros_like(f)
    return jnp.stack([jnp.stack([f, z, z + w / 2.0]), jnp.stack([z, f, z + h / 2.0]),
                      jnp.array([0.0, 0.0, 1.0])]).astype(dtype)


def scale_intrinsics(K, from_hw: tuple[int, int], to_hw: tuple[int, int]):
    """K for an image of size `from_hw` -> K for the same camera sampled at `to_hw` (e.g. a feature map).

    Continuous pixel coordinates scale with the image edges (0 and W map to 0 and W'), so pixel
    centres stay at +0.5 at both resolutions: the grid of block pooling and depth-to-space up-sampling.
    A strided conv tower's feature map is on another grid (`strided_intrinsics`).
    f32[..., 3, 3] -> f32[..., 3, 3].
    """
    K = jnp.asarray(K)
    sy, sx = to_hw[0] / from_hw[0], to_hw[1] / from_hw[1]
    s = jnp.array([[sx], [sy], [1.0]], K.dtype)
    return K * s


def tower_stride(from_hw: tuple[int, int], to_hw: tuple[int, int]) -> tuple[int, int]:
    """(sy, sx): the integer power-of-2 factors by which `to_hw` divides `from_hw`; ValueError otherwise."""
    out = []
    for n, m in zip(tuple(from_hw), tuple(to_hw)):
        s = n // m if m > 0 else 0
        if m <= 0 or s * m != n or s & (s - 1):
            raise ValueError(f"a feature map of {tuple(to_hw)} over an image of {tuple(from_hw)}: each image size "
                             f"must be the feature size times a power of 2 (a tower of stride-2 convs)")
        out.append(s)
    return tuple(out)


def strided_intrinsics(K, from_hw: tuple[int, int], to_hw: tuple[int, int]):
    """K for an image of size `from_hw` -> K for the feature map that a tower of stride-2 3x3 'SAME' convs
    (`nets.UNet2D`) computes from it, of size `to_hw` = from_hw / s (s a power of 2 per axis).

    A stride-2 'SAME' conv of an odd kernel on an even size pads only after the end, so its output pixel i
    is centred on input pixel 2i + 1; after log2(s) of them, feature pixel i is centred on image pixel
    s*i + s - 1. In continuous coordinates (pixel centres at +0.5 at both resolutions)
    u_image = s * u_feature + (s - 1) / 2, so cx' = (cx - (s - 1)/2) / s and fx' = fx / s.
    `scale_intrinsics` (u_image = s * u_feature, edges aligned) is the grid of block pooling or
    depth-to-space up-sampling; for a conv tower it is (s - 1)/2 image pixels off.
    Why describe the convs' grid instead of moving it: no padding of a 3-tap stride-2 conv centres an output
    on the edge-aligned 2i + 1 (a pixel boundary, integer taps sit on pixel centres 2i + 0.5 or 2i + 1.5);
    that needs an even kernel, i.e. other weights. A different K costs nothing at run time and leaves the
    towers, their conv impls and their parameters as they are.
    f32[..., 3, 3] -> f32[..., 3, 3].
    """
    K = jnp.asarray(K)
    sy, sx = tower_stride(from_hw, to_hw)
    r2 = K[..., 2, :]
    rows = [(K[..., 0, :] - (sx - 1) / 2.0 * r2) / sx, (K[..., 1, :] - (sy - 1) / 2.0 * r2) / sy, r2]
    return jnp.stack(rows, axis=-2).astype(K.dtype)


def world_to_camera(T_wc, pts):
    """World points -> camera coordinates (camera looks along -z). T_wc f32[4, 4], pts f32[..., 3] -> f32[..., 3]."""
    T_wc, pts = jnp.asarray(T_wc), jnp.asarray(pts)
    R, t = T_wc[:3, :3], T_wc[:3, 3]
    return vecmat(pts - t, R)  # R^T (p - t), row-vector form


def camera_to_world(T_wc, pts_cam):
    """Camera coordinates -> world points. T_wc f32[4, 4], pts_cam f32[..., 3] -> f32[..., 3]."""
    T_wc, pts_cam = jnp.asarray(T_wc), jnp.asarray(pts_cam)
    return vecmat(pts_cam, T_wc[:3, :3].T) + T_wc[:3, 3]


def project(K, T_wc, pts):
    """Project world points into the image.

    K f32[3, 3], T_wc f32[4, 4], pts f32[..., 3] -> (uv f32[..., 2], z f32[...]): continuous pixel
    coordinates and planar depth along the view axis (positive in front of the camera). `uv` is
    meaningless where z <= MIN_DEPTH (behind the camera); callers mask with z.
    """
    K = jnp.asarray(K)
    xc = world_to_camera(T_wc, pts)
    z = -xc[..., 2]
    zs = jnp.where(jnp.abs(z) < MIN_DEPTH, MIN_DEPTH, z)
    # image-plane coordinates with y flipped to rows-down: (x/z, -y/z, 1)
    a, b = xc[..., 0] / zs, -xc[..., 1] / zs
    u = K[0, 0] * a + K[0, 1] * b + K[0, 2]
    v = K[1, 0] * a + K[1, 1] * b + K[1, 2]
    return jnp.stack([u, v], axis=-1), z


def backproject(K, T_wc, uv, depth):
    """Pixels at planar depth -> world points (inverse of `project`).

    K f32[3, 3], T_wc f32[4, 4], uv f32[..., 2], depth f32[...] -> f32[..., 3]. Depth 0 (no return)
    gives the camera centre; mask with depth > 0.
    """
    K, uv, depth = jnp.asarray(K), jnp.asarray(uv), jnp.asarray(depth)
    Ki = _inv3(K)
    ab = vecmat(uv, Ki[:2, :2].T) + Ki[:2, 2]
    xc = jnp.stack([ab[..., 0] * depth, -ab[..., 1] * depth, -depth], axis=-1)
    return camera_to_world(T_wc, xc)


def depth_to_points(depth, K, T_wc):
    """Depth image -> world point per pixel centre. depth f32[H, W], K f32[3, 3], T_wc f32[4, 4] -> f32[H, W, 3].

    Pixels with depth 0 (no return) map to the camera centre; mask them with depth > 0.
    """
    depth = jnp.asarray(depth)
    h, w = depth.shape
    return backproject(K, T_wc, pixel_grid(h, w, depth.dtype), depth)
