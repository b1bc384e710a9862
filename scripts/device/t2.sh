# call 3: the 2-object models (paper_2obj, with the varfinger and novel test sets), Table 2, Table 4 with two
# objects, then the MJX upper bound; like t1.sh, every stage resumes from what an earlier call left on disk
# (on a machine kept warm), and OUT's results come back in $OUT/repro.tgz (common.sh's pack).
source scripts/device/common.sh
T=${T:-540}
S=${S:-train_s=100,episodes=24,control_shards=4}
t0=$(date +%s)
timeout $T bash -c "$R --sizes $S --stages data2 && $R --sizes $S --stages train2 && { ($R --sizes $S --stages control2 > /tmp/repro_control2.out 2>&1 &) ; $R --sizes $S --stages eval2 ; sleep 1; while pgrep -f 'stages control2' >/dev/null; do sleep 2; done; $R --sizes $S --stages control_mjx; $R --sizes $S --stages report; }" 2>&1 | tail -80
tail -30 /tmp/repro_control2.out
echo "t2 took $(( $(date +%s) - t0 )) s"
pack
