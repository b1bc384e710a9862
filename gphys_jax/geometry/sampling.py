"""Channels-last interpolation: trilinear volume sampling and bilinear / nearest image sampling.

Each is an explicit corner gather over a flattened `[N, C]` table, so one gather fetches all
channels of a corner (DESIGN.md: never `jax.scipy.ndimage.map_coordinates`, one channel at a time).
Weights are computed and accumulated in float32 (at least); the result has the input's dtype.
The corners are gathered from the table at its own dtype and widened after the gather (`_rows`), so a
bf16 table moves half the bytes of an f32 one; the gathers' transposes in a backward pass are float32
scatter-adds all the same: a bf16 scatter-add is a 16-bit atomic read-modify-write per update on a GPU,
with tens of voxels landing on each feature pixel. Why: a bf16 train step whose backward had bf16
scatter-adds here ran far slower than f32's (docs/archive/BENCHMARKS-history.md). Widening a gathered
row equals gathering from the widened table, so values and gradients do not depend on where the cast is.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["trilinear", "trilinear_lattice", "bilinear_image", "nearest_image"]


def _compute_dtype(*dts):
    return jnp.promote_types(jnp.result_type(*dts), jnp.float32)


@jax.custom_jvp
def _rows(table, idxs):
    """The rows of a table at each index array, widened: table [N, C] (any float dtype), idxs a tuple of
    int32[M] in [0, N) -> a tuple of [M, C] at the table's dtype promoted to at least float32. Each gather
    reads the table at its own dtype. The tangent rule gathers from the tangent table widened once, so in
    a backward pass every index array's rows are scatter-added in the wide dtype into one accumulator and
    cast to the table's dtype once: the same values and gradients as widening the table first."""
    wide = _compute_dtype(table.dtype)
    return tuple(jnp.take(table, i, axis=0, mode="clip").astype(wide) for i in idxs)


@_rows.defjvp
def _rows_jvp(primals, tangents):
    table, idxs = primals
    dtable = tangents[0].astype(_compute_dtype(table.dtype))
    return _rows(table, idxs), tuple(jnp.take(dtable, i, axis=0, mode="clip") for i in idxs)


def trilinear(vol, coords):
    """Trilinear sampling in continuous voxel coordinates (centre of voxel i at i).

    vol f32[X, Y, Z, C], coords f32[..., 3] -> f32[..., C]. Corners outside the volume contribute
    zero (the volume is zero-padded), so per channel this equals
    `scipy.ndimage.map_coordinates(vol[..., c], coords, order=1, mode='grid-constant', cval=0)`.
    (SciPy's `mode='constant'` differs: it returns cval for any point outside [0, n-1] instead of
    fading to zero over the last voxel.) Non-finite coordinates sample zero. Differentiable in vol
    and coords (the gradient in coords is that of the piecewise-linear interpolant).
    """
    vol, coords = jnp.asarray(vol), jnp.asarray(coords)
    if vol.ndim != 4 or coords.shape[-1:] != (3,):
        raise ValueError(f"trilinear: expected vol [X, Y, Z, C] and coords [..., 3], got {vol.shape} and {coords.shape}")
    X, Y, Z, C = vol.shape
    cdt = _compute_dtype(coords.dtype, vol.dtype)
    batch = coords.shape[:-1]
    c = coords.reshape(-1, 3).astype(cdt)
    finite = jnp.all(jnp.isfinite(c), axis=-1)
    dims = jnp.array([X, Y, Z], cdt)
    # keep far-away points far away but representable as int32; they get zero weight anyway
    c = jnp.clip(jnp.where(finite[:, None], c, -4.0), -4.0, dims + 3.0)
    f = jnp.floor(c)
    w1 = c - f
    w0 = 1.0 - w1
    i0 = f.astype(jnp.int32)
    flat = vol.reshape(X * Y * Z, C)                      # gathered at its dtype, its gradient scatter-added in cdt
    lins, wgts = [], []
    for dx in (0, 1):
        ix = i0[:, 0] + dx
        wx = w1[:, 0] if dx else w0[:, 0]
        vx = (ix >= 0) & (ix < X)
        for dy in (0, 1):
            iy = i0[:, 1] + dy
            wy = w1[:, 1] if dy else w0[:, 1]
            vy = vx & (iy >= 0) & (iy < Y)
            for dz in (0, 1):
                iz = i0[:, 2] + dz
                wz = w1[:, 2] if dz else w0[:, 2]
                valid = vy & (iz >= 0) & (iz < Z) & finite
                lins.append((jnp.clip(ix, 0, X - 1) * Y + jnp.clip(iy, 0, Y - 1)) * Z + jnp.clip(iz, 0, Z - 1))
                wgts.append(jnp.where(valid, wx * wy * wz, 0.0))
    out = jnp.zeros((c.shape[0], C), cdt)
    for rows, wgt in zip(_rows(flat, tuple(lins)), wgts):
        out = out + rows.astype(cdt) * wgt[:, None]
    return out.astype(vol.dtype).reshape(batch + (C,))


