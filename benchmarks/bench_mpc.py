"""Latency of one MPC planning step (gphys_jax.mpc.plan, jitted, after warm-up, median of repeats).

    python benchmarks/bench_mpc.py --out /tmp/bench_mpc.json            # N in 256/1024/4096, H in 1/5
    python benchmarks/bench_mpc.py --small --out /tmp/bench_mpc.json    # quick CPU run

Rollouts: gphys_jax.mpc.analytic_rollout (2 objects) and freshly initialised learned models: 'ours' is
the model experiments/configs/paper_2obj.py trains (128x128 views, F = 32 memory channels, the head's
strides (1, 2, 2, 2)); 'ours_s2' the same with `dyn_strides=(2,2,2,1)`, a first head conv at stride 2
(8x fewer FLOPs per plan by `benchmarks/flops.py --plan`); 'ours_bf16' and 'ours_s2_bf16' the same two in
bfloat16 compute (variants timed at N = 1,024 only); 'xyz'. Every learned model is rolled out by
`gphys_jax.rollout`, the closed loop's, which warps the initial crops by the cumulative motion after
each push (the paper's skip connections); older result files whose rows chained `predict` on the
perceived crops are not the planner's cost (benchmarks/RESULTS.md keeps only rows of this form).
The state is what `perceive` gives for random views; perception is timed separately. `--small`: N in
64/256, the learned 'ours' model at a small config, H = 1 only for it. Prints a table and writes JSON (with
`card`, jax.devices()[0].device_kind, which benchmarks/check_speed.py matches its references on).
"""
from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # `python benchmarks/bench_mpc.py`

from benchmarks import impl_flags  # noqa: E402
from envs.fileio import write_json_atomic  # noqa: E402  (atomic: a killed run never leaves a truncated file)
from gphys_jax import mpc  # noqa: E402


PAPER_CONFIG = "experiments/configs/paper_2obj.py"
GOAL = ((-0.1, -0.1), (0.05, 0.2))   # the goal xy of each of the two objects in every timed plan


def _time(fn, repeats):
    jax.block_until_ready(fn(0))          # compile
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(i + 1))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), ts


def model_config(kind, small, dyn_strides=None, compute_dtype="float32", compose_dtype="float32", impl=None,
                 world=False, background=None):
    """The ModelConfig of a timed learned model: paper_2obj's for 'ours' (its push-frame head), the small
    test config with `small`; `impl`: ModelConfig's implementation switches ({field: value},
    `impl_flags.model_fields`); `world`: the paper's world-frame head (`dyn_push_frame=False`);
    `background` (None: the config's) sets `rollout_background`."""
    from gphys_jax import geometry as geo
    from gphys_jax import model as M
    kw = dict(kind=kind, num_objects=2, view_prediction=False, compute_dtype=compute_dtype,
              rollout_compose_dtype=compose_dtype, **(impl or {}))
    if dyn_strides is not None:
        kw.update(dyn_strides=tuple(dyn_strides))
    if small:
        kw.update(image_hw=(64, 64), grid=geo.GridSpec((-0.32, -0.32, -0.02), (0.32, 0.32, 0.14), (32, 32, 8)),
                  unet2d_features=(16, 32, 64), feat2d=16, unet3d_channels=(8, 16, 32), feat_view=16, feat=16,
                  crop_size=8, dyn_channels=(16, 16, 32, 32), dyn_hidden=64)
    elif kind == "ours":   # the model experiments/configs/paper_2obj.py trains (F = 32, the paper's head)
        from envs.cli import load_config_file
        from experiments.train import build_model_config
        pc = build_model_config(load_config_file(PAPER_CONFIG)[0])
        kw = {**{f.name: getattr(pc, f.name) for f in dataclasses.fields(pc)}, **kw}
    if world:
        kw.update(dyn_push_frame=False)
    if background is not None:
        kw.update(rollout_background=bool(background))
    return M.ModelConfig(**kw)


