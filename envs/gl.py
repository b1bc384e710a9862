"""Pick MuJoCo's headless OpenGL backend before MuJoCo's rendering is imported.

MuJoCo's Python package reads ``MUJOCO_GL`` once, when ``import mujoco`` runs
(``mujoco/rendering/classic/gl_context.py``), so the choice must be made before the first
``import mujoco`` anywhere in the process. ``envs/scene.py``, ``envs/render.py`` and
``tests/conftest.py`` call :func:`configure_gl` at import time, before they import mujoco.

Rules (first match wins):

1. ``MUJOCO_GL`` already set in the environment: respected as is (this is the user override,
   e.g. ``MUJOCO_GL=osmesa pytest``).
2. An NVIDIA driver is present (``/proc/driver/nvidia`` exists or ``libEGL_nvidia`` is
   findable): ``egl`` (GPU rendering).
3. ``libEGL.so.1`` loads (Mesa's EGL, software or GPU): ``egl``.
4. Otherwise ``osmesa`` (needs ``libosmesa6``).

``PYOPENGL_PLATFORM`` is set to the same value (``egl`` / ``osmesa``) unless it is already set;
PyOpenGL, which MuJoCo's EGL/OSMesa contexts use, must agree with ``MUJOCO_GL``.

The only side effect is setting those two environment variables when unset. If mujoco was already
imported before :func:`configure_gl` runs, the variables are still set, but mujoco keeps what it
picked at import; a warning says so when the two disagree.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import warnings

__all__ = ["configure_gl", "detect_backend"]

_VALID = ("egl", "osmesa", "glfw", "glx")


def _has_nvidia_driver() -> bool:
    if os.path.exists("/proc/driver/nvidia"):
        return True
    return ctypes.util.find_library("EGL_nvidia") is not None


def _can_load(*names: str) -> bool:
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def detect_backend() -> str:
    """The backend rules 2-4 above would pick (ignores the environment)."""
    if _has_nvidia_driver():
        return "egl"
    if _can_load("libEGL.so.1", "libEGL.so"):
        return "egl"
    return "osmesa"


def configure_gl() -> str:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) if unset; return the backend in force."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        backend = detect_backend()
        if "mujoco" in sys.modules:
            warnings.warn(
                f"envs.gl.configure_gl(): mujoco was imported before MUJOCO_GL was set; it will not "
                f"use the detected backend {backend!r}. Import envs.render (or call configure_gl) first.",
                RuntimeWarning, stacklevel=2)
        os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


configure_gl()
