# Where the stride-2 bf16 plan's device time goes, with bf16 composition (b12's fastest option): profile_step's
# kernel table (stream kernels timed as the union of their intervals since 2026-12-22, third session) and its
# idle-gap table (prof_gaps), then bench_mpc with command buffers off (mpc_nocb, the profile's setting) and on
# (mpc_cb, XLA's default). Any card; about 2 min with compiles.
source scripts/device/common.sh
T=${T:-240}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
O="--compose-dtype compute"
M="python3 benchmarks/bench_mpc.py --repeats 9 --models ours_s2_bf16 --candidates 1024 $O"
for s in ${ONLY:-gaps nocb cb}; do case $s in
  gaps) TAILN=40 step prof_gaps 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 $O --top 16 --out /tmp/b2/prof_gaps.json;;
  nocb) XLA_FLAGS=--xla_gpu_enable_command_buffer= step mpc_nocb 100 $M --out /tmp/b2/mpc_nocb.json;;
  cb) step mpc_cb 100 $M --out /tmp/b2/mpc_cb.json;;
  *) echo "b14: unknown step $s (gaps nocb cb)"; exit 2;;
esac; done
echo "b14 took $(( $(date +%s) - t0 )) s"
