# The speed record issue 8 asks for (training ex/s per model, evaluation ex/s, MPC latency, JAX vs PyTorch), on a
# machine that has just run t1/t2 (data1 is on disk), in the order that completes it first. Its steps share b2.sh's
# names, so a b2.sh call on the same warm machine skips them (b5's mpc step lacks b2's ours_bf16 row).
source scripts/device/common.sh
T=${T:-555}; t0=$(date +%s)
D=/tmp/repro/data/paper_1obj
step data1 90 $R --stages data1
step train_f32 150 python3 benchmarks/bench_train.py --eval --kinds ours --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_f32.json
step train_kinds 150 python3 benchmarks/bench_train.py --eval --kinds ours-depth,xyz,2d-multiview --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_kinds.json
step mpc 150 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2 --out /tmp/b2/mpc.json
step encoder 170 python3 benchmarks/bench_encoder.py --torch-variants default --out /tmp/b2/encoder.json
step train_bf16 150 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --data $D --out /tmp/b2/train_bf16.json
cp $D/manifest.json $OUT/data1_manifest.json 2>/dev/null
echo "b5 took $(( $(date +%s) - t0 )) s"
