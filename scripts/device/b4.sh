# short call for a small budget: MPC latency, MJX pushes/s, then a small paper_1obj set and ours'
# train throughput from it (f32 and bf16, with the loader's GPU-busy fraction). ~6.5 min with the defaults.
source scripts/device/common.sh
mkdir -p /tmp/repro/bench /tmp/repro/logs
timeout ${T1:-100} python3 benchmarks/bench_mpc.py --repeats 3 --out /tmp/repro/bench/mpc.json 2>&1 | tail -25
timeout ${T2:-80} python3 benchmarks/bench_mjx.py --batch 256 1024 4096 --out /tmp/repro/bench/mjx.json 2>&1 | tail -15
timeout ${T3:-170} bash -c "python3 -m envs.generate --config envs/configs/paper_1obj.py --out /tmp/repro/data/paper_1obj \
  --workers 16 --config.n_trajectories=${N:-64} > /tmp/repro/logs/gen.log 2>&1; tail -4 /tmp/repro/logs/gen.log; \
  python3 benchmarks/bench_train.py --kinds ours --batch-sizes 8,32 --steps 10 --data /tmp/repro/data/paper_1obj \
  --out /tmp/repro/bench/train.json" 2>&1 | tail -15
pack
