"""Render throughput: views/s at 128x128 for a 2-object push scene with the arm, all 27 cameras.

Modes: ``rgbd`` (RGB + depth, one pass per view) and ``rgbd_seg`` (RGB + depth + segmentation, two
passes per view). Measured in one process, and in N processes (multiprocessing, spawn, each with its
own scene and renderer, started together behind a barrier) for each N in ``--procs`` (default: 1 and
all cores). Aggregate views/s = total views rendered / wall time of the slowest worker.

    python benchmarks/bench_render.py --out /tmp/bench_render.json [--seconds 3] [--size 128]

Prints a table and writes JSON (machine, GL backend, load average, per mode and process count).
``views/CPU-s`` divides by the CPU time of the rendering processes (all their threads, llvmpipe's
included): less sensitive than wall-clock views/s to other jobs on a shared machine.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from envs import gl  # noqa: E402

gl.configure_gl()

from envs.fileio import write_json_atomic  # noqa: E402  (atomic: a killed run never leaves a truncated file)

MODES = {"rgbd": dict(rgb=True, depth=True, seg=False), "rgbd_seg": dict(rgb=True, depth=True, seg=True)}


def _worker(args):
    size, seconds, mode, seed, barrier = args
    import numpy as np
    from envs.render import MultiViewRenderer
    from envs.scene import SceneConfig, build_scene
    s = build_scene(SceneConfig(n_objects=2, image_size=(size, size)), np.random.default_rng(seed))
    s.settle(0.1)
    kw = MODES[mode]
    with MultiViewRenderer(s.model, size, size) as r:
        for _ in range(3):
            r.render(s.data, s.camera_ids, **kw)        # warm-up
        if barrier is not None:
            barrier.wait()
        n, t0, c0 = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - t0 < seconds:
            r.render(s.data, s.camera_ids, **kw)
            n += len(s.camera_ids)
        return n, time.perf_counter() - t0, time.process_time() - c0


def run(size, seconds, mode, nproc):
    if nproc == 1:
        n, t, c = _worker((size, seconds, mode, 0, None))
        return n / t, n / c
    ctx = mp.get_context("spawn")
    with ctx.Manager() as mgr:
        barrier = mgr.Barrier(nproc)
        with ctx.Pool(nproc) as pool:
            res = pool.map(_worker, [(size, seconds, mode, k, barrier) for k in range(nproc)])
    n = sum(r[0] for r in res)
    return n / max(r[1] for r in res), n / sum(r[2] for r in res)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--procs", type=int, nargs="*", default=None, help="process counts (default: 1 and all cores)")
    ap.add_argument("--modes", nargs="*", default=list(MODES), choices=list(MODES))
    ap.add_argument("--out", default=None, help="JSON output path")
    a = ap.parse_args()
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    procs = a.procs or sorted({1, ncpu})
    rows = []
    print(f"render benchmark: {a.size}x{a.size}, 27 cameras, 2 objects + arm, MUJOCO_GL={os.environ['MUJOCO_GL']}, "
          f"{ncpu} cores")
    print(f"{'mode':<10} {'procs':>5} {'views/s':>10} {'views/s/proc':>13} {'27-view frames/s':>17} "
          f"{'views/CPU-s':>12}")
    for mode in a.modes:
        for n in procs:
            vps, vpc = run(a.size, a.seconds, mode, n)
            rows.append(dict(mode=mode, procs=n, views_per_s=vps, views_per_s_per_proc=vps / n,
                             frames27_per_s=vps / 27, views_per_cpu_s=vpc))
            print(f"{mode:<10} {n:>5} {vps:>10.1f} {vps / n:>13.1f} {vps / 27:>17.2f} {vpc:>12.1f}", flush=True)
    result = dict(benchmark="bench_render", size=a.size, seconds=a.seconds, cores=ncpu,
                  loadavg_after=os.getloadavg(),
                  mujoco_gl=os.environ["MUJOCO_GL"], machine=platform.platform(),
                  processor=platform.processor(), python=platform.python_version(), rows=rows)
    import mujoco
    result["mujoco"] = mujoco.__version__
    if a.out:
        write_json_atomic(a.out, result, indent=2, sort_keys=False)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
