# `--fold-s2 pair` (gphys_jax.nets.FOLD_S2): a folded stride-2 conv reads its x axis as channel pairs (a 1x transpose)
# instead of stacking 3 strided slices (1.5x; 0.86 ms a push for the MPC head's first conv, 2026-12-22 third session).
# For ours_s2_bf16 at N = 1,024 with bf16 composition, on one machine: mpc_c (the baseline), mpc_pair, then
# prof_pair, its profile. Any card; about 2 min with compiles.
source scripts/device/common.sh
T=${T:-240}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
O="--compose-dtype compute"
M="python3 benchmarks/bench_mpc.py --repeats 9 --models ours_s2_bf16 --candidates 1024 $O"
for s in ${ONLY:-c pair prof}; do case $s in
  c) step mpc_c 100 $M --out /tmp/b2/mpc_c.json;;
  pair) step mpc_pair 100 $M --fold-s2 pair --out /tmp/b2/mpc_pair.json;;
  prof) TAILN=40 step prof_pair 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 $O --fold-s2 pair --top 16 --out /tmp/b2/prof_pair.json;;
  *) echo "b17: unknown step $s (c pair prof)"; exit 2;;
esac; done
echo "b17 took $(( $(date +%s) - t0 )) s"
