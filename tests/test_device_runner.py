"""scripts/device/run.sh on this CPU machine, with the device's tools stubbed (dpkg, ldconfig, nvidia-smi, pip):
its syntax, the scripts it names, stage-name checks before anything runs, and one benchmark stage end to end
(result JSON, context, merged bench.json, the packed tarball, the mark that skips it on a later call);
scripts/device/ship.sh moving a trained run out of one call and into another."""
import json
import os
import re
import subprocess
import sys
import tarfile

import pytest

RUNNER = "scripts/device/run.sh"
SHELL = [RUNNER, "scripts/device/common.sh", "scripts/device/extra-wheels.sh", "scripts/device/ship.sh",
         "studies/head_stride.sh"]


@pytest.mark.parametrize("path", SHELL)
def test_shell_syntax(path):
    p = subprocess.run(["bash", "-n", path], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr


def test_every_script_the_runner_names_exists():
    text = open(RUNNER).read()
    scripts = re.findall(r"script=([^\s;]+)", text)
    assert len(scripts) == len(re.findall(r"^\s+(\w+)\)\s+cap=", text, re.M)) >= 10
    assert [s for s in scripts if not os.path.isfile(s)] == []


@pytest.fixture
def device(tmp_path):
    """Environment for run.sh: stub device tools first on PATH, python3 = this interpreter, OUT and WORK in tmp."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    for name, body in {"dpkg": "exit 0", "ldconfig": "exit 0",
                       "nvidia-smi": 'echo "name, memory.total [MiB], driver_version"; echo "stub, 0 MiB, 0"',
                       "python3": f'[ "$1" = -m ] && [ "$2" = pip ] && exit 0\nexec {sys.executable} "$@"'}.items():
        (bin_ / name).write_text(f"#!/bin/sh\n{body}\n")
        (bin_ / name).chmod(0o755)
    env = dict(os.environ, PATH=f"{bin_}:{os.environ['PATH']}", OUT=str(tmp_path / "out"), WORK=str(tmp_path / "work"),
               SITE=str(tmp_path / "site"), T="200")
    return env, tmp_path


def _run(env, *args):
    return subprocess.run(["bash", RUNNER, *args], capture_output=True, text=True, env=env, timeout=300)


def test_usage_and_bad_stages_fail_before_any_stage_runs(device):
    env, tmp = device
    p = _run(env, "-h")
    assert p.returncode == 0 and "run.sh STAGE" in p.stdout and "tables1" in p.stdout
    assert _run(env).returncode == 2
    p = _run(env, "data1", "nosuch")
    assert p.returncode == 2 and "unknown stage 'nosuch'" in p.stderr and "== " not in p.stdout
    p = _run(env, "bench_geometry", "data1", "--", "--small")                 # ARGS for two programs
    assert p.returncode == 2 and "several programs" in p.stderr
    assert not os.path.exists(tmp / "work" / "bench" / "bench_geometry.json")


@pytest.mark.slow
def test_a_benchmark_stage_end_to_end(device):
    env, tmp = device
    p = _run(dict(env, TAG="small"), "bench_geometry", "--", "--small", "--n", "1")
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    work, out = tmp / "work", tmp / "out"
    res = json.loads((work / "bench" / "bench_geometry_small.json").read_text())
    assert json.loads((out / "bench.json").read_text())["bench_geometry_small"] == res
    assert "other_gpu_processes" in json.loads((work / "bench" / "bench_geometry_small.context.json").read_text())
    with tarfile.open(out / "repro.tgz") as t:
        assert "./bench/bench_geometry_small.json" in t.getnames()
    assert "stub" in (out / "gpu.txt").read_text() and (work / "bench" / "bench_geometry_small.done").exists()


def test_the_numerics_stage_prints_the_fingerprint_the_manifest_holds(device, tiny_model_data):
    """run.sh numerics: the machine's BLAS kernels and numpy SIMD, then the tiny config generated afresh,
    whose fingerprint is the reference tiny dataset's (the same physics) and is printed in the call's log."""
    env, tmp = device
    env = {k: v for k, v in env.items() if k not in ("OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")}
    p = _run(env, "numerics")
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    man = json.loads((tmp / "work" / "numerics_tiny" / "manifest.json").read_text())
    ref = json.loads((tiny_model_data / "manifest.json").read_text())
    assert man["trajectories_sha256"] == ref["trajectories_sha256"]
    assert f"trajectories fingerprint {man['trajectories_sha256'][:16]}" in p.stdout
    assert "blas_core" in p.stdout and (tmp / "work" / "bench" / "numerics.done").exists()


def test_eval_beside_control_runs_every_stage_then_report(device):
    """eval2_control2: control2 then control2_keep (in that order) beside eval2, report last, each given ARGS."""
    env, tmp = device
    calls = tmp / "calls"
    (tmp / "bin" / "python3").write_text(
        "#!/bin/sh\n[ \"$1\" = -m ] && [ \"$2\" = pip ] && exit 0\n"
        f"[ \"$1\" = -m ] && [ \"$2\" = experiments.reproduce ] && {{ echo \"$*\" >> {calls}; exit 0; }}\n"
        f"exec {sys.executable} \"$@\"\n")
    p = _run(env, "eval2_control2", "--", "--models", "ours,xyz")
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    stages = [re.search(r"--stages (\S+)", line).group(1) for line in calls.read_text().splitlines()]
    assert sorted(stages[:3]) == ["control2", "control2_keep", "eval2"] and stages[3:] == ["report"]
    assert stages.index("control2") < stages.index("control2_keep")
    assert all("--models ours,xyz" in line for line in calls.read_text().splitlines())


@pytest.mark.slow
def test_ship_moves_a_trained_run_out_and_back_in(device, tiny_model_data):
    """ship.sh out -> unpack -> in with a real tiny run: the pieces fit the returned-file limit, the carry plan
    names the run, the imported run is the selected step (eval-only marker, final metrics), a damaged piece
    and an $OUT already full are refused."""
    env, tmp = device
    run = tmp / "work" / "runs" / "1obj_xyz_s0"
    p = subprocess.run([sys.executable, "-m", "experiments.train", "--config", "experiments/configs/tiny.py",
                        f"--config.data.path={tiny_model_data}", "--config.model.kind=xyz", "--config.train.steps=4",
                        "--config.eval.every=2", "--config.checkpoint.every=2", "--config.eval.num_views=(2,)",
                        "--workdir", str(run)], capture_output=True, text=True, timeout=300, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    ship = ["bash", "scripts/device/ship.sh"]
    p = subprocess.run([*ship, "out", "--eval-only", "1obj_xyz_s0"], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    pieces = sorted((tmp / "out").glob("ship.tar.*"))
    assert pieces and all(f.stat().st_size <= 15 * 2 ** 20 for f in pieces)
    dest = tmp / "carried"
    p = subprocess.run([*ship, "unpack", str(tmp / "out"), str(dest)], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0 and f'"{dest}/1obj_xyz_s0"' in p.stdout, p.stdout + p.stderr
    env2 = dict(env, WORK=str(tmp / "work2"))
    p = subprocess.run([*ship, "in", str(dest)], capture_output=True, text=True, env=env2, timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    moved = tmp / "work2" / "runs" / "1obj_xyz_s0"
    assert (moved / "eval_only.json").exists() and (moved / "final_metrics.json").exists()
    step = json.loads((run / "final_metrics.json").read_text())["step"]
    assert [d.name for d in (moved / "best").iterdir() if d.name.isdigit()] == [str(step)]
    part = next(dest.glob("*/*.part000"))
    part.write_bytes(bytes([part.read_bytes()[0] ^ 1]) + part.read_bytes()[1:])
    p = subprocess.run([*ship, "in", str(dest)], capture_output=True, text=True, env=dict(env, WORK=str(tmp / "w3")),
                       timeout=300)
    assert p.returncode != 0 and "damaged part" in p.stderr
    for i in range(8):                          # $OUT already holds 8 files: nothing more would come back
        (tmp / "out" / f"f{i}").write_text("x")
    p = subprocess.run([*ship, "out", "1obj_xyz_s0"], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 1 and "do not come back" in p.stderr


def test_setups_at_once_install_the_wheels_once_and_a_later_one_skips_them(device):
    """Two setups at once (an evaluation started beside training) take turns at SITE, and a setup whose
    wheels SITE already holds installs nothing; other wheels are installed again."""
    env, tmp = device
    tree, log = tmp / "tree", tmp / "pip.log"
    (tree / ".whl").mkdir(parents=True)
    (tree / ".whl" / "fake-1.0-py3-none-any.whl").write_bytes(b"x")
    (tmp / "bin" / "python3").write_text(
        f'#!/bin/sh\nif [ "$1" = -m ] && [ "$2" = pip ]; then echo start >> {log}; sleep 1; echo end >> {log}; '
        f'exit 0; fi\nexec {sys.executable} "$@"\n')
    setup = ["bash", "-c", f"source {os.path.abspath('scripts/device/common.sh')} > /dev/null"]
    procs = [subprocess.Popen(setup, cwd=tree, env=env, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0], [p.stderr.read()[-2000:] for p in procs]
    assert log.read_text().split() == ["start", "end"]           # once, and never two at a time
    subprocess.run(setup, cwd=tree, env=env, check=True, timeout=120)
    assert log.read_text().split() == ["start", "end"]
    (tree / ".whl" / "fake-1.0-py3-none-any.whl").write_bytes(b"xy")   # another build of the wheel
    subprocess.run(setup, cwd=tree, env=env, check=True, timeout=120)
    assert log.read_text().split() == ["start", "end"] * 2


def test_mjx_wheel_travels_apart_and_the_mjx_stages_say_so(device):
    """.whl-mjx/ (extra-wheels.sh moves the mujoco-mjx wheel there) is installed with .whl when carried; a stage
    that runs MJX on a machine without it stops in seconds with what to carry."""
    env, tmp = device
    tree, log = tmp / "tree", tmp / "pip.log"
    for d, name in ((".whl", "fake-1.0-py3-none-any.whl"), (".whl-mjx", "fake_mjx-1.0-py3-none-any.whl")):
        (tree / d).mkdir(parents=True)
        (tree / d / name).write_bytes(b"x")
    (tmp / "bin" / "python3").write_text(
        f'#!/bin/sh\nif [ "$1" = -m ] && [ "$2" = pip ]; then echo "$@" >> {log}; exit 0; fi\nexec {sys.executable} "$@"\n')
    setup = ["bash", "-c", f"source {os.path.abspath('scripts/device/common.sh')} > /dev/null"]
    subprocess.run(setup, cwd=tree, env=env, check=True, timeout=120)
    assert ".whl/fake-1.0" in log.read_text() and ".whl-mjx/fake_mjx-1.0" in log.read_text()
    fake = tmp / "site" / "mujoco"            # a mujoco without mjx, first on the path the runner sets
    (fake / "mjx").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "mjx" / "__init__.py").write_text("raise ImportError('no mjx here')")
    p = _run(env, "control_mjx")
    assert p.returncode == 2 and "stage control_mjx runs MJX" in p.stderr and "carry .whl-mjx too" in p.stderr
