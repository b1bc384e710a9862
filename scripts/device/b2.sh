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
# padding the odd channel counts to 8 end to end, where bench_conv says it pays (>= 1.1x): head -> MPC, towers -> training
pays() { python3 -c "import json,sys; r=json.load(open('$OUT/conv.json'))['rows']; sys.exit(0 if any(x['case'].startswith('$1') and x['c_padded']%8==0 and x['c_padded']<x['c_in']+8 and x['speedup']>=1.1 for x in r) else 1)" 2>/dev/null; }
pays head && step mpc_pad8 90 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_bf16 --candidates 1024 --pad-channels 8 --out $OUT/mpc_pad8.json
step encoder 120 python3 benchmarks/bench_encoder.py --torch-variants default --out $OUT/encoder.json
step train_kinds 150 python3 benchmarks/bench_train.py --eval --kinds ours-depth,xyz,2d-multiview --batch-sizes 32 --dtypes f32 --data $D --out $OUT/train_kinds.json
pays tower && step train_pad8 120 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --pad-channels 8 --out $OUT/train_pad8.json
step flops 100 python3 benchmarks/flops.py --backend default --kinds ours --fused --card h100 --out $OUT/flops.json
echo "b2 took $(( $(date +%s) - t0 )) s"
