# short fallback: MPC latency, MJX pushes/s, then ours train ex/s on synthetic batches (no dataset)
source scripts/device/common.sh
mkdir -p /tmp/repro/bench
timeout ${T1:-110} python3 benchmarks/bench_mpc.py --repeats 3 --out /tmp/repro/bench/mpc.json 2>&1 | tail -25
timeout ${T2:-90} python3 benchmarks/bench_mjx.py --batch 256 1024 4096 --out /tmp/repro/bench/mjx.json 2>&1 | tail -15
timeout ${T3:-100} python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --out /tmp/repro/bench/train.json 2>&1 | tail -15
pack
