"""benchmarks/check_speed.py on injected figures (no benchmark runs, no timing asserted): the verdicts, the
choice of reference by card and date, the commands a reference row is re-run with, and the exit codes."""
import json
import time

from benchmarks import check_speed as cs

TRAIN_ROWS = [dict(kind="ours", precision="bf16", batch=32, unroll=1, examples_per_s=1000.0,
                   loader_examples_per_s=980.0, loader_workers=2),
              dict(kind="ours", precision="f32", batch=32, unroll=1, examples_per_s=600.0)]
MPC_ROWS = [dict(model="ours", method="random", N=1024, H=5, rollout_chunk=256, plan_ms=60.0, perceive_ms=5.0,
                 conv_impl="fold", shift_impl="gather"),
            dict(model="ours", method="random", N=1024, H=1, rollout_chunk=256, plan_ms=13.0, perceive_ms=5.0,
                 conv_impl="fold", shift_impl="gather"),
            dict(model="analytic", method="cem", N=256, H=5, rollout_chunk=0, plan_ms=2.0, perceive_ms=None)]


def _train_run(rows=TRAIN_ROWS, **kw):
    return dict(dict(config="/elsewhere/experiments/configs/paper_1obj.py", steps=10, warmup=2, conv_impl="fold",
                     fold_s2="auto", pad_channels=0, data=None, rows=rows), **kw)


def _scaled(rows, f):
    """Rows as a re-run would give them, every figure f times as fast (f < 1: slower)."""
    out = []
    for r in rows:
        r = dict(r)
        for k in ("examples_per_s", "loader_examples_per_s"):
            if k in r:
                r[k] *= f
        for k in ("plan_ms", "perceive_ms"):
            if r.get(k) is not None:
                r[k] /= f
        out.append(r)
    return out


def _verdicts(ref, new, tol=0.1):
    return {(v["row"], v["metric"]): v["verdict"] for v in cs.compare_rows(ref, new, tol)}


def test_verdicts_per_metric_direction():
    assert set(_verdicts(TRAIN_ROWS + MPC_ROWS, _scaled(TRAIN_ROWS + MPC_ROWS, 0.8)).values()) == {"SLOWER"}
    assert set(_verdicts(TRAIN_ROWS + MPC_ROWS, _scaled(TRAIN_ROWS + MPC_ROWS, 0.95)).values()) == {"ok"}
    assert set(_verdicts(TRAIN_ROWS + MPC_ROWS, _scaled(TRAIN_ROWS + MPC_ROWS, 1.25)).values()) == {"faster"}
    v = cs.judge(60.0, 72.0, False, 0.1)                    # 20% more ms: slower by 0.2
    assert v["verdict"] == "SLOWER" and abs(v["slower_by"] - 0.2) < 1e-12 and abs(v["ratio"] - 1.2) < 1e-12
    assert cs.judge(1000.0, 850.0, True, 0.2)["verdict"] == "ok"   # the tolerance decides
    assert cs.judge(1000.0, None, True, 0.1)["verdict"] == "MISSING"


def test_rows_matched_by_key_and_what_is_compared():
    got = _verdicts(TRAIN_ROWS + MPC_ROWS, _scaled(TRAIN_ROWS + MPC_ROWS, 1.0))
    assert got == {("ours bf16 bs 32", "examples_per_s"): "ok", ("ours bf16 bs 32", "loader_examples_per_s"): "ok",
                   ("ours f32 bs 32", "examples_per_s"): "ok",
                   ("ours random N=1024 H=5 chunk=256", "plan_ms"): "ok",
                   ("ours", "perceive_ms"): "ok",                                      # once per model
                   ("ours random N=1024 H=1 chunk=256", "plan_ms"): "ok",
                   ("analytic cem N=256 H=5 chunk=0", "plan_ms"): "ok"}          # no perception figure: none compared
    # loader-fed figures only where both sides have them; a row the re-run lacks (or failed) is MISSING
    no_loader = [{k: v for k, v in r.items() if k != "loader_examples_per_s"} for r in TRAIN_ROWS]
    assert ("ours bf16 bs 32", "loader_examples_per_s") not in _verdicts(TRAIN_ROWS, no_loader)
    failed = [dict(kind="ours", precision="f32", batch=32, unroll=1, error="OOM")]
    assert _verdicts(TRAIN_ROWS, failed) == {("ours bf16 bs 32", "examples_per_s"): "MISSING",
                                             ("ours f32 bs 32", "examples_per_s"): "MISSING"}
    swapped = [dict(TRAIN_ROWS[0], examples_per_s=600.0), dict(TRAIN_ROWS[1], examples_per_s=1000.0)][::-1]
    assert _verdicts(TRAIN_ROWS, swapped)[("ours bf16 bs 32", "examples_per_s")] == "SLOWER"   # by key, not order
    assert cs.compare_rows([dict(TRAIN_ROWS[0], error="OOM")], TRAIN_ROWS, 0.1) == []   # no reference figure


def _write(path, doc):
    path.write_text(json.dumps(doc))
    return str(path)


