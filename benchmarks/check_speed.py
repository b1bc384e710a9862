"""Speed check: re-run, on this card, the rows of a recorded bench_train / bench_mpc run, and compare.

    python benchmarks/check_speed.py --data DIR                         # against benchmarks/results/*.json
    python benchmarks/check_speed.py --against A.json B.json --card-of A.json="NVIDIA H200"
    python benchmarks/check_speed.py --card "NVIDIA H200" --card-of A.json="NVIDIA H200" --dry-run --against A.json
    bash scripts/device/run.sh data_small check_speed -- --card-of FILE="NVIDIA H200"   # on the GPU machine
    python benchmarks/bench_train.py --small --out /tmp/ref.json                        # CPU: the logic, on
    python benchmarks/check_speed.py --small --against /tmp/ref.json                    # a CPU reference

References are the raw JSON the benchmarks write (benchmarks/results/*.json, or a run's --out file): any
layout, a benchmark's own output or a device call's merge of several (`{name: run, name.context: ...}`,
`calls[].steps`); a run is a dict whose 'rows' are bench_train rows (kind, precision, batch) or bench_mpc
rows (model, N, H, plan_ms), unless it says `"rerun": false` (a run of code that is not the commit's, e.g. an
A/B test with a file swapped in, whose configuration a re-run cannot reproduce). A run applies to one card: its `card` (jax.devices()[0].device_kind, which
the benchmarks record; the nearest enclosing 'card' string in older files), or the NAME of
`--card-of FILE=NAME`, which sets or replaces the card of every run in FILE. For each benchmark, the
reference is the newest FILE (its runs' '*.context' 'started' or 'date', else the file's mtime) with a
run on the current card, and its rows are every such run's rows in that file.

Each reference run is re-run by the benchmark script itself, in its own process, with the run's recorded
configuration (config, steps, warmup, conv_impl, fold_s2, pad_channels; a flag the run does not record
gets today's default): bench_train one process per row (kind, precision, batch, unroll), loader-fed when a
dataset is at hand (--data, else the run's own 'data' folder where it exists here); bench_mpc one process
per model (and per row options: compose_dtype, shift_impl, ...), with the run's N values and its --small.
Compared, per row: bench_train examples_per_s (and loader_examples_per_s where both sides have it),
higher is better; bench_mpc plan_ms per (model, method, N, H, chunk) and perceive_ms per model, lower is
better. A row is SLOWER when it is slower than the reference by more than --tolerance (a fraction of the
reference: ex/s below (1 - tol) x, or ms above (1 + tol) x), 'faster' when faster by more, else ok;
MISSING when the re-run gave no figure for it. Prints the card, commit and date, then a Markdown table
row | reference | now | ratio (now / reference) | verdict; --out writes it all as JSON.

Exit codes: 0 every row ok or faster (or --dry-run); 1 a row SLOWER or MISSING; 2 no reference run for
the current card among the files (one line says so), nothing to compare, JAX could not name the card, or
bad arguments.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from typing import Callable, NamedTuple

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

from benchmarks import impl_flags  # noqa: E402
from envs.fileio import write_json_atomic  # noqa: E402  (atomic: a killed run never leaves a truncated file)


class Metric(NamedTuple):
    name: str                # the row's field
    label: str
    higher_is_better: bool
    required: bool           # False: compared only where both sides have it
    key: tuple | None        # row fields it is compared per (None: the benchmark's row key)


class Bench(NamedTuple):
    script: str
    key: tuple               # the fields that name a row: a re-run row matches a reference row on them
    metrics: tuple


BENCHES = {
    "bench_train": Bench("bench_train.py", ("kind", "precision", "batch", "unroll"), (
        Metric("examples_per_s", "ex/s", True, True, None),
        Metric("loader_examples_per_s", "loader-fed ex/s", True, False, None))),
    "bench_mpc": Bench("bench_mpc.py", ("model", "method", "N", "H", "rollout_chunk"), (
        Metric("plan_ms", "plan ms", False, True, None),
        Metric("perceive_ms", "perceive ms", False, True, ("model",)))),
}
# run-level fields of a bench_train JSON -> its flags; row-level fields of a bench_mpc row -> its flags
# (the implementation switches' flags: impl_flags, as the two scripts add them)
_TRAIN_FLAGS = {"steps": "--steps", "warmup": "--warmup", **{k: impl_flags.FLAGS[k] for k in impl_flags.CONV}}
_MPC_FLAGS = {**{k: impl_flags.FLAGS[k] for k in impl_flags.ALL}, "compose_dtype": "--compose-dtype",
              "rollout_background": "--rollout-background"}


def bench_of(row) -> str | None:
    """The benchmark a result row comes from: 'bench_train', 'bench_mpc' or None (another table's row)."""
    if not isinstance(row, dict):
        return None
    if {"kind", "precision", "batch"} <= row.keys():
        return "bench_train"
    if {"model", "N", "H"} <= row.keys() and "plan_ms" in row:
        return "bench_mpc"
    return None


def find_runs(doc, path: str = "") -> list[dict]:
    """Benchmark runs in a loaded result JSON of any layout.

    doc: the JSON (dict / list). Returns one dict per (run, benchmark): bench ('bench_train' | 'bench_mpc'),
    name (the run's key in its parent dict, None at the top), path, card / date / commit (str | None: the
    run's own or the nearest enclosing string field; date also from the sibling 'NAME.context' 'started'),
    run (the run's dict: its run-level fields) and rows (list[dict], that benchmark's rows).
    """
    found = []

    def walk(node, name, card, date, commit):
        if isinstance(node, list):
            for x in node:
                walk(x, name, card, date, commit)
            return
        if not isinstance(node, dict):
            return
        card = node["card"] if isinstance(node.get("card"), str) else card
        date = node["date"] if isinstance(node.get("date"), str) else date
        commit = node["commit"] if isinstance(node.get("commit"), str) else commit
        if isinstance(node.get("rows"), list):
            if node.get("rerun") is False:           # recorded, not a reference: its code is not the commit's
                return
            for bench in BENCHES:
                rows = [r for r in node["rows"] if bench_of(r) == bench]
                if rows:
                    found.append(dict(bench=bench, name=name, path=path, card=card, date=date, commit=commit,
                                      run=node, rows=rows))
            return
        for k, v in node.items():
            if isinstance(k, str) and k.endswith(".context"):
                continue
            ctx = node.get(f"{k}.context")
            started = ctx.get("started") if isinstance(ctx, dict) else None
            walk(v, k, card, started if isinstance(started, str) else date, commit)

    walk(doc, None, None, None, None)
    return found


def same_card(a: str | None, b: str | None) -> bool:
    """Whether two card names (device_kind strings) are the same card: equal up to case and spacing."""
    norm = lambda s: " ".join(s.split()).casefold()
    return isinstance(a, str) and isinstance(b, str) and norm(a) == norm(b)


def _file_date(path: str) -> str:
    """A file's date where its runs name none: its sibling NAME.context.json's 'started' (how run.sh leaves
    a benchmark's JSON in $WORK/bench), else its mtime, both ISO 8601 UTC."""
    try:
        with open(path[:-5] + ".context.json") as f:
            started = json.load(f).get("started")
        if isinstance(started, str):
            return started
    except (OSError, ValueError, AttributeError):
        pass
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(os.path.getmtime(path)))


