# Python 3.12 wheels the device machine lacks beyond the shared prep's list (mujoco, mjx, trimesh, ...):
# the object library's geometry packages (coacd: imported meshes' convex decomposition) and the TensorBoard writer, at pyproject.toml's pins, into .whl/.
# Run from the repository root after the shared device prep, before the first device call (common.sh checks the
# imports first, so a call without them fails in seconds):
#   bash scripts/device/extra-wheels.sh
set -euo pipefail
pins=$(python3 - <<'PY'
import re
want = ("manifold3d", "shapely", "tensorboardX", "coacd")
txt = open("pyproject.toml").read()
print(" ".join(m.group(1) for w in want for m in [re.search(r'"(%s==[^"]+)"' % re.escape(w), txt)] if m))
PY
)
mkdir -p .whl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d .whl $pins
echo "in .whl: $pins"