def _stamp(s: float) -> str:
    """A benchmark context's 'started' stamp, `s` seconds after an arbitrary fixed instant."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(1.8e9 + s))


def test_pick_reference_by_card_then_date(tmp_path):
    new = _write(tmp_path / "new.json", {"bench_train.context": {"started": _stamp(86400)},
                                         "bench_train": _train_run(card="NVIDIA H200")})
    old = _write(tmp_path / "old.json", {"bench_train.context": {"started": _stamp(0)},
                                         "bench_train": _train_run(), "bench_mpc": dict(rows=MPC_ROWS, small=False),
                                         "bench_mpc.context": {"started": _stamp(300)}})
    legacy = _write(tmp_path / "legacy.json", {"card": "name, memory.total [MiB]\nNVIDIA H100 80GB HBM3, 81559 MiB",
                                               "calls": [{"commit": "abc1234", "steps": {"train": _train_run()}}]})
    enc = _write(tmp_path / "enc.json", {"rows": [dict(framework="jax", precision="f32", examples_per_s=1.0)]})
    files = [new, old, legacy, enc, str(tmp_path / "absent.json")]
    got = cs.pick_reference(files, "nvidia  h200")                  # card names compare up to case and spacing
    assert list(got) == ["bench_train"] and [r["path"] for r in got["bench_train"]] == [new]
    # a file without a card gets one from --card-of; per benchmark, the newest file that has a run on the card
    got = cs.pick_reference(files, "NVIDIA H200", {old: "NVIDIA H200"})
    assert got["bench_train"][0]["path"] == new and got["bench_mpc"][0]["path"] == old
    assert got["bench_mpc"][0]["date"] == _stamp(300)
    assert cs.pick_reference(files, "NVIDIA H100 80GB HBM3") == {}    # the legacy card string names no card exactly
    got = cs.pick_reference(files, "NVIDIA H100 80GB HBM3", {legacy: "NVIDIA H100 80GB HBM3"})["bench_train"]
    assert [(r["name"], r["commit"], len(r["rows"])) for r in got] == [("train", "abc1234", 2)]


def test_runs_marked_rerun_false_are_not_references():
    """A run recorded with `"rerun": false` (its code was not the commit's) is no reference; its siblings are."""
    doc = {"card": "NVIDIA H200", "bench_train": _train_run(),
           "bench_train_ab": _train_run(rows=TRAIN_ROWS[:1], rerun=False)}
    assert [r["name"] for r in cs.find_runs(doc)] == ["bench_train"]
    doc["bench_train_ab"]["rerun"] = True
    assert [r["name"] for r in cs.find_runs(doc)] == ["bench_train", "bench_train_ab"]


def test_rerun_plan_uses_the_recorded_configuration(tmp_path):
    ref = dict(bench="bench_train", run=_train_run(data=str(tmp_path)), rows=TRAIN_ROWS)
    (bf16, rows0), (f32, rows1) = cs.rerun_plan(ref)
    assert rows0 == [TRAIN_ROWS[0]] and rows1 == [TRAIN_ROWS[1]]      # one process per row
    assert bf16[:2] == ["--config", f"{cs.ROOT}/experiments/configs/paper_1obj.py"]   # the repo's, by name
    assert bf16[2:] == ["--steps", "10", "--warmup", "2", "--pad-channels", "0", "--conv-impl", "fold", "--fold-s2",
                        "auto", "--kinds", "ours", "--dtypes", "bf16", "--batch-sizes", "32", "--unroll", "1",
                        "--data", str(tmp_path), "--loader-workers", "2"]   # the run's data folder exists here
    assert "--data" not in f32                                        # its reference has no loader-fed figure
    assert "--data" not in cs.rerun_plan(dict(ref, run=_train_run(data="/nonexistent")))[0][0]
    mpc = cs.rerun_plan(dict(bench="bench_mpc", run=dict(rows=MPC_ROWS, small=True), rows=MPC_ROWS))
    assert mpc == [(["--models", "ours", "--conv-impl", "fold", "--shift-impl", "gather", "--small",
                     "--candidates", "1024"], MPC_ROWS[:2]),
                   (["--models", "analytic", "--small", "--candidates", "256"], MPC_ROWS[2:])]


def test_main_exit_codes_on_injected_figures(tmp_path, capsys):
    ref = _write(tmp_path / "ref.json", {"bench_train": _train_run(), "bench_mpc": dict(rows=MPC_ROWS, small=False)})
    calls = []

    def rerun_at(f):
        def rerun(bench, args):
            calls.append((bench, args))
            return dict(card="Test Card", rows=_scaled(TRAIN_ROWS if bench == "bench_train" else MPC_ROWS, f))
        return rerun

    argv = ["--against", ref, "--card", "Test Card", "--card-of", f"{ref}=Test Card"]
    out = tmp_path / "check.json"
    assert cs.main(argv + ["--out", str(out)], rerun=rerun_at(0.8)) == 1          # 20% slower: fails
    text = capsys.readouterr().out
    assert "| ours bf16 bs 32, ex/s | 1000.0 | 800.0 | 0.800 | SLOWER |" in text and "card Test Card" in text
    assert [b for b, _ in calls] == ["bench_train"] * 2 + ["bench_mpc"] * 2        # one process per train row / model
    res = json.loads(out.read_text())
    assert res["complete"] and res["exit_code"] == 1 and {v["verdict"] for v in res["verdicts"]} == {"SLOWER"}
    assert cs.main(argv, rerun=rerun_at(0.95)) == 0
    assert cs.main(argv + ["--tolerance", "0.3"], rerun=rerun_at(0.8)) == 0
    assert cs.main(argv + ["--benches", "bench_mpc"], rerun=lambda b, a: None) == 1   # no figure: MISSING
    capsys.readouterr()
    assert cs.main(["--against", ref, "--card", "Other Card"], rerun=rerun_at(1.0)) == 2
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 and "no bench_train/bench_mpc reference for card 'Other Card'" in lines[0]
    assert cs.main(argv + ["--dry-run"], rerun=None) == 0 and "would run: bench_mpc.py --models ours" in \
        capsys.readouterr().out
