"""Benchmark the geometry hot paths: unprojection, the 3D spatial transformer and the push frame's crop turn.

    python benchmarks/bench_geometry.py --out /tmp/bench_geometry.json        # paper sizes (GPU)
    python benchmarks/bench_geometry.py --small --out /tmp/bench_small.json    # quick CPU run

Cases (vmapped over the batch, jitted, median of --n runs after warm-up, block_until_ready):
  unproject : B x V views of h x w x C features into the X x Y x Z grid (paper: 8 x 3 x 128^2 x 32 -> 64x64x16)
  transform : rotate+translate N object crops 16^3 x C (paper: 1024 x 16^3 x 32)
  turn      : `frames.turn_crops` of N crops about +z, each `ModelConfig.turn_impl` (paper: 2048 x 16^3 x 32,
              one plan step's crops: 1,024 candidates x 2 objects)
Bytes moved = output bytes + gathered input bytes (4 corners per sample for bilinear, 8 for
trilinear; the turn's 'matmul' reads its weight matrices instead; no cache reuse assumed), so GB/s is
comparable with HBM bandwidth (~3.35 TB/s on an H100); a figure above HBM bandwidth means the corner
gathers hit in cache. `min MB` / `min GB/s` count only compulsory traffic (output + each input byte
once), a lower bound on what HBM must move.
"""
from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import gphys_jax.geometry as g
from gphys_jax.kinds.frames import TURN_IMPLS, turn_crops


def _look_at(eye, target):
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, u, -f, eye
    return T


def _time(fn, args, n):
    jax.block_until_ready(fn(*args))  # compile + warm-up
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def bench_unproject(B, V, h, w, C, grid, dtype, n):
    rng = np.random.default_rng(0)
    feats = jnp.asarray(rng.normal(size=(B, V, h, w, C)), dtype)
    K = np.asarray(g.intrinsics_from_fovy(h, w, 45.0))
    Ks = jnp.asarray(np.broadcast_to(K, (B, V, 3, 3)), jnp.float32)
    az = np.deg2rad(np.linspace(90, -90, V))
    T = np.stack([_look_at(np.array([np.cos(a) * np.cos(0.7), np.sin(a) * np.cos(0.7), np.sin(0.7)]) + [0, 0, 0.1],
                           [0, 0, 0.1]) for a in az])
    Ts = jnp.asarray(np.broadcast_to(T, (B, V, 4, 4)), jnp.float32)
    fn = jax.jit(jax.vmap(lambda f, k, t: g.unproject(f, k, t, grid)))
    sec = _time(fn, (feats, Ks, Ts), n)
    item = jnp.dtype(dtype).itemsize
    out_bytes = B * V * grid.num_voxels * C * item
    moved = out_bytes + 4 * out_bytes
    return dict(case="unproject", shape=f"{B}x{V}x{h}x{w}x{C} -> {grid.shape}", dtype=jnp.dtype(dtype).name,
                ms=sec * 1e3, bytes=moved, gbps=moved / sec / 1e9,
                min_bytes=out_bytes + feats.size * item, min_gbps=(out_bytes + feats.size * item) / sec / 1e9)


def bench_transform(N, S, C, dtype, n):
    rng = np.random.default_rng(1)
    vols = jnp.asarray(rng.normal(size=(N, S, S, S, C)), dtype)
    q = rng.normal(size=(N, 4))
    qs = jnp.asarray(q / np.linalg.norm(q, axis=1, keepdims=True), jnp.float32)
    ts = jnp.asarray(rng.normal(size=(N, 3)), jnp.float32)
    fn = jax.jit(jax.vmap(g.transform_grid))
    sec = _time(fn, (vols, qs, ts), n)
    item = jnp.dtype(dtype).itemsize
    out_bytes = N * S ** 3 * C * item
    moved = out_bytes + 8 * out_bytes
    return dict(case="transform_grid", shape=f"{N}x{S}^3x{C}", dtype=jnp.dtype(dtype).name,
                ms=sec * 1e3, bytes=moved, gbps=moved / sec / 1e9,
                min_bytes=2 * out_bytes, min_gbps=2 * out_bytes / sec / 1e9)


def bench_turn(N, S, C, dtype, n, impl):
    rng = np.random.default_rng(2)
    vols = jnp.asarray(rng.normal(size=(N, S, S, S, C)), dtype)
    yaw = jnp.asarray(rng.uniform(-np.pi, np.pi, N), jnp.float32)
    voxel = jnp.float32([0.01, 0.01, 0.01])
    fn = jax.jit(lambda v, y: turn_crops(v, y, voxel, impl))
    sec = _time(fn, (vols, yaw), n)
    item = jnp.dtype(dtype).itemsize
    out_bytes = N * S ** 3 * C * item
    read = {"gather": 8 * out_bytes, "columns": 4 * out_bytes, "matmul": out_bytes + N * S ** 4 * 4}[impl]
    return dict(case=f"turn {impl}", shape=f"{N}x{S}^3x{C}", dtype=jnp.dtype(dtype).name,
                ms=sec * 1e3, bytes=out_bytes + read, gbps=(out_bytes + read) / sec / 1e9,
                min_bytes=2 * out_bytes, min_gbps=2 * out_bytes / sec / 1e9)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--small", action="store_true", help="small sizes for a quick CPU run")
    ap.add_argument("--n", type=int, default=None, help="timed runs per case (median reported)")
    ap.add_argument("--out", type=str, default=None, help="write results as JSON here")
    args = ap.parse_args()
    if args.small:
        n = args.n or 3
        grid = g.GridSpec(lo=(-0.32, -0.32, -0.02), hi=(0.32, 0.32, 0.14), shape=(32, 32, 8))
        cfg_u, cfg_t, cfg_r = dict(B=2, V=3, h=64, w=64, C=8), dict(N=64, S=16, C=8), dict(N=128, S=16, C=8)
    else:
        n = args.n or 20
        grid = g.DEFAULT_GRID
        cfg_u, cfg_t, cfg_r = dict(B=8, V=3, h=128, w=128, C=32), dict(N=1024, S=16, C=32), dict(N=2048, S=16, C=32)
    rows = []
    for dt in (jnp.float32, jnp.bfloat16):
        rows.append(bench_unproject(**cfg_u, grid=grid, dtype=dt, n=n))
        rows.append(bench_transform(**cfg_t, dtype=dt, n=n))
        rows += [bench_turn(**cfg_r, dtype=dt, n=n, impl=impl) for impl in TURN_IMPLS]
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, median of {n}")
    print(f"{'case':<16}{'shape':<36}{'dtype':<10}{'ms':>10}{'MB moved':>12}{'GB/s':>10}{'min MB':>10}{'min GB/s':>10}")
    for r in rows:
        print(f"{r['case']:<16}{r['shape']:<36}{r['dtype']:<10}{r['ms']:>10.3f}{r['bytes'] / 1e6:>12.1f}{r['gbps']:>10.1f}"
              f"{r['min_bytes'] / 1e6:>10.1f}{r['min_gbps']:>10.1f}")
    if args.out:
        from envs.fileio import write_json_atomic   # `complete`: experiments.reproduce skips it
        write_json_atomic(args.out, dict(device=dev.device_kind, platform=dev.platform, jax=jax.__version__, n=n,
                                          small=args.small, results=rows, complete=True))


if __name__ == "__main__":
    main()
