#!/usr/bin/env bash
# A paired ablation at quickstart scale, on a CPU: does an option help the quickstart model?
#
#   bash studies/qs_ablation.sh OUT "SEEDS" NAME=ARGS NAME=ARGS ...
#   bash studies/qs_ablation.sh runs/aug "0 1 2" base= aug=--config.train.augment=quarter_turns
#   QS_ARGS="--config.train.steps=1500" bash studies/qs_ablation.sh runs/aug1500 "0 1 2" base= sin=--config.train.rotation_loss=sin
#
# The quickstart data set (envs/configs/quickstart.py, generator seed 0) and a held-out set of 48 trajectories
# (generator seed 1, every trajectory a test one: 240 single-step examples) under OUT; then, for every arm and
# training seed, `experiments/configs/quickstart.py` trained for all its steps (no `max_seconds` cap, so a loaded
# machine cannot shorten one arm) with QS_ARGS (overrides every arm shares, e.g. more steps and validation with
# `--config.eval.every=N`, which keeps the checkpoint of lowest error on the data set's own test split) and then
# the arm's ARGS (space-separated config overrides, given to training and evaluation alike; empty for the
# reference), and evaluated on the held-out set (evaluation seed 0 for every run, so all runs share their
# examples and views). Last, each arm against the first: `experiments.compare` of the seed means (each example's
# error averaged over the seeds), trajectories resampled, into OUT/cmp_NAME.md.
# GEN_ARGS: overrides for both data sets' generator (e.g. "--config.n_objects=2": two-object scenes).
# TEST_SEED=N (default 1) evaluates on another held-out set, of generator seed N (OUT/data_test_sN, each run's
# eval_test_sN, OUT/cmp_NAME_sN.md): to confirm, on a set no choice was made on, what was found on the first.
# Resumable: a finished run (final_metrics.json), evaluation (errors.npz) or data set is not redone. Runs the
# code of the repository the script is in (to measure one commit while editing another: run it from a
# `git archive` of that commit). PY picks the interpreter (default: that repository's .venv/bin/python if
# present, else python).
set -euo pipefail
[ $# -ge 4 ] || { echo "usage: bash studies/qs_ablation.sh OUT \"SEEDS\" NAME=ARGS NAME=ARGS ... (a reference arm and at least one other)" >&2; exit 2; }
mkdir -p "$1"
out=$(cd "$1" && pwd) seeds=$2; shift 2
cd "$(dirname "$0")/.."          # the repository this script is in: its code, configs and .venv
PY=${PY:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python )}
cfg=experiments/configs/quickstart.py gen=envs/configs/quickstart.py
for a in "$@"; do [[ $a == *=* && ${a%%=*} =~ ^[A-Za-z0-9_]+$ ]] || { echo "error: arm '$a' is not NAME=ARGS" >&2; exit 2; }; done
mkdir -p "$out/logs"

gen_args=(${GEN_ARGS:-})
"$PY" -m envs.generate --config $gen --out "$out/data_qs" --workers 2 "${gen_args[@]}" > "$out/logs/gen_train.log" 2>&1
ts=${TEST_SEED:-1}
sfx=$( [ "$ts" = 1 ] || echo "_s$ts" )          # names of the held-out set's data, evaluations and comparisons
test=$out/data_test$sfx
"$PY" -m envs.generate --config $gen --out "$test" --workers 2 --config.seed=$ts \
  --config.n_trajectories=48 --config.test_fraction=1.0 "${gen_args[@]}" > "$out/logs/gen_test$sfx.log" 2>&1
data=(--config.data.path="$out/data_qs" --config.data.auto_generate=False)

for seed in $seeds; do for a in "$@"; do
  name=${a%%=*} args=(${QS_ARGS:-} ${a#*=}) run=$out/${a%%=*}_s$seed
  if [ ! -f "$run/final_metrics.json" ]; then
    echo "train $name seed $seed"
    "$PY" -m experiments.train --config $cfg --workdir "$run" "${data[@]}" --config.train.max_seconds=0 \
      --config.seed=$seed "${args[@]}" > "$out/logs/train_${name}_s$seed.log" 2>&1
  fi
  if [ ! -f "$run/eval_test$sfx/errors.npz" ]; then
    echo "evaluate $name seed $seed${sfx:+ on held-out set $ts}"
    "$PY" -m experiments.evaluate --config $cfg "${data[@]}" --config.seed=0 "${args[@]}" --figures 0 \
      --checkpoint "$run" --data "$test" --out "$run/eval_test$sfx" > "$out/logs/eval_${name}_s$seed$sfx.log" 2>&1
  fi
done; done

ref=${1%%=*}; shift
for a in "$@"; do
  A="" B=""
  for seed in $seeds; do
    A+=${A:+,}$out/${ref}_s$seed/eval_test$sfx/errors.npz; B+=${B:+,}$out/${a%%=*}_s$seed/eval_test$sfx/errors.npz
  done
  "$PY" -m experiments.compare "$A" "$B" --out "$out/cmp_${a%%=*}$sfx.md"
done
