#!/usr/bin/env bash
# One device call: the named stages in order under one time budget, the results packed into $OUT.
#
#   [T=SECONDS] bash scripts/device/run.sh STAGE [STAGE ...] [-- ARGS ...]
#
# Run from the repository root on the GPU machine, carrying .whl and .gl, and .whl-mjx for the stages that run
# MJX (control_mjx, tables2, bench_mjx, bench, bench_sim). Fill them here first with the shared device prep and
# `bash scripts/device/extra-wheels.sh`. Examples:
#   T=560 bash scripts/device/run.sh tables1 -- --sizes chunk_s=400 --models ours,xyz
#   T=540 bash scripts/device/run.sh tables1 -- --sizes train_s=100,episodes=24,control_shards=4   # all in one call
#   bash scripts/device/run.sh bench                        # reproduce's benchmark list, each alone on the GPU
#   bash scripts/device/run.sh data_small bench_train bench_mpc
#   TAG=window bash scripts/device/run.sh bench_mpc -- --shift-impl window     # -> bench/bench_mpc_window.json
#   TAG=plan bash scripts/device/run.sh profile_step -- --plan 1024x5 --dtype bf16
#   T=590 bash scripts/device/run.sh data_small check_speed -- --card-of benchmarks/results/FILE.json="NVIDIA H200"
#   T=590 bash scripts/device/run.sh bench_torch            # JAX against PyTorch eager and torch.compile, same weights
#
# Stages:
#   a stage of experiments.reproduce (data1, data1n, data2, data_many, train1, train2, eval1, eval2, control1,
#       control1_far, control2, control2_keep, control_mjx, tables, report, bench, bench_enc, bench_sim;
#       `python -m experiments.reproduce --help`):
#       `reproduce --out $WORK --stages NAME ARGS` (ARGS: --sizes, --models, --scale).
#   tables1, tables2   the tables for 1 / 2 objects: data1n / data2, train1 / train2, then control1 / control2
#       beside eval1 / eval2 (tables2: then control_mjx), then report; ARGS go to every reproduce call.
#   eval1_control1, eval2_control2   trained models' tables: control1 then control1_far (control2 then
#       control2_keep) in the background beside eval1 (eval2), then report.
#   data_small         a small paper_1obj set (SMALL_N trajectories, default 48) in $WORK/data/small_1obj, which
#       bench_train and bench_loader read when it is there (loader-fed rows: the GPU-busy fraction; another set:
#       `-- --data /tmp/repro/data/paper_1obj`, the default WORK, after data1).
#   bench_train bench_mpc bench_mjx bench_geometry bench_loader bench_render profile_step flops check_speed bench_torch
#       (benchmarks/; bench_torch: ours' fwd+bwd in JAX against its PyTorch twin, eager and torch.compile: T=590),
#   bench_encoder bench_conv (studies/): the script alone on the GPU with the default arguments listed in
#       `bench_stage` below, then ARGS (a flag in ARGS overrides the default's), writing
#       $WORK/bench/NAME[_TAG].json; a stage that finished is skipped by a later call on the warm machine.
#   ceiling, head_stride   the studies of studies/README.md (ARGS: more flags for the study).
#   grad_balance       studies.grad_balance on a trained run ($WORK/runs/${GB_RUN:-1obj_ours_s0}, after train1) and
#       its data: each loss term's gradient per module, -> $WORK/bench/grad_balance.json (ARGS: more flags).
#   numerics           what this machine generates with (`python -m envs.numerics`: BLAS kernels, numpy SIMD) and
#       the tiny config's trajectories fingerprint (envs/numerics.py): equal fingerprints, equal physics.
#   repro:NAME         reproduce's stage NAME where a benchmark has taken the name (repro:bench_train).
# ARGS go to every stage named, so name the stages of one program per call when giving ARGS.
#
# Training stages leave checkpointed and resumable 50 s before T (reproduce's --sizes leave_at), so a next call
# on the warm machine, or with the run's exported checkpoint, resumes them however long start-up took.
# Environment: T (seconds for the whole call, default 540; every stage gets what is left), WORK (default
# /tmp/repro), TAG (suffix of a benchmark's result name), STEP_S (a benchmark stage's limit instead of its own),
# TAILN (log lines shown per stage), SNAP (run a copy, see common.sh); XLA_FLAGS and the like pass through.
# Returned in $OUT: gpu.txt, repro.tgz (every result file of $WORK, see common.sh's pack), bench.json, bench.log.
set -o pipefail

usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; }
[ $# -eq 0 ] && { usage >&2; exit 2; }
case "$1" in -h|--help) usage; exit 0;; esac

