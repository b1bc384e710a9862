"""Session-wide test setup.

Picks MuJoCo's headless GL backend (``envs.gl.configure_gl``: MUJOCO_GL / PYOPENGL_PLATFORM, only if
unset) before any test module imports mujoco, which reads MUJOCO_GL once at import, and pins the CPU
numerics (``envs.numerics.pin``) before anything imports numpy.
Provides ``tiny_model_data``: the `tiny` dataset, generated once per session with the CLI (and once
for all workers when the suite runs under pytest-xdist, `-n 2`), and one persistent JAX compilation
cache for the session, inherited by every test process and child process: several tests compile the
same tiny train step, and on a 2-core CPU a compile costs tens of seconds.
"""
import fcntl
import json
import os
import subprocess
import sys
import tempfile

import pytest

from envs import gl as _gl
from envs import numerics as _numerics

_gl.configure_gl()
_numerics.pin()   # before numpy loads: in-process generation then runs as the CLI does (envs/numerics.py)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


_CACHE_ENV = {"JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"}


def pytest_configure(config):
    """Session compilation cache: made by the first process (the xdist controller, whose environment
    the workers inherit), unless the caller set JAX_COMPILATION_CACHE_DIR."""
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="gphys_jax_test_cache_")
        for k, v in _CACHE_ENV.items():
            os.environ.setdefault(k, v)
    import jax
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                      int(os.environ.get("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")))


def shared_tmp(tmp_path_factory):
    """A directory shared by all xdist workers of this session (the session's base temp otherwise)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def make_tiny(tmp_path_factory, name: str = "tiny_ref", overrides: tuple = ()):
    """The `tiny` dataset (envs/configs/tiny.py, plus `--config.key=value` overrides) made once per
    session under `name` by the generator CLI, under a file lock so that concurrent xdist workers wait
    for one generation; its stdout in stdout.txt."""
    root = shared_tmp(tmp_path_factory)
    out = root / name
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        m = out / "manifest.json"
        if not (m.exists() and json.loads(m.read_text()).get("complete")):
            p = subprocess.run([sys.executable, "-m", "envs.generate", "--config", "envs/configs/tiny.py",
                                "--out", str(out), "--quiet", *overrides],
                               capture_output=True, text=True, timeout=300, cwd=REPO)
            assert p.returncode == 0, p.stderr
            (out / "stdout.txt").write_text(p.stdout)
    return out


@pytest.fixture(scope="session")
def tiny_model_data(tmp_path_factory):
    """Path of the `tiny` dataset (envs/configs/tiny.py), generated once per session by the CLI.
    Tests must not modify it (copy it first)."""
    return make_tiny(tmp_path_factory)


@pytest.fixture(scope="session")
def tiny_three_push_data(tmp_path_factory):
    """The tiny config with 3 pushes per trajectory and one test trajectory (about 3 s to generate):
    for what differs only from the third push on (skip vs no-skip rollouts). Read-only, as above."""
    return make_tiny(tmp_path_factory, "tiny_3push",
                     ("--config.n_steps=3", "--config.n_trajectories=2", "--config.test_fraction=0.5"))


@pytest.fixture(scope="session")
def tiny_three_object_data(tmp_path_factory):
    """The tiny config with 3 objects per scene (6 trajectories: 5 train, 1 test): for models trained
    on fewer objects (issue 48). Read-only, as above."""
    return make_tiny(tmp_path_factory, "tiny_3obj",
                     ("--config.n_objects=3", "--config.n_trajectories=6", "--config.test_fraction=0.2",
                      "--config.shard_size=6"))


@pytest.fixture(scope="session")
def tiny_one_object_data(tmp_path_factory):
    """The tiny config with 1 object per scene and 12 trajectories (9 train, 3 test): enough pushes for
    a tiny model to learn single-object motion. Read-only, as above."""
    return make_tiny(tmp_path_factory, "tiny_1obj",
                     ("--config.n_objects=1", "--config.n_trajectories=12", "--config.test_fraction=0.25",
                      "--config.shard_size=6"))
