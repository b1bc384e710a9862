# 2026-12-21, second session, after b9/b10 (benchmarks/RESULTS.md, "H200 and H100, 2026-12-21 (second session)"):
# - mpc_fused: issue 7's 1,024-candidate rows after commit 6c6853c (eq. 4's neighbour term at the composed transform);
# - train_cb / train_base: issue 5's bf16 row (batch 32, 30 steps, loader-fed) with cuDNN convs captured into XLA's
#   command buffers (CUDA graphs), if this XLA knows the CONVOLUTION command type, and without (the same machine);
# - prof_plan_fused: where the stride-2 bf16 plan's time goes after the change.
source scripts/device/common.sh
T=${T:-560}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
data_small
step mpc_fused 170 python3 benchmarks/bench_mpc.py --repeats 5 --models ours,ours_bf16,ours_s2_bf16 --candidates 1024 --out /tmp/b2/mpc_fused.json
CB=--xla_gpu_enable_command_buffer=+CONVOLUTION
if XLA_FLAGS=$CB python3 -c "import jax; jax.numpy.ones(1).block_until_ready()" > /tmp/cbprobe.log 2>&1; then
  XLA_FLAGS=$CB step train_cb 150 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --steps 30 --warmup 3 --data $D --out /tmp/b2/train_cb.json
else echo "== train_cb: this XLA rejects $CB"; grep -m2 -i "illegal\|failed" /tmp/cbprobe.log; fi
step train_base 150 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --steps 30 --warmup 3 --data $D --out /tmp/b2/train_base.json
TAILN=30 step prof_plan_fused 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 --top 20 --out /tmp/b2/prof_plan_fused.json
echo "b11 took $(( $(date +%s) - t0 )) s"
