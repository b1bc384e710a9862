"""Where a training step's (or one MPC plan's) *measured* time goes, by module: a profiler trace of the
compiled step, each kernel's time joined to the Flax module that made it.

    python benchmarks/profile_step.py --out prof.json                          # ours, paper_1obj, batch 32, f32
    python benchmarks/profile_step.py --dtype bf16 --out prof_bf16.json
    python benchmarks/profile_step.py --plan 1024x5 --out prof_plan.json       # bench_mpc's ours, 2 objects
    python benchmarks/profile_step.py --small                                  # CPU smoke run (seconds)

`flops.py` counts what a step must do; this measures what it did. Method:
- The step is compiled once (`jit(...).lower(...).compile()`): for training, `gphys_jax.train.make_train_step` on
  `bench_train.synthetic_batch`; for `--plan NxH`, `gphys_jax.mpc.plan` (random shooting, all N candidates at
  once) with `bench_mpc`'s model and state.
- That compiled object is run `--warmup` times, then `--steps` times under `jax.profiler.trace`, and the trace's
  `*.trace.json.gz` (Chrome trace format) is read back.
- Each kernel event names its HLO instruction (`args.hlo_op`). `flops.fused_bytes` maps the instruction to its
  op_name metadata, hence to a module (`flops.module_of`: unet2d, view3d, agg3d, detector, view_decoder,
  dynamics, ..., forward or backward), and to the bytes its operands and result occupy.
- Times are *self* times (an event's duration less the events nested in it on the same thread, e.g. a while
  loop's body), so nothing is counted twice.
- On a GPU, only the device's tracks count: the kernels on its streams, which name their HLO op; the 'XLA Ops'
  summary line where they do not (`op_events`). On a CPU the host's op events count. `trace_layout` in the JSON
  records what the trace held, so a new backend's layout can be checked.

By default `--xla_gpu_enable_command_buffer=` is added to XLA_FLAGS before JAX starts. Kernels run inside a CUDA
graph can lose their per-op attribution in the trace (openxla/xprof#3070); `--keep-command-buffers` leaves the
default alone. The wall time per step is timed outside the trace with the same flags, and printed beside the
kernels' sum, so the cost of turning command buffers off shows.

Prints a table per module (ms per step, share of kernel time) and the `--top` most expensive kernels with
their achieved GB/s (bytes / time: near the card's HBM bandwidth means memory-bound). Writes JSON with
`--out`. Nothing here is a pass/fail figure: it tells where to look.
"""
from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import sys
import tempfile
import time
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import impl_flags  # noqa: E402
from envs.fileio import write_json_atomic  # noqa: E402  (atomic: a killed run never leaves a truncated file)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=None, help="experiments config (default paper_1obj; --small: tiny)")
    p.add_argument("--kind", default="ours")
    p.add_argument("--batch", type=int, default=None, help="training batch (default 32; --small: 2)")
    p.add_argument("--dtype", default="f32", choices=("f32", "bf16"))
    p.add_argument("--plan", default="", metavar="NxH", help="profile one MPC plan of N candidates x H pushes instead")
    p.add_argument("--dyn-strides", default="", metavar="S,S,S,S",
                   help="--plan only: the dynamics head's conv strides (e.g. 2,2,2,1: bench_mpc's ours_s2)")
    p.add_argument("--compose-dtype", default="float32", choices=("float32", "compute"),
                   help="--plan: model.rollout_compose_dtype (as bench_mpc.py --compose-dtype)")
    impl_flags.add_flags(p, impl_flags.ALL, help_suffix={"shift_impl": "--plan only"})
    p.add_argument("--steps", type=int, default=None, help="profiled runs (default 5; --small: 2)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--top", type=int, default=25, help="kernels listed")
    p.add_argument("--small", action="store_true", help="tiny config / small model (a CPU smoke run)")
    p.add_argument("--keep-command-buffers", action="store_true",
                   help="leave XLA's GPU command buffers on (per-kernel attribution may be lost)")
    p.add_argument("--trace-dir", default="", help="keep the raw trace here (default: a temporary directory)")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    if a.plan:
        try:
            a.plan_n, a.plan_h = (int(x) for x in a.plan.lower().split("x"))
        except ValueError:
            p.error(f"--plan takes NxH, e.g. 1024x5, not {a.plan!r}")
    try:
        a.dyn_strides = tuple(int(x) for x in a.dyn_strides.split(",")) if a.dyn_strides else None
    except ValueError:
        p.error(f"--dyn-strides takes comma-separated ints, e.g. 2,2,2,1, not {a.dyn_strides!r}")
    if (a.dyn_strides or a.compose_dtype != "float32" or a.shift_impl != impl_flags.SWITCHES["shift_impl"].default
            ) and not a.plan:
        p.error("--dyn-strides, --compose-dtype and --shift-impl apply to --plan only")
    return a


