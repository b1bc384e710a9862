# call 2: 1-object models on the data1 left by call 1 (data1 is redone if the machine was not kept warm):
# Tables 1 and 3, Table 4 with one object (common.sh's `tables`)
source scripts/device/common.sh
T=${T:-540}
S=${S:-train_s=100,episodes=24,control_shards=4}
tables 1
