# After b15 (2026-12-22, third session; its --join-action was 48% slower and is gone) and b16's first form (the action
# part im2col 22.17 / xla 21.95 against 21.06 ms): the head's first conv's crop part (32 channels) is folded, and
# building the folded input costs 0.855 ms a push. Each row for ours_s2_bf16, N = 1,024, on one machine, with bf16
# composition, the joint warp and unroll: mpc_cju (the baseline), mpc_s_xla (`--split-conv-impls xla,auto`: cuDNN's
# 3D conv reads the crops as they are) and mpc_s_im2col (im2col,auto).
source scripts/device/common.sh
T=${T:-240}; t0=$(date +%s)
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache
O="--compose-dtype compute --warp-impl joint --unroll"
M="python3 benchmarks/bench_mpc.py --repeats 9 --models ours_s2_bf16 --candidates 1024 $O"
for s in ${ONLY:-cju xla im2col}; do case $s in
  cju) step mpc_cju 100 $M --out /tmp/b2/mpc_cju.json;;
  xla) step mpc_s_xla 100 $M --split-conv-impls xla,auto --out /tmp/b2/mpc_s_xla.json;;
  im2col) step mpc_s_im2col 100 $M --split-conv-impls im2col,auto --out /tmp/b2/mpc_s_im2col.json;;
  *) echo "b16: unknown step $s (cju xla im2col)"; exit 2;;
esac; done
echo "b16 took $(( $(date +%s) - t0 )) s"