# ---------------------------------------------------------------------------------------------- trace parsing
def load_trace(trace_dir: str) -> dict:
    """The newest `*.trace.json.gz` under a `jax.profiler.trace` directory, as a dict."""
    files = sorted(glob.glob(os.path.join(trace_dir, "plugins", "profile", "*", "*.trace.json.gz")), key=os.path.getmtime)
    if not files:
        raise FileNotFoundError(f"no *.trace.json.gz under {trace_dir}/plugins/profile: did the profiler run?")
    with gzip.open(files[-1], "rb") as f:
        return json.load(f)


def _by_track(events: list[dict]) -> list[list[dict]]:
    """Complete events grouped by (pid, tid) track, each track's sorted by start (the longer first at a tie)."""
    by_track = defaultdict(list)
    for e in events:
        by_track[(e["pid"], e["tid"])].append(e)
    return [sorted(evs, key=lambda e: (float(e["ts"]), -float(e.get("dur", 0)))) for evs in by_track.values()]


def _self_times(events: list[dict]) -> list[tuple[dict, float]]:
    """(event, self time in us) for complete events: each event's duration minus that of the events directly
    nested in it on the same (pid, tid) track."""
    out = []
    for evs in _by_track(events):
        stack: list[list] = []            # [event, end, child time]
        done = []
        for e in evs:
            ts, end = float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0))
            while stack and ts >= stack[-1][1] - 1e-9:
                done.append(stack.pop())
            if stack:
                stack[-1][2] += float(e.get("dur", 0))
            stack.append([e, end, 0.0])
        done += stack
        out += [(e, max(float(e.get("dur", 0)) - child, 0.0)) for e, _end, child in done]
    return out


_SUMMARY_LINES = ("XLA Modules", "XLA Ops", "Steps", "Framework Name Scope", "Framework Ops", "Source code")


def _stream_times(events: list[dict]) -> list[tuple[dict, float]]:
    """(event, time in us) for kernels on device stream tracks, where events do not nest but can overlap (a
    kernel launched before the last one ends, e.g. by programmatic dependent launch on an H100): each event gets
    the part of its interval not already covered by an earlier-starting event of its track, so a track's times
    sum to the union of its intervals. (`_self_times` would take an overlapped kernel for a child and subtract
    it, and a track's kernels would sum to more than its busy time.)"""
    out = []
    for evs in _by_track(events):
        cover = float("-inf")
        for e in evs:
            ts, end = float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0))
            out.append((e, max(end - max(ts, cover), 0.0)))
            cover = max(cover, end)
    return out


