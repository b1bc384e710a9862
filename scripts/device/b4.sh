# a short speed call for a small device budget (about 4 min): ours' training f32/bf16 at batch 32 on synthetic
# batches (no dataset, so no busy fraction), MPC latency of ours' variants at N = 1,024, the conv padding check.
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log.
source scripts/device/common.sh
T=${T:-230}; t0=$(date +%s)
step b4_train32 120 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --steps 10 --out /tmp/b2/b4_train32.json
step b4_mpc 80 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_bf16,ours_s2,ours_s2_bf16 --candidates 1024 --out /tmp/b2/b4_mpc.json
step b4_conv 40 python3 benchmarks/bench_conv.py --n 5 --out /tmp/b2/b4_conv.json
echo "b4 took $(( $(date +%s) - t0 )) s"
