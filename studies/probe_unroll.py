"""What does a 3D-feature model's head read when it is unrolled? A probe under the TRUE motion.

    python -m studies.probe_unroll --config experiments/configs/quickstart.py --checkpoint RUN \\
        --data DIR [--views 2] [--max-trajectories 48] [--out probe.json] [--config.key=value ...]

For every test trajectory and every push t, the model's head is given the true poses before push t
and one of these crops, and its translation error against the true motion of push t is measured:
  perceived   crops of the scene memory perceived from the step-t views (what single-step sees);
  skip        the t = 0 crops warped by the true cumulative rotation and composed at the true
              positions (eqs. 2-4: what a skip-connection rollout feeds the head, teacher-forced);
  skip+bg     the same with the static scene filled in around the objects (`rollout_background`);
  no skip     the previous step's composed crops warped by the last true rotation (the ablation);
  no features the crops all zero: the head sees only the action fields.
Also the relative L2 distance between the skip and no-skip crops. If 'no features' is about as
good as 'skip', the head does not read the warped appearance, and skip vs no skip cannot matter.
Prints a table (one row per push); writes JSON to --out. Poses are the dataset's, so nothing here
compounds: this isolates what the rollout's inputs cost, push by push.
"""
from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs import cli
from envs.cli import ConfigError
from envs.fileio import write_json_atomic

__all__ = ["probe", "main"]

VARIANTS = ("perceived", "skip", "skip+bg", "no skip", "no features")


@jax.jit
def _perceive(params, obs):
    from gphys_jax import model as M
    return M.perceive_batch(params, obs, False, None)[0]


@jax.jit
def _step(params, st0, st_t, prev_crops, prev_masks, cum, dq_last, pos, quat, action):
    """One push t for a batch of scenes: (dp per variant, next no-skip crops/masks, crop distance)."""
    from gphys_jax import model as M
    from gphys_jax import unroll as R
    voxel = R._crop_voxel(st0)
    nxt = jax.vmap(lambda *a, background=None: R.next_crops(*a, voxel, background=background))
    on = params.with_config(rollout_background=True)
    skip_c, skip_m = nxt(st0.crops, st0.masks, cum, pos, st0.valid)
    bg_c, _ = nxt(st0.crops, st0.masks, cum, pos, st0.valid, background=R._backgrounds(on, st0, pos))
    ns_c, ns_m = nxt(prev_crops, prev_masks, dq_last, pos, st0.valid)
    base = st0.replace(pos=pos, quat=quat)
    crops = {"perceived": st_t.crops, "skip": skip_c, "skip+bg": bg_c, "no skip": ns_c,
             "no features": jnp.zeros_like(skip_c)}
    dp = {k: M.predict_batch(params, base.replace(crops=c), action)[0] for k, c in crops.items()}
    dist = jnp.sqrt(jnp.sum((skip_c - ns_c) ** 2, (2, 3, 4, 5)) / (jnp.sum(skip_c ** 2, (2, 3, 4, 5)) + 1e-12))
    return dp, ns_c, ns_m, dist