def _track_names(trace: dict) -> tuple[dict, dict]:
    """({pid: process name}, {(pid, tid): thread name}) from a Chrome-format trace's metadata events."""
    ev = trace.get("traceEvents", [])
    procs = {e["pid"]: e.get("args", {}).get("name", "") for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    threads = {(e["pid"], e["tid"]): e.get("args", {}).get("name", "") for e in ev
               if e.get("ph") == "M" and e.get("name") == "thread_name"}
    return procs, threads


def _device_events(trace: dict):
    """(complete events on the trace's device tracks, or None when it has none; a function giving an event's
    thread name)."""
    procs, threads = _track_names(trace)
    dev = {p for p, n in procs.items() if "/device:" in n}
    xs = [e for e in trace.get("traceEvents", []) if e.get("ph") == "X" and e["pid"] in dev] if dev else None
    return xs, lambda e: threads.get((e["pid"], e["tid"]), "")


def op_events(trace: dict) -> tuple[list[tuple[str, float]], str]:
    """((HLO op name, self time us), ...) of the program's kernels in a Chrome-format trace, and where they came
    from. Device (GPU/TPU) tracks are used when the trace has any, in this order of preference:
      1. kernel events on the stream lines that name their `hlo_op` ('device');
      2. the 'XLA Ops' summary line, one event per HLO op, named by `hlo_op` or by the event's own name up to
         its first space ('device XLA Ops');
      3. every device event under its own (e.g. CUDA kernel) name, joined to nothing ('device (kernel names
         only)').
    Summary lines (XLA Modules, XLA Ops, Steps, framework scopes) are never summed with the kernels, so no work
    is counted twice. Without device tracks, the host's op events that name an `hlo_op` ('host': a CPU run)."""
    xs, line = _device_events(trace)
    if xs is None:
        picked = [e for e in trace.get("traceEvents", []) if e.get("ph") == "X" and e.get("args", {}).get("hlo_op")]
        return [(e["args"]["hlo_op"], t) for e, t in _self_times(picked)], "host"
    kernels = [e for e in xs if line(e) not in _SUMMARY_LINES and e.get("args", {}).get("hlo_op")]
    if kernels:
        return [(e["args"]["hlo_op"], t) for e, t in _stream_times(kernels)], "device"
    ops_line = [e for e in xs if line(e) == "XLA Ops"]
    if ops_line:
        name = lambda e: e.get("args", {}).get("hlo_op") or e["name"].lstrip("%").split(" ")[0]
        return [(name(e), t) for e, t in _self_times(ops_line)], "device XLA Ops"
    rest = [e for e in xs if line(e) not in _SUMMARY_LINES]
    return [(e["name"], t) for e, t in _self_times(rest)], "device (kernel names only)"


def idle_gaps(trace: dict, n_runs: int, top: int = 12) -> dict:
    """Where the device waits: the union of its kernel events (device tracks, summary lines excluded) against
    the span from the first kernel's start to the last one's end, and the idle gaps between consecutive busy
    intervals, summed by (op before, op after) and listed largest first (ms per run). Gaps between runs count
    too: they are the host's dispatch when the runs are pipelined. {} without device tracks."""
    xs, line = _device_events(trace)
    if xs is None:
        return {}
    dx = [e for e in xs if line(e) not in _SUMMARY_LINES]
    xs = sorted((float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0)),
                 e.get("args", {}).get("hlo_op") or e["name"]) for e in dx)
    if not xs:
        return {}
    other = defaultdict(lambda: [0.0, 0])                     # device work `op_events` cannot name (no hlo_op)
    for e in dx:
        if not e.get("args", {}).get("hlo_op"):
            o = other[e["name"]]
            o[0] += float(e.get("dur", 0))
            o[1] += 1
    busy, gaps = 0.0, defaultdict(lambda: [0.0, 0])
    cur_s, cur_e, cur_op = xs[0]
    for ts, end, op in xs[1:]:
        if ts > cur_e:                                        # a gap: close the busy interval
            busy += cur_e - cur_s
            g = gaps[(cur_op, op)]
            g[0] += ts - cur_e
            g[1] += 1
            cur_s, cur_e, cur_op = ts, end, op
        elif end > cur_e:
            cur_e, cur_op = end, op
    busy += cur_e - cur_s
    span = cur_e - xs[0][0]
    rows = sorted(gaps.items(), key=lambda kv: -kv[1][0])[:top]
    return dict(span_ms_per_run=span / 1e3 / n_runs, busy_ms_per_run=busy / 1e3 / n_runs,
                idle_ms_per_run=(span - busy) / 1e3 / n_runs, n_gaps=sum(g[1] for g in gaps.values()),
                top_gaps=[dict(before=b, after=a, ms_per_run=g[0] / 1e3 / n_runs, count=g[1]) for (b, a), g in rows],
                no_hlo_op=[dict(name=k, ms_per_run=v[0] / 1e3 / n_runs, count=v[1])
                           for k, v in sorted(other.items(), key=lambda kv: -kv[1][0])[:top]])


def trace_layout(trace: dict, n: int = 12) -> dict:
    """Process and thread names, and the arg keys of a few complete events per track: what a trace held,
    kept in the JSON so a run on a new backend can be checked against `op_events`' assumptions."""
    ev = trace.get("traceEvents", [])
    procs, threads = _track_names(trace)
    tracks = defaultdict(lambda: dict(n=0, arg_keys=set(), names=[]))
    for e in ev:
        if e.get("ph") != "X":
            continue
        t = tracks[(procs.get(e["pid"], str(e["pid"])), threads.get((e["pid"], e["tid"]), str(e["tid"])))]
        t["n"] += 1
        t["arg_keys"] |= set(e.get("args", {}))
        if len(t["names"]) < 3:
            t["names"].append(e["name"][:80])
    top = sorted(tracks.items(), key=lambda kv: -kv[1]["n"])[:n]
    return dict(processes=sorted(set(procs.values())),
                tracks=[dict(process=p, thread=t, n=v["n"], arg_keys=sorted(v["arg_keys"]), names=v["names"])
                        for (p, t), v in top])


