"""Shared helpers and fixtures of the fault-injection suite (docs/RELIABILITY.md).

`tiny_ref`: the `envs/configs/tiny.py` dataset made once per session by the generator CLI, at the
same place and in the same way as tests/envs/test_generate.py's `tiny_dataset` (so a session running
both suites generates it once). `traj_bytes(root)`: every trajectory of a dataset, keyed by its
global index, as raw bytes per array, read through `envs.dataset.Dataset` with eager checksums.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from envs import gl as _gl

_gl.configure_gl()

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TINY = os.path.join(REPO, "envs", "configs", "tiny.py")
TINY_TRAIN = os.path.join(REPO, "experiments", "configs", "tiny.py")


def sub_env(**extra) -> dict:
    """Environment for child processes: the repo importable, JAX on the CPU, no progress noise."""
    env = dict(os.environ)
    env["PYTHONPATH"] = REPO + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env.setdefault("JAX_PLATFORMS", "cpu")
    env.update({k: str(v) for k, v in extra.items()})
    return env


def gen_cli(out, *extra, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "envs.generate", "--config", TINY, "--out", str(out), "--quiet",
                             *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=sub_env(), **kw)


def make_tiny_ref(tmp_path_factory):
    out = tmp_path_factory.getbasetemp() / "tiny_ref"
    m = out / "manifest.json"
    if not (m.exists() and json.loads(m.read_text()).get("complete")):
        p = gen_cli(out)
        so, se = p.communicate(timeout=300)
        assert p.returncode == 0, se
        (out / "stdout.txt").write_text(so)
    return out


def traj_bytes(root) -> dict:
    """{global trajectory index: {array name: (dtype, shape, bytes)}} over both splits."""
    from envs.dataset import Dataset
    out = {}
    for split in ("train", "test"):
        ds = Dataset(root, split, verify="eager")
        for t in range(ds.n_trajectories):
            tr = ds.trajectory(t)
            i = int(tr["traj_index"])
            assert i not in out
            out[i] = {k: (v.dtype.str, v.shape, np.ascontiguousarray(v).tobytes()) for k, v in tr.items()}
    return out
