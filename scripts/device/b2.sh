# The whole speed record on one card, each benchmark alone on the GPU, in priority order for the issues' aims
# (5: ours' training ex/s in bf16 and f32 with the busy fraction; 7: MPC latency; 8: eval ex/s, the other kinds,
# JAX vs PyTorch, data generation views/s, the fused FLOP/traffic count). T = seconds for the whole call.
# Logs and JSON go to /tmp/b2 on the machine; after every step they are merged into $OUT/b2.json ({step: the
# benchmark's JSON, partial ones too: the benchmarks write after every row}) and $OUT/b2.log, because the device
# tool returns at most 8 files. A step that finished is skipped by a later call while the machine is still warm
# (/tmp/b2done), so `T=555 bash scripts/device/b2.sh` twice on one warm machine runs the whole list.
# Limits: 2026-12-20's H200 compiled ours' f32 training step in 39 s, its bf16 step in 71 s.
source scripts/device/common.sh
T=${T:-555}; t0=$(date +%s); left() { echo $(( T - ($(date +%s) - t0) )); }
D=/tmp/repro/data/paper_1obj
mkdir -p /tmp/b2done /tmp/b2
collect() {
  python3 - <<'PY'
import glob, json, os
out = {}
for f in sorted(glob.glob("/tmp/b2/*.json")):
    try:
        out[os.path.basename(f)[:-5]] = json.load(open(f))
    except ValueError as e:
        out[os.path.basename(f)[:-5]] = {"unreadable": str(e)}
json.dump(out, open(os.environ["OUT"] + "/b2.json", "w"), indent=1)
PY
  for f in /tmp/b2/*.log; do echo "##### $f"; grep -v cuda_timer "$f"; done > $OUT/b2.log 2>/dev/null
}
step() {  # step NAME MAXSECONDS cmd...: run with min(MAX, time left - 5); the benchmark writes /tmp/b2/NAME.json
  local n=$1 m=$2; shift 2; local l=$(( $(left) - 5 )); [ $l -gt $m ] && l=$m
  [ -f /tmp/b2done/$n ] && { echo "== $n: done in an earlier call"; return; }
  [ $l -lt 20 ] && { echo "== $n: skipped, $l s left"; return; }
  python3 -c "import json,time; from experiments.reproduce import gpu_processes; json.dump(dict(other_gpu_processes=gpu_processes(), started=time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())), open('/tmp/b2/$n.context.json','w'))"
  local s=$(date +%s); echo "== $n (limit $l s)"
  timeout $l "$@" > /tmp/b2/$n.log 2>&1; local rc=$?
  echo "== $n rc $rc in $(( $(date +%s) - s )) s"; grep -v cuda_timer /tmp/b2/$n.log | tail -${TAILN:-14}
  [ $rc -eq 0 ] && touch /tmp/b2done/$n
  collect
}
step data1 90 $R --stages data1
step train_bf16 180 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16 --data $D --out /tmp/b2/train_bf16.json
step mpc 200 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_s2,ours_bf16 --out /tmp/b2/mpc.json
step train_f32 180 python3 benchmarks/bench_train.py --eval --kinds ours --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_f32.json
step train_bf16_b64 180 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 64 --dtypes bf16 --data $D --out /tmp/b2/train_bf16_b64.json
step train_pad8 180 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --dtypes bf16,f32 --pad-channels 8 --data $D --out /tmp/b2/train_pad8.json
step encoder 170 python3 benchmarks/bench_encoder.py --torch-variants default --out /tmp/b2/encoder.json
step train_kinds 170 python3 benchmarks/bench_train.py --eval --kinds ours-depth,xyz,2d-multiview --batch-sizes 32 --dtypes f32 --data $D --out /tmp/b2/train_kinds.json
step mpc_rest 150 python3 benchmarks/bench_mpc.py --repeats 3 --models ours_s2_bf16,xyz,analytic --out /tmp/b2/mpc_rest.json
step flops 150 python3 benchmarks/flops.py --backend default --kinds ours --fused --card h100 --out /tmp/b2/flops.json
step conv 90 python3 benchmarks/bench_conv.py --out /tmp/b2/conv.json
cp $D/manifest.json $OUT/data1_manifest.json 2>/dev/null
echo "b2 took $(( $(date +%s) - t0 )) s"
