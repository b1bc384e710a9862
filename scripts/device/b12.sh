# Issue 7's next levers (after 2026-12-21's b9-b11, benchmarks/RESULTS.md "H200 and H100, 2026-12-21 (second session)"),
# each against the default on the same machine, for the bf16 models at N = 1,024 (H = 1 and 5):
# - mpc_base: the defaults (f32 composition, per-voxel gather for the neighbour term);
# - mpc_cbf16: `--compose-dtype compute`, a bf16 model's crops warped and composed in bf16;
# - mpc_window: `--shift-impl window`, the neighbour term as one dynamic window and three lerps;
# - mpc_both: both; then prof_plan_both, the stride-2 bf16 plan's profile with both. Any card; about 6 min with compiles.
source scripts/device/common.sh
T=${T:-480}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
M="python3 benchmarks/bench_mpc.py --repeats 5 --models ${MODELS:-ours_bf16,ours_s2_bf16} --candidates 1024"
# ONLY="base both": these steps alone, in that order (a short call); default: all five. MODELS=ours_s2_bf16: one model
for s in ${ONLY:-base cbf16 window both prof}; do case $s in
  base) step mpc_base 120 $M --out /tmp/b2/mpc_base.json;;
  cbf16) step mpc_cbf16 120 $M --compose-dtype compute --out /tmp/b2/mpc_cbf16.json;;
  window) step mpc_window 120 $M --shift-impl window --out /tmp/b2/mpc_window.json;;
  both) step mpc_both 120 $M --compose-dtype compute --shift-impl window --out /tmp/b2/mpc_both.json;;
  # where the stride-2 bf16 plan's time goes with both options (compare prof_plan_s2bf16 in 2026-12-21b_h100.json)
  prof) TAILN=30 step prof_plan_both 100 python3 benchmarks/profile_step.py --plan 1024x5 --dyn-strides 2,2,2,1 --dtype bf16 --compose-dtype compute --shift-impl window --top 20 --out /tmp/b2/prof_plan_both.json;;
  *) echo "b12: unknown step $s (base cbf16 window both prof)"; exit 2;;
esac; done
echo "b12 took $(( $(date +%s) - t0 )) s"
