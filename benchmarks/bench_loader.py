"""Loader throughput: examples/s at 3 views of 128x128 (paper shape), 1 and N worker threads.

    python benchmarks/bench_loader.py --data DIR [--split train] --out loader.json
    python benchmarks/bench_loader.py --make-fake /tmp/fake_paper --out loader.json   # synthetic set

--make-fake writes a synthetic dataset of the paper_1obj shape (27 cameras, 128x128, 5 steps, grid
64x64x16) with the real shard writer and manifest (random pixels; pure I/O measurement), then
measures it. Prints a table; writes JSON to --out. The first pass over a set reads from disk; later
passes from the page cache (both are reported: 'cold' is only cold if the cache was dropped).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from envs import generate  # noqa: E402
from envs.cli import load_config_file  # noqa: E402
from envs.dataset import Dataset  # noqa: E402
from envs.fileio import write_json_atomic  # noqa: E402


def make_fake(out: str, n: int, shard_size: int, seed: int = 0) -> None:
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg, _ = load_config_file(os.path.join(here, "envs", "configs", "paper_1obj.py"))
    cfg.n_trajectories = n
    cfg.test_fraction = 0.0
    cfg.shard_size = shard_size
    rng = np.random.default_rng(seed)
    T, C, H, W = cfg.n_steps, len(cfg.camera_ids), *cfg.image_size
    O, (X, Y, Z), P = cfg.n_objects, cfg.grid_shape, cfg.push.path_points
    metas = {}
    os.makedirs(os.path.join(out, "train"), exist_ok=True)
    for split, num, ind in generate.plan_shards(cfg):
        res = []
        for i in ind:
            q = rng.normal(size=(T + 1, O, 4)).astype(np.float32)
            q /= np.linalg.norm(q, axis=-1, keepdims=True)
            a = dict(
                rgb=rng.integers(0, 256, (T + 1, C, H, W, 3), dtype=np.uint8),
                depth=rng.integers(0, 2000, (T + 1, C, H, W), dtype=np.uint16),
                K=np.tile(np.eye(3, dtype=np.float32), (C, 1, 1)), T_wc=np.tile(np.eye(4, dtype=np.float32), (C, 1, 1)),
                obj_pos=rng.normal(size=(T + 1, O, 3)).astype(np.float32), obj_quat=q,
                obj_box=rng.normal(size=(T + 1, O, 2, 3)).astype(np.float32),
                obj_occ=rng.integers(0, 256, (T + 1, O, X, Y, Z), dtype=np.uint8),
                obj_valid=np.ones(O, bool), obj_id=np.zeros(O, np.int16),
                action=rng.normal(size=(T, 4)).astype(np.float32),
                tip_path=rng.normal(size=(T, P, 3)).astype(np.float32),
                dp=rng.normal(size=(T, O, 3)).astype(np.float32), dq=rng.normal(size=(T, O, 4)).astype(np.float32),
                contact=np.ones(T, bool), touched_other=np.zeros(T, bool), target=np.zeros(T, np.int16),
                interact=np.array(False), effector=np.array(0, np.int16))
            res.append((i, 0, a, {}))
        metas[(split, num)] = generate.write_shard(os.path.join(out, split), num, ind, res)
    write_json_atomic(os.path.join(out, "manifest.json"),
                                generate._manifest(cfg, metas, complete=True, extra={"fake": True}))


def measure(ds: Dataset, batch_size: int, views: int, workers: int, n_batches: int, seed: int) -> dict:
    it = ds.batches(batch_size, views, rng_seed=seed, workers=workers)
    next(it)   # warm-up (thread start, first shard verification)
    t0 = time.perf_counter()
    nbytes = 0
    for _ in range(n_batches):
        b = next(it)
        nbytes += sum(v.nbytes for v in b.values())
    dt = time.perf_counter() - t0
    it.close()
    return {"workers": workers, "batch_size": batch_size, "views": views, "batches": n_batches,
            "examples_per_s": n_batches * batch_size / dt, "MB_per_s": nbytes / dt / 1e6, "seconds": dt}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", help="a generated dataset directory")
    ap.add_argument("--make-fake", metavar="DIR", help="write a synthetic paper-shaped set to DIR and measure it")
    ap.add_argument("--fake-trajectories", type=int, default=32)
    ap.add_argument("--split", default="train")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--workers", type=int, default=max(2, min(8, os.cpu_count() or 2)))
    ap.add_argument("--out", default=None, help="JSON results path")
    a = ap.parse_args(argv)
    if not (a.data or a.make_fake):
        ap.error("give --data DIR or --make-fake DIR")
    path = a.data
    if a.make_fake:
        path = a.make_fake
        if not os.path.exists(os.path.join(path, "manifest.json")):
            t = time.perf_counter()
            make_fake(path, a.fake_trajectories, shard_size=16)
            print(f"wrote fake set {path} ({a.fake_trajectories} trajectories) in {time.perf_counter() - t:.1f} s")
    ds = Dataset(path, split=a.split)
    rows = []
    for w in (0, 1, a.workers):
        for rep in ("first", "second"):
            r = measure(ds, a.batch_size, a.views, w, a.batches, seed=len(rows))
            r["pass"] = rep
            rows.append(r)
    print(f"dataset {path} ({a.split}: {ds.n_trajectories} trajectories, {len(ds)} examples, "
          f"{ds.n_cameras} cameras, {ds.image_size[0]}x{ds.image_size[1]})")
    print(f"{'workers':>8} {'pass':>7} {'batch':>6} {'views':>6} {'examples/s':>11} {'MB/s':>8}")
    for r in rows:
        print(f"{r['workers']:>8} {r['pass']:>7} {r['batch_size']:>6} {r['views']:>6} "
              f"{r['examples_per_s']:>11.1f} {r['MB_per_s']:>8.1f}")
    res = {"data": path, "split": a.split, "n_examples": len(ds), "cameras": ds.n_cameras,
           "image_size": list(ds.image_size), "cpu_count": os.cpu_count(), "rows": rows}
    if a.out:
        write_json_atomic(a.out, res, sort_keys=False)
    return res


if __name__ == "__main__":
    main()