STAGES_IN=(); ARGS=()
while [ $# -gt 0 ]; do
  [ "$1" = "--" ] && { shift; ARGS=("$@"); break; }
  STAGES_IN+=("$1"); shift
done

BENCHES="bench_train bench_mpc bench_mjx bench_geometry bench_loader bench_render profile_step flops bench_encoder bench_conv check_speed bench_torch"

source scripts/device/common.sh
source studies/head_stride.sh
for s in "${STAGES_IN[@]}"; do   # MJX's wheel travels apart (.whl-mjx, scripts/device/extra-wheels.sh)
  case " control_mjx tables2 bench_mjx bench bench_sim " in *" $s "*)
    python3 -c "import mujoco.mjx" 2> /dev/null \
      || { echo "run.sh: stage $s runs MJX, which this machine lacks: carry .whl-mjx too" >&2; exit 2; };; esac
done
D=$WORK/data/small_1obj

# reproduce's stage names, checked before anything runs (a typo fails in seconds, not after the first stages)
REPRO_STAGES=" $(python3 -c 'from experiments.reproduce import STAGES; print(*STAGES)') " || exit 1
prog() {   # the program a stage runs, to refuse ARGS meant for two programs
  case " $BENCHES " in *" $1 "*) echo "$1"; return;; esac
  case "$1" in tables1|tables2|eval1_control1|eval2_control2|repro:*) echo reproduce;; data_small|numerics) echo -;; ceiling|head_stride|grad_balance) echo "$1";;
    *) case "$REPRO_STAGES" in *" $1 "*) echo reproduce;; *) echo "?";; esac;; esac
}
progs=""
for s in "${STAGES_IN[@]}"; do
  p=$(prog "$s")
  [ "$p" = "?" ] && { echo "run.sh: unknown stage '$s'; stages:$REPRO_STAGES tables1 tables2 eval1_control1 eval2_control2 data_small numerics $BENCHES ceiling head_stride grad_balance" >&2; exit 2; }
  [ "$p" = "-" ] || case " $progs " in *" $p "*) ;; *) progs="$progs $p";; esac
done
if [ ${#ARGS[@]} -gt 0 ] && [ $(wc -w <<< "$progs") -gt 1 ]; then
  echo "run.sh: ARGS would go to several programs ($progs ); give ARGS to the stages of one program per call" >&2; exit 2
fi

trap 'collect; pack' EXIT

limit() {   # limit CAP: seconds a stage may run, the lesser of CAP and the call's time left less a margin for pack
  local l=$(( $(left) - 20 )); [ -n "$1" ] && [ "$l" -gt "$1" ] && l=$1; echo $l
}

repro() {   # repro STAGE: one reproduce stage under the time left, with ARGS
  local l; l=$(limit)
  [ "$l" -lt 20 ] && { echo "== $1: skipped, $l s left"; return 1; }
  echo "== reproduce $1 (limit $l s)"; local s=$(date +%s)
  # training runs leave, checkpointed and resumable, 50 s before the call's end (after it: the stage's kill)
  timeout "$l" $R --stages "$1" "${ARGS[@]}" --sizes leave_at=$(( t0 + T - 50 )) 2>&1 | tail -"${TAILN:-80}"; local rc=$?
  echo "== reproduce $1 rc $rc in $(( $(date +%s) - s )) s"; return $rc
}

tables() {  # tables N: the tables for N objects, control beside eval (waited for by its pid)
  local n=$1 d=data$1; [ "$n" = 1 ] && d=data1n   # with the novel-object set, which eval1 evaluates
  repro $d && repro train$n || return 1
  local l; l=$(limit)
  timeout "$l" $R --stages control$n "${ARGS[@]}" > "$WORK/logs/control$n.out" 2>&1 & local c=$!
  repro eval$n; wait $c; echo "== reproduce control$n rc $?"; tail -30 "$WORK/logs/control$n.out"
  [ "$n" = 2 ] && repro control_mjx
  repro report
}

beside() {  # beside N CONTROL...: the control stages one after another in the background, beside evalN; then report
  local n=$1 c; shift
  ( for c in "$@"; do repro "$c"; done ) > "$WORK/logs/beside$n.out" 2>&1 & local pid=$!
  repro eval$n; wait $pid; cat "$WORK/logs/beside$n.out"
  repro report
}

bench_run() {  # bench_run NAME CAP CMD...: one benchmark alone on the GPU, its JSON $WORK/bench/NAME.json
  local n=$1 cap=${STEP_S:-$2}; shift 2
  if [ -f "$WORK/bench/$n.done" ]; then echo "== $n: done in an earlier call (rm $WORK/bench/$n.done to rerun)"; return 0; fi
  local l; l=$(limit "$cap")
  [ "$l" -lt 20 ] && { echo "== $n: skipped, $l s left"; return 1; }
  python3 -c "import sys, time; from envs.fileio import write_json_atomic; from experiments.reproduce import gpu_processes; write_json_atomic(sys.argv[1], dict(other_gpu_processes=gpu_processes(), started=time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())), indent=None, sort_keys=False)" \
    "$WORK/bench/$n.context.json"
  echo "== $n (limit $l s)"; local s=$(date +%s)
  timeout "$l" "$@" > "$WORK/logs/step_$n.log" 2>&1; local rc=$?
  echo "== $n rc $rc in $(( $(date +%s) - s )) s"; grep -v cuda_timer "$WORK/logs/step_$n.log" | tail -"${TAILN:-14}"
  [ $rc -eq 0 ] && touch "$WORK/bench/$n.done"
  collect; return $rc
}

bench_stage() {  # bench_stage NAME: a benchmark script, its default arguments, then ARGS
  local n=$1 cap script; local -a def=()
  local data=(); [ -f "$D/manifest.json" ] && data=(--data "$D")
  case $n in
    bench_train)    cap=240; script=benchmarks/bench_train.py
                    def=(--kinds ours --batch-sizes 32 --dtypes bf16,f32 --steps 10 --warmup 2 "${data[@]}");;
    bench_mpc)      cap=150; script=benchmarks/bench_mpc.py
                    def=(--repeats 3 --models ours,ours_s2,ours_bf16,ours_s2_bf16 --candidates 1024);;
    bench_mjx)      cap=120; script=benchmarks/bench_mjx.py; def=(--batch 256 1024 4096);;
    bench_geometry) cap=90;  script=benchmarks/bench_geometry.py;;
    bench_loader)   cap=90;  script=benchmarks/bench_loader.py
                    [ ${#data[@]} -gt 0 ] || { echo "== $n: needs the data_small stage first"; return 1; }
                    def=("${data[@]}");;
    bench_render)   cap=90;  script=benchmarks/bench_render.py;;
    profile_step)   cap=150; script=benchmarks/profile_step.py; def=(--kind ours --batch 32 --dtype f32);;
    flops)          cap=150; script=benchmarks/flops.py; def=(--backend default --kinds ours --fused --card h100);;
    bench_encoder)  cap=170; script=studies/bench_encoder.py; def=(--torch-variants default);;
    bench_conv)     cap=150; script=studies/bench_conv.py; def=(--impls xla,xla8,fold --n 10);;
    check_speed)    cap=560; script=benchmarks/check_speed.py; def=("${data[@]}");;   # rc 1: a row SLOWER
    bench_torch)    cap=560; script=benchmarks/bench_torch.py;;      # the device's python3 has torch; rc 1: check failed
  esac
  local name=$n; [ -n "$TAG" ] && name=${n}_$TAG
  bench_run "$name" $cap python3 $script "${def[@]}" "${ARGS[@]}" --out "$WORK/bench/$name.json"
}

