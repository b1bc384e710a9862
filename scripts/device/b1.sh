# call 1: data1 then the GPU benchmarks alone on the GPU. T = seconds for the whole thing.
source scripts/device/common.sh
T=${T:-540}
t0=$(date +%s)
timeout $T bash -c "$R --stages data1 && $R --stages bench" 2>&1 | tail -80
echo "b1 took $(( $(date +%s) - t0 )) s"
pack
