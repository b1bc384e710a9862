# Is the dynamics head's stride-2 first conv (model.dyn_strides=(2,2,2,1), the fast MPC head) as accurate as the
# paper's stride 1 at paper scale? Paired, on one GPU: paper_2obj (N2 trajectories) and its held-out test_2obj (T2)
# through reproduce's data2 stage (without varfinger and novel), then `ours` trained four times at once, the same
# data and wall-clock budget each (TRAIN_S s): head stride 1 and 2, training seeds 0 and 1; all four evaluated with
# true boxes on test_2obj (3 views, then 1; evaluation seed 0 for every run, so all share their examples), and
# `experiments.compare` of stride 1 against stride 2 at each seed. Under $WORK/head_stride/{runs,eval,cmp}.
#
#   T=560 bash scripts/device/run.sh head_stride          # carry .whl and .gl
#   SCALE=smoke N2=12 T2=4 TRAIN_S=20 bash scripts/device/run.sh head_stride -- SMOKE_TRAIN_ARGS   # wiring check
#
# Sourced by scripts/device/run.sh (which defines R, WORK, ARGS and limit); ARGS go to experiments.train and
# experiments.evaluate (e.g. reproduce's smoke extra_train for SCALE=smoke).

head_stride() {
  local n2=${N2:-160} t2=${T2:-48} train_s=${TRAIN_S:-150} s0=$(date +%s)
  local o=$WORK/head_stride runs="" r s seed st
  mkdir -p "$o/cmp" "$WORK/logs"
  # the data through reproduce's own stage (its datasets, held-out seed and resume check)
  $R --scale "${SCALE:-paper}" --sizes n2=$n2,t2=$t2,n_var=0,n_novel=0 --stages data2 > "$WORK/logs/data2.log" 2>&1 \
    || { tail -20 "$WORK/logs/data2.log"; return 1; }
  echo "data: $(( $(date +%s) - s0 )) s"
  for s in 1 2; do for seed in 0 1; do
    r=s${s}_seed$seed; runs="$runs $r"
    st=(); [ $s = 2 ] && st=("--config.model.dyn_strides=(2,2,2,1)")
    [ -f "$o/runs/$r/final_metrics.json" ] && continue
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout "$(limit)" python3 -m experiments.train \
      --config experiments/configs/paper_2obj.py --workdir "$o/runs/$r" --config.model.kind=ours \
      --config.data.path="$WORK/data/paper_2obj" --config.name=$r "${st[@]}" --config.seed=$seed \
      --config.train.max_seconds=$train_s --config.train.steps=100000 --config.train.batch_size=8 \
      --config.eval.every=0 --config.checkpoint.every=500 --config.train.loader_workers=2 "${ARGS[@]}" \
      > "$WORK/logs/train_$r.log" 2>&1 &
  done; done
  wait; echo "train: $(( $(date +%s) - s0 )) s"
  for r in $runs; do
    echo "$r: $(grep -ho "max_seconds=[0-9]* reached at step [0-9]*" "$WORK/logs/train_$r.log") $(grep -h "^held-out" "$WORK/logs/train_$r.log" | tail -1)"
  done
  for r in $runs; do
    [ -f "$o/eval/$r/eval.json" ] && continue
    st=(); case $r in s2*) st=("--config.model.dyn_strides=(2,2,2,1)");; esac
    XLA_PYTHON_CLIENT_PREALLOCATE=false timeout "$(limit)" python3 -m experiments.evaluate \
      --config experiments/configs/paper_2obj.py --config.model.kind=ours "${st[@]}" --config.seed=0 \
      --checkpoint "$o/runs/$r" --out "$o/eval/$r" --data "$WORK/data/test_2obj" --views 3,1 --boxes gt \
      --batch-size 32 "${ARGS[@]}" > "$WORK/logs/eval_$r.log" 2>&1 &
  done
  wait; echo "eval: $(( $(date +%s) - s0 )) s"
  for seed in 0 1; do
    python3 -m experiments.compare "$o/eval/s1_seed$seed/errors.npz" "$o/eval/s2_seed$seed/errors.npz" \
      --out "$o/cmp/seed$seed.md" 2>&1 | grep -e "single step" -e "push 5 skip_" -e "^|  *|" -e "metric"
  done
  echo "head_stride: $(( $(date +%s) - s0 )) s"
}
