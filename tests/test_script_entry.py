"""Every script whose docstring says to run it as `python <path>` starts that way from the repository root in a
clean environment (no PYTHONPATH): its imports of the repository's own packages resolve, and `--help` prints
its usage. The device runner sets PYTHONPATH, so only this check sees a script that needs it."""
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT_DIRS = ("benchmarks", "studies")


def _path_scripts() -> list[str]:
    """The scripts (relative paths) whose own text shows them run as `python <their path>`."""
    out = []
    for d in SCRIPT_DIRS:
        for name in sorted(os.listdir(os.path.join(ROOT, d))):
            rel = f"{d}/{name}"
            if not name.endswith(".py"):
                continue
            text = open(os.path.join(ROOT, rel)).read()
            if "__main__" in text and re.search(rf"python3? {re.escape(rel)}\b", text):
                out.append(rel)
    return out


def test_path_scripts_found():
    scripts = _path_scripts()
    assert "benchmarks/bench_mpc.py" in scripts and "benchmarks/bench_train.py" in scripts, scripts


def test_path_scripts_start_without_pythonpath():
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["JAX_PLATFORMS"] = "cpu"
    procs = {s: subprocess.Popen([sys.executable, s, "--help"], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True) for s in _path_scripts()}
    failed = {}
    for s, p in procs.items():
        out, _ = p.communicate(timeout=300)
        if p.returncode != 0 or "usage:" not in out:
            failed[s] = out[-400:]
    assert not failed, failed
