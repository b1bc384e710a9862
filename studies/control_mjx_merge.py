"""Table 4's MJX column (the simulator-in-the-loop bound) from a GPU control run whose MJX episodes were cut
short, completed by CPU shards of the same seeded episodes (the episode seed fixes scene, objects, goal and camera).

    python -m experiments.control --config experiments/configs/control_1obj.py --config.model=mjx \\
        --out runs/mjx_cpu/1obj --config.episodes=21 --config.first_episode=3 --config.num_views=1 --no_progress
    python -m studies.control_mjx_merge --gpu GPU_CONTROL_DIR --out OUT_DIR --objects 1 runs/mjx_cpu/1obj [more shards ...]

GPU_CONTROL_DIR is the GPU run's control folder (`experiments.reproduce`'s OUT/control, as unpacked from the
device): its `<n>obj/results.json` holds the ours, xyz and mjx results, and `<n>obj_<model>/` each run's videos.
The MJX episodes of the GPU run and of the CPU shards are merged (`experiments.control.merge_results`) into
OUT_DIR/<n>obj/{results_mjx.json,table4.md}, beside the GPU run's ours and xyz columns, and the paired
comparison is printed per episode. The CPU shards' videos are left where they are.
"""
import argparse
import json
import os
import sys

from envs.cli import ConfigError, run_main
from envs.fileio import write_json_atomic
from experiments.control import _aggregate, merge_results, write_table4


def _load(path: str):
    if not os.path.isfile(path):
        raise ConfigError(f"no control results at {path}")
    with open(path) as f:
        return json.load(f)


def merge(n: int, gpu_dir: str, cpu_dirs: list[str], out_root: str) -> dict:
    """Merged MJX results of the GPU run `gpu_dir` and the CPU shards, written under `out_root`/<n>obj."""
    gpu = _load(os.path.join(gpu_dir, f"{n}obj", "results.json"))
    by = {next(iter(r["episodes"])): r for r in gpu}
    missing = {"ours", "xyz", "mjx"} - set(by)
    if missing:
        raise ConfigError(f"{gpu_dir}/{n}obj/results.json has no {', '.join(sorted(missing))} results")
    for k, r in by.items():   # video paths are relative to the GPU run's out (on the device), now under gpu_dir
        r["out"] = os.path.abspath(os.path.join(gpu_dir, f"{n}obj_{k}"))
    out = os.path.join(out_root, f"{n}obj")
    os.makedirs(out, exist_ok=True)
    cpu = [_load(os.path.join(d, "results.json")) for d in cpu_dirs]
    for r in cpu:
        for e in r["episodes"]["mjx"]:
            e.pop("video", None)
            e.pop("paths_png", None)
            e["device"] = r["device"]
    for e in by["mjx"]["episodes"]["mjx"]:
        e["device"] = by["mjx"]["device"]
    gpu_eps = sorted(e["episode"] for e in by["mjx"]["episodes"]["mjx"])
    m = merge_results([by["mjx"], *cpu], out)
    # a shard stopped after its last wanted episode reads incomplete; what counts is that every episode ours ran is here
    m["complete"] = sorted(e["episode"] for e in m["episodes"]["mjx"]) == sorted(e["episode"] for e in by["ours"]["episodes"]["ours"])
    print(write_table4(os.path.join(out, "table4.md"), [by["ours"], by["xyz"], m]))
    # no path of this machine in the written JSON
    m.update(out=out, shards=[f"{os.path.join(gpu_dir, f'{n}obj_mjx')} (episodes {gpu_eps}, GPU)", *cpu_dirs],
             checkpoint=None, note="MJX episodes of a GPU run and of CPU shards of the same seeded scenes, goals and "
                                   "cameras; plan times are per device (each episode's 'device')")
    write_json_atomic(os.path.join(out, "results_mjx.json"), m, sort_keys=False)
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
    return m


USAGE = "python -m studies.control_mjx_merge --gpu GPU_CONTROL_DIR --out OUT_DIR [--objects N] SHARD_DIR ..."


class _Parser(argparse.ArgumentParser):
    def error(self, message):   # one line, as every CLI of the project
        raise ConfigError(f"{message}; usage: {USAGE}")


def main(argv) -> None:
    p = _Parser(prog="python -m studies.control_mjx_merge", add_help=False)
    p.add_argument("--gpu", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--objects", type=int, default=1)
    p.add_argument("shards", nargs="*")
    a = p.parse_args(argv)
    merge(a.objects, a.gpu, a.shards, a.out)


if __name__ == "__main__":
    run_main(main, sys.argv[1:])
