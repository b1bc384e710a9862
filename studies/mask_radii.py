"""How far the push-ring radii that `ours` perceives are from the true ones, per mask threshold.

    python -m studies.mask_radii --config experiments/configs/control_1obj.py --checkpoint WORKDIR \
        [--thresholds 0.5,0.6,0.7,0.8] [--config.seed=7 --config.episodes=30 ...]

For each control episode's initial scene (`experiments.control`'s seeded scenes, cameras and
image size from the control config), it renders the views, runs the model's `perceive`, and
sizes each object's footprint from its predicted mask at each threshold exactly as the planner
does (`gphys_jax.mpc.state_fields`: `footprint_radius` with the Voronoi split against the other
objects). The
reference is the true circumscribed xy radius of the object's box (what the planner uses for the
gt-state models). Prints the perceived - true difference (mean, median, min, max over objects) per
threshold and writes it as JSON with `--out FILE`. Calibrate on seeds other than the evaluation
episodes' (e.g. `--config.seed=7`; the control runs use seed 0).
"""
from __future__ import annotations

import sys

import numpy as np

from envs import cli
from envs.fileio import write_json_atomic


def main(argv) -> None:
    cfg, extra = cli.parse_args(argv, extra={"checkpoint": None, "thresholds": "0.5,0.6,0.7,0.8", "out": None})
    try:
        ths = [float(t) for t in str(extra["thresholds"]).split(",") if t.strip()]
    except ValueError:
        raise cli.ConfigError(f"--thresholds must be comma-separated numbers, got {extra['thresholds']!r}") from None
    if not ths or not all(0.0 < t < 1.0 for t in ths):
        raise cli.ConfigError(f"--thresholds must lie in (0, 1), got {extra['thresholds']!r}")
    import mujoco
    from tqdm import tqdm

    from envs import render as _render
    from experiments import control as C
    from gphys_jax import mpc

    model = C.make_model("ours", cfg, extra["checkpoint"])
    H, W = (int(x) for x in cfg.image_size)
    diffs = {t: [] for t in ths}
    first = int(cfg.get("first_episode", 0))
    for ep in tqdm(range(first, first + int(cfg.episodes)), desc="mask radii", disable=not sys.stderr.isatty()):
        scene, _, _ = C._scene_for(cfg, ep)
        rend = _render.MultiViewRenderer(scene.model, H, W)
        try:
            mujoco.mj_forward(scene.model, scene.data)
            st = model.perceive(scene, rend.render(scene.data, scene.camera_ids, seg=False))
        finally:
            rend.close()
        ring, _ = C._radii(scene)
        for t in ths:   # the planner's own radii (mpc.state_fields) at this threshold
            r = np.asarray(mpc.state_fields(st, mpc.PlannerConfig(mask_thresh=t))[3])
            diffs[t] += [float(r[i]) - float(ring[i]) for i in range(len(ring))]
    res = {}
    for t in ths:
        d = np.asarray(diffs[t]) * 100
        res[str(t)] = {"mean_cm": float(d.mean()), "median_cm": float(np.median(d)), "min_cm": float(d.min()),
                       "max_cm": float(d.max()), "n": int(d.size)}
        print(f"thresh {t}: perceived - true radius: mean {d.mean():+.2f} cm, median {np.median(d):+.2f}, "
              f"min {d.min():+.2f}, max {d.max():+.2f} (n={d.size})")
    if extra["out"]:
        write_json_atomic(extra["out"], {"checkpoint": extra["checkpoint"], "seed": int(cfg.seed),
                                         "episodes": int(cfg.episodes), "n_objects": int(cfg.n_objects),
                                         "per_threshold": res}, sort_keys=False)


if __name__ == "__main__":
    cli.run_main(main, sys.argv[1:])