def probe(params, ds, num_views: int, seed: int, max_trajectories: int = 0, batch_size: int = 16) -> dict:
    """Per push t (0-based) and variant: mean translation error (mm) over valid objects under the
    true poses, mean |dp| of the truth, and the skip / no-skip crop distance. params: a 3D-feature
    kind ('ours', 'ours-depth'); ds: envs.dataset.Dataset (a test split)."""
    from experiments.evaluate import initial_observation
    from gphys_jax import geometry as geo
    from gphys_jax.model import kind_of
    if kind_of(params.config).rollout_mode != "features":
        raise ConfigError(f"probe_unroll needs a 3D feature model ('ours', 'ours-depth'), got {params.config.kind!r}")
    n = ds.n_trajectories if not max_trajectories else min(max_trajectories, ds.n_trajectories)
    T = ds.n_steps
    err = {v: [[] for _ in range(T)] for v in VARIANTS}
    dist, mag = [[] for _ in range(T)], [[] for _ in range(T)]
    for s in range(0, n, batch_size):
        trajs = [(i, ds.trajectory(i)) for i in range(s, min(n, s + batch_size))]
        obs = []                                                          # per push t: the batch's views at t
        for t in range(T):
            scenes = [initial_observation(ds, a, i, num_views, seed, t) for i, a in trajs]
            obs.append({k: np.stack([sc[k] for sc in scenes]) for k in scenes[0]})
        st0 = _perceive(params, obs[0])
        valid = np.stack([a["obj_valid"] for _, a in trajs])
        q0 = jnp.asarray(obs[0]["obj_quat"])
        prev_c, prev_m = st0.crops, st0.masks
        dq_last = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), q0.shape)
        for t in range(T):
            pos, quat = jnp.asarray(obs[t]["obj_pos"]), jnp.asarray(obs[t]["obj_quat"])
            if t > 0:
                dq_last = geo.quat_mul(quat, geo.quat_conj(jnp.asarray(obs[t - 1]["obj_quat"])))
            cum = geo.quat_mul(quat, geo.quat_conj(q0))
            st_t = _perceive(params, obs[t])
            action = jnp.asarray(np.stack([a["action"][t] for _, a in trajs]))
            dp, nc, nm, d = _step(params, st0, st_t, prev_c, prev_m, cum, dq_last, pos, quat, action)
            if t > 0:    # a rollout's crops for push 2 come from the perceived ones either way
                prev_c, prev_m = nc, nm
            true = np.stack([a["dp"][t] for _, a in trajs])
            for k, x in dp.items():
                err[k][t].append(1000 * np.linalg.norm(np.asarray(x) - true, axis=-1)[valid])
            dist[t].append(np.asarray(d)[valid])
            mag[t].append(1000 * np.linalg.norm(true, axis=-1)[valid])
    cat = lambda xs: float(np.mean(np.concatenate(xs)))          # noqa: E731
    return {"n_trajectories": n, "num_views": num_views,
            "pushes": [{"push": t + 1, "true_mm": cat(mag[t]), "crop_dist": cat(dist[t]),
                        **{v: cat(err[v][t]) for v in VARIANTS}} for t in range(T)]}


def _table(res) -> str:
    head = "| push | true motion (mm) | " + " | ".join(VARIANTS) + " | skip vs no-skip crops (rel. L2) |"
    rows = [head, "|" + "---|" * (len(VARIANTS) + 3)]
    for r in res["pushes"]:
        rows.append(f"| {r['push']} | {r['true_mm']:.1f} | " + " | ".join(f"{r[v]:.2f}" for v in VARIANTS)
                    + f" | {r['crop_dist']:.3f} |")
    return "\n".join(rows)


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    config, ex = cli.parse_args(argv, extra={"checkpoint": None, "data": None, "views": 2,
                                             "max-trajectories": 0, "out": None})
    if not ex["checkpoint"] or not ex["data"]:
        raise ConfigError("needs --checkpoint RUN and --data DIR (a dataset with a test split)")
    from envs.dataset import Dataset, DatasetError
    from experiments.evaluate import load_checkpoint
    from experiments.train import _expect
    try:
        ds = Dataset(ex["data"], "test", expect=_expect(config))
    except DatasetError as e:
        raise ConfigError(f"test set {ex['data']}: {e}") from None
    params, step = load_checkpoint(config, ex["checkpoint"])
    res = probe(params, ds, int(ex["views"]), int(config.seed) + 1, int(ex["max-trajectories"]))
    res.update(checkpoint=os.path.abspath(ex["checkpoint"]), step=step, data=os.path.abspath(ex["data"]))
    print(f"translation error (mm) of push t's prediction from the true poses before it, {res['n_trajectories']} "
          f"test trajectories, {ex['views']} views, step {step}")
    print(_table(res))
    if ex["out"]:
        write_json_atomic(ex["out"], res, sort_keys=False)
        print(f"wrote {ex['out']}")


if __name__ == "__main__":
    cli.run_main(main)   # -h / --help: the module docstring
