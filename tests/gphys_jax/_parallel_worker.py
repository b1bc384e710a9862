"""Run by test_parallel.py in a subprocess with 4 fake CPU devices (XLA_FLAGS): trains a few steps
of the tiny config with a 1-device mesh (what `experiments.train` uses on one device) and a 4-device
mesh on the same global batches and prints how far apart their losses and final parameters are, as
one JSON line. (No mesh vs a 1-device mesh is checked in test_parallel.py's own process, on the
cheaper xyz model: each compile of the `ours` train step costs about a minute on a 2-core CPU.)"""
import json
import os
import sys
import time

import jax
import numpy as np

from envs import cli
from envs.dataset import Dataset
from experiments import train as T
from gphys_jax import parallel
from gphys_jax import train as TL

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _metrics(m) -> dict:
    m = jax.device_get(m)
    return {k: float(v) for k, v in m.items() if k in ("loss", "grad_norm") or k.startswith("loss_")}


def tiny_setup(data, kind, steps, norm=None):
    """(ModelConfig, TrainConfig, `steps` model batches of 4 examples x 2 views) of the tiny training
    config with model.kind (and model.norm) overridden; also used by test_parallel.py in-process."""
    cfg, validate = cli.load_config_file(os.path.join(REPO, "experiments/configs/tiny.py"))
    cfg.data.path = str(data)
    cli.apply_override(cfg, "model.kind", kind)
    if norm is not None:
        cli.apply_override(cfg, "model.norm", norm)
    validate(cfg)
    ds = Dataset(data, "train")
    batches = [TL.model_batch(b) for _, b in
               zip(range(steps), ds.batches(4, 2, rng_seed=0, with_view=kind != "xyz"))]
    return T.build_model_config(cfg), T.build_train_config(cfg), batches


def main(data, kind, norm, steps):
    assert jax.device_count() == 4, jax.devices()
    mcfg, tcfg, batches = tiny_setup(data, kind, steps, norm)
    out, starts = {}, []
    for name, mesh in (("mesh1", parallel.make_mesh(jax.devices()[:1])), ("mesh4", parallel.make_mesh())):
        t0 = time.time()
        state = TL.create_train_state(mcfg, tcfg, 0, mesh=mesh)
        step = TL.make_train_step(tcfg, mesh)
        rec, same = [], []
        for i, b in enumerate(TL.device_prefetch(batches, 2, mesh=mesh)):
            if name == "mesh4":
                assert len(b["action"].sharding.device_set) == 4, b["action"].sharding
                # the same step from the 1-device run's state: one step's losses, no Adam drift
                _, m = step(parallel.replicate(starts[i], mesh), b)
                same.append(_metrics(m))
            if name == "mesh1":
                starts.append(jax.device_get(state))   # copy: the step donates the state
            state, m = step(state, b)
            rec.append(_metrics(m))
        out[name] = {"metrics": rec, "same_start": same,
                     "params": [np.asarray(x, np.float64) for x in
                                jax.tree.leaves(jax.device_get(state.params.variables))],
                     "state_devices": len(jax.tree.leaves(state.params.variables)[0].sharding.device_set),
                     "seconds": round(time.time() - t0, 1)}

    def rel(a, b):  # max relative difference of every logged loss and the grad norm over all steps
        return max(abs(x[k] - y[k]) / max(abs(x[k]), 1e-12) for x, y in zip(a, b) for k in x)

    def pdiff(a, b):
        return max(float(np.max(np.abs(x - y))) for x, y in zip(a, b))

    ref = out["mesh1"]
    res = {"steps": len(ref["metrics"]), "keys": sorted(ref["metrics"][0]),
           "losses_mesh1": [m["loss"] for m in ref["metrics"]],
           "losses_mesh4": [m["loss"] for m in out["mesh4"]["metrics"]],
           "rel_mesh4": rel(ref["metrics"], out["mesh4"]["metrics"]),
           "rel_mesh4_same_start": rel(ref["metrics"], out["mesh4"]["same_start"]),
           "rel_mesh4_loss": max(abs(x["loss"] - y["loss"]) / abs(x["loss"])
                                 for x, y in zip(ref["metrics"], out["mesh4"]["metrics"])),
           "param_mesh4": pdiff(ref["params"], out["mesh4"]["params"]),
           "state_devices": {k: v["state_devices"] for k, v in out.items()},
           "seconds": {k: v["seconds"] for k, v in out.items()}}
    print("RESULT " + json.dumps(res))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))