def _learned(kind, small, dyn_strides=None, compute_dtype="float32", compose_dtype="float32", impl=None,
             world=False, background=None):
    """(params, state, rollout, perceive seconds) of a fresh learned model of `model_config`'s arguments."""
    from gphys_jax import model as M
    cfg = model_config(kind, small, dyn_strides, compute_dtype, compose_dtype, impl, world, background)
    params = M.init_params(cfg, 0)   # an int seed: the RBG PRNG (XLA CPU compiles threefry inits slowly)
    H, W = cfg.image_hw
    rng = np.random.default_rng(0)
    K = np.array([[H / 2 / np.tan(np.deg2rad(22.5)), 0, W / 2], [0, H / 2 / np.tan(np.deg2rad(22.5)), H / 2], [0, 0, 1]],
                 np.float32)
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = [0.0, -0.7, 0.8]
    c, s = np.cos(np.deg2rad(40)), np.sin(np.deg2rad(40))
    # OpenGL camera axes (docs/ARCHITECTURE.md): columns right, up, back; it looks along +y and 40 deg down, at
    # the table from -y (its transpose looks away from the table: empty memory and crops, a meaningless timing)
    T[:3, :3] = np.array([[1, 0, 0], [0, s, -c], [0, c, s]], np.float32)
    obs = dict(rgb=rng.integers(0, 255, (1, H, W, 3), dtype=np.uint8),
               depth=rng.uniform(0.6, 1.2, (1, H, W)).astype(np.float32), K=K[None], T_wc=T[None],
               obj_pos=np.array([[0.05, 0.0, 0.025], [-0.1, 0.1, 0.025]], np.float32),
               obj_quat=np.tile(np.array([1, 0, 0, 0], np.float32), (2, 1)), obj_valid=np.ones(2, bool))
    perc = lambda i: M.perceive(params, obs)
    t_perc, _ = _time(perc, 20)   # a few ms each: 20 runs, so one slow launch does not make the median
    state = M.perceive(params, obs)
    from gphys_jax.unroll import rollout
    return params, state, rollout, t_perc


