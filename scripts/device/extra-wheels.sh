# Python 3.12 wheels the device machine lacks beyond the shared prep's list (mujoco, mjx, trimesh, ...; its mjx wheel
# is moved to .whl-mjx/, carried only by calls that run MJX):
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
# the mujoco-mjx wheel (the shared prep's) apart in .whl-mjx/: only the MJX stages need it, and leaving it out of
# a call's carry makes room for a trained run (scripts/device/ship.sh); carry .whl-mjx for control_mjx, bench_mjx
mkdir -p .whl-mjx
for f in .whl/mujoco_mjx-*.whl; do [ -e "$f" ] && mv "$f" .whl-mjx/; done
ls .whl-mjx/*.whl > /dev/null 2>&1 && echo "in .whl-mjx: $(cd .whl-mjx && ls)"
