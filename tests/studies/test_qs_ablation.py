"""studies/qs_ablation.sh refuses malformed arguments in one line, before it generates or trains anything
(a real run trains the quickstart model several times: minutes, so not in the suite)."""
import os
import subprocess

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _run(*args, cwd):
    return subprocess.run(["bash", os.path.join(REPO, "studies/qs_ablation.sh"), *args], capture_output=True,
                          text=True, timeout=60, cwd=cwd)


def test_usage_and_malformed_arms_are_refused(tmp_path):
    p = _run(str(tmp_path / "out"), "0", "base=", cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.startswith("usage: bash studies/qs_ablation.sh OUT"), p.stderr
    p = _run(str(tmp_path / "out"), "0", "base=", "no equals sign", cwd=tmp_path)
    assert p.returncode == 2 and p.stderr.strip() == "error: arm 'no equals sign' is not NAME=ARGS", p.stderr
    p = _run(str(tmp_path / "out"), "0", "base=", "a/b=--config.seed=1", cwd=tmp_path)
    assert p.returncode == 2 and "is not NAME=ARGS" in p.stderr
    assert not (tmp_path / "out" / "data_qs").exists()
