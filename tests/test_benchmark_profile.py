"""benchmarks/profile_step.py: the trace reader on hand-made traces laid out as a GPU's and a CPU's, and one real
profiled train step on the CPU, every kernel joined to the module that made it."""
import os

from benchmarks import profile_step as ps


def _meta(pid, tid, pname, tname):
    return [dict(ph="M", name="process_name", pid=pid, tid=0, args=dict(name=pname)),
            dict(ph="M", name="thread_name", pid=pid, tid=tid, args=dict(name=tname))]


def _x(pid, tid, name, ts, dur, **args):
    return dict(ph="X", pid=pid, tid=tid, name=name, ts=ts, dur=dur, args=args)


def _gpu_meta():
    return (_meta(1, 10, "/host:CPU", "python") + _meta(2, 20, "/device:GPU:0 (pid 2)", "XLA Ops")
            + [dict(ph="M", name="thread_name", pid=2, tid=21, args=dict(name="Stream #13(Compute)")),
               dict(ph="M", name="thread_name", pid=2, tid=22, args=dict(name="XLA Modules"))])


def test_gpu_layout_counts_stream_kernels_once():
    """Device tracks only: the stream's kernels (two kernels of one cuDNN conv add up), not the 'XLA Ops' and
    'XLA Modules' lines that summarise the same work; host events ignored."""
    ev = _gpu_meta() + [
        _x(1, 10, "fusion.1", 0, 500, hlo_op="fusion.1"),                                      # host: ignored
        _x(2, 22, "jit_step(1)", 0, 100),
        _x(2, 20, "fusion.1", 0, 10, hlo_op="fusion.1", hlo_module="jit_step"),               # summary line
        _x(2, 21, "loop_fusion_kernel", 0, 10, hlo_op="fusion.1", hlo_module="jit_step"),
        _x(2, 21, "sm90_xmma_fprop", 15, 20, hlo_op="convolution.2", hlo_module="jit_step"),
        _x(2, 21, "cudnn_reduce", 35, 10, hlo_op="convolution.2", hlo_module="jit_step")]
    ops, source = ps.op_events(dict(traceEvents=ev))
    assert source == "device"
    got = {}
    for n, t in ops:
        got[n] = got.get(n, 0) + t
    assert got == {"fusion.1": 10.0, "convolution.2": 30.0}
    kernels = {"fusion.1": ("fwd", "unet2d", "fusion", 4_000_000, "jit(step)/unet2d/x"),
               "convolution.2": ("bwd", "detector", "custom-call", 2_000_000, "transpose(...)/detector/c")}
    r = ps.attribute(ops, kernels, n_runs=2)
    assert abs(r["kernel_ms_per_run"] - 0.020) < 1e-12 and r["matched_share"] == 1.0      # 40 us over 2 runs
    mods = {(m["module"], m["phase"]): m for m in r["modules"]}
    assert abs(mods[("detector", "bwd")]["ms"] - 0.015) < 1e-12 and abs(mods[("unet2d", "fwd")]["share"] - 0.25) < 1e-12
    top = r["top_kernels"][0]
    assert top["kernel"] == "convolution.2" and abs(top["gb_s"] - 2e6 / 15e-6 / 1e9) < 1e-9   # 2 MB in 15 us


def test_idle_gaps_are_the_span_less_the_union_of_kernels():
    """`idle_gaps`: overlapping kernels (two streams) count once, summary lines and host events not at all; each
    gap is charged to the ops either side of it, largest first, per run."""
    ev = _gpu_meta() + [dict(ph="M", name="thread_name", pid=2, tid=23, args=dict(name="Stream #14(Compute)"))] + [
        _x(1, 10, "host", 0, 500),
        _x(2, 20, "fusion.1", 0, 200, hlo_op="fusion.1"),                                    # summary line
        _x(2, 21, "k", 0, 10, hlo_op="fusion.1"),
        _x(2, 21, "k", 15, 20, hlo_op="convolution.2"),
        _x(2, 21, "k", 35, 10, hlo_op="convolution.2"),
        _x(2, 21, "k", 60, 10, hlo_op="fusion.1"),
        _x(2, 23, "k", 62, 18, hlo_op="fusion.3"),
        _x(2, 21, "MemcpyD2D", 81, 4)]
    r = ps.idle_gaps(dict(traceEvents=ev), n_runs=2)
    assert r["no_hlo_op"] == [dict(name="MemcpyD2D", ms_per_run=0.002, count=1)]
    # busy [0, 10] [15, 45] [60, 80] [81, 85]: 10 + 30 + 20 + 4 = 64 of a span of 85
    assert abs(r["span_ms_per_run"] - 0.0425) < 1e-12 and abs(r["busy_ms_per_run"] - 0.032) < 1e-12
    assert abs(r["idle_ms_per_run"] - 0.0105) < 1e-12 and r["n_gaps"] == 3
    got = [(g["before"], g["after"], round(g["ms_per_run"] * 1e3, 9), g["count"]) for g in r["top_gaps"]]
    assert got == [("convolution.2", "fusion.1", 7.5, 1), ("fusion.1", "convolution.2", 2.5, 1),
                   ("fusion.3", "MemcpyD2D", 0.5, 1)], got
    assert ps.idle_gaps(dict(traceEvents=_meta(1, 10, "/host:CPU", "python")), n_runs=1) == {}


