"""envs.numerics: generated trajectories do not depend on the BLAS kernels or SIMD the CPU offers.

The reference is the tiny dataset the CLI generates (tests/conftest.py). Another OpenBLAS kernel set
(Prescott: no FMA, other summation orders) changes the physics of a chaotic push, so a process that
loaded numpy with it first must still produce the reference, bit for bit; one that asks for it
explicitly (the user's override) gets other trajectories, which shows the check can fail.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from envs import numerics
from tests.envs.test_generate import _arrays   # every .npy of a dataset, by (split, shard, file)

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TINY = os.path.join(REPO, "envs", "configs", "tiny.py")

needs_pin = pytest.mark.skipif(not numerics._applies(), reason="the pin applies to x86-64 CPUs with AVX2 and FMA")

# loads numpy with Prescott's kernels and numpy's widest SIMD, then unsets the variable and generates
_LATE = """
import os, sys
os.environ["OPENBLAS_CORETYPE"] = "Prescott"
import numpy
del os.environ["OPENBLAS_CORETYPE"]
from envs import generate, numerics
assert not numerics.pinned(), numerics.active()
generate.main(["--config", sys.argv[1], "--out", sys.argv[2], "--quiet"])
"""


def _clean_env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in numerics.PINS}
    env.update(extra)
    return env


def _diff(a, b):
    assert a.keys() == b.keys()
    return [k for k in a if not np.array_equal(a[k], b[k])]


@needs_pin
def test_generation_is_pinned_whatever_numpy_loaded_first(tiny_model_data, tmp_path):
    ref = json.loads((tiny_model_data / "manifest.json").read_text())["last_run"]["numerics"]
    assert numerics.pinned(ref) and ref["blas_core"] == "Haswell"
    subprocess.run([sys.executable, "-c", _LATE, TINY, str(tmp_path / "late")], cwd=REPO, env=_clean_env(),
                   check=True, capture_output=True, text=True)
    assert _diff(_arrays(tiny_model_data), _arrays(tmp_path / "late")) == []
    late = json.loads((tmp_path / "late" / "manifest.json").read_text())
    got = late["last_run"]["numerics"]
    assert got["blas_core"] == ref["blas_core"] and got["numpy_simd"] == ref["numpy_simd"]
    assert late["trajectories_sha256"] == json.loads((tiny_model_data / "manifest.json").read_text())["trajectories_sha256"]


@needs_pin
def test_other_blas_kernels_change_the_trajectories(tiny_model_data, tmp_path):
    """The user's explicit OPENBLAS_CORETYPE is kept; Prescott's kernels move the pushed objects."""
    subprocess.run([sys.executable, "-m", "envs.generate", "--config", TINY, "--out", str(tmp_path / "p"), "--quiet"],
                   cwd=REPO, env=_clean_env(OPENBLAS_CORETYPE="Prescott"), check=True, capture_output=True)
    changed = {k[2] for k in _diff(_arrays(tiny_model_data), _arrays(tmp_path / "p"))}
    assert {"obj_pos.npy", "dp.npy"} <= changed
    man = json.loads((tmp_path / "p" / "manifest.json").read_text())
    got = man["last_run"]["numerics"]
    assert got["blas_core"] != "Haswell" and not numerics.pinned(got)
    assert man["trajectories_sha256"] != json.loads((tiny_model_data / "manifest.json").read_text())["trajectories_sha256"]


def test_the_fingerprint_ignores_the_rendering(tiny_model_data, tmp_path):
    """The same trajectories rendered at 32x32 instead of 64x64: every array but the images and cameras
    equal, the fingerprint equal, and it is the hash of those arrays' checksums (recomputed here)."""
    import hashlib
    from envs import generate
    subprocess.run([sys.executable, "-m", "envs.generate", "--config", TINY, "--out", str(tmp_path / "s"), "--quiet",
                    "--config.image_size=(32,32)"], cwd=REPO, check=True, capture_output=True)
    a, b = _arrays(tiny_model_data), _arrays(tmp_path / "s")
    assert set(_diff(a, b)) and {k[2] for k in _diff(a, b)} <= set(generate.IMAGE_FILES)
    ref = json.loads((tiny_model_data / "manifest.json").read_text())
    assert json.loads((tmp_path / "s" / "manifest.json").read_text())["trajectories_sha256"] == ref["trajectories_sha256"]
    h = hashlib.sha256()
    for split in ("test", "train"):
        d = tiny_model_data / split
        for shard in sorted(os.listdir(d)):
            for f in sorted(os.listdir(d / shard)):
                if f.endswith(".npy") and f not in generate.IMAGE_FILES:
                    h.update(f"{split}/{shard}/{f}:{hashlib.sha256((d / shard / f).read_bytes()).hexdigest()}\n".encode())
    assert h.hexdigest() == ref["trajectories_sha256"]


