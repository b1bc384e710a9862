# The last few device minutes of a session (about 4 min of commands), on whatever card comes:
# - an H100: issue 5's training rows (ours, batch 32, bf16 and f32, loader-fed on a 48-trajectory set: the busy
#   fraction) and issue 7's headline MPC rows (ours and ours_s2 at N = 1,024, H = 1 and 5);
# - any other card: the MPC latency table with the closed loop's rollout (gphys_jax.rollout, the crops warped after
#   each push; bench_mpc chained `predict` before 2026-12-20's third session), ours_bf16 with channels padded to 8,
#   then where the 1,024 x 5 plan's time goes (profile_step --plan).
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log.
source scripts/device/common.sh
T=${T:-230}; t0=$(date +%s)
if nvidia-smi --query-gpu=name --format=csv,noheader | grep -q H100; then
  D=/tmp/b6/paper_1obj
  step data_small 40 python3 -m envs.generate --config envs/configs/paper_1obj.py --out $D --workers 16 --config.n_trajectories=48 --quiet
  step train_bf16 75 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --steps 10 --warmup 2 --data $D --out /tmp/b2/train_bf16.json
  step train_f32 55 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes f32 --steps 10 --warmup 2 --data $D --out /tmp/b2/train_f32.json
  step mpc 80 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2 --candidates 1024 --out /tmp/b2/mpc.json
else
  step mpc 150 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2,ours_bf16,ours_s2_bf16 --out /tmp/b2/mpc.json
  step mpc_pad8 35 python3 benchmarks/bench_mpc.py --repeats 3 --models ours_bf16 --candidates 1024 --pad-channels 8 --out /tmp/b2/mpc_pad8.json
  step profile_plan 50 python3 benchmarks/profile_step.py --plan 1024x5 --out /tmp/b2/profile_plan.json
fi
echo "b7 took $(( $(date +%s) - t0 )) s"
