"""Push throughput: MJX (``envs.mjx_push.MJXPusher.push_batch``, one jit(vmap) call per batch, on the
default JAX device, the GPU where there is one) vs MuJoCo C (``envs.mjx_push.mujoco_push``) on N CPU
processes (multiprocessing, spawn, N = all cores by default) for the same pushes.

World: ``--objects`` (default rect1 rect3: the pushed box and a second box), ``--effector`` rod,
dt ``--timestep`` 0.005 s, pushes of ``--push-length`` (8 cm) at 0.1 m/s aimed at object 0's centre
with a random offset, + ``--settle`` 0.3 s (220 world steps per push by default).

MJX: compile time (first call, includes tracing), then pushes/s = B / wall time of one batch
(median of ``--repeats``, after block_until_ready). MuJoCo C: the first ``--cpu-pushes`` pushes of
the batch (default min(B, 512); cycled to at least ``--cpu-min`` = 128 so that pool overhead does not
dominate) on a pool of N processes (each builds its model once, outside the timing); pushes/s =
pushes / wall time. The MJX-vs-C errors are over the first min(B, cpu-pushes) pushes. Also prints how far MJX is from MuJoCo C on those pushes.

    python benchmarks/bench_mjx.py --out /tmp/bench_mjx.json [--batch 256 1024 4096] [--procs N]
    python benchmarks/bench_mjx.py --small --out /tmp/bench_mjx_small.json     # CPU, batch 4, quick
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from envs.fileio import write_json_atomic  # noqa: E402  (atomic: a killed run never leaves a truncated file)

_WORKER = {}


def make_pushes(object_names, batch, push_length, seed=0):
    """Random scenes (objects at random yaw on a row with gaps, jittered) and pushes aimed at obj0."""
    from envs.objects import get_object
    rng = np.random.default_rng(seed)
    assets = [get_object(n) for n in object_names]
    O = len(assets)
    pos = np.zeros((batch, O, 3))
    quat = np.zeros((batch, O, 4))
    radii = np.array([np.linalg.norm(a.half_extents[:2]) for a in assets])
    for i, a in enumerate(assets):
        yaw = rng.uniform(-np.pi, np.pi, batch)
        quat[:, i] = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1)
        x = -0.1 + sum(2 * radii[:i]) + 0.025 * i + (radii[i] - radii[0])
        pos[:, i] = np.c_[np.full(batch, x) + rng.uniform(-0.01, 0.01, batch),
                          rng.uniform(-0.02, 0.02, batch), np.full(batch, a.half_extents[2])]
    th = rng.uniform(-0.5, 0.5, batch)           # push direction, mostly along +x towards the others
    u = np.c_[np.cos(th), np.sin(th)]
    n = np.c_[-u[:, 1], u[:, 0]]
    start = pos[:, 0, :2] - u * (radii[0] + 0.012) + n * rng.uniform(-0.02, 0.02, (batch, 1))
    actions = np.c_[start, start + u * push_length]
    return pos, quat, actions


def _init_worker(model_kw, push_kw):
    from envs.mjx_push import build_push_model
    import mujoco
    _WORKER["model"] = build_push_model(**model_kw)
    _WORKER["data"] = mujoco.MjData(_WORKER["model"])
    _WORKER["push_kw"] = push_kw


def _cpu_push(args):
    from envs.mjx_push import mujoco_push
    p, q, a = args
    return mujoco_push(_WORKER["model"], p, q, a, data=_WORKER["data"], **_WORKER["push_kw"])


def _yaw(q):
    return np.degrees(2 * np.arctan2(q[..., 3], q[..., 0]))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[256, 1024, 4096])
    ap.add_argument("--objects", nargs="+", default=["rect1", "rect3"])
    ap.add_argument("--effector", default="rod")
    ap.add_argument("--collision", default="pieces", choices=["pieces", "hull"])
    ap.add_argument("--timestep", type=float, default=0.005)
    ap.add_argument("--push-length", type=float, default=0.08)
    ap.add_argument("--settle", type=float, default=0.3)
    ap.add_argument("--procs", type=int, default=os.cpu_count())
    ap.add_argument("--cpu-pushes", type=int, default=512)
    ap.add_argument("--cpu-min", type=int, default=128,
                    help="time MuJoCo C on at least this many pushes (the batch's pushes, cycled)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--small", action="store_true", help="batch 4, 1 repeat: a quick CPU run")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    if args.small:
        args.batch, args.repeats = [4], 1

    import jax
    from envs.mjx_push import MJXPusher, build_push_model
    model_kw = dict(object_names=args.objects, effector=args.effector, timestep=args.timestep,
                    collision=args.collision)
    push_kw = dict(push_speed=0.1, push_height=0.02, settle_time=args.settle, max_push_length=args.push_length)
    model = build_push_model(**model_kw)
    sim = MJXPusher(model, **push_kw)
    dev = jax.devices()[0]
    info = dict(machine=platform.node(), cpu_count=os.cpu_count(), processor=platform.processor(),
                jax=jax.__version__, device=str(dev), device_kind=getattr(dev, "device_kind", ""),
                steps_per_push=sim.n_steps, ngeom=int(model.ngeom), **model_kw, **push_kw, procs=args.procs)
    print(f"device {dev} ({info['device_kind']}), {sim.n_steps} steps/push, {model.ngeom} geoms, "
          f"{args.procs} CPU procs", flush=True)

    rows = []
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.procs, initializer=_init_worker, initargs=(model_kw, push_kw)) as pool:
        pool.map(int, range(args.procs))   # start the workers outside the timing
        for B in args.batch:
            pos, quat, actions = make_pushes(args.objects, B, args.push_length, seed=B)
            t0 = time.perf_counter()
            p, q = jax.block_until_ready(sim.push_batch(pos, quat, actions))
            compile_s = time.perf_counter() - t0
            times = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                p, q = jax.block_until_ready(sim.push_batch(pos, quat, actions))
                times.append(time.perf_counter() - t0)
            t_mjx = float(np.median(times))
            nc = min(B, args.cpu_pushes)
            n_timed = max(nc, args.cpu_min)
            t0 = time.perf_counter()
            ref = pool.map(_cpu_push, [(pos[i % nc], quat[i % nc], actions[i % nc]) for i in range(n_timed)],
                           chunksize=max(1, n_timed // (4 * args.procs)))
            t_cpu = time.perf_counter() - t0
            ref = ref[:nc]
            ref_p = np.stack([r[0] for r in ref])
            ref_q = np.stack([r[1] for r in ref])
            err = np.linalg.norm(np.asarray(p[:nc]) - ref_p, axis=-1)               # [nc, O]
            yerr = np.abs((_yaw(np.asarray(q[:nc], np.float64)) - _yaw(ref_q) + 180) % 360 - 180)
            moved = np.linalg.norm(ref_p[:, 0, :2] - pos[:nc, 0, :2], axis=-1)
            row = dict(batch=B, compile_s=compile_s, mjx_s=t_mjx, mjx_pushes_per_s=B / t_mjx,
                       mjx_steps_per_s=B * sim.n_steps / t_mjx, cpu_pushes=n_timed, cpu_s=t_cpu,
                       cpu_pushes_per_s=n_timed / t_cpu, speedup=(B / t_mjx) / (n_timed / t_cpu),
                       err_mm_median=float(np.median(err) * 1e3), err_mm_max=float(err.max() * 1e3),
                       yaw_deg_median=float(np.median(yerr)), yaw_deg_max=float(yerr.max()),
                       obj0_moved_mm_median=float(np.median(moved) * 1e3))
            rows.append(row)
            print(f"B={B}: compile {compile_s:.1f}s, MJX {row['mjx_pushes_per_s']:.1f} pushes/s, "
                  f"MuJoCo C x{args.procs} {row['cpu_pushes_per_s']:.1f} pushes/s", flush=True)
            write_json_atomic(args.out, dict(info=info, rows=rows, complete=False))   # after every batch: a cut run keeps these

    hdr = (f"{'batch':>6} {'compile s':>9} {'MJX push/s':>11} {'MJX step/s':>11} {'C push/s':>9} "
           f"{'MJX/C':>6} {'err mm med/max':>15} {'yaw deg med/max':>16}")
    print(hdr)
    for r in rows:
        print(f"{r['batch']:>6} {r['compile_s']:>9.1f} {r['mjx_pushes_per_s']:>11.1f} {r['mjx_steps_per_s']:>11.0f} "
              f"{r['cpu_pushes_per_s']:>9.1f} {r['speedup']:>6.2f} "
              f"{r['err_mm_median']:>7.2f}/{r['err_mm_max']:<7.2f} {r['yaw_deg_median']:>7.2f}/{r['yaw_deg_max']:<7.2f}")
    write_json_atomic(args.out, dict(info=info, rows=rows, complete=True))   # `complete`: reproduce skips it
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
