# 3D conv formulations on the GPU, then the headline rows with each (any card; T seconds for the call):
# - conv_impls: every 3^3 conv shape of the paper models (bench_conv.py --impls): cuDNN's 3D conv ('xla'),
#   the same padded to 8 channels ('xla8'), and the x axis folded into the batch, one 2D conv ('fold');
# - mpc1024 / mpc1024_fold: ours and ours_s2 at N = 1,024, H = 1 and 5 (the real rollout), `--conv-impl`
#   'xla' then 'fold-all' (every 3^3 conv folded: what 'fold' meant when this ran on 2026-12-21);
# - train / train_fold: ours, batch 32, bf16 and f32, synthetic batches, 'xla' then 'fold-all';
# - profile_plan_fold: where the 1,024 x 5 plan's time goes with 'fold-all', if time is left.
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log.
source scripts/device/common.sh
T=${T:-560}; t0=$(date +%s)
step conv_impls 150 python3 benchmarks/bench_conv.py --impls xla,xla8,fold --n 10 --out /tmp/b2/conv_impls.json
step mpc1024 60 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2 --candidates 1024 --conv-impl xla --out /tmp/b2/mpc1024.json
step mpc1024_fold 60 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2 --candidates 1024 --conv-impl fold-all --out /tmp/b2/mpc1024_fold.json
step train 130 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16,f32 --steps 10 --warmup 2 --conv-impl xla --out /tmp/b2/train.json
step train_fold 130 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16,f32 --steps 10 --warmup 2 --conv-impl fold-all --out /tmp/b2/train_fold.json
step profile_plan_fold 50 python3 benchmarks/profile_step.py --plan 1024x5 --conv-impl fold-all --out /tmp/b2/profile_plan_fold.json
echo "b8 took $(( $(date +%s) - t0 )) s"
