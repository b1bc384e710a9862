#!/usr/bin/env bash
# Move trained runs between GPU machines (and sessions) within the device tool's limits: at most 8 files of
# 16 MiB (64 MiB together) come back from $OUT, and at most 64 MiB travel to the machine, wheels included.
#
#   bash scripts/device/ship.sh out [--eval-only] RUN [RUN ...]      on the GPU machine, after training
#       $WORK/runs/RUN (reproduce's run names, e.g. 1obj_ours_s0) exported by `experiments.checkpoint export`
#       into one tar, returned as $OUT/ship.tar.000, .001, ... (15 MiB each); refused, before anything is
#       written, when it would not come back. --eval-only: each run's validation-selected step without its
#       optimizer state (ours: about 12 MB instead of 37 per step), which evaluates and plans but cannot be
#       trained further.
#   bash scripts/device/ship.sh unpack FILES_AT [DIR]                  here, with the returned files
#       each run's parts into DIR/RUN/ (default .ship, git-ignored); prints the carry lists that fit a call.
#   bash scripts/device/ship.sh in DIR [DIR ...]                       on a GPU machine, carrying them
#       every run exported under DIR (DIR/RUN/ or DIR itself) imported into $WORK/runs/RUN, parts checked
#       first; then reproduce's stages (eval1, control1, train1 to resume, ...) find them.
#
# A warm machine keeps what earlier calls carried (ignored paths) and installed, so runs that do not fit one
# call arrive over several calls chained closely (a warm machine goes back after 30 s idle): the first
# carries .whl, .gl and the run folders that fit, each next one more run folders, each running `ship.sh in`
# on what it carried. Environment: WORK (default /tmp/repro), OUT (on the GPU machine).
set -o pipefail
usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; }
[ $# -eq 0 ] && { usage >&2; exit 2; }
WORK=${WORK:-/tmp/repro}
setup() {   # the device call's setup (wheels, PYTHONPATH) unless this python already has what export needs
  PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH} python3 -c "import experiments.train, orbax.checkpoint" 2> /dev/null \
    && { export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}; ROOT=$PWD; return; }
  source scripts/device/common.sh
}
MIB=$((1024 * 1024))
PIECE=$((15 * MIB))     # a returned file, under the 16-MiB limit
LIMIT=$((64 * MIB))     # what travels to the machine, and what comes back in one call

case "$1" in
  -h|--help) usage; exit 0;;
  out)
    shift; flags=()
    [ "$1" = "--eval-only" ] && { flags=(--eval-only); shift; }
    [ $# -gt 0 ] || { echo "ship.sh out: name the runs (e.g. 1obj_ours_s0)" >&2; exit 2; }
    : "${OUT:?OUT must name the folder whose files the device call returns}"
    setup; mkdir -p "$OUT"
    for r in "$@"; do [ -d "$WORK/runs/$r" ] || { echo "ship.sh out: no run $WORK/runs/$r" >&2; exit 2; }; done
    rm -rf "$WORK/ship"; mkdir -p "$WORK/ship"
    for r in "$@"; do
      python3 -m experiments.checkpoint export "$WORK/runs/$r" "$WORK/ship/$r" "${flags[@]}" > /dev/null || exit 1
    done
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
    # what already travels: the tracked and untracked-not-ignored files
    tree=$(git ls-files -z -c -o --exclude-standard | xargs -0 -r stat -c %s 2>/dev/null | awk '{ s += $1 } END { print s + 0 }')
    kit=$(du -sbc .whl .gl 2>/dev/null | tail -1 | cut -f1)
    echo "ship.sh unpack: runs in $dest (tree $((tree / MIB)) MiB, .whl + .gl $((kit / MIB)) MiB travel too):"
    room=$((LIMIT - tree - kit - 2 * MIB)); group='".whl", ".gl"'; n=2; call=1; sum=0
    for d in "$dest"/*/; do
      d=${d%/}; s=$(du -sb "$d" | cut -f1); echo "  $d  $((s / MIB)) MiB"
      if [ $((sum + s)) -gt $room ] || [ $n -ge 8 ]; then
        echo "  call $call carries [$group]"; call=$((call + 1)); room=$((LIMIT - tree - 2 * MIB)); group=""; n=0; sum=0
      fi
      [ $s -gt $room ] && { echo "ship.sh unpack: $d alone is over what one call carries" >&2; exit 1; }
      group="${group:+$group, }\"$d\""; n=$((n + 1)); sum=$((sum + s))
    done
    echo "  call $call carries [$group]"
    echo "each call's command: bash scripts/device/ship.sh in DIR... (its carried run folders), then its stages";;
  in)
    shift; [ $# -gt 0 ] || { echo "ship.sh in: name the carried folders" >&2; exit 2; }
    setup
    mkdir -p "$WORK/runs"
    for d in "$@"; do
      cd "$ROOT" || exit 1
      mans=$(find "$d" -maxdepth 2 -name '*.parts.json' 2>/dev/null)
      [ -n "$mans" ] || { echo "ship.sh in: no exported run in '$d'" >&2; exit 2; }
      for m in $mans; do
        r=$(basename "$m" .parts.json)
        python3 -m experiments.checkpoint import "$(dirname "$m")" "$WORK/runs/$r" --name "$r" || exit 1
      done
    done;;
  *) usage >&2; exit 2;;
esac
