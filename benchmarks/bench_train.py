"""Training throughput of the full model: gphys_jax.train's jitted, donated step on paper_1obj-shaped batches.

    python benchmarks/bench_train.py --out train.json                          # GPU: ours,xyz x bs 8,32 x f32,bf16
    python benchmarks/bench_train.py --out train.json --data data/paper_1obj   # + GPU-busy fraction from the loader
    python benchmarks/bench_train.py --small --out /tmp/train_small.json       # CPU smoke run (tiny config)

Model and loss are exactly what `python -m experiments.train --config experiments/configs/paper_1obj.py`
trains (experiments.train.build_model_config / build_train_config; config.model.kind and
compute_dtype overridden per row): 'ours' = towers + detector + dynamics + view decoder, eq. 1 +
detection + view losses, Adam; gt boxes (config.model.boxes='gt'). Kinds not in
gphys_jax.model.MODEL_KINDS are reported as skipped.

Per row (kind, compute dtype, batch size), on synthetic batches of the loader's layout (3 views of
128x128 RGB-D, cameras 1 m from the table, one object with its box, occupancy, action, motion):
  step_ms        median of --steps steps, each blocked (block_until_ready) on a pre-staged device batch
  pipelined_ms   mean step time of --steps steps dispatched back to back, one block at the end: the
                 pure device step time (what the GPU needs per step)
  examples_per_s batch / pipelined_ms
With --eval, f32 rows also time evaluation: experiments.evaluate's jitted single-step function
(perceive + predict, no gradient; gt boxes) on the same synthetic batch with config.eval.num_views[0]
views, dispatched back to back: eval_pipelined_ms, eval_examples_per_s (and eval_compile_s).
With --data DIR (an envs.generate dataset of the config's shape), also the loop experiments.train runs:
Dataset.batches (--loader-workers threads) -> train.device_prefetch(2) -> step -> device_get(previous metrics),
  loader_wall_ms wall time per step, and busy_frac = pipelined_ms / loader_wall_ms (1 = the loader
  keeps up; below 1 the GPU waits for data or for the host); loop_next_ms / loop_dispatch_ms / loop_get_ms
  split it on the host: taking the next batch (the loader's queue and device_put), calling the step (its
  dispatch) and reading the previous step's metrics (the wait for the GPU, where a GPU-bound loop spends
  its time). The set is opened with every shard's sha256 checked first (loader_verify_s, untimed by
  the loop): training pays that check once per shard, on first touch.
Prints a table; writes JSON to --out (with `card`, jax.devices()[0].device_kind, which
benchmarks/check_speed.py matches its references on).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import impl_flags  # noqa: E402
from envs.fileio import write_json_atomic  # noqa: E402  (atomic: a killed run never leaves a truncated file)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="")
    p.add_argument("--small", action="store_true", help="CPU smoke run: experiments/configs/tiny.py, batch 2")
    p.add_argument("--config", default=None, help="experiments config file (default paper_1obj; --small: tiny)")
    p.add_argument("--kinds", default="ours,xyz,2d-multiview")
    p.add_argument("--batch-sizes", default=None, help="comma list (default 8,32; --small: 2)")
    p.add_argument("--dtypes", default=None, help="comma list of f32 | bf16 (default both; --small: f32)")
    p.add_argument("--steps", type=int, default=None, help="timed steps (default 20; --small: 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed steps after compiling (default 3; --small: 1)")
    p.add_argument("--unroll", default="1", help="comma list of train.unroll values (teacher-forced pushes per example)")
    p.add_argument("--data", default="", help="dataset dir: also time the real loader loop")
    p.add_argument("--loader-workers", type=int, default=None, help="default: config.train.loader_workers")
    p.add_argument("--seed", type=int, default=0)
    impl_flags.add_flags(p, impl_flags.CONV)
    p.add_argument("--eval", action="store_true", help="f32 rows: also time evaluation's forward pass (ex/s)")
    return p.parse_args(argv)


def look_at(eye, target=(0.0, 0.0, 0.1)):
    """T_wc f32[4, 4] of a camera at `eye` looking at `target` along its -z, +y up (as in envs)."""
    eye, target = np.asarray(eye, np.float64), np.asarray(target, np.float64)
    zc = eye - target
    zc /= np.linalg.norm(zc)
    xc = np.cross([0.0, 0.0, 1.0], zc)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = xc, yc, zc, eye
    return T.astype(np.float32)


def synthetic_batch(config, B: int, with_view: bool, seed: int, unroll: int = 1) -> dict:
    """A numpy batch of the loader's layout (docs/ARCHITECTURE.md) at the config's shapes; with
    unroll U > 1 also the loader's unroll_* keys for U - 1 further pushes (all valid)."""
    rng = np.random.default_rng(seed)
    d = config.data
    V, (H, W), O = int(config.train.num_views), tuple(d.image_size), int(d.n_objects)
    X, Y, Z = (int(s) for s in d.grid_shape)
    f = (H / 2) / np.tan(np.deg2rad(45.0) / 2)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float32)

    def cam():
        az, el = np.deg2rad(rng.uniform(-90, 90)), np.deg2rad(rng.choice([20.0, 40.0, 60.0]))
        return look_at(np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]) + [0, 0, 0.1])

    pos = np.concatenate([rng.uniform(-0.2, 0.2, (B, O, 2)), np.full((B, O, 1), 0.04)], -1).astype(np.float32)
    yaw = rng.uniform(-np.pi, np.pi, (B, O))
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], -1).astype(np.float32)
    box = np.stack([pos - 0.04, pos + 0.04], 2).astype(np.float32)
    lo, vs = np.asarray(d.grid_lo, np.float32), float(d.voxel_size)
    ctr = lo + (np.stack(np.meshgrid(np.arange(X), np.arange(Y), np.arange(Z), indexing="ij"), -1) + 0.5) * vs
    occ = np.all((ctr[None, None] >= box[:, :, None, None, None, 0]) & (ctr[None, None] <= box[:, :, None, None, None, 1]),
                 -1).astype(np.uint8) * 255
    start = pos[:, 0, :2] + rng.uniform(-0.15, 0.15, (B, 2))
    action = np.concatenate([start, pos[:, 0, :2] + rng.uniform(-0.05, 0.05, (B, 2))], -1).astype(np.float32)
    dq = np.concatenate([np.ones((B, O, 1)), rng.normal(0, 0.02, (B, O, 3))], -1)
    depth = rng.uniform(0.7, 1.3, (B, V, H, W)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0
    b = dict(rgb=rng.integers(0, 256, (B, V, H, W, 3), dtype=np.uint8), depth=depth,
             K=np.broadcast_to(K, (B, V, 3, 3)).copy(), T_wc=np.stack([np.stack([cam() for _ in range(V)]) for _ in range(B)]),
             obj_pos=pos, obj_quat=quat, obj_valid=np.ones((B, O), bool), obj_box=box, obj_occ=occ, action=action,
             dp=rng.normal(0, 0.01, (B, O, 3)).astype(np.float32),
             dq=(dq / np.linalg.norm(dq, axis=-1, keepdims=True)).astype(np.float32))
    if with_view:
        b.update(view_rgb=rng.integers(0, 256, (B, H, W, 3), dtype=np.uint8), view_K=b["K"][:, 0].copy(),
                 view_T_wc=np.stack([cam() for _ in range(B)]))
    if unroll > 1:
        k = unroll - 1
        qk = np.concatenate([np.ones((B, k, O, 1)), rng.normal(0, 0.02, (B, k, O, 3))], -1)
        b.update(unroll_action=np.repeat(action[:, None], k, 1), unroll_valid=np.ones((B, k), bool),
                 unroll_dp=rng.normal(0, 0.01, (B, k, O, 3)).astype(np.float32),
                 unroll_dq=(qk / np.linalg.norm(qk, axis=-1, keepdims=True)).astype(np.float32),
                 unroll_pos=(pos[:, None] + rng.normal(0, 0.01, (B, k, O, 3))).astype(np.float32),
                 unroll_quat=np.repeat(quat[:, None], k, 1))
    return b


def bench_eval(config, params, B: int, steps: int, warmup: int, seed: int) -> dict:
    """Evaluation throughput: experiments.evaluate._single_fn (what `experiments.evaluate` jits per batch of
    its single-step pass, gt boxes) on one synthetic batch of B examples with config.eval.num_views[0] views."""
    import jax
    from experiments import evaluate as ev
    config = config.copy_and_resolve_references()
    config.train.num_views = int(tuple(config.eval.num_views)[0])
    b = synthetic_batch(config, B, False, seed + 7)
    from gphys_jax.train import model_batch
    batch = jax.device_put(model_batch(b))
    t0 = time.perf_counter()
    out = jax.block_until_ready(ev._single_fn(params, None, batch))
    compile_s = time.perf_counter() - t0
    for _ in range(warmup):
        out = ev._single_fn(params, None, batch)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(steps):
        out = ev._single_fn(params, None, batch)
    jax.block_until_ready(out)
    ms = (time.perf_counter() - t0) * 1e3 / steps
    return dict(eval_views=config.train.num_views, eval_compile_s=compile_s, eval_pipelined_ms=ms,
                eval_examples_per_s=B / ms * 1e3)


def bench_row(config, kind, dtype, B, steps, warmup, data, workers, seed, unroll=1, with_eval=False):
    import jax
    from experiments.train import _expect, build_model_config, build_train_config
    from gphys_jax import model as model_lib
    from gphys_jax import train as train_lib

    config = config.copy_and_resolve_references()
    config.model.kind = kind
    config.model.compute_dtype = "bfloat16" if dtype == "bf16" else "float32"
    config.train.batch_size = B
    mcfg, tcfg = build_model_config(config), build_train_config(config)
    with_view = train_lib.needs_view(mcfg, tcfg)
    state = train_lib.create_train_state(mcfg, tcfg, seed)
    n_params = model_lib.param_count(state.params.variables)
    step = train_lib.make_train_step(tcfg)
    staged = [jax.device_put(train_lib.model_batch(synthetic_batch(config, B, with_view, seed + i, unroll)))
              for i in range(2)]
    t0 = time.perf_counter()
    state, m = step(state, staged[0])
    jax.block_until_ready((state, m))
    compile_s = time.perf_counter() - t0
    for i in range(warmup):
        state, m = step(state, staged[i % 2])
    jax.block_until_ready((state, m))
    ts = []
    for i in range(steps):
        t0 = time.perf_counter()
        state, m = step(state, staged[i % 2])
        jax.block_until_ready((state, m))
        ts.append((time.perf_counter() - t0) * 1e3)
    t0 = time.perf_counter()
    for i in range(steps):
        state, m = step(state, staged[i % 2])
    jax.block_until_ready((state, m))
    pipe_ms = (time.perf_counter() - t0) * 1e3 / steps
    row = dict(kind=kind, precision=dtype, batch=B, unroll=unroll, params=n_params, compile_s=compile_s,
               step_ms=statistics.median(ts), pipelined_ms=pipe_ms, examples_per_s=B / pipe_ms * 1e3,
               loss=float(m["loss"]), isfinite=float(m["isfinite"]), step_all=ts)
    if with_eval and dtype == "f32":
        row.update(bench_eval(config, state.params, B, steps, warmup, seed))
    if data:
        from envs.dataset import Dataset
        t0 = time.perf_counter()
        # every shard's sha256 checked up front (in parallel), not on first touch inside the timed loop: on a
        # large set just generated, the lazy check would set the loop's pace (a one-time cost, timed apart)
        ds = Dataset(data, "train", expect=_expect(config), verify="eager")
        verify_s = time.perf_counter() - t0
        it = train_lib.device_prefetch(ds.batches(B, int(config.train.num_views), rng_seed=seed, shuffle=True,
                                                  with_view=with_view, workers=workers, unroll=unroll), 2)
        for _ in range(max(warmup, 1)):          # fill the loader's and the prefetch queues
            state, m = step(state, next(it))
            jax.device_get(m)
        t0 = time.perf_counter()
        prev = None
        split = dict(next=0.0, dispatch=0.0, get=0.0)   # where the loop's wall time goes, on the host
        for _ in range(steps):
            a = time.perf_counter()
            b = next(it)
            c = time.perf_counter()
            state, m = step(state, b)
            d = time.perf_counter()
            if prev is not None:
                jax.device_get(prev)             # as experiments.train does: the previous step's metrics,
            prev = m                             # read while this step runs
            split["next"] += c - a
            split["dispatch"] += d - c
            split["get"] += time.perf_counter() - d
        d = time.perf_counter()
        jax.device_get(prev)
        split["get"] += time.perf_counter() - d             # the three add up to the wall time
        wall = (time.perf_counter() - t0) * 1e3 / steps
        row.update(loader_wall_ms=wall, busy_frac=pipe_ms / wall, loader_examples_per_s=B / wall * 1e3,
                   loader_workers=workers, loader_verify_s=verify_s,
                   **{f"loop_{k}_ms": v * 1e3 / steps for k, v in split.items()})
    del state, staged
    return row


def main(argv=None):
    args = parse_args(argv)
    if args.small:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from envs.cli import load_config_file
    from gphys_jax.model import MODEL_KINDS

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg_path = args.config or os.path.join(here, "experiments", "configs", "tiny.py" if args.small else "paper_1obj.py")
    config, _ = load_config_file(cfg_path)
    config.model.update(impl_flags.model_fields(args, impl_flags.CONV))   # config fields: in every row's model config
    bss = [int(b) for b in (args.batch_sizes or ("2" if args.small else "8,32")).split(",") if b]
    dtypes = [d for d in (args.dtypes or ("f32" if args.small else "f32,bf16")).split(",") if d]
    if set(dtypes) - {"f32", "bf16"}:   # any other name would silently run in f32 (bench_row tests == "bf16")
        raise SystemExit(f"bench_train: --dtypes {args.dtypes!r}: a comma list of f32 | bf16")
    unrolls = [int(u) for u in args.unroll.split(",") if u]
    steps = args.steps or (3 if args.small else 20)
    warmup = args.warmup if args.warmup is not None else (1 if args.small else 3)
    workers = args.loader_workers if args.loader_workers is not None else int(config.train.loader_workers)
    res = {"config": os.path.relpath(os.path.abspath(cfg_path), here), "jax": jax.__version__,
           "device": str(jax.devices()[0]), "card": jax.devices()[0].device_kind, "steps": steps,
           "warmup": warmup, "data": args.data or None, **impl_flags.record(args, impl_flags.CONV), "rows": [],
           "skipped": {}}
    print(f"config {os.path.basename(cfg_path)}: {config.train.num_views} views of {tuple(config.data.image_size)}, "
          f"grid {tuple(config.data.grid_shape)}, {config.data.n_objects} object(s); JAX {jax.__version__} on "
          f"{jax.devices()[0]}")
    for kind in [k for k in args.kinds.split(",") if k]:
        if kind not in MODEL_KINDS:
            res["skipped"][kind] = f"not registered (MODEL_KINDS has {sorted(MODEL_KINDS)})"
            print(f"  {kind}: skipped, not registered")
            continue
        for dt, B, U in [(dt, B, U) for dt in dtypes for B in bss for U in unrolls]:
            tag = f"{kind} {dt} bs {B}" + (f" unroll {U}" if U > 1 else "")
            try:
                r = bench_row(config, kind, dt, B, steps, warmup, args.data, workers, args.seed, U, args.eval)
            except Exception as e:  # noqa: BLE001  (e.g. out of memory at a large batch: record, go on)
                r = dict(kind=kind, precision=dt, batch=B, unroll=U, error=repr(e)[:500])
                print(f"  {tag}: failed: {e!r}"[:300])
            else:
                print(f"  {tag}: step {r['step_ms']:.1f} ms, pipelined {r['pipelined_ms']:.1f} ms, "
                      f"{r['examples_per_s']:.1f} ex/s (compile {r['compile_s']:.1f} s)"
                      + (f", loader {r['loader_wall_ms']:.1f} ms/step, busy {r['busy_frac']:.2f} (host: next batch "
                         f"{r['loop_next_ms']:.1f}, dispatch {r['loop_dispatch_ms']:.1f}, wait for the GPU "
                         f"{r['loop_get_ms']:.1f} ms)" if args.data else "")
                      + (f", eval {r['eval_examples_per_s']:.1f} ex/s" if "eval_examples_per_s" in r else ""))
            res["rows"].append(r)
            if args.out:   # after every row, `complete` false: a run cut by a time limit keeps these; reproduce reruns it
                write_json_atomic(args.out, dict(res, complete=False))
    print()
    hdr = f"{'kind':<14} {'prec':<5} {'batch':>5} {'unroll':>6} {'params':>10} {'step ms':>9} {'pipe ms':>9} {'ex/s':>9}"
    if args.data:
        hdr += f" {'loader ms':>10} {'busy':>6} {'next':>6} {'disp':>6} {'wait':>6}"
    if args.eval:
        hdr += f" {'eval ex/s':>10}"
    print(hdr)
    for r in res["rows"]:
        if "error" in r:
            print(f"{r['kind']:<14} {r['precision']:<5} {r['batch']:>5} {r.get('unroll', 1):>6} error: {r['error'][:70]}")
            continue
        line = (f"{r['kind']:<14} {r['precision']:<5} {r['batch']:>5} {r['unroll']:>6} {r['params']:>10,} {r['step_ms']:>9.2f} "
                f"{r['pipelined_ms']:>9.2f} {r['examples_per_s']:>9.1f}")
        if args.data:
            line += (f" {r['loader_wall_ms']:>10.2f} {r['busy_frac']:>6.2f} {r['loop_next_ms']:>6.2f} "
                     f"{r['loop_dispatch_ms']:>6.2f} {r['loop_get_ms']:>6.2f}")
        if args.eval:
            line += f" {r['eval_examples_per_s']:>10.1f}" if "eval_examples_per_s" in r else f" {'-':>10}"
        print(line)
    for k, why in res["skipped"].items():
        print(f"{k:<14} skipped: {why}")
    if args.out:
        write_json_atomic(args.out, dict(res, complete=True))
        print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
