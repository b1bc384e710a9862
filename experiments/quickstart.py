"""The README's main command: the whole pipeline at a small CPU size (about 10 minutes on 2 cores).

    python -m experiments.quickstart [--workdir runs/quickstart] [--config.key=value ...]

1. generates `data/quickstart` (MuJoCo push videos, 8 cameras at 64x64) if it is missing;
2. trains the quickstart 'ours' model (experiments/configs/quickstart.py) with Orbax checkpoints;
3. evaluates it on the held-out split against the zero-motion baseline (single step, 2 and 1 views;
   multi-step with and without temporal skip connections) and writes tables and figures to
   `<workdir>/eval_gt/` (eval.md, eval.json, PNGs).
Running it again resumes or skips what is already done.
"""
from __future__ import annotations

import json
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
        with open(final_path) as f:
            final = json.load(f)
    else:
        final = train.train(config, workdir)
    out = os.path.join(workdir, "eval_gt")
    evaluate.evaluate_checkpoint(config, workdir, out, views=list(config.eval.num_views), boxes="gt",
                                 n_figure=2)
    print(f"\nquickstart done: held-out single-step translation error {final['trans_mm']:.2f} mm "
          f"(zero-motion baseline {final['zero_motion_trans_mm']:.2f} mm), rotation {final['rot_deg']:.2f} deg "
          f"(zero motion {final['zero_motion_rot_deg']:.2f}).\nTables and figures: {out}/eval.md")


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
