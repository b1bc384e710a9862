# one call of the whole speed record on one card, each benchmark alone on the GPU, JSON and log straight to $OUT,
# in priority order: paper_1obj (256 trajectories); ours' training f32/bf16 at batch 32 with eval ex/s (the bf16
# re-time); MPC latency; conv channel padding (and end to end where it pays); encoder JAX vs PyTorch; the other
# kinds' training; ours at batch 8; the fused FLOP/traffic count. T = seconds for the whole call. A step that
# finished on this machine is skipped by a later call while the machine is still warm (/tmp/b2done).
source scripts/device/common.sh
T=${T:-560}; t0=$(date +%s); left() { echo $(( T - ($(date +%s) - t0) )); }
D=/tmp/repro/data/paper_1obj
mkdir -p /tmp/b2done
step() {  # step NAME MAXSECONDS cmd...: run with min(MAX, time left - 5) and log its tail
  local n=$1 m=$2; shift 2; local l=$(( $(left) - 5 )); [ $l -gt $m ] && l=$m
  [ -f /tmp/b2done/$n ] && { echo "== $n: done in an earlier call"; return; }
  [ $l -lt 20 ] && { echo "== $n: skipped, $l s left"; return; }
  python3 -c "import json,sys,time; from experiments.reproduce import gpu_processes; json.dump(dict(other_gpu_processes=gpu_processes(), started=time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())), open('$OUT/$n.context.json','w'))"
  local s=$(date +%s); echo "== $n (limit $l s)"
  timeout $l "$@" > $OUT/$n.log 2>&1; local rc=$?
  echo "== $n rc $rc in $(( $(date +%s) - s )) s"; tail -${TAILN:-30} $OUT/$n.log
  [ $rc -eq 0 ] && touch /tmp/b2done/$n
}
# padding the odd channel counts to 8 pays (>= 1.1x in bench_conv) for the head (MPC) or the towers (training)?
pays() { python3 -c "import json,sys; r=json.load(open('$OUT/conv.json'))['rows']; sys.exit(0 if any(x['case'].startswith('$1') and x['c_padded']%8==0 and x['c_padded']<x['c_in']+8 and x['speedup']>=1.1 for x in r) else 1)" 2>/dev/null; }
step data1 150 $R --stages data1
step train32 150 python3 benchmarks/bench_train.py --eval --kinds ours --batch-sizes 32 --data $D --out $OUT/train32.json
step mpc 140 python3 benchmarks/bench_mpc.py --repeats 3 --out $OUT/mpc.json
step conv 60 python3 benchmarks/bench_conv.py --out $OUT/conv.json
pays head && step mpc_pad8 90 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_bf16 --candidates 1024 --pad-channels 8 --out $OUT/mpc_pad8.json
step encoder 120 python3 benchmarks/bench_encoder.py --torch-variants default --out $OUT/encoder.json
step train_kinds 150 python3 benchmarks/bench_train.py --eval --kinds ours-depth,xyz,2d-multiview --batch-sizes 32 --dtypes f32 --data $D --out $OUT/train_kinds.json
step train8 110 python3 benchmarks/bench_train.py --eval --kinds ours --batch-sizes 8 --data $D --out $OUT/train8.json
pays tower && step train_pad8 120 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --pad-channels 8 --out $OUT/train_pad8.json
step flops 100 python3 benchmarks/flops.py --backend default --kinds ours --fused --card h100 --out $OUT/flops.json
echo "b2 took $(( $(date +%s) - t0 )) s"
