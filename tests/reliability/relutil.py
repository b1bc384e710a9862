"""Shared helpers and fixtures of the fault-injection suite (docs/RELIABILITY.md).

`tiny_ref` (conftest.py): the `envs/configs/tiny.py` dataset made once per session by the generator
CLI, the same one as tests/conftest.py's `tiny_model_data`. `traj_bytes(root)`: every trajectory of
a dataset, keyed by its global index, as raw bytes per array, read through `envs.dataset.Dataset`
with eager checksums.
"""
import os
import subprocess
import sys

import numpy as np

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