def attribute(ops: list[tuple[str, float]], kernels: dict, n_runs: int, top: int = 25) -> dict:
    """Per-module and per-kernel time (ms per run) from `op_events`' (name, self us) and `kernels` =
    {instruction name: (phase, module, opcode, bytes, op_name)} (`flops.fused_bytes(..., with_names=True)`)."""
    per_k = defaultdict(float)
    for n, t in ops:
        per_k[n] += t
    total = sum(per_k.values())
    per_m = defaultdict(lambda: dict(ms=0.0, n_kernels=0, bytes=0))
    rows = []
    matched = 0.0
    for n, t in per_k.items():
        phase, mod, op, nb, op_name = kernels.get(n, ("-", "(unmatched)", "?", 0, ""))
        if n in kernels:
            matched += t
        ms = t / 1e3 / n_runs
        r = per_m[(mod, phase)]
        r["ms"] += ms
        r["n_kernels"] += 1
        r["bytes"] += nb
        rows.append(dict(kernel=n, module=mod, phase=phase, op=op, ms=ms, bytes=nb,
                         gb_s=(nb / (ms * 1e-3) / 1e9) if ms > 0 else 0.0, op_name=op_name))
    mods = [dict(module=m, phase=p, share=(v["ms"] * 1e3 * n_runs / total) if total else 0.0, **v)
            for (m, p), v in sorted(per_m.items(), key=lambda kv: -kv[1]["ms"])]
    rows.sort(key=lambda r: -r["ms"])
    return dict(kernel_ms_per_run=total / 1e3 / n_runs, matched_share=matched / total if total else 0.0,
                n_kernel_names=len(per_k), modules=mods, top_kernels=rows[:top])


# ---------------------------------------------------------------------------------------------- the programs
def _train_program(args):
    """(compiled step, args tuple, run(args) -> args for the next run, label)."""
    import jax
    from benchmarks.bench_train import synthetic_batch
    from benchmarks.flops import _kind_config
    from envs.cli import load_config_file
    from experiments.train import build_model_config, build_train_config
    from gphys_jax import train as train_lib

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg_path = args.config or os.path.join(here, "experiments", "configs", "tiny.py" if args.small else "paper_1obj.py")
    config = _kind_config(load_config_file(cfg_path)[0], args.kind, args.dtype)
    config.model.update(impl_flags.model_fields(args, impl_flags.CONV))
    B = args.batch or (2 if args.small else 32)
    config.train.batch_size = B
    mcfg, tcfg = build_model_config(config), build_train_config(config)
    with_view = train_lib.needs_view(mcfg, tcfg)
    state = train_lib.create_train_state(mcfg, tcfg, 0)
    batch = jax.device_put(train_lib.model_batch(synthetic_batch(config, B, with_view, 0)))
    compiled = train_lib.make_train_step(tcfg).lower(state, batch).compile()

    def run(a):
        st, m = compiled(*a)
        return (st, a[1]), (st, m)
    return compiled, (state, batch), run, f"train {args.kind} {args.dtype} batch {B} ({os.path.basename(cfg_path)})"


def _plan_program(args):
    import jax
    import jax.numpy as jnp
    from benchmarks.bench_mpc import GOAL, _learned
    from gphys_jax import mpc

    dtype = "bfloat16" if args.dtype == "bf16" else "float32"
    impl = impl_flags.model_fields(args, impl_flags.ALL)
    params, state, rollout, _ = _learned(args.kind, args.small, args.dyn_strides, dtype, args.compose_dtype, impl)
    goal = jnp.asarray(GOAL)
    pcfg = mpc.PlannerConfig(num_candidates=args.plan_n, horizon=args.plan_h, method="random", rollout_chunk=0)
    fn = jax.jit(lambda p, st, k: mpc.plan(rollout, p, st, goal, k, pcfg))
    key = jax.random.PRNGKey(0)
    compiled = fn.lower(params, state, key).compile()

    def run(a):
        out = compiled(*a)
        return a, out
    label = [f"plan {args.kind} {args.dtype} N={args.plan_n} H={args.plan_h}"]
    label += [f"dyn_strides={args.dyn_strides}"] if args.dyn_strides else []
    label += [f"compose={args.compose_dtype}"] if args.compose_dtype != "float32" else []
    label += [f"shift={args.shift_impl}"] if args.shift_impl != "gather" else []
    return compiled, (params, state, key), run, " ".join(label)


