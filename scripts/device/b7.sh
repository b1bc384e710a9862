# The last few device minutes of a session, on whatever card comes, most valuable step first (each step's JSON is
# kept as soon as it ends, so a call cut short keeps what it finished):
# - an H100: issue 5's training rows (ours, batch 32, bf16 and f32, loader-fed on a 48-trajectory set: the busy
#   fraction) and issue 7's headline MPC rows (ours and ours_s2 at N = 1,024, H = 1 and 5);
# - any other card: ours' 1,024-candidate MPC rows with the closed loop's rollout (gphys_jax.rollout, the crops
#   warped after each push; bench_mpc chained `predict` before 2026-12-20's third session); ours' training at
#   batch 32 in bf16 and f32 on synthetic batches (the 1^3 convs as matmuls since then); the rest of the MPC table;
#   the 1,024 x 5 plan's profile.
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log.
source scripts/device/common.sh
T=${T:-290}; t0=$(date +%s)
if nvidia-smi --query-gpu=name --format=csv,noheader | grep -q H100; then
  data_small 40
  step train_bf16 80 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --steps 10 --warmup 2 --data $D --out /tmp/b2/train_bf16.json
  step train_f32 60 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes f32 --steps 10 --warmup 2 --data $D --out /tmp/b2/train_f32.json
  step mpc 90 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2 --candidates 1024 --out /tmp/b2/mpc.json
else
  step mpc1024 60 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2 --candidates 1024 --out /tmp/b2/mpc1024.json
  step train_bf16 80 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --steps 10 --warmup 2 --out /tmp/b2/train_bf16.json
  step train_f32 60 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes f32 --steps 10 --warmup 2 --out /tmp/b2/train_f32.json
  step mpc_rest 80 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_bf16 --candidates 256,4096 --out /tmp/b2/mpc_rest.json
  step profile_plan 50 python3 benchmarks/profile_step.py --plan 1024x5 --out /tmp/b2/profile_plan.json
fi
echo "b7 took $(( $(date +%s) - t0 )) s"
