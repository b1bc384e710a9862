# The head's first stride at paper scale, paired (issue 7's only route under ~25 ms per 1,024 x 5 plan is the
# stride-2 head; it may become paper_2obj's default only if it is as accurate as the paper's stride-1 head).
# One call: paper_2obj (N2 trajectories) and its held-out test_2obj (T2), then `ours` trained four times at once on
# the one GPU, same data and the same wall-clock budget each (TRAIN_S s from the first compiled step):
# head stride 1 (the paper's) and stride 2 (model.dyn_strides=(2,2,2,1)), training seeds 0 and 1; then all four
# evaluated with true boxes on test_2obj (3 views, then 1; evaluation seed 0 for every run, so all four share
# their examples) and `experiments.compare` for s1 vs s2 at each seed. Results come back as $OUT/repro.tgz.
#   T=560 bash scripts/device/t3.sh        (carry .whl and .gl; about 8 min on an H100 or H200)
# For a CPU check of the wiring: SCALE=smoke (reproduce's toy generator sizes) and EXTRA_TRAIN = more train-and-evaluate
# arguments (reproduce's smoke extra_train), with small N2, T2 and TRAIN_S.
source scripts/device/common.sh
T=${T:-560}; N2=${N2:-160}; T2=${T2:-48}; TRAIN_S=${TRAIN_S:-150}; t0=$(date +%s)
O=/tmp/repro; mkdir -p $O/logs $O/cmp
export JAX_COMPILATION_CACHE_DIR=$O/jax_cache
# the data through reproduce's own stage (its datasets, held-out seed and resume check), without varfinger and novel
$R --scale ${SCALE:-paper} --sizes n2=$N2,t2=$T2,n_var=0,n_novel=0 --stages data2 > $O/logs/data2.log 2>&1 \
  || { tail -20 $O/logs/data2.log; exit 1; }
echo "data: $(( $(date +%s) - t0 )) s"
runs=""
for s in 1 2; do for seed in 0 1; do
  r=s${s}_seed$seed; runs="$runs $r"
  st=(); [ $s = 2 ] && st=("--config.model.dyn_strides=(2,2,2,1)")
  [ -f $O/runs/$r/final_metrics.json ] && continue
  XLA_PYTHON_CLIENT_PREALLOCATE=false python3 -m experiments.train --config experiments/configs/paper_2obj.py \
    --workdir $O/runs/$r --config.model.kind=ours --config.data.path=$O/data/paper_2obj --config.name=$r \
    "${st[@]}" --config.seed=$seed --config.train.max_seconds=$TRAIN_S --config.train.steps=100000 \
    --config.train.batch_size=8 --config.eval.every=0 --config.checkpoint.every=500 \
    --config.train.loader_workers=2 $EXTRA_TRAIN > $O/logs/train_$r.log 2>&1 &
done; done
wait; echo "train: $(( $(date +%s) - t0 )) s"
for r in $runs; do echo "$r: $(grep -ho "max_seconds=[0-9]* reached at step [0-9]*" $O/logs/train_$r.log) $(grep -h "^held-out" $O/logs/train_$r.log | tail -1)"; done
for r in $runs; do
  [ -f $O/eval/$r/eval.json ] && continue
  st=(); case $r in s2*) st=("--config.model.dyn_strides=(2,2,2,1)");; esac
  XLA_PYTHON_CLIENT_PREALLOCATE=false timeout $(( $(left) - 25 )) python3 -m experiments.evaluate \
    --config experiments/configs/paper_2obj.py --config.model.kind=ours "${st[@]}" --config.seed=0 \
    --checkpoint $O/runs/$r --out $O/eval/$r --data $O/data/test_2obj --views 3,1 --boxes gt \
    --batch-size 32 $EXTRA_TRAIN > $O/logs/eval_$r.log 2>&1 &
done
wait; echo "eval: $(( $(date +%s) - t0 )) s"
for seed in 0 1; do
  python3 -m experiments.compare $O/eval/s1_seed$seed/errors.npz $O/eval/s2_seed$seed/errors.npz \
    --out $O/cmp/seed$seed.md 2>&1 | grep -e "single step" -e "push 5 skip_" -e "^|  *|" -e "metric"
done
echo "t3 took $(( $(date +%s) - t0 )) s"
pack