def test_pin_keeps_what_the_user_set(monkeypatch):
    monkeypatch.setattr(numerics, "_applies", lambda: True)
    monkeypatch.setenv("OPENBLAS_CORETYPE", "SkylakeX")
    monkeypatch.setenv("NPY_DISABLE_CPU_FEATURES", "")
    done = numerics.pin()
    assert os.environ["OPENBLAS_CORETYPE"] == "SkylakeX"
    assert done == {"NPY_DISABLE_CPU_FEATURES": numerics.PINS["NPY_DISABLE_CPU_FEATURES"]}
    monkeypatch.delenv("NPY_DISABLE_CPU_FEATURES")
    with numerics.pinned_env() as done:                  # set for the block only, the user's value kept
        assert done == {"NPY_DISABLE_CPU_FEATURES": numerics.PINS["NPY_DISABLE_CPU_FEATURES"]}
        assert os.environ["NPY_DISABLE_CPU_FEATURES"] == numerics.PINS["NPY_DISABLE_CPU_FEATURES"]
    assert "NPY_DISABLE_CPU_FEATURES" not in os.environ and os.environ["OPENBLAS_CORETYPE"] == "SkylakeX"
    monkeypatch.setattr(numerics, "_applies", lambda: False)
    monkeypatch.delenv("OPENBLAS_CORETYPE")
    assert numerics.pin() == {} and "OPENBLAS_CORETYPE" not in os.environ
    assert numerics.pinned({"blas_core": "Zen", "numpy_simd": ["AVX512_SKX"]})   # nothing to pin there


def test_pinned_reads_the_state():
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(numerics, "_applies", lambda: True)
        assert numerics.pinned({"blas_core": "Haswell", "numpy_simd": ["X86_V3"]})
        assert not numerics.pinned({"blas_core": "SkylakeX", "numpy_simd": ["X86_V3"]})
        assert not numerics.pinned({"blas_core": "Haswell", "numpy_simd": ["X86_V3", "X86_V4"]})
        assert not numerics.pinned({"blas_core": "unknown", "numpy_simd": ["X86_V3"]})
    s = numerics.active()
    assert set(s) == {"machine", "blas_core", "numpy_simd", "numpy"} and s["numpy"] == np.__version__


def test_pin_leaves_numpy_alone_where_it_cannot_drop_the_loops(monkeypatch):
    """A numpy whose baseline holds a feature refuses to disable it and would not import; the pin
    probes first (here with this numpy's own baseline) and then sets only OpenBLAS's variable."""
    try:
        from numpy._core._multiarray_umath import __cpu_baseline__
    except ImportError:                                        # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_baseline__
    if not __cpu_baseline__:
        pytest.skip("this numpy has no baseline SIMD to refuse")
    assert not numerics._numpy_takes(__cpu_baseline__[-1])
    assert numerics._numpy_takes(numerics.PINS["NPY_DISABLE_CPU_FEATURES"])
    monkeypatch.setattr(numerics, "_applies", lambda: True)
    monkeypatch.setitem(numerics.PINS, "NPY_DISABLE_CPU_FEATURES", __cpu_baseline__[-1])
    for k in numerics.PINS:
        monkeypatch.delenv(k, raising=False)
    assert numerics.pin() == {"OPENBLAS_CORETYPE": "Haswell"} and "NPY_DISABLE_CPU_FEATURES" not in os.environ
