#!/usr/bin/env bash
# Set up gphys-jax on a fresh Debian/Ubuntu machine: system OpenGL for headless MuJoCo rendering
# (EGL via Mesa, and OSMesa as a fallback), a virtual environment in .venv, and the package.
# Usage: bash scripts/setup.sh [--test]     (--test also installs the [test] extra)
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
for p in libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 libglfw3; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${need[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
extra=""; [ "${1:-}" = "--test" ] && extra="[test]"
.venv/bin/python -m pip install -q -e ".${extra}"
echo "setup: done (.venv)"