def trilinear_lattice(vol, origin, step, shape):
    """`trilinear` at the points of an axis-aligned lattice, as gathers of whole z-columns.

    vol f32[X, Y, Z, C], origin f32[3] (the continuous voxel coordinates of lattice point (0, 0, 0), centre
    of voxel i at i), step: a float or f32[3] (the lattice spacing in voxels per axis), shape (S0, S1, S2)
    -> f32[S0, S1, S2, C], equal (up to summation order) to `trilinear(vol, origin + step * (i, j, k))`
    over the lattice's (i, j, k): zero outside the volume, zero everywhere for a non-finite origin or step.
    The lattice is separable, so output column (i, j) is the bilinear blend of the 4 source z-columns
    around it (rows of Z * C values of vol laid out as [X * Y, Z * C]), and its S2 samples are a 2-tap
    lerp along z of that blend: 4 gathers of Z * C values per output column against `trilinear`'s 8
    gathers of C values per output voxel. The rows are gathered at vol's dtype and widened after the
    gather (`_rows`), weights and sums in float32 at least, as in `trilinear`.
    """
    vol = jnp.asarray(vol)
    if vol.ndim != 4 or len(shape) != 3:
        raise ValueError(f"trilinear_lattice: expected vol [X, Y, Z, C] and a 3-axis shape, got {vol.shape} and {shape}")
    X, Y, Z, C = vol.shape
    cdt = _compute_dtype(jnp.asarray(origin).dtype, vol.dtype)
    o = jnp.asarray(origin, cdt).reshape(3)
    st = jnp.broadcast_to(jnp.asarray(step, cdt), (3,))
    finite = jnp.all(jnp.isfinite(o)) & jnp.all(jnp.isfinite(st))
    dims = (X, Y, Z)

    def axis(a):   # sample coordinates along axis a -> (first corner index int32[S], its weights, the next's)
        u = o[a] + st[a] * jnp.arange(shape[a], dtype=cdt)
        u = jnp.clip(jnp.where(finite, u, -4.0), -4.0, dims[a] + 3.0)   # far away: zero weight, as in `trilinear`
        f = jnp.floor(u)
        i0 = f.astype(jnp.int32)
        w1 = u - f
        inside = lambda i: (i >= 0) & (i < dims[a])                     # noqa: E731
        return i0, jnp.where(inside(i0), 1.0 - w1, 0.0), jnp.where(inside(i0 + 1), w1, 0.0)

    (ix0, wx0, wx1), (iy0, wy0, wy1), (iz0, wz0, wz1) = axis(0), axis(1), axis(2)
    S0, S1, S2 = shape
    lins, wgts = [], []
    for ix, wx in ((ix0, wx0), (ix0 + 1, wx1)):
        for iy, wy in ((iy0, wy0), (iy0 + 1, wy1)):
            lins.append((jnp.clip(ix, 0, X - 1)[:, None] * Y + jnp.clip(iy, 0, Y - 1)[None, :]).reshape(S0 * S1))
            wgts.append((wx[:, None] * wy[None, :]).reshape(S0 * S1, 1))
    col = jnp.zeros((S0 * S1, Z * C), cdt)
    for rows, w in zip(_rows(vol.reshape(X * Y, Z * C), tuple(lins)), wgts):
        col = col + rows * w
    col = col.reshape(S0 * S1, Z, C)
    out = (jnp.take(col, jnp.clip(iz0, 0, Z - 1), axis=1) * wz0[None, :, None]
           + jnp.take(col, jnp.clip(iz0 + 1, 0, Z - 1), axis=1) * wz1[None, :, None])
    return out.astype(vol.dtype).reshape(S0, S1, S2, C)


