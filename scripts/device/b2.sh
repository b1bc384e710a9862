# one call of the whole speed record on one card, each benchmark alone on the GPU, JSON straight to $OUT:
# paper_1obj (256 trajectories), ours' training f32/bf16 (the bf16 re-time) and eval, MPC latency, conv channel
# padding, encoder JAX vs PyTorch,
# the other kinds' training, then the fused FLOP/traffic count. T = seconds for the whole call.
source scripts/device/common.sh
T=${T:-560}; t0=$(date +%s); left() { echo $(( T - ($(date +%s) - t0) )); }
D=/tmp/repro/data/paper_1obj
step() {  # step NAME MAXSECONDS cmd...: run with min(MAX, time left - 5) and log its tail
  local n=$1 m=$2; shift 2; local l=$(( $(left) - 5 )); [ $l -gt $m ] && l=$m
  [ $l -lt 20 ] && { echo "== $n: skipped, $l s left"; return; }
  python3 -c "import json,sys,time; from experiments.reproduce import gpu_processes; json.dump(dict(other_gpu_processes=gpu_processes(), started=time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())), open('$OUT/$n.context.json','w'))"
  local s=$(date +%s); echo "== $n (limit $l s)"
  timeout $l "$@" > $OUT/$n.log 2>&1; echo "== $n rc $? in $(( $(date +%s) - s )) s"; tail -${TAILN:-30} $OUT/$n.log
}
step data1 150 $R --stages data1
step train 200 python3 benchmarks/bench_train.py --eval --kinds ours --batch-sizes 8,32 --data $D --out $OUT/train.json
step mpc 140 python3 benchmarks/bench_mpc.py --repeats 3 --out $OUT/mpc.json
step conv 60 python3 benchmarks/bench_conv.py --out $OUT/conv.json
step encoder 120 python3 benchmarks/bench_encoder.py --torch-variants default --out $OUT/encoder.json
step train_kinds 150 python3 benchmarks/bench_train.py --eval --kinds ours-depth,xyz,2d-multiview --batch-sizes 32 --dtypes f32 --data $D --out $OUT/train_kinds.json
step flops 100 python3 benchmarks/flops.py --backend default --kinds ours --fused --card h100 --out $OUT/flops.json
echo "b2 took $(( $(date +%s) - t0 )) s"