def pick_reference(files: list[str], card: str, card_of: dict | None = None) -> dict[str, list[dict]]:
    """The reference runs for `card`: for each benchmark, its runs on that card in the newest file that has any.

    files: result JSON paths (unreadable ones are skipped with a note on stderr); card: the current card's
    device_kind; card_of: {path: card name} setting (or replacing) the card of every run in that file.
    Returns {bench: [run dict of find_runs, with date filled from the file where the run has none]};
    benchmarks without a run on `card` are absent. Ties in date go to the later file in `files`.
    """
    forced = {os.path.realpath(k): v for k, v in (card_of or {}).items()}
    best = {}
    for i, path in enumerate(files):
        try:
            with open(path) as f:
                doc = json.load(f)
        except (OSError, ValueError) as e:
            print(f"check_speed: skipped {path}: {e}", file=sys.stderr)
            continue
        runs = find_runs(doc, path)
        fallback = _file_date(path) if any(r["date"] is None for r in runs) else None
        for r in runs:
            r["card"] = forced.get(os.path.realpath(path), r["card"])
            r["date"] = r["date"] or fallback
        for bench in BENCHES:
            mine = [r for r in runs if r["bench"] == bench and same_card(r["card"], card)]
            if mine:
                rank = (max(r["date"] for r in mine), i)
                if bench not in best or rank > best[bench][0]:
                    best[bench] = (rank, mine)
    return {b: runs for b, (_, runs) in best.items()}