def test_overlapping_stream_kernels_share_the_union():
    """Kernels on a stream that overlap (an early launch) are not nested: the overlap goes to the earlier one,
    and the times sum to the union of the intervals, not less."""
    ev = _gpu_meta() + [
        _x(2, 21, "a", 0, 100, hlo_op="fusion.1"),
        _x(2, 21, "b", 90, 50, hlo_op="convolution.2"),          # starts 10 us before fusion.1 ends
        _x(2, 21, "c", 100, 20, hlo_op="fusion.3"),              # inside convolution.2's interval
        _x(2, 21, "d", 200, 10, hlo_op="fusion.1")]
    ops, source = ps.op_events(dict(traceEvents=ev))
    got = {}
    for n, t in ops:
        got[n] = got.get(n, 0) + t
    assert source == "device" and got == {"fusion.1": 110.0, "convolution.2": 40.0, "fusion.3": 0.0}, got
    r = ps.idle_gaps(dict(traceEvents=ev), n_runs=1)
    assert abs(r["busy_ms_per_run"] * 1e3 - sum(got.values())) < 1e-9


def test_gpu_xla_ops_line_alone_gives_self_times():
    """Only the 'XLA Ops' line names ops: a while op's time less the ops nested in it; names without hlo_op
    args taken up to the first space."""
    ev = _gpu_meta() + [
        _x(2, 20, "fusion.1", 0, 10, hlo_op="fusion.1"),
        _x(2, 20, "while.3", 10, 50, hlo_op="while.3"),
        _x(2, 20, "%convolution.2 = f32[8] custom-call(...)", 15, 30),       # inside the while
        _x(2, 21, "sm90_xmma_fprop", 15, 30)]                                 # a kernel that names no op
    ops, source = ps.op_events(dict(traceEvents=ev))
    got = {}
    for n, t in ops:
        got[n] = got.get(n, 0) + t
    assert source == "device XLA Ops" and got == {"fusion.1": 10.0, "while.3": 20.0, "convolution.2": 30.0}
    r = ps.attribute(ops, {"convolution.2": ("fwd", "dynamics", "custom-call", 0, "")}, n_runs=1)
    assert abs(r["matched_share"] - 0.5) < 1e-12


def test_device_tracks_without_op_names_fall_back_to_kernel_names():
    ev = _meta(2, 21, "/device:GPU:0", "Stream #7") + [_x(2, 21, "ampere_sgemm", 0, 8), _x(2, 21, "ampere_sgemm", 9, 4)]
    ops, source = ps.op_events(dict(traceEvents=ev))
    assert source.startswith("device") and sorted(ops) == [("ampere_sgemm", 4.0), ("ampere_sgemm", 8.0)]


def test_profiled_cpu_train_step_is_attributed_to_modules(tmp_path, monkeypatch):
    for var in ("XLA_FLAGS", "JAX_PLATFORMS"):      # main() adds to them: keep that out of later tests' subprocesses
        monkeypatch.setenv(var, os.environ.get(var, ""))
    r = ps.main(["--small", "--steps", "1", "--warmup", "1", "--top", "5", "--out", str(tmp_path / "p.json")])
    assert r["source"] == "host" and r["kernel_ms_per_run"] > 0 and r["matched_share"] > 0.9
    mods = {m["module"] for m in r["modules"] if m["ms"] > 0}
    assert {"unet2d", "view3d", "agg3d", "detector", "dynamics"} <= mods, mods
    assert (tmp_path / "p.json").stat().st_size > 1000 and r["trace_layout"]["tracks"]
