"""Data parallelism: one mesh axis 'data' over every device (all hosts), batches split along their
leading axis, the train state replicated. The same code runs on 1 and N devices (docs/PARALLEL.md).

    mesh = make_mesh()                              # Mesh(jax.devices(), ('data',))
    check_batch_size(B, mesh)                       # ValueError unless B % mesh.size == 0
    batch = shard_batch(numpy_batch, mesh)          # NamedSharding(mesh, P('data')), per-host local rows

The jitted step sees global arrays; XLA's SPMD partitioner inserts the gradient all-reduce (a mean
over the batch is a global mean), so N-device losses equal 1-device losses up to summation order.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

__all__ = ["DATA_AXIS", "make_mesh", "data_sharding", "replicated", "check_batch_size", "process_rows",
           "shard_batch", "replicate"]

DATA_AXIS = "data"


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh over `devices` (default `jax.devices()`: every device of every process)."""
    devs = list(jax.devices() if devices is None else devices)
    return Mesh(np.asarray(devs, dtype=object), (DATA_AXIS,))


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over 'data', other axes whole."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def check_batch_size(batch_size: int, mesh: Mesh, name: str = "train.batch_size") -> None:
    """ValueError (one line) unless the global batch splits evenly over the mesh's devices."""
    n = mesh.size
    if int(batch_size) % n:
        raise ValueError(f"{name}={int(batch_size)} is not divisible by {n} devices "
                         f"(choose a multiple of {n})")


def process_rows(mesh: Mesh, global_batch: int) -> slice:
    """The rows of a global batch whose shards live on this process's devices (all rows on 1 host).

    A per-host loader keeps these rows of the (identical, seeded) global batch; they are contiguous
    because `jax.devices()` lists each process's devices together.
    """
    idx = data_sharding(mesh).addressable_devices_indices_map((int(global_batch),))
    starts = sorted(s[0].start or 0 for s in idx.values())
    stops = sorted(global_batch if s[0].stop is None else s[0].stop for s in idx.values())
    lo, hi = starts[0], stops[-1]
    if hi - lo != len(set(starts)) * (global_batch // mesh.size):
        raise ValueError(f"this process's devices hold non-contiguous batch rows {sorted(zip(starts, stops))}")
    return slice(lo, hi)


def shard_batch(batch: Mapping[str, Any], mesh: Mesh) -> dict:
    """numpy batch (this process's rows, see `process_rows`) -> global arrays split over 'data'.

    Asynchronous like `jax.device_put`. Every leaf must have the batch as its leading axis.
    """
    sh = data_sharding(mesh)
    if jax.process_count() == 1:
        return jax.device_put(dict(batch), sh)
    return {k: jax.make_array_from_process_local_data(sh, np.asarray(v)) for k, v in batch.items()}


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf whole on every device of the mesh (the value must be the same on every process)."""
    sh = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sh, np.asarray(x), np.shape(x)), tree)