def rerun_plan(ref: dict, data: str | None = None) -> list[tuple[list[str], list[dict]]]:
    """The benchmark processes that re-run a reference run's rows.

    ref: a run dict of find_runs / pick_reference; data: a dataset folder for bench_train's loader-fed
    figures (None: the run's own 'data' where it is a folder here, else none). Returns [(args, rows)]: the
    script's arguments (list[str], without --out) and the reference rows (list[dict]) that process re-runs.
    """
    run, groups = ref["run"], {}
    if ref["bench"] == "bench_train":
        common = []
        cfg = run.get("config")
        if cfg:   # relative to the repository (older results: absolute on the machine that ran them); else the
                  # repository's config of that name
            local = os.path.join(ROOT, "experiments", "configs", os.path.basename(cfg))
            common += ["--config", cfg if os.path.isfile(cfg) else local]
        common += [x for k, flag in _TRAIN_FLAGS.items() if run.get(k) is not None for x in (flag, str(run[k]))]
        data = data or (run.get("data") if run.get("data") and os.path.isdir(run["data"]) else None)
        for r in ref["rows"]:
            if "error" in r:
                continue
            args = common + ["--kinds", r["kind"], "--dtypes", r["precision"], "--batch-sizes", str(r["batch"]),
                             "--unroll", str(r.get("unroll", 1))]
            if data and r.get("loader_examples_per_s") is not None:
                args += ["--data", data] + (["--loader-workers", str(r["loader_workers"])]
                                            if r.get("loader_workers") is not None else [])
            groups.setdefault(tuple(args), []).append(r)
        return [(list(a), rows) for a, rows in groups.items()]
    for r in ref["rows"]:
        args = ["--models", r["model"]]
        args += [x for k, flag in _MPC_FLAGS.items() if r.get(k) is not None for x in (flag, str(r[k]))]
        args += ["--small"] if run.get("small") else []
        groups.setdefault(tuple(args), []).append(r)
    return [(list(a) + ["--candidates", ",".join(str(n) for n in sorted({r["N"] for r in rows}))], rows)
            for a, rows in groups.items()]


def judge(reference: float, now: float | None, higher_is_better: bool, tolerance: float) -> dict:
    """One figure against its reference: {ratio (now / reference, None if no figure now), slower_by
    (fraction of the reference the new figure is worse by; negative: better), verdict: 'ok' | 'SLOWER' |
    'faster' | 'MISSING'}."""
    if now is None:
        return dict(ratio=None, slower_by=None, verdict="MISSING")
    ratio = now / reference
    slower_by = 1.0 - ratio if higher_is_better else ratio - 1.0
    verdict = "SLOWER" if slower_by > tolerance else "faster" if slower_by < -tolerance else "ok"
    return dict(ratio=ratio, slower_by=slower_by, verdict=verdict)


def _label(row: dict, fields: tuple) -> str:
    bench = bench_of(row)
    if bench == "bench_train":
        return f"{row['kind']} {row['precision']} bs {row['batch']}" + (
            f" unroll {row['unroll']}" if row.get("unroll", 1) != 1 else "")
    if fields == ("model",):
        return row["model"]
    return f"{row['model']} {row['method']} N={row['N']} H={row['H']}" + (
        f" chunk={row['rollout_chunk']}" if "rollout_chunk" in row else "")


