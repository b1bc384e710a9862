# a short speed call for a small device budget (about 4 min): ours' training f32/bf16 at batch 32 on synthetic
# batches (no dataset, so no busy fraction), MPC latency of ours' variants at N = 1,024, the conv padding check.
source scripts/device/common.sh
T=${T:-230}; t0=$(date +%s)
run() { local n=$1 m=$2; shift 2; local l=$(( T - ($(date +%s) - t0) - 5 )); [ $l -gt $m ] && l=$m
  [ $l -lt 20 ] && { echo "== $n: skipped"; return; }
  echo "== $n (limit $l s)"; local s=$(date +%s); timeout $l "$@" > $OUT/$n.log 2>&1; echo "== $n rc $? in $(( $(date +%s) - s )) s"; tail -${TAILN:-14} $OUT/$n.log; }
nvidia-smi --query-compute-apps=pid,process_name --format=csv,noheader > $OUT/other_gpu_processes.txt
run train32 120 python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --steps 10 --out $OUT/train32.json
run mpc 80 python3 benchmarks/bench_mpc.py --repeats 3 --models ours,ours_bf16,ours_s2,ours_s2_bf16 --candidates 1024 --out $OUT/mpc.json
run conv 40 python3 benchmarks/bench_conv.py --n 5 --out $OUT/conv.json
echo "b4 took $(( $(date +%s) - t0 )) s"
