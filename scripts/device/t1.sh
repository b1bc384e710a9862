# call 2: 1-object models on the data1 left by call 1 (data1 is redone if the machine was not kept warm)
source scripts/device/common.sh
T=${T:-540}
S=${S:-train_s=100,episodes=24,control_shards=4}
t0=$(date +%s)
timeout $T bash -c "$R --sizes $S --stages data1 && $R --sizes $S --stages train1 && { ($R --sizes $S --stages control1 > /tmp/repro_control1.out 2>&1 &) ; $R --sizes $S --stages eval1 ; sleep 1; while pgrep -f 'stages control1' >/dev/null; do sleep 2; done; $R --sizes $S --stages report; }" 2>&1 | tail -80
tail -30 /tmp/repro_control1.out
echo "t1 took $(( $(date +%s) - t0 )) s"
pack