def compare_rows(reference_rows: list[dict], new_rows: list[dict], tolerance: float) -> list[dict]:
    """Verdicts of re-run rows against reference rows (either benchmark's, told apart by bench_of).

    A new row matches a reference row on the benchmark's key fields that the reference row has (the first
    such row); a reference row that recorded an error is not a reference. A metric keyed coarser than the
    row (bench_mpc perceive_ms: per model) is judged once per key. Returns [dict(bench, row (a label),
    metric, label, higher_is_better, reference, now (float | None), ratio, slower_by, verdict)], see judge.
    """
    out, seen = [], set()
    for ref in reference_rows:
        bench = bench_of(ref)
        if bench is None or "error" in ref:
            continue
        spec = BENCHES[bench]
        keys = [k for k in spec.key if k in ref]
        now = next((r for r in new_rows if bench_of(r) == bench and all(r.get(k) == ref[k] for k in keys)), None)
        for m in spec.metrics:
            fields = m.key or spec.key
            ident = (bench, m.name) + tuple(ref.get(k) for k in fields)
            if not isinstance(ref.get(m.name), (int, float)) or ref[m.name] <= 0 or ident in seen:
                continue
            seen.add(ident)
            value = None if now is None else now.get(m.name)
            if value is None and not m.required:
                continue                  # e.g. loader-fed ex/s: the re-run had no dataset
            out.append(dict(bench=bench, row=_label(ref, fields), metric=m.name, label=m.label,
                            higher_is_better=m.higher_is_better, reference=float(ref[m.name]),
                            now=None if value is None else float(value),
                            **judge(float(ref[m.name]), value, m.higher_is_better, tolerance)))
    return out


def exit_code(verdicts: list[dict]) -> int:
    """1 if a verdict is SLOWER or MISSING, else 0."""
    return int(any(v["verdict"] in ("SLOWER", "MISSING") for v in verdicts))


def format_table(verdicts: list[dict]) -> str:
    """The verdicts as a Markdown table: row | reference | now | ratio | verdict."""
    num = lambda v: "-" if v is None else f"{v:.1f}" if abs(v) >= 100 else f"{v:.2f}"
    lines = ["| row | reference | now | ratio | verdict |", "|---|---|---|---|---|"]
    for v in verdicts:
        name = f"{v['run']}: " if v.get("run") else ""
        lines.append(f"| {name}{v['row']}, {v['label']} | {num(v['reference'])} | {num(v['now'])} | "
                     f"{'-' if v['ratio'] is None else format(v['ratio'], '.3f')} | {v['verdict']} |")
    return "\n".join(lines)


def run_benchmark(bench: str, args: list[str], env: dict, out_dir: str) -> dict | None:
    """Run benchmarks/<bench>.py ARGS --out FILE in its own process (output passed through) and return its
    JSON (dict; possibly with complete=False if it stopped early), or None if it wrote none."""
    out = tempfile.NamedTemporaryFile(dir=out_dir, prefix=f"{bench}_", suffix=".json", delete=False).name
    os.unlink(out)
    cmd = [sys.executable, os.path.join(HERE, BENCHES[bench].script), *args, "--out", out]
    print("== " + shlex.join(cmd[1:-2]), flush=True)
    rc = subprocess.run(cmd, env=env, cwd=ROOT).returncode
    try:
        with open(out) as f:
            res = json.load(f)
    except (OSError, ValueError):
        res = None
    if rc != 0:
        print(f"== {bench} exited {rc}" + ("" if res else ", no result"), flush=True)
    return res


def current_card(env: dict) -> str:
    """jax.devices()[0].device_kind, asked of a child process: this one never holds the GPU its re-runs need."""
    p = subprocess.run([sys.executable, "-c", "import jax; print(jax.devices()[0].device_kind)"],
                       env=env, capture_output=True, text=True)
    if p.returncode != 0:
        print(f"check_speed: could not ask JAX for the card: {p.stderr.strip()[-500:]}", file=sys.stderr)
        raise SystemExit(2)
    return p.stdout.strip().splitlines()[-1]


def commit() -> str:
    """The checkout's commit (+ a mark for uncommitted changes), or 'unknown' outside a git checkout: what a
    benchmark's result records (bench_torch.py uses it too)."""
    try:
        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head + (" + uncommitted changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--against", nargs="+", default=None, metavar="FILE",
                   help="reference JSON files (default: benchmarks/results/*.json)")
    p.add_argument("--card-of", action="append", default=[], metavar="FILE=NAME",
                   help="the card FILE's runs were measured on (sets or replaces their card); repeatable")
    p.add_argument("--tolerance", type=float, default=0.10, help="fraction a row may be slower by (default 0.10)")
    p.add_argument("--benches", default=",".join(BENCHES), help="comma list of the benchmarks to check")
    p.add_argument("--data", default=None, help="dataset folder for bench_train's loader-fed rows "
                   "(default: the reference's own, where it exists here)")
    p.add_argument("--card", default=None, help="take the current card to be NAME (default: JAX's device_kind); "
                   "with --dry-run, to see what a card would re-run")
    p.add_argument("--small", action="store_true", help="CPU: the card probe and the re-runs on the CPU "
                   "(JAX_PLATFORMS=cpu), for a reference written on the CPU (e.g. by the benchmarks' --small runs)")
    p.add_argument("--dry-run", action="store_true", help="print the references and the commands, run nothing")
    p.add_argument("--out", default="", help="write card, commit, date, references and verdicts as JSON")
    args = p.parse_args(argv)
    if not 0 <= args.tolerance < 1:
        p.error("--tolerance: a fraction in [0, 1)")
    if any("=" not in c for c in args.card_of):
        p.error("--card-of: FILE=NAME")
    if set(b for b in args.benches.split(",") if b) - BENCHES.keys():
        p.error(f"--benches: choose from {', '.join(BENCHES)}")
    return args


