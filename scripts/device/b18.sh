# Issue 5's train step with `--fold-s2 pair` against the default stacked fold (ours, paper_1obj, bf16, batch 32,
# synthetic batches, 10 steps), on one machine: whether FOLD_S2='pair' can be the GPU default. About 3 min.
source scripts/device/common.sh
T=${T:-200}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
M="python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --steps 10 --warmup 2"
for s in ${ONLY:-pair stack}; do case $s in
  pair) step train_pair 100 $M --fold-s2 pair --out /tmp/b2/train_pair.json;;
  stack) step train_stack 100 $M --out /tmp/b2/train_stack.json;;
  *) echo "b18: unknown step $s (pair stack)"; exit 2;;
esac; done
echo "b18 took $(( $(date +%s) - t0 )) s"
