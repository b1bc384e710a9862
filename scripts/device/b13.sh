# Issue 7's next levers after b12.sh (2026-12-22, third session: bf16 composition 22.29 ms, the window shift no gain),
# each against bf16 composition on the same machine, for ours_s2_bf16 at N = 1,024 (H = 1 and 5):
# - mpc_c: `--compose-dtype compute` (b12's mpc_cbf16, the baseline here);
# - mpc_cj: + `--warp-impl joint` (eq. 2's crop and mask warped as one trilinear sample);
# - mpc_cu: + `--unroll` (no while loop: XLA may fuse a push's composition into the next push's head input);
# - mpc_cju: both; then prof_cju, its profile. Any card; about 4 min with compiles.
source scripts/device/common.sh
T=${T:-300}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
M="python3 benchmarks/bench_mpc.py --repeats 5 --models ${MODELS:-ours_s2_bf16} --candidates 1024 --compose-dtype compute"
for s in ${ONLY:-c cj cu cju prof}; do case $s in
  c) step mpc_c 120 $M --out /tmp/b2/mpc_c.json;;
  cj) step mpc_cj 120 $M --warp-impl joint --out /tmp/b2/mpc_cj.json;;
  cu) step mpc_cu 150 $M --unroll --out /tmp/b2/mpc_cu.json;;
  cju) step mpc_cju 150 $M --warp-impl joint --unroll --out /tmp/b2/mpc_cju.json;;
  prof) TAILN=30 step prof_cju 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 --compose-dtype compute --warp-impl joint --unroll --top 20 --out /tmp/b2/prof_cju.json;;
  *) echo "b13: unknown step $s (c cj cu cju prof)"; exit 2;;
esac; done
echo "b13 took $(( $(date +%s) - t0 )) s"
