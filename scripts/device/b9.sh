# The 2026-12-21 changes timed (any card; T seconds for the call; about 9 min with compiles):
# 'fold' by the F >= 16 rule (nets' default since commit 109d191), tree_norm and the detector's merged heads.
# - data_small, train: issue 5's rows, ours at batch 32 in bf16 and f32, loader-fed (the busy fraction);
# - mpc1024: issue 7's headline rows, ours / ours_s2 / ours_bf16 / ours_s2_bf16 at N = 1,024, H = 1 and 5;
# - profile_bf16: where ours' bf16 train step's time goes now;
# - train_b64: ours at batch 64 in bf16, loader-fed.
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log. A step that finished
# is skipped by a later call on the still-warm machine, so a call cut short can simply be sent again.
source scripts/device/common.sh
T=${T:-560}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
data_small
step train 240 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16,f32 --steps 10 --warmup 2 --data $D --out /tmp/b2/train.json
step mpc1024 150 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2,ours_bf16,ours_s2_bf16 --candidates 1024 --out /tmp/b2/mpc1024.json
step profile_bf16 100 python3 benchmarks/profile_step.py --dtype bf16 --out /tmp/b2/profile_bf16.json
step train_b64 160 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 64 --dtypes bf16 --steps 10 --warmup 2 --data $D --out /tmp/b2/train_b64.json
echo "b9 took $(( $(date +%s) - t0 )) s"
