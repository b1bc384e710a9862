"""Session-wide test setup.

Picks MuJoCo's headless GL backend (``envs.gl.configure_gl``: MUJOCO_GL / PYOPENGL_PLATFORM, only if
unset) before any test module imports mujoco, which reads MUJOCO_GL once at import.
"""

from envs import gl as _gl

_gl.configure_gl()
