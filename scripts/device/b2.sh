# The whole speed record on one card, each benchmark alone on the GPU, in priority order for the issues' aims
# (5: ours' training ex/s in bf16 and f32 with the busy fraction; 7: MPC latency; then where the time of both goes,
# profile_step.py's per-module kernel times; 8: eval ex/s, the other kinds,
# JAX vs PyTorch, data generation views/s, the fused FLOP/traffic count). T = seconds for the whole call.
# Each step is common.sh's `step`: JSON and logs merged into $OUT/b2.json and $OUT/b2.log after every step; a
# step that finished is skipped by a later call while the machine is still warm, so
# `T=555 bash scripts/device/b2.sh` twice on one warm machine runs the whole list.
# Limits: 2026-12-20's H200 compiled ours' f32 training step in 39 s, its bf16 step in 71 s.
source scripts/device/common.sh
T=${T:-555}; t0=$(date +%s)
D=/tmp/repro/data/paper_1obj
step data1 90 $R --stages data1
step train_bf16 180 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --data $D --out /tmp/b2/train_bf16.json
step mpc 200 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2,ours_bf16 --out /tmp/b2/mpc.json
step train_f32 180 python3 benchmarks/bench_train.py --eval --kinds ours --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_f32.json
step profile 150 python3 benchmarks/profile_step.py --kind ours --batch 32 --dtype f32 --out /tmp/b2/profile.json
step profile_plan 150 python3 benchmarks/profile_step.py --plan 1024x5 --out /tmp/b2/profile_plan.json
step train_bf16_b64 180 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 64 --dtypes bf16 --data $D --out /tmp/b2/train_bf16_b64.json
step train_pad8 180 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16,f32 --pad-channels 8 --data $D --out /tmp/b2/train_pad8.json
step encoder 170 python3 benchmarks/bench_encoder.py --torch-variants default --out /tmp/b2/encoder.json
step train_kinds 170 python3 benchmarks/bench_train.py --eval --kinds ours-depth,xyz,2d-multiview --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_kinds.json
step mpc_rest 150 python3 benchmarks/bench_mpc.py --repeats 3 --models ours_s2_bf16,xyz,analytic --out /tmp/b2/mpc_rest.json
step flops 150 python3 benchmarks/flops.py --backend default --kinds ours --fused --card h100 --out /tmp/b2/flops.json
step conv 90 python3 benchmarks/bench_conv.py --out /tmp/b2/conv.json
cp $D/manifest.json $OUT/data1_manifest.json 2>/dev/null
echo "b2 took $(( $(date +%s) - t0 )) s"
