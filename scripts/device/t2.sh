# call 3: the 2-object models (paper_2obj, with the varfinger and novel test sets), Table 2, Table 4 with two
# objects, then the MJX upper bound (common.sh's `tables`)
source scripts/device/common.sh
T=${T:-540}
S=${S:-train_s=100,episodes=24,control_shards=4}
tables 2 control_mjx
