#!/usr/bin/env bash
# Move trained runs between GPU machines (and sessions) within the device tool's limits: at most 8 files of
# 16 MiB (64 MiB together) come back from $OUT, and at most 64 MiB travel to the machine, wheels included.
#
#   bash scripts/device/ship.sh out [--eval-only] RUN [RUN ...]      on the GPU machine, after training
#       $WORK/runs/RUN (reproduce's run names, e.g. 1obj_ours_s0) exported by `experiments.checkpoint export`
#       into one tar, returned as $OUT/ship.tar.000, .001, ... (15 MiB each); refused, before anything goes
#       into $OUT, when it would not come back. Without --eval-only a run resumes training where it stood
#       (its latest step whole, the selected one as parameters: with Adam, four thirds of a step); with it,
#       the selected step alone as parameters (a third), which evaluates and plans but cannot be trained
#       further. Run it after run.sh in the same command: run.sh's files count against the limits too.
#   bash scripts/device/ship.sh unpack FILES_AT [DIR]                  here, with the returned files
#       each run's parts into DIR/RUN/ (default .ship, git-ignored); then what `plan` prints.
#   bash scripts/device/ship.sh plan [DIR]                             here
#       the calls that carry DIR's runs (default .ship), each within what travels, largest runs first.
#   bash scripts/device/ship.sh in DIR [DIR ...]                       on a GPU machine, carrying them
#       every run exported under DIR (DIR/RUN/ or DIR itself) imported into $WORK/runs/RUN, parts checked
#       first; then reproduce's stages (eval1, control1, train1 to resume, ...) find them.
#
# A warm machine keeps what earlier calls installed and imported (/tmp), so runs that do not fit one call
# arrive over several calls chained closely (a warm machine goes back after 30 s idle): the first carries
# .whl, .gl and the run folders that fit (not .whl-mjx, which only the MJX stages need: one ours run fits beside
# the wheels without it), each next one more run folders (without the wheels), each running `ship.sh in` on what
# it carried. Environment: WORK (default /tmp/repro), OUT (on the GPU machine).
set -o pipefail
usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; }
[ $# -eq 0 ] && { usage >&2; exit 2; }
WORK=${WORK:-/tmp/repro}
setup() {   # the device call's setup (wheels, PYTHONPATH) unless this python, with what an earlier run.sh or call
            # installed in SITE, already has what export and import need
  local path=${SITE:-/tmp/site}:$PWD${PYTHONPATH:+:$PYTHONPATH}
  PYTHONPATH=$path python3 -c "import experiments.train, orbax.checkpoint" 2> /dev/null \
    && { export PYTHONPATH=$path; ROOT=$PWD; return; }
  source scripts/device/common.sh
}
MIB=$((1024 * 1024))
PIECE=$((15 * MIB))     # a returned file, under the 16-MiB limit
LIMIT=$((64 * MIB))     # what travels to the machine, and what comes back in one call

plan() {   # plan DIR: the runs under DIR and the calls that carry them within what travels
  local dest=$1
  ls -d "$dest"/*/ > /dev/null 2>&1 || { echo "ship.sh plan: no runs in '$dest'" >&2; exit 2; }
  # what already travels: the tracked and untracked-not-ignored files; then first-fit of the runs, largest first
  tree=$(git ls-files -z -c -o --exclude-standard | xargs -0 -r stat -c %s 2>/dev/null | awk '{ s += $1 } END { print s + 0 }')
  kit=$(du -sbc .whl .gl 2>/dev/null | tail -1 | cut -f1)
  du -sb "$dest"/*/ | python3 -c '
import sys
limit, tree, kit, mib = (int(x) for x in sys.argv[1:])
runs = sorted(((int(n), d.rstrip("/")) for n, d in (line.split("\t") for line in sys.stdin.read().splitlines())),
              reverse=True)
print(f"ship.sh plan: {len(runs)} runs; {tree / mib:.1f} MiB of tree travel with every call, .whl and .gl "
      f"({kit / mib:.1f} MiB) with the first")
room = limit - tree - 2 * mib
calls = [[kit, [".whl", ".gl"]]]
for n, d in runs:
    print(f"  {d}  {n / mib:.1f} MiB")
    c = next((c for c in calls if c[0] + n <= room and len(c[1]) < 8), None)
    if c is None:
        if n > room:
            sys.exit(f"ship.sh plan: {d} alone is over what one call carries")
        calls.append(c := [0, []])
    c[0] += n
    c[1].append(d)
for i, (n, paths) in enumerate(calls, 1):
    print(f"call {i} ({(n + tree) / mib:.1f} MiB) carries " + ", ".join(chr(34) + p + chr(34) for p in paths))
' $LIMIT "$tree" "${kit:-0}" $MIB || exit 1
  echo "each call's command: bash scripts/device/ship.sh in DIR... (its carried run folders), then its stages"
}

case "$1" in
  -h|--help) usage; exit 0;;
  out)
    shift; eval_only=0
    [ "$1" = "--eval-only" ] && { eval_only=1; shift; }
    [ $# -gt 0 ] || { echo "ship.sh out: name the runs (e.g. 1obj_ours_s0)" >&2; exit 2; }
    : "${OUT:?OUT must name the folder whose files the device call returns}"
    setup; mkdir -p "$OUT"
    for r in "$@"; do [ -d "$WORK/runs/$r" ] || { echo "ship.sh out: no run $WORK/runs/$r" >&2; exit 2; }; done
    rm -rf "$WORK/ship"; mkdir -p "$WORK/ship"
    python3 - "$WORK" $eval_only "$@" <<'PY' || exit 1   # one process for every run: JAX loads once
import os, sys
from envs.cli import ConfigError
from experiments.checkpoint import export_parts
work, eval_only, runs = sys.argv[1], sys.argv[2] == "1", sys.argv[3:]
try:
    for r in runs:
        export_parts(os.path.join(work, "runs", r), os.path.join(work, "ship", r), eval_only=eval_only)
except ConfigError as e:
    sys.exit(f"ship.sh out: {e}")
PY
    total=$(du -sb "$WORK/ship" | cut -f1)
    # run.sh's files (repro.tgz up to 15 MiB, gpu.txt, bench.json, bench.log) may come back beside these
    have=$(find "$OUT" -type f | wc -l); used=$(find "$OUT" -type f -printf '%s\n' | awk '{ s += $1 } END { print s + 0 }')
    pieces=$(( (total + PIECE - 1) / PIECE ))
    if [ $((have + pieces)) -gt 8 ] || [ $((used + total)) -gt $LIMIT ]; then
      echo "ship.sh out: $((total / MIB)) MiB of runs in $pieces files do not come back beside the $have files" \
           "($((used / MIB)) MiB) already in \$OUT (at most 8 files, 64 MiB): ship fewer runs per call" >&2; exit 1
    fi
    tar cf - -C "$WORK/ship" "$@" | split -b $PIECE -d -a 3 - "$OUT/ship.tar."
    ls -l "$OUT"/ship.tar.* | awk '{ print "ship.sh out:", $5, $NF }'
    echo "ship.sh out: $# runs, $((total / MIB)) MiB; here: bash scripts/device/ship.sh unpack FILES_AT";;
  unpack)
    src=$2; dest=${3:-.ship}
    ls "$src"/ship.tar.* > /dev/null 2>&1 || { echo "ship.sh unpack: no ship.tar.* in '$src'" >&2; exit 2; }
    mkdir -p "$dest"
    cat "$src"/ship.tar.* | tar xf - -C "$dest" || exit 1
    plan "$dest";;
  plan)
    plan "${2:-.ship}";;
  in)
    shift; [ $# -gt 0 ] || { echo "ship.sh in: name the carried folders" >&2; exit 2; }
    setup
    mans=()
    for d in "$@"; do
      found=$(find "$d" -maxdepth 2 -name '*.parts.json' 2>/dev/null)
      [ -n "$found" ] || { echo "ship.sh in: no exported run in '$d'" >&2; exit 2; }
      mans+=($found)
    done
    python3 - "$WORK" "${mans[@]}" <<'PY' || exit 1   # one process for every run, each checked before written
import os, sys
from envs.cli import ConfigError
from experiments.checkpoint import import_parts
work, mans = sys.argv[1], sys.argv[2:]
try:
    for m in mans:
        r = os.path.basename(m)[:-len(".parts.json")]
        print(f"imported into {import_parts(os.path.dirname(m), os.path.join(work, 'runs', r), r)}")
except ConfigError as e:
    sys.exit(f"ship.sh in: {e}")
PY
    ;;
  *) usage >&2; exit 2;;
esac
