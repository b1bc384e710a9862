# Issue 7's next lever (after 2026-12-21's b9-b11, benchmarks/RESULTS.md "H200 and H100, 2026-12-21 (second session)"):
# the bf16 models' rollout composing its crops in bf16 (`bench_mpc.py --compose-dtype compute`) against f32 composition
# (the default), both on the same machine. Any card; about 4 min with compiles.
source scripts/device/common.sh
T=${T:-400}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
step mpc_c32 150 python3 benchmarks/bench_mpc.py --repeats 5 --models ours_bf16,ours_s2_bf16 --candidates 1024 --out /tmp/b2/mpc_c32.json
step mpc_cbf16 150 python3 benchmarks/bench_mpc.py --repeats 5 --models ours_bf16,ours_s2_bf16 --candidates 1024 --compose-dtype compute --out /tmp/b2/mpc_cbf16.json
echo "b12 took $(( $(date +%s) - t0 )) s"
