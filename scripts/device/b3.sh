# short fallback: MPC latency, MJX pushes/s, then ours' train throughput: on synthetic batches, or with
# N=64 (trajectories) on a small paper_1obj set, f32 and bf16 with the loader's GPU-busy fraction.
# About 5 min (N unset) or 6.5 min (N=64, T3=170) with the defaults.
source scripts/device/common.sh
mkdir -p /tmp/repro/bench /tmp/repro/logs
timeout ${T1:-110} python3 benchmarks/bench_mpc.py --repeats 3 --out /tmp/repro/bench/mpc.json 2>&1 | tail -25
timeout ${T2:-90} python3 benchmarks/bench_mjx.py --batch 256 1024 4096 --out /tmp/repro/bench/mjx.json 2>&1 | tail -15
if [ -n "$N" ]; then
  timeout ${T3:-170} bash -c "python3 -m envs.generate --config envs/configs/paper_1obj.py --out /tmp/repro/data/paper_1obj \
    --workers 16 --config.n_trajectories=$N > /tmp/repro/logs/gen.log 2>&1; tail -4 /tmp/repro/logs/gen.log; \
    python3 benchmarks/bench_train.py --kinds ours --batch-sizes 8,32 --steps 10 --data /tmp/repro/data/paper_1obj \
    --out /tmp/repro/bench/train.json" 2>&1 | tail -15
else
  timeout ${T3:-100} python3 benchmarks/bench_train.py --kinds ours --batch-sizes 32 --out /tmp/repro/bench/train.json 2>&1 | tail -15
fi
pack
