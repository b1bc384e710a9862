# Setup of a device call, sourced by scripts/device/run.sh: a GPU machine that receives this tree with
# .whl/ (the Python 3.12 wheels it lacks: the shared device prep's, then scripts/device/extra-wheels.sh's) and
# .gl/ (EGL loader .debs), and returns what is written under $OUT.
#
# After sourcing: PYTHONPATH, MUJOCO_GL and the compilation cache are set; WORK (default /tmp/repro) holds the
# run (reproduce's --out: data/, runs/, eval/, bench/, logs/); R is the reproduce command; left() is the time left
# of the call's budget T (seconds, from t0); pack() and collect() put the results into $OUT.

: "${OUT:?OUT must name the folder whose files the device call returns}"
ROOT=$PWD                       # the carried tree (SNAP runs a copy of it, below)
SITE=${SITE:-/tmp/site}
# The kit (.gl's loaders, .whl's wheels into SITE) is installed under a lock, so two setups at once (a stage
# started beside another, e.g. an evaluation beside training) do not both rewrite SITE, and only when the
# wheels differ from what SITE holds (.kit: their names and sizes), so a warm machine's later call skips it.
# A warm machine's later call may come without .whl (ship.sh's calls): what an earlier call installed is there.
# .whl-mjx/ (the mujoco-mjx wheel, which scripts/device/extra-wheels.sh keeps apart: 7 MiB that only the MJX
# stages need) is installed with .whl when a call carries it.
install_kit() {
  for f in .gl/*.deb; do [ -e "$f" ] && dpkg -x "$f" /; done; ldconfig   # none in a later warm call: unpacked before
  ls .whl/*.whl > /dev/null 2>&1 || return 0
  local whl=(.whl/*.whl); ls .whl-mjx/*.whl > /dev/null 2>&1 && whl+=(.whl-mjx/*.whl)
  local stamp; stamp=$(stat -c '%n %s' "${whl[@]}" | md5sum | cut -d' ' -f1)
  [ "$(cat "$SITE/.kit" 2> /dev/null)" = "$stamp" ] && return 0
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" "${whl[@]}" \
    && echo "$stamp" > "$SITE/.kit"
}
mkdir -p "$SITE"
if command -v flock > /dev/null; then
  ( flock 9 && install_kit ) 9> "$SITE.lock" || exit 1
else
  install_kit || exit 1
fi
# fail in seconds, not after a machine start's worth of stages, when a wheel is missing (mujoco.mjx is run.sh's
# check, for the stages that need it)
PYTHONPATH=$SITE python3 -c "import mujoco, manifold3d, shapely, trimesh, ml_collections, tensorboardX" \
  || { echo "missing wheels: run scripts/device/extra-wheels.sh (and the shared device prep) here first"; exit 1; }
cd "${SNAP:-.}" || exit 1       # SNAP=.snap: run a `git archive HEAD` copy instead of the working tree
export PYTHONPATH=$SITE:$PWD MUJOCO_GL=egl PYTHONUNBUFFERED=1
WORK=${WORK:-/tmp/repro}
mkdir -p "$WORK/logs" "$WORK/bench" "$OUT"
# one persistent XLA cache for every stage: a stage rerun on a warm machine loads its compiled programs
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$WORK/jax_cache}
R="python3 -m experiments.reproduce --out $WORK"
T=${T:-540}; t0=$(date +%s)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee -a "$OUT/gpu.txt"
python3 -c "import jax, flax, mujoco; print('jax', jax.__version__, 'flax', flax.__version__, 'mujoco', mujoco.__version__, jax.devices())" | tee -a "$OUT/gpu.txt"

left() { echo $(( T - ($(date +%s) - t0) )); }

# The device tool returns few files from $OUT (16 MiB each): the run's small result files (JSON, logs, tables,
# figures, videos, the datasets' manifests, evaluate's per-example errors.npz for experiments.compare; no data,
# checkpoints or XLA cache) go into ONE tarball, $OUT/repro.tgz, without the videos where it would pass 15 MiB.
# Unpack here with tar xzf.
pack() {
  [ -d "$WORK" ] || return 0
  (cd "$WORK" && { find . -path ./data -prune -o -path ./jax_cache -prune -o -path '*/checkpoints' -prune -o -type f \
     \( -name '*.json' -o -name '*.jsonl' -o -name '*.md' -o -name '*.log' -o -name '*.out' -o -name '*.png' -o -name '*.gif' \
        -o -name '*.mp4' -o -name '*.txt' -o -name '*.csv' -o -name 'errors.npz' \) -size -8M -print
     find ./data -maxdepth 2 -name manifest.json 2>/dev/null; } > "$WORK/.pack.list"
   tar czf "$OUT/repro.tgz" -T "$WORK/.pack.list"
   if [ "$(stat -c %s "$OUT/repro.tgz")" -gt 15728640 ]; then
     grep -v -e '\.gif$' -e '\.mp4$' "$WORK/.pack.list" > "$WORK/.pack.small"; tar czf "$OUT/repro.tgz" -T "$WORK/.pack.small"
     echo "pack: videos left out (the tarball would pass 15 MiB)"; fi
   echo "pack: $(wc -l < "$WORK/.pack.list") files, $(du -h "$OUT/repro.tgz" | cut -f1) in \$OUT/repro.tgz")
  true
}

# Every benchmark JSON so far (WORK/bench/*.json, partial ones too: the benchmarks write after every row) merged
# into $OUT/bench.json, their logs into $OUT/bench.log: readable without unpacking repro.tgz.
collect() {
  python3 - "$WORK/bench" "$OUT/bench.json" <<'PY'
import glob, json, os, sys
from envs.fileio import write_json_atomic
out = {}
for f in sorted(glob.glob(os.path.join(sys.argv[1], "*.json"))):
    try:
        out[os.path.basename(f)[:-5]] = json.load(open(f))
    except ValueError as e:
        out[os.path.basename(f)[:-5]] = {"unreadable": str(e)}
write_json_atomic(sys.argv[2], out, sort_keys=False)
PY
  for f in "$WORK"/logs/step_*.log "$WORK"/logs/bench_*.log; do [ -f "$f" ] && { echo "##### $f"; grep -v cuda_timer "$f"; }; done > "$OUT/bench.log"
  true
}
