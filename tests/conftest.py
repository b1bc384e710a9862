"""Session-wide test setup.

Picks MuJoCo's headless GL backend (``envs.gl.configure_gl``: MUJOCO_GL / PYOPENGL_PLATFORM, only if
unset) before any test module imports mujoco, which reads MUJOCO_GL once at import.
Provides ``tiny_model_data``: the `tiny` dataset, generated once per session with the CLI.
"""
import json
import os
import subprocess
import sys

import pytest

from envs import gl as _gl

_gl.configure_gl()

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="session")
def tiny_model_data(tmp_path_factory):
    """Path of the `tiny` dataset (envs/configs/tiny.py), generated once per session by the CLI."""
    out = tmp_path_factory.getbasetemp() / "tiny_model_data"
    m = out / "manifest.json"
    if not (m.exists() and json.loads(m.read_text()).get("complete")):
        p = subprocess.run([sys.executable, "-m", "envs.generate", "--config", "envs/configs/tiny.py",
                            "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300, cwd=REPO)
        assert p.returncode == 0, p.stderr
    return out