def parser() -> argparse.ArgumentParser:
    """This script's flags (`impl_flags`' switches among them)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-learned", action="store_true")
    ap.add_argument("--candidates", default="", help="comma list of N (default 256,1024,4096; --small: 64,256)")
    impl_flags.add_flags(ap, impl_flags.ALL)
    ap.add_argument("--compose-dtype", default="float32", choices=("float32", "compute"),
                    help="model.rollout_compose_dtype: the dtype the rollout warps and composes crops in "
                         "('compute': the model's compute dtype, bf16 for the *_bf16 models)")
    ap.add_argument("--rollout-background", default="config", choices=("config", "on", "off"),
                    help="model.rollout_background of the learned models: 'config' (paper_2obj's, on: what a "
                         "trained model plans with), 'on' or 'off' (eq. 3's crops alone: the plans before the "
                         "paper configs turned it on)")
    ap.add_argument("--models", default="ours,ours_s2,ours_bf16,ours_s2_bf16,xyz,analytic",
                    help="comma list of ours, ours_s2 (ours with a stride-2 first head conv: "
                         "model.dyn_strides=(2,2,2,1), N=1024 only), ours_bf16 and ours_s2_bf16 (the same in "
                         "model.compute_dtype='bfloat16', N=1024 only), each of the four with '_world' "
                         "appended (the paper's world-frame head, model.dyn_push_frame=False, N=1024 only: "
                         "what the push frame costs, on the same machine), xyz, analytic")
    return ap


def main():
    ap = parser()
    args = ap.parse_args()
    Ns = tuple(int(n) for n in args.candidates.split(",") if n) or ((64, 256) if args.small else (256, 1024, 4096))
    impl = impl_flags.model_fields(args, impl_flags.ALL)
    Hs = (1, 5)
    goal = jnp.asarray(GOAL)
    an_state = {"obj_pos": jnp.array([[0.05, 0.0, 0.025], [-0.1, 0.15, 0.025]]), "obj_valid": jnp.ones(2, bool),
                "obj_radius": jnp.full(2, 0.04)}
    want = {m for m in args.models.split(",") if m}
    # name: kind, head strides (None: the config's), compute dtype
    learned = {"xyz": ("xyz", None, "float32"), "ours_s2_bf16": ("ours", (2, 2, 2, 1), "bfloat16"),
               "ours_bf16": ("ours", None, "bfloat16"), "ours_s2": ("ours", (2, 2, 2, 1), "float32"),
               "ours": ("ours", None, "float32")}
    # and the world-frame flag: every ours variant again as '<name>_world', the paper's head
    learned = {**{n: v + (False,) for n, v in learned.items()},
               **{f"{n}_world": v + (True,) for n, v in learned.items() if n.startswith("ours")}}
    known = {*learned, "analytic"}
    if want - known:
        ap.error(f"--models: unknown {sorted(want - known)}; choose from {', '.join(sorted(known))}")
    models = [("analytic", mpc.analytic_params(an_state["obj_radius"]), an_state, mpc.analytic_rollout, None, Hs,
               None)] if "analytic" in want else []
    if not args.no_learned:
        bg = {"config": None, "on": True, "off": False}[args.rollout_background]
        for name, (kind, strides, dtype, world) in learned.items():
            if name not in want:
                continue
            p, st, ro, tp = _learned(kind, args.small, strides, dtype, args.compose_dtype, impl, world=world,
                                     background=bg)
            hs = (1,) if (args.small and kind == "ours") else Hs
            models.append((name, p, st, ro, tp, hs, p.config.rollout_background))
    models = models[::-1]   # learned models first: under a time limit their rows matter most
    rows = []
    dev = str(jax.devices()[0])
    head = dict(device=dev, card=jax.devices()[0].device_kind, small=args.small)   # card: check_speed matches on it
    for name, params, state, rollout, t_perc, hs, background in models:
        # the headline cell (N=1024, H=5) first, then H=1: under a time limit these rows matter most
        ns = (min(Ns, key=lambda n: abs(n - 1024)),) if name.startswith("ours_") else Ns   # variants: N = 1024 only
        order = sorted(((H, N) for H in hs for N in ns), key=lambda hn: (hn != (5, 1024), -(hn[0] == 1), hn[1]))
        for H, N in order:
            # ours: chunks of 256 bound memory at N=4096, H=5; the control loop on a GPU scores all candidates at
            # once (chunk 0), so at N=1024 both are timed (at N <= 256 they are the same computation)
            chunks = ((0,) if N <= 256 else (256, 0) if N <= 1024 else (256,)) if name == "ours" else (0,)
            methods = ("random", "cem") if name == "analytic" else ("random",)
            for method, chunk in itertools.product(methods, chunks):
                cfg = mpc.PlannerConfig(num_candidates=N, horizon=H, method=method, cem_elites=min(64, N),
                                        rollout_chunk=chunk)
                fn = lambda i: mpc.plan(rollout, params, state, goal, jax.random.PRNGKey(i), cfg)
                med, ts = _time(fn, args.repeats)
                rows.append(dict(model=name, method=method, N=N, H=H, rollout_chunk=chunk, plan_ms=med * 1e3,
                                 **impl_flags.record(args, impl_flags.ALL), compose_dtype=args.compose_dtype,
                                 rollout_background=None if background is None else ("on" if background else "off"),
                                 perceive_ms=None if t_perc is None else t_perc * 1e3, device=dev))
                print(f"{name:9s} {method:6s} N={N:5d} H={H} chunk={chunk:3d}  plan {med * 1e3:9.2f} ms"
                      + ("" if t_perc is None else f"   (perceive {t_perc * 1e3:.1f} ms, separate)"), flush=True)
                if args.out:   # after every row: a run cut off by a time limit keeps what it measured
                    write_json_atomic(args.out, dict(head, rows=rows, complete=False))
    print("\n| model | method | N | H | chunk | plan ms (median) | perceive ms |\n|---|---|---|---|---|---|---|")
    for r in rows:
        pm = "-" if r["perceive_ms"] is None else f"{r['perceive_ms']:.1f}"
        print(f"| {r['model']} | {r['method']} | {r['N']} | {r['H']} | {r['rollout_chunk']} | {r['plan_ms']:.2f} "
              f"| {pm} |")
    if args.out:
        write_json_atomic(args.out, dict(head, rows=rows, complete=True))


if __name__ == "__main__":
    main()
