# The b9 rows again on an H100 (2026-12-21's b9 call came on an H200; issue 5 and 7 name an H100):
# ours at batch 32 in bf16 and f32, loader-fed, and the 1,024-candidate plans of ours and ours_s2_bf16.
source scripts/device/common.sh
T=${T:-560}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
data_small
step train 240 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16,f32 --steps 10 --warmup 2 --data $D --out /tmp/b2/train.json
step mpc1024 150 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2_bf16 --candidates 1024 --out /tmp/b2/mpc1024.json
echo "b10 took $(( $(date +%s) - t0 )) s"
