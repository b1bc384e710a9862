# After b13/b14 (2026-12-22, third session): the device is busy ~19 of every 19.2 ms of the stride-2 bf16 plan,
# so what counts is its work. `--join-action`: from the second push on, the head's first conv reads crops + action
# as one input instead of a 32-channel conv plus a slow 4-channel one. Each row for ours_s2_bf16, N = 1,024, on
# one machine: mpc_cju (bf16 composition, joint warp, unroll: b14's 20.35 ms), mpc_cjuj (+ join), mpc_cjj (join
# without unroll), then prof_cjuj, its profile (kernel times now the union of each stream's intervals).
source scripts/device/common.sh
T=${T:-240}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
O="--compose-dtype compute --warp-impl joint"
M="python3 benchmarks/bench_mpc.py --repeats 9 --models ours_s2_bf16 --candidates 1024 $O"
for s in ${ONLY:-cju cjuj cjj prof}; do case $s in
  cju) step mpc_cju 100 $M --unroll --out /tmp/b2/mpc_cju.json;;
  cjuj) step mpc_cjuj 100 $M --unroll --join-action --out /tmp/b2/mpc_cjuj.json;;
  cjj) step mpc_cjj 100 $M --join-action --out /tmp/b2/mpc_cjj.json;;
  prof) TAILN=45 step prof_cjuj 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 $O --unroll --join-action --top 16 --out /tmp/b2/prof_cjuj.json;;
  *) echo "b15: unknown step $s (cju cjuj cjj prof)"; exit 2;;
esac; done
echo "b15 took $(( $(date +%s) - t0 )) s"
