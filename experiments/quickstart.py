"""The README's main command: the whole pipeline at a small CPU size (a few minutes on 2 cores).

    python -m experiments.quickstart [--workdir runs/quickstart] [--config.key=value ...]

1. generates `data/quickstart` (MuJoCo push videos, 8 cameras at 64x64) if it is missing;
2. trains the quickstart 'ours' model (experiments/configs/quickstart.py) with Orbax checkpoints;
3. evaluates it on the held-out split against the zero-motion baseline (single step, 2 and 1 views;
   multi-step with and without temporal skip connections) and writes tables and figures to
   `<workdir>/eval_gt/` (eval.md, eval.json, PNGs); the line it ends with is eval.md's headline number
   (single-step translation error, 2 views) beside zero motion's.
Running it again resumes or skips what is already done.
"""
from __future__ import annotations

import os
import sys

from envs import cli

CONFIG = "experiments/configs/quickstart.py"


def main(argv) -> None:
    argv = list(argv)
    if not any(a == "--config" or a.startswith("--config=") for a in argv):
        argv = ["--config", CONFIG, *argv]
    config, extra = cli.parse_args(argv, extra={"workdir": None})
    workdir = extra["workdir"] or os.path.join("runs", config.name)
    from experiments import evaluate, train
    final_path = os.path.join(workdir, "final_metrics.json")
    if os.path.isfile(final_path):
        print(f"quickstart: {workdir} already trained (delete it to retrain)")
    else:
        train.train(config, workdir)
    out = os.path.join(workdir, "eval_gt")
    print(f"quickstart: evaluating {workdir}; tables and figures go to {out}", flush=True)
    res = evaluate.evaluate_checkpoint(config, workdir, out, views=list(config.eval.num_views), boxes="gt",
                                       n_figure=2)
    print("\n" + headline(res, out))


def headline(res: dict, out: str) -> str:
    """The quickstart's one number: the first test set's single-step translation error at the first
    number of views, as eval.md in `out` tables it (the same rounding), beside zero motion's."""
    label, d = next(iter(res["datasets"].items()))
    v = str(res["meta"]["views"][0])
    s = d["single_step"][v]
    return (f"quickstart done: single-step translation error {s['trans_mm']['mean']:.2f} mm against "
            f"{s['zero_trans_mm']['mean']:.2f} mm for zero motion ({label} set, {v} views, "
            f"{s['trans_mm']['n']} examples): {os.path.join(out, 'eval.md')}")


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
