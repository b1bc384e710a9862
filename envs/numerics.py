"""Pin the CPU numerics that make generated data depend on the machine.

A push trajectory is chaotic: a one-ulp difference in an arm command (the IK's small linear algebra,
`envs.arm`) or in an object's placement changes where the contacts go and so the whole trajectory.
Two per-CPU choices change such bits with the same packages installed:

- OpenBLAS (numpy's and scipy's BLAS and LAPACK) picks its kernels for the CPU it runs on
  (Haswell, SkylakeX, Zen, SapphireRapids, ...), and kernels sum in different orders;
- numpy dispatches its loops to the widest SIMD the CPU has (AVX2, AVX-512).

Both are read once, when the library loads, from ``OPENBLAS_CORETYPE`` and
``NPY_DISABLE_CPU_FEATURES``. :func:`pin` sets them, where unset, to what every x86-64 CPU with AVX2
and FMA runs the same way: OpenBLAS's Haswell kernels, numpy without its AVX-512 loops (where this
Python's numpy can run without them: one with AVX-512 in its baseline keeps them). It must run
before numpy is first imported in the process: ``python -m envs.generate`` calls it first thing, and
the processes it spawns inherit the variables. A process that loaded numpy first keeps its numerics:
:func:`active` says what a process runs with, :func:`pinned` whether that is the pinned set, and
``envs.generate.generate`` called in such a process runs its trajectories in a spawned process
started under :func:`pinned_env` (the variables set for the spawn only, so that the caller's other
children, e.g. a training loader, keep the CPU's full SIMD); it records :func:`active` in
``manifest.json`` (``last_run.numerics``).

What this does not pin: the package versions themselves (another numpy or MuJoCo build may round
differently; ``pyproject.toml`` pins them for this project's environment), non-x86 CPUs and x86 CPUs
without AVX2 (left as they are), and rendering (pixels may differ between OpenGL drivers; the
physics, and so every label, does not depend on them).
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import platform
import sys

__all__ = ["PINS", "pin", "pinned_env", "active", "pinned"]

# numpy's AVX-512 dispatch targets across numpy 1.2x-2.x (names a version does not know are ignored
# with an ImportWarning, hidden by default)
_NPY_AVX512 = ("X86_V4 AVX512_ICL AVX512_SPR AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX "
               "AVX512_CLX AVX512_CNL")
PINS = {"OPENBLAS_CORETYPE": "Haswell", "NPY_DISABLE_CPU_FEATURES": _NPY_AVX512}


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _applies() -> bool:
    """x86-64 Linux with AVX2 and FMA: the CPUs that run the pinned set."""
    return platform.machine() in ("x86_64", "AMD64") and {"avx2", "fma"} <= _cpu_flags()


def pin() -> dict:
    """Set `PINS` in os.environ where unset or empty (x86-64 with AVX2 and FMA only) -> the variables set
    now (empty when none was). Has no effect on a numpy already loaded in this process (see `pinned`)."""
    if not _applies():
        return {}
    done = {}
    for k, v in PINS.items():
        if not os.environ.get(k) and (k != "NPY_DISABLE_CPU_FEATURES" or _numpy_takes(v)):
            os.environ[k] = v
            done[k] = v
    return done


def _numpy_takes(features: str) -> bool:
    """Whether this Python's numpy imports with NPY_DISABLE_CPU_FEATURES=features (a numpy built with
    AVX-512 in its baseline refuses to disable it, and would not import at all)."""
    import subprocess
    env = dict(os.environ, NPY_DISABLE_CPU_FEATURES=features)
    try:
        return subprocess.run([sys.executable, "-c", "import numpy"], env=env, capture_output=True,
                              timeout=120).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


@contextlib.contextmanager
def pinned_env():
    """`pin` for the duration of the block (processes started in it inherit the variables), then the
    variables it set removed again."""
    done = pin()
    try:
        yield done
    finally:
        for k in done:
            os.environ.pop(k, None)


def _blas_core() -> str:
    """The kernel set numpy's bundled OpenBLAS runs with ('unknown' where it cannot be asked)."""
    try:
        import numpy
    except ImportError:
        return "unknown"
    base = os.path.dirname(numpy.__file__)
    libs = sorted(glob.glob(base + ".libs/*openblas*.so*") + glob.glob(os.path.join(base, ".libs", "*openblas*.so*")))
    for lib in libs:
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename",
                     "openblas_get_corename64_", "openblas_get_corename"):
            f = getattr(handle, name, None)
            if f is not None:
                f.restype = ctypes.c_char_p
                return f().decode()
    return "unknown"


def active() -> dict:
    """What this process computes with: {'machine', 'blas_core' (OpenBLAS kernels, or 'unknown'),
    'numpy_simd' (numpy's dispatch targets enabled here, sorted), 'numpy'}. Imports numpy."""
    import numpy
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:                                    # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    simd = sorted(k for k in __cpu_dispatch__ if __cpu_features__.get(k))
    return {"machine": platform.machine(), "blas_core": _blas_core(), "numpy_simd": simd,
            "numpy": numpy.__version__}


def pinned(state: dict | None = None) -> bool:
    """Whether `state` (default: `active()`) is the pinned set: OpenBLAS's Haswell kernels and no numpy
    AVX-512 loop (False for a BLAS that cannot be asked: it may pick kernels per CPU too). True where
    the pin does not apply (non-x86 or no AVX2): nothing to pin there."""
    if not _applies():
        return True
    s = active() if state is None else state
    avx512 = set(_NPY_AVX512.split())
    return s["blas_core"] == PINS["OPENBLAS_CORETYPE"] and not (set(s["numpy_simd"]) & avx512)


if __name__ == "__main__":                                 # python -m envs.numerics: what this process runs
    pin()
    print(active(), "pinned" if pinned() else "not pinned", file=sys.stdout)
