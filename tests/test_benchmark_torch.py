"""benchmarks/bench_torch.py's agreement check on the CPU, where torch is importable (GPHYS_TORCH_SITE=DIR adds
a site-packages that holds it; torch is no dependency of the package, so CI skips this): given the JAX
parameters, the PyTorch twin (benchmarks/torch_twin.py) computes ours' scene memory, object crops, push-frame
turn, action fields and predicted motion as JAX does, and its crop and turn, fed JAX's own M and crops,
sample as geometry.trilinear does. Agreement only: tests never time. The gradient check (the script's
default) is left out here: compiling the backward pass would cost more than the rest of the test."""
import json
import os
import subprocess
import sys

import pytest

SITE = os.environ.get("GPHYS_TORCH_SITE", "")
if SITE and SITE not in sys.path:
    sys.path.append(SITE)
pytest.importorskip("torch")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_small_check_torch_twin_agrees_with_jax(tmp_path):
    out = tmp_path / "torch_small.json"
    cmd = [sys.executable, os.path.join(REPO, "benchmarks", "bench_torch.py"), "--small", "--check-only",
           "--no-check-grads", "--out", str(out)] + (["--torch-site", SITE] if SITE else [])
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    res = json.loads(out.read_text())
    chk = res["check"]
    assert res["complete"] and res["small"] and res["rows"] == [] and chk["failures"] == []
    assert chk["params_jax"] == chk["params_torch"] > 2_000_000
    # f32 on the CPU: the same sums in another order
    for name in ("rel_err_crop_alone", "rel_err_turn_alone", "rel_err_fields_alone", "rel_err_fields", "rel_err_yaw"):
        assert chk[name] < 1e-5, (name, chk[name])
    for name in ("rel_err_M", "rel_err_crops", "rel_err_turned", "rel_err_dp", "rel_err_dq", "rel_err_motion"):
        assert chk[name] < 1e-4, (name, chk[name])
    assert "rel_err_grads" not in chk