def profile(args) -> dict:
    import jax
    from benchmarks.flops import fused_bytes

    compiled, a, run, label = (_plan_program if args.plan else _train_program)(args)
    kernels = {k[0]: k[1:] for k in fused_bytes(compiled.as_text(), with_names=True)}
    steps = args.steps or (2 if args.small else 5)
    for _ in range(args.warmup):
        a, out = run(a)
    jax.block_until_ready(out)
    t0 = time.perf_counter()
    for _ in range(steps):
        a, out = run(a)
    jax.block_until_ready(out)
    wall_ms = (time.perf_counter() - t0) * 1e3 / steps
    tdir = args.trace_dir or tempfile.mkdtemp(prefix="gphys_prof_")
    with jax.profiler.trace(tdir):
        for _ in range(steps):
            a, out = run(a)
        jax.block_until_ready(out)
    trace = load_trace(tdir)
    ops, source = op_events(trace)
    res = attribute(ops, kernels, steps, args.top)
    res["trace_layout"] = trace_layout(trace)
    res["idle"] = idle_gaps(trace, steps)
    res.update(label=label, **impl_flags.record(args, impl_flags.ALL), device=str(jax.devices()[0]), jax=jax.__version__,
               source=source, steps=steps,
               wall_ms_per_run=wall_ms, xla_flags=os.environ.get("XLA_FLAGS", ""), trace_dir=tdir,
               n_compiled_kernels=len(kernels))
    return res


def print_report(r: dict) -> None:
    print(f"{r['label']} on {r['device']} (JAX {r['jax']}; {r['source']} events, {r['steps']} runs)")
    print(f"wall {r['wall_ms_per_run']:.2f} ms per run (outside the trace); kernels {r['kernel_ms_per_run']:.2f} ms; "
          f"{100 * r['matched_share']:.1f}% of kernel time joined to a compiled instruction "
          f"({r['n_kernel_names']} names seen, {r['n_compiled_kernels']} compiled)")
    print(f"\n{'module':28s} {'phase':5s} {'ms/run':>9s} {'share':>7s} {'kernels':>8s} {'MB':>10s}")
    for m in r["modules"]:
        print(f"{m['module'][:28]:28s} {m['phase']:5s} {m['ms']:9.3f} {100 * m['share']:6.1f}% {m['n_kernels']:8d} "
              f"{m['bytes'] / 1e6:10.1f}")
    idle = r.get("idle") or {}
    if idle:
        print(f"device span {idle['span_ms_per_run']:.2f} ms per run, busy {idle['busy_ms_per_run']:.2f}, idle "
              f"{idle['idle_ms_per_run']:.2f} in {idle['n_gaps']} gaps; largest (ms per run, count, before -> after):")
        for g in idle["top_gaps"]:
            print(f"  {g['ms_per_run']:7.3f} {g['count']:5d}  {g['before'][:40]} -> {g['after'][:40]}")
        if idle.get("no_hlo_op"):
            print("device events without an hlo_op (not in the kernel table; ms per run, count, name):")
            for g in idle["no_hlo_op"]:
                print(f"  {g['ms_per_run']:7.3f} {g['count']:5d}  {g['name'][:90]}")
    print(f"\n{'kernel':32s} {'module':18s} {'ph':3s} {'op':14s} {'ms/run':>8s} {'MB':>8s} {'GB/s':>7s}  op_name")
    for k in r["top_kernels"]:
        print(f"{k['kernel'][:32]:32s} {k['module'][:18]:18s} {k['phase'][:3]:3s} {k['op'][:14]:14s} {k['ms']:8.3f} "
              f"{k['bytes'] / 1e6:8.1f} {k['gb_s']:7.0f}  {k['op_name'][-70:]}")


def main(argv=None):
    args = parse_args(argv)
    if args.small:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if not args.keep_command_buffers and "xla_gpu_enable_command_buffer" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_gpu_enable_command_buffer=").strip()
    r = profile(args)
    print_report(r)
    if args.out:
        write_json_atomic(args.out, r, sort_keys=False)
        print(f"wrote {args.out}")
    return r


if __name__ == "__main__":
    main()
