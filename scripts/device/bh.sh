# head study on the GPU from the carried sim cache (runs/ceiling_head: sim/ + occ npz)
source scripts/device/common.sh
cp -r "${CEIL_SIM:-$OLDPWD/runs/ceiling_head}" /tmp/ceil   # carry runs/ceiling_head (sim/ + occ npz, about 6 MB)
TH=${TH:-500}
MODELS=${MODELS:-'dynamics head + occupancy oracle, push frame;dynamics head + occupancy oracle'}
timeout $TH python3 -m experiments.ceiling --config envs/configs/paper_1obj.py --out /tmp/ceil --trajectories 1600 --gpu-n 256 \
  --large-sizes ${SIZES:-600,0} --seeds ${SEEDS:-2} --head-steps ${HS:-4000} --head-batch 64 --workers 16 --models "$MODELS" 2>&1 | tr '\r' '\n' | grep -v "it/s\]$" | tail -40
mkdir -p $OUT/ceil; cp /tmp/ceil/ceiling.* $OUT/ceil/ 2>/dev/null; true
