# Where the stride-2 bf16 plan's device idles (2026-12-22, third session: b13's profile summed 11.8 ms of kernels
# in a 19.0-ms pipelined run, and bench_mpc timed 21.1 ms): profile_step's idle-gap table for bf16 composition +
# the joint warp + unroll (prof_gaps), then bench_mpc for it with command buffers off (mpc_cju_nocb, the profile's
# setting) and on (mpc_cju, XLA's default). Any card; about 2 min with compiles.
source scripts/device/common.sh
T=${T:-240}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
O="--compose-dtype compute --warp-impl joint --unroll"
M="python3 benchmarks/bench_mpc.py --repeats 9 --models ours_s2_bf16 --candidates 1024 $O"
for s in ${ONLY:-gaps nocb cb}; do case $s in
  gaps) TAILN=40 step prof_gaps 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 $O --top 12 --out /tmp/b2/prof_gaps.json;;
  nocb) XLA_FLAGS=--xla_gpu_enable_command_buffer= step mpc_cju_nocb 100 $M --out /tmp/b2/mpc_cju_nocb.json;;
  cb) step mpc_cju 100 $M --out /tmp/b2/mpc_cju.json;;
  *) echo "b14: unknown step $s (gaps nocb cb)"; exit 2;;
esac; done
echo "b14 took $(( $(date +%s) - t0 )) s"