def main(argv=None, rerun: Callable[[str, list[str]], dict | None] | None = None) -> int:
    """The check; returns the exit code (see the module docstring).

    rerun(bench, args) -> the benchmark's result JSON (dict with 'rows') or None: how a reference run's
    rows are re-run (default run_benchmark, the script in its own process); tests inject figures here.
    """
    args = parse_args(argv)
    files = args.against or sorted(glob.glob(os.path.join(HERE, "results", "*.json")))
    card_of = dict(c.split("=", 1) for c in args.card_of)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH")) if p))
    if args.small:
        env["JAX_PLATFORMS"] = "cpu"
    card = args.card or current_card(env)
    wanted = [b for b in args.benches.split(",") if b]
    refs = {b: r for b, r in pick_reference(files, card, card_of).items() if b in wanted}
    if not refs:
        print(f"check_speed: no {'/'.join(wanted)} reference for card {card!r} in {len(files)} file(s) "
              "(a run names its card in 'card'; give older files one with --card-of FILE=NAME)")
        return 2
    head, date = commit(), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    print(f"check_speed: card {card}, commit {head}, {date}, tolerance {args.tolerance:.0%}")
    for bench, runs in refs.items():
        for r in runs:
            print(f"  {bench} reference: {os.path.relpath(r['path'])}" + (f" [{r['name']}]" if r["name"] else "")
                  + f", {r['date']}" + (f", commit {r['commit']}" if r["commit"] else "")
                  + f", {len(r['rows'])} row(s)")
    res = dict(card=card, commit=head, date=date, tolerance=args.tolerance, verdicts=[], complete=False,
               references=[{k: r[k] for k in ("bench", "path", "name", "date", "commit", "card")}
                           for runs in refs.values() for r in runs])
    with tempfile.TemporaryDirectory(prefix="check_speed_") as tmp:
        rerun = rerun or (lambda bench, a: run_benchmark(bench, a, env, tmp))
        for bench, runs in refs.items():
            for ref in runs:
                plan = rerun_plan(ref, args.data)
                if bench == "bench_train" and not any("--data" in a for a, _ in plan) and any(
                        r.get("loader_examples_per_s") is not None for r in ref["rows"]):
                    print(f"  {bench}: loader-fed ex/s not compared (no dataset here: --data DIR)")
                for a, rows in plan:
                    if args.dry_run:
                        print(f"  would run: {BENCHES[bench].script} {shlex.join(a)}")
                        continue
                    new = rerun(bench, a) or {}
                    if new.get("card") is not None and not same_card(new["card"], card):
                        print(f"  warning: the re-run reports card {new['card']!r}, not {card!r}")
                    for v in compare_rows(rows, new.get("rows", []), args.tolerance):
                        res["verdicts"].append(dict(v, run=ref["name"] if ref["name"] != bench else None,
                                                    path=ref["path"]))
                    if args.out:   # after every process: a run cut off by a time limit keeps what it compared
                        write_json_atomic(args.out, res)
    if args.dry_run:
        return 0
    print(f"\ncard {card}, commit {head}, {date}; ratio = now / reference; SLOWER: worse by more than "
          f"{args.tolerance:.0%}\n" + format_table(res["verdicts"]))
    rc = exit_code(res["verdicts"]) if res["verdicts"] else 2
    if not res["verdicts"]:
        print("check_speed: the references had no row to compare")
    if args.out:
        write_json_atomic(args.out, dict(res, complete=True, exit_code=rc))
        print(f"wrote {args.out}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
