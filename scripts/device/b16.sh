# After b15 (2026-12-22, third session; its --join-action was 48% slower and is gone): the head's first conv runs its
# 4 action channels as a separate folded conv (12 channels, 0.385 ms a push at 470 GB/s). Each row for ours_s2_bf16,
# N = 1,024, on one machine, with bf16 composition, the joint warp and unroll: mpc_cju (the baseline), mpc_x_im2col
# and mpc_x_xla (`--extra-conv-impl`); then prof_x, the profile with the faster of the two if it beat the baseline.
source scripts/device/common.sh
T=${T:-240}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
O="--compose-dtype compute --warp-impl joint --unroll"
M="python3 benchmarks/bench_mpc.py --repeats 9 --models ours_s2_bf16 --candidates 1024 $O"
for s in ${ONLY:-cju im2col xla}; do case $s in
  cju) step mpc_cju 100 $M --out /tmp/b2/mpc_cju.json;;
  im2col) step mpc_x_im2col 100 $M --extra-conv-impl im2col --out /tmp/b2/mpc_x_im2col.json;;
  xla) step mpc_x_xla 100 $M --extra-conv-impl xla --out /tmp/b2/mpc_x_xla.json;;
  *) echo "b16: unknown step $s (cju im2col xla)"; exit 2;;
esac; done
echo "b16 took $(( $(date +%s) - t0 )) s"
