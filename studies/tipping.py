"""How often each object tips (or fails another physics check) under the generator's random pushes.

    python -m studies.tipping --pushes 40 --out runs/tipping.json [--objects bowl0,bowl1,mug0] [--workers 2]

For every object: one-object scenes of `envs/configs/paper_1obj.py` (rod effector) with that object only,
settled as the generator settles them, then pushes drawn by `envs.push.sample_action` and run by
`envs.push.execute_push`, a fresh scene per push (seed (object index, push)); each push either passes every
check or raises `envs.push.Rejected` with its reason. Prints, per object and per category, the fraction
of pushes rejected for each reason with its Wilson 95% interval, and writes them as JSON. A high
'tipped' rate means the generator keeps only that object's trajectories in which it did not tip (it
redraws any trajectory with a rejected push), so the models never see it tip while a closed-loop episode
can end that way (Table 4's failures).
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import multiprocessing as mp

import numpy as np

from envs import push as P
from envs import scene as S
from envs.cli import load_config_file
from envs.fileio import write_json_atomic
from experiments.control import wilson_interval as wilson

CONFIG = "envs/configs/paper_1obj.py"


@functools.lru_cache(maxsize=1)
def rod_setup():
    """(generator config of CONFIG, its rod scene config, its push config): read once per worker process
    (studies.symmetry_parity uses it too)."""
    cfg = load_config_file(CONFIG)[0]
    return cfg, P.scene_config_from(cfg, "rod"), P.push_config_from(cfg)


def one_push(args) -> str:
    """The outcome ('ok' or a Rejected reason) of one random push on a scene holding only `name`."""
    name, i_obj, k = args
    cfg, base, pcfg = rod_setup()
    rng = np.random.default_rng((7, i_obj, k))
    scene = S.build_scene(dataclasses.replace(base, n_objects=1, object_names=(name,)), rng)
    scene.settle(float(cfg.settle_s))
    try:
        P.execute_push(scene, P.sample_action(scene, rng, 0, pcfg), pcfg, target=0)
    except P.Rejected as e:
        return e.reason
    return "ok"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default="", help="comma list (default: the built-in training objects)")
    ap.add_argument("--pushes", type=int, default=40, help="pushes per object")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from envs import objects as O
    names = [n for n in a.objects.split(",") if n] or list(O.TRAIN_OBJECTS)
    unknown = sorted(set(names) - set(O.BUILTIN.names))
    if unknown:
        ap.error(f"--objects: unknown {unknown}")
    jobs = [(n, i, k) for i, n in enumerate(names) for k in range(a.pushes)]
    with mp.get_context("spawn").Pool(a.workers) as pool:
        outcomes = pool.map(one_push, jobs, chunksize=4)
    per: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for (n, _, _), r in zip(jobs, outcomes):
        per[n][r] += 1
    cat: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for n, c in per.items():
        cat[O.BUILTIN.get(n).category].update(c)
    out = {"pushes_per_object": a.pushes, "config": CONFIG, "effector": "rod", "objects": {}, "categories": {}}
    print(f"{'object':10s} {'pushes':>6s} {'tipped':>16s}  other rejections")
    for key, table in (("objects", per), ("categories", cat)):
        for n, c in sorted(table.items()):
            tot = sum(c.values())
            row = {r: dict(n=v, rate=v / tot, wilson95=wilson(v, tot)) for r, v in sorted(c.items())}
            out[key][n] = dict(pushes=tot, outcomes=row)
            lo, hi = wilson(c["tipped"], tot)
            other = {r: v for r, v in c.items() if r not in ("ok", "tipped")}
            print(f"{n:10s} {tot:6d} {c['tipped'] / tot:5.2f} [{lo:.2f}, {hi:.2f}]  {other or ''}")
        print()
    if a.out:
        write_json_atomic(a.out, out, sort_keys=False)
    return out


if __name__ == "__main__":
    main()
