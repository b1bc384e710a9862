# Where the time goes, on any card (about 5 min): profile_step.py on ours' train step (batch 32, f32 and bf16)
# and on bench_mpc's 1,024 x 5 plan (f32 and bf16), each kernel's time joined to its module. No dataset needed.
# Steps are common.sh's `step`: JSON merged into $OUT/b2.json, logs into $OUT/b2.log.
source scripts/device/common.sh
T=${T:-330}; t0=$(date +%s)
step profile 110 python3 benchmarks/profile_step.py --kind ours --batch 32 --dtype f32 --out /tmp/b2/profile.json
step profile_plan 80 python3 benchmarks/profile_step.py --plan 1024x5 --out /tmp/b2/profile_plan.json
step profile_bf16 120 python3 benchmarks/profile_step.py --kind ours --batch 32 --dtype bf16 --out /tmp/b2/profile_bf16.json
step profile_plan_bf16 80 python3 benchmarks/profile_step.py --plan 1024x5 --dtype bf16 --out /tmp/b2/profile_plan_bf16.json
echo "p1 took $(( $(date +%s) - t0 )) s"
