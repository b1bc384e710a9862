# Issues 5 and 7's headline rows in about 5 min, for a small device budget (what b2 does first, on a smaller set):
# a 48-trajectory paper_1obj set (enough for the loader-fed busy fraction), ours' training at batch 32 in bf16
# and f32 with the busy fraction, MPC latency of ours for N = 256, 1,024 and 4,096 at H = 1 and 5.
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log.
source scripts/device/common.sh
T=${T:-330}; t0=$(date +%s)
D=/tmp/b6/paper_1obj
step data_small 60 python3 -m envs.generate --config envs/configs/paper_1obj.py --out $D --workers 16 --config.n_trajectories=48
step train_bf16 110 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --data $D --out /tmp/b2/train_bf16.json
step train_f32 90 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_f32.json
step mpc 120 python3 benchmarks/bench_mpc.py --repeats 3 --models ours --out /tmp/b2/mpc.json
echo "b6 took $(( $(date +%s) - t0 )) s"