def bilinear_image(img, uv):
    """Bilinear image sampling at continuous pixel coordinates (pixel centre of column j at u = j + 0.5).

    img f32[H, W, C], uv f32[..., 2] (u = column axis, v = row axis) -> f32[..., C]. Inside the image
    rectangle [0, W] x [0, H] the image is clamped to its edge pixels (so the half-pixel border is
    the edge value, not a fade to zero); outside it the result is zero. Non-finite uv samples zero.
    """
    img, uv = jnp.asarray(img), jnp.asarray(uv)
    H, W, C = img.shape
    cdt = _compute_dtype(uv.dtype, img.dtype)
    batch = uv.shape[:-1]
    p = uv.reshape(-1, 2).astype(cdt)
    inside = (jnp.all(jnp.isfinite(p), axis=-1) & (p[:, 0] >= 0) & (p[:, 0] <= W)
              & (p[:, 1] >= 0) & (p[:, 1] <= H))
    x = jnp.clip(jnp.where(inside, p[:, 0], 0.0), 0.0, W) - 0.5
    y = jnp.clip(jnp.where(inside, p[:, 1], 0.0), 0.0, H) - 0.5
    x0f, y0f = jnp.floor(x), jnp.floor(y)
    wx1, wy1 = x - x0f, y - y0f
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
    flat = img.reshape(H * W, C)                          # gathered at its dtype, its gradient scatter-added in cdt
    lins, wgts = [], []
    for dy in (0, 1):
        iy = jnp.clip(y0 + dy, 0, H - 1)
        wy = wy1 if dy else 1.0 - wy1
        for dx in (0, 1):
            ix = jnp.clip(x0 + dx, 0, W - 1)
            wx = wx1 if dx else 1.0 - wx1
            lins.append(iy * W + ix)
            wgts.append(jnp.where(inside, wx * wy, 0.0))
    out = jnp.zeros((p.shape[0], C), cdt)
    for rows, wgt in zip(_rows(flat, tuple(lins)), wgts):
        out = out + rows.astype(cdt) * wgt[:, None]
    return out.astype(img.dtype).reshape(batch + (C,))


def nearest_image(img, uv):
    """Nearest-pixel lookup: the pixel whose square [j, j+1) x [i, i+1) contains (u, v).

    img f32[H, W, C], uv f32[..., 2] -> (f32[..., C], inside bool[...]); zero where not inside.
    Use this for depth, where bilinear mixing across a depth edge invents surfaces that do not exist.
    """
    img, uv = jnp.asarray(img), jnp.asarray(uv)
    H, W, C = img.shape
    batch = uv.shape[:-1]
    p = uv.reshape(-1, 2)
    fin = jnp.all(jnp.isfinite(p), axis=-1)
    p = jnp.where(fin[:, None], p, -1.0)
    j = jnp.floor(jnp.clip(p[:, 0], -1.0, W + 1.0)).astype(jnp.int32)
    i = jnp.floor(jnp.clip(p[:, 1], -1.0, H + 1.0)).astype(jnp.int32)
    inside = fin & (j >= 0) & (j < W) & (i >= 0) & (i < H)
    val = jnp.take(img.reshape(H * W, C), jnp.clip(i, 0, H - 1) * W + jnp.clip(j, 0, W - 1), axis=0, mode="clip")
    val = jnp.where(inside[:, None], val, jnp.zeros((), img.dtype))
    return val.reshape(batch + (C,)), inside.reshape(batch)
