"""Table 4's MJX column (the simulator-in-the-loop bound) over the same 24 seeded episodes as ours and xyz.

The paper-scale GPU run of 2026-12-20 (docs/gpu_2026-12-20/control) ran MJX for episodes 0-2 only. Episodes 3-23
were run on a CPU with the same config (the episode seed fixes scene, objects, goal and camera):

    python -m experiments.control --config experiments/configs/control_1obj.py --config.model=mjx \
        --out runs/mjx_cpu/1obj --config.episodes=21 --config.first_episode=3 --config.num_views=1 --no_progress
    python scripts/control_mjx_merge.py 1 runs/mjx_cpu/1obj [more shard dirs ...]

This merges those shards with the GPU episodes (experiments.control.merge_results), writes
docs/control_mjx_2026-12-22/<n>obj/{results_mjx.json,table4.md} with the GPU run's ours and xyz columns, and prints
the paired comparison per episode. The CPU shards' videos stay in runs/ (git-ignored).
"""
import json
import os
import sys

from experiments.control import _aggregate, merge_results, write_table4


def main(n: int, cpu_dirs: list[str]) -> None:
    gpu = json.load(open(f"docs/gpu_2026-12-20/control/{n}obj/results.json"))
    by = {next(iter(r["episodes"])): r for r in gpu}
    for k, r in by.items():   # video paths are relative to the GPU run's out (/tmp/repro/... there), now under docs/
        r["out"] = os.path.abspath(f"docs/gpu_2026-12-20/control/{n}obj_{k}")
    out = f"docs/control_mjx_2026-12-22/{n}obj"
    os.makedirs(out, exist_ok=True)
    cpu = [json.load(open(os.path.join(d, "results.json"))) for d in cpu_dirs]
    for r in cpu:
        for e in r["episodes"]["mjx"]:
            e.pop("video", None)
            e.pop("paths_png", None)
            e["device"] = r["device"]
    for e in by["mjx"]["episodes"]["mjx"]:
        e["device"] = by["mjx"]["device"]
    m = merge_results([by["mjx"], *cpu], out)
    # a shard stopped after its last wanted episode reads incomplete; what counts is that every episode ours ran is here
    m["complete"] = sorted(e["episode"] for e in m["episodes"]["mjx"]) == sorted(e["episode"] for e in by["ours"]["episodes"]["ours"])
    print(write_table4(os.path.join(out, "table4.md"), [by["ours"], by["xyz"], m]))
    # no path of this machine in the committed JSON
    m.update(out=out, shards=[f"docs/gpu_2026-12-20/control/{n}obj_mjx (episodes 0-2, GPU)", *cpu_dirs], checkpoint=None,
             note="episodes 0-2 ran on the GPU machine of 2026-12-20, the others on a 2-core CPU on 2026-12-22 (the same "
                  "seeded scenes, goals and cameras); plan times are per device (each episode's 'device')")
    with open(os.path.join(out, "results_mjx.json"), "w") as f:
        json.dump(m, f, indent=1)
    eps = {k: {e["episode"]: e for e in by[k]["episodes"][k]} for k in ("ours", "xyz")}
    eps["mjx"] = {e["episode"]: e for e in m["episodes"]["mjx"]}
    ids = sorted(set(eps["mjx"]) & set(eps["ours"]) & set(eps["xyz"]))
    print(f"paired episodes: {len(ids)}")
    for a in ("ours", "xyz"):
        only_m = [i for i in ids if eps["mjx"][i]["success"] and not eps[a][i]["success"]]
        only_a = [i for i in ids if eps[a][i]["success"] and not eps["mjx"][i]["success"]]
        print(f"{a}: episodes only mjx won {only_m}; only {a} won {only_a}")
    for k in ("ours", "xyz", "mjx"):   # over the paired episodes only (ours and xyz ran more where MJX did not finish)
        a = _aggregate([eps[k][i] for i in ids])
        print(f"{k}: success {a['successes']}/{a['episodes']}, mean final {100 * a['mean_final_dist']:.2f} cm, "
              f"mean pushes {a['mean_steps']:.2f}, failures {[(i, eps[k][i]['failure']) for i in ids if eps[k][i]['failure']]}")
    for dev in sorted({e["device"] for e in eps["mjx"].values()}):
        a = _aggregate([eps["mjx"][i] for i in ids if eps["mjx"][i]["device"] == dev])
        print(f"mjx plan per step on {dev}: median {a['plan_s_median']:.2f} s over {a['episodes']} episodes")


if __name__ == "__main__":
    main(int(sys.argv[1]), sys.argv[2:])