ceiling() {  # the shape-oracle study's GPU part (the heads), from a carried simulation cache if there is one
  local sim=${CEIL_SIM:-$ROOT/runs/ceiling_head}
  mkdir -p "$WORK/ceiling"; [ -d "$sim" ] && cp -r "$sim/." "$WORK/ceiling/"
  local l; l=$(limit)
  echo "== ceiling (limit $l s)"
  timeout "$l" python3 -m studies.ceiling --config envs/configs/paper_1obj.py --out "$WORK/ceiling" --trajectories 1600 \
    --gpu-n 256 --large-sizes 600,0 --seeds 2 --head-steps 4000 --head-batch 64 --workers 16 \
    --models 'dynamics head + occupancy oracle, push frame;dynamics head + occupancy oracle' "${ARGS[@]}" 2>&1 \
    | tr '\r' '\n' | grep -v "it/s\]$" | tail -"${TAILN:-40}"
}

grad_balance() {   # which loss term drives which network, on a run trained by an earlier stage
  local run=$WORK/runs/${GB_RUN:-1obj_ours_s0} l; l=$(limit 240)
  mkdir -p "$WORK/bench"
  echo "== grad_balance $run (limit $l s)"
  timeout "$l" python3 -m studies.grad_balance --checkpoint "$run" --out "$WORK/bench/grad_balance.json" "${ARGS[@]}" 2>&1 \
    | tail -"${TAILN:-40}"
}

rc=0
for s in "${STAGES_IN[@]}"; do
  case $s in
    tables1) tables 1;;
    tables2) tables 2;;
    eval1_control1) beside 1 control1 control1_far;;
    eval2_control2) beside 2 control2 control2_keep;;
    data_small) bench_run data_small 60 python3 -m envs.generate --config envs/configs/paper_1obj.py --out "$D" \
                  --workers 16 --config.n_trajectories="${SMALL_N:-48}" --quiet;;
    numerics) rm -rf "$WORK/numerics_tiny"; bench_run numerics 60 bash -c 'python3 -m envs.numerics && \
                python3 -m envs.generate --config envs/configs/tiny.py --out "$0" --quiet' "$WORK/numerics_tiny";;
    ceiling) ceiling;;
    head_stride) head_stride;;
    grad_balance) grad_balance;;
    repro:*) repro "${s#repro:}";;
    *) case " $BENCHES " in *" $s "*) bench_stage "$s";; *) repro "$s";; esac;;
  esac || rc=1
done
echo "run.sh: $(( $(date +%s) - t0 )) s of T=$T"
exit $rc
