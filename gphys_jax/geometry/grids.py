"""World-aligned voxel grids: `GridSpec` and world <-> continuous voxel coordinates.

Voxel (i, j, k) has centre `lo + (ijk + 0.5) * voxel_size`; in continuous voxel coordinates the
centre of voxel i is at i, so `idx = (p - lo) / voxel_size - 0.5` (ARCHITECTURE.md).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["GridSpec", "DEFAULT_GRID", "world_to_voxel", "voxel_to_world"]


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Axis-aligned metric voxel grid. Hashable: pass it as a static jit argument; it is also a
    static pytree (no leaves), so it may sit inside pytrees given to jit/vmap.

    lo, hi: (x, y, z) metres; shape: (X, Y, Z) voxels. Arrays on it are `[..., X, Y, Z, C]`.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    shape: tuple[int, int, int]

    def __post_init__(self):
        lo = tuple(float(v) for v in np.asarray(self.lo, dtype=np.float64).reshape(-1))
        hi = tuple(float(v) for v in np.asarray(self.hi, dtype=np.float64).reshape(-1))
        shape = tuple(int(v) for v in np.asarray(self.shape).reshape(-1))
        if len(lo) != 3 or len(hi) != 3 or len(shape) != 3:
            raise ValueError(f"GridSpec needs 3 values each for lo, hi, shape; got {lo}, {hi}, {shape}")
        if not all(h > l for l, h in zip(lo, hi)):
            raise ValueError(f"GridSpec needs hi > lo on every axis; got lo={lo}, hi={hi}")
        if not all(s > 0 for s in shape):
            raise ValueError(f"GridSpec needs positive shape; got {shape}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        object.__setattr__(self, "shape", shape)

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        """(sx, sy, sz) metres per voxel."""
        return tuple((h - l) / s for l, h, s in zip(self.lo, self.hi, self.shape))

    @property
    def voxel_diag(self) -> float:
        """Length of a voxel's diagonal, metres."""
        return math.sqrt(sum(s * s for s in self.voxel_size))

    @property
    def num_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    def centres(self, dtype=jnp.float32):
        """f32[X, Y, Z, 3]: world coordinates of the voxel centres."""
        axes = [jnp.asarray(l + (np.arange(n) + 0.5) * s, dtype)
                for l, n, s in zip(self.lo, self.shape, self.voxel_size)]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)

    def voxel_centres(self, dtype=jnp.float32):
        """f32[X, Y, Z, 3]: continuous voxel coordinates of the voxel centres (= integer indices)."""
        axes = [jnp.arange(n, dtype=dtype) for n in self.shape]
        return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


jax.tree_util.register_static(GridSpec)

DEFAULT_GRID = GridSpec(lo=(-0.32, -0.32, -0.02), hi=(0.32, 0.32, 0.14), shape=(64, 64, 16))


def world_to_voxel(grid: GridSpec, p):
    """World points -> continuous voxel coordinates (centre of voxel i at i). f32[..., 3] -> f32[..., 3]."""
    p = jnp.asarray(p)
    dt = p.dtype if jnp.issubdtype(p.dtype, jnp.floating) else jnp.float32
    lo = jnp.asarray(grid.lo, dt)
    size = jnp.asarray(grid.voxel_size, dt)
    return (p - lo) / size - 0.5


def voxel_to_world(grid: GridSpec, idx):
    """Continuous voxel coordinates -> world points. f32[..., 3] -> f32[..., 3]."""
    idx = jnp.asarray(idx)
    dt = idx.dtype if jnp.issubdtype(idx.dtype, jnp.floating) else jnp.float32
    lo = jnp.asarray(grid.lo, dt)
    size = jnp.asarray(grid.voxel_size, dt)
    return lo + (idx.astype(dt) + 0.5) * size
