"""A trained run and the observations it takes, for using a model from Python (README, "From Python").

    from experiments import runs
    run = runs.load_run("runs/quickstart")                        # an experiments.train workdir
    obs = runs.dataset_observation(run.config.data.path, traj=0, views=2)   # a held-out trajectory at t = 0
    scene = runs.dataset_scene(run.config.data.path, seed=0)      # a new envs scene like the dataset's
    obs = runs.scene_observation(scene, views=2, num_objects=run.params.config.num_objects)
    state = gphys_jax.perceive(run.params, obs)

An observation is the dict `gphys_jax.perceive` takes for one scene (no batch axis): rgb u8[V, H, W, 3],
depth f32[V, H, W] in metres (0 = no return; datasets store uint16 millimetres, converted here),
K f32[V, 3, 3], T_wc f32[V, 4, 4], and the ground-truth objects obj_pos f32[O, 3], obj_quat f32[O, 4],
obj_valid bool[O] (the model's boxes='gt' crops at them; 'xyz' reads only them). This module wires
`envs` (datasets, scenes, rendering) to `gphys_jax` params; neither package imports the other.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from envs.cli import ConfigError

__all__ = ["Run", "load_run", "dataset_observation", "dataset_scene", "scene_observation"]


@dataclasses.dataclass(frozen=True)
class Run:
    """A restored experiments.train run: `params` (gphys_jax Params, the model config included), the
    run's own `config` (its config.json as a ConfigDict), the checkpoint `step`, its `workdir` and the
    Orbax folder the params came from (`checkpoint_dir`: WORKDIR/best where training kept one)."""
    params: Any
    config: Any
    step: int
    workdir: str
    checkpoint_dir: str


def load_run(path: str, boxes: str | None = None, log=None) -> Run:
    """The model of the experiments.train run at `path` (its workdir, or one of its checkpoint folders)
    -> Run. The model config is the one the run was trained with (its config.json); `boxes` ('gt' or
    'detected', None: as trained) is where perception crops the objects. A path that is no run is a
    ConfigError naming it."""
    from experiments.checkpoint import run_config, run_dirs
    from experiments.evaluate import load_checkpoint
    if boxes not in (None, "gt", "detected"):
        raise ConfigError(f"boxes must be 'gt' or 'detected', got {boxes!r}")
    work, ckdir = run_dirs(path)
    config = run_config(work)
    if config is None:
        raise ConfigError(f"{work} has no config.json (not an experiments.train workdir)")
    params, step = load_checkpoint(config, path, boxes, log=log or (lambda *a, **k: None))
    return Run(params, config, step, work, ckdir)


def _views(n_cameras: int, views, rng: np.random.Generator) -> np.ndarray:
    """Camera indices i64[V]: `views` as given (a sequence of indices), or that many (an int) drawn
    without replacement, sorted."""
    if isinstance(views, (int, np.integer)):
        if not 1 <= int(views) <= n_cameras:
            raise ValueError(f"views={int(views)}: the set has {n_cameras} cameras (1 to {n_cameras})")
        return np.sort(rng.choice(n_cameras, int(views), replace=False))
    v = np.asarray(views, np.int64).reshape(-1)
    if v.size == 0 or v.min() < 0 or v.max() >= n_cameras:
        raise ValueError(f"views={list(v)}: camera indices must be in [0, {n_cameras - 1}]")
    return v


def dataset_observation(data, traj: int = 0, t: int = 0, views: int | Sequence[int] = 2, split: str = "test",
                        seed: int = 0, gt_masks: bool = False) -> dict:
    """The observation of trajectory `traj` of a generated dataset at time step `t` (0: before the first
    push) -> dict (module docstring; depth converted from uint16 mm to f32 metres).

    `data`: a dataset directory (envs.generate) or an `envs.dataset.Dataset` (its `split` then ignored).
    `views`: how many of the set's cameras (drawn from `seed` and `traj`, as experiments.evaluate does)
    or which ones (indices into the set's cameras). `gt_masks=True` adds obj_occ u8[O, X, Y, Z], the
    true occupancy, which `perceive` then uses as the object masks instead of the detector's.
    The trajectory's pushes are `dataset.trajectory(traj)['action']` f32[T, 4].
    """
    from envs.dataset import Dataset
    ds = data if isinstance(data, Dataset) else Dataset(str(data), split)
    if not 0 <= int(traj) < ds.n_trajectories:
        raise ValueError(f"traj={traj}: the {ds.split} split of {ds.path} has {ds.n_trajectories} trajectories")
    if not 0 <= int(t) <= ds.n_steps:
        raise ValueError(f"t={t}: trajectories of {ds.path} have time steps 0 to {ds.n_steps}")
    a = ds.trajectory(int(traj))
    v = _views(ds.n_cameras, views, np.random.default_rng([int(seed), 2, int(traj)]))
    obs = {"rgb": np.asarray(a["rgb"][t, v]), "depth": a["depth"][t, v].astype(np.float32) * np.float32(0.001),
           "K": np.asarray(a["K"][v], np.float32), "T_wc": np.asarray(a["T_wc"][v], np.float32),
           "obj_pos": np.asarray(a["obj_pos"][t], np.float32), "obj_quat": np.asarray(a["obj_quat"][t], np.float32),
           "obj_valid": np.asarray(a["obj_valid"], bool)}
    if gt_masks:
        obs["obj_occ"] = np.asarray(a["obj_occ"][t])
    return obs


def dataset_scene(data, seed: int = 0, n_objects: int | None = None):
    """A new MuJoCo scene drawn as the dataset's generator draws one (its object pool, effector, image
    size and cameras; `n_objects`, None: the dataset's), settled -> envs.scene.Scene. `data`: a dataset
    directory or an `envs.dataset.Dataset`; `seed`: any `numpy.random.default_rng` seed."""
    import ml_collections

    from envs import push as _push
    from envs import scene as _scene
    from envs.dataset import Dataset
    ds = data if isinstance(data, Dataset) else Dataset(str(data), "train")
    cfg = ml_collections.ConfigDict(ds.config)
    if n_objects is not None:
        cfg.n_objects = int(n_objects)
    effs = tuple(cfg.get("effectors") or ()) or (cfg.effector,)
    rng = np.random.default_rng(seed)
    scene = _scene.build_scene(_push.scene_config_from(cfg, effs[0]), rng)
    scene.settle(float(cfg.settle_s))
    return scene


def scene_observation(scene, views: int | Sequence[int] | None = None, num_objects: int | None = None,
                      seed: int = 0) -> dict:
    """Render a live `envs.scene.Scene` in its current state -> observation dict (module docstring).

    `views`: how many of the scene's cameras (`scene.camera_ids`, drawn from `seed`), which ones (indices
    into them), or None: all of them. Images are `scene.config.image_size`. `num_objects` (the model's
    `config.num_objects`; None: the scene's) pads the object arrays with invalid objects; fewer slots than
    the scene has objects is a ValueError.
    """
    import mujoco

    from envs import render as _render
    cams = np.asarray(scene.camera_ids)
    v = np.arange(len(cams)) if views is None else _views(len(cams), views, np.random.default_rng(seed))
    O = scene.n_objects if num_objects is None else int(num_objects)
    if O < scene.n_objects:
        raise ValueError(f"num_objects={O}: the scene has {scene.n_objects} objects")
    H, W = (int(x) for x in scene.config.image_size)
    mujoco.mj_forward(scene.model, scene.data)
    with _render.MultiViewRenderer(scene.model, H, W) as rend:
        r = rend.render(scene.data, cams[v], seg=False)
    pos, quat = scene.object_poses()
    n = len(pos)
    obs = {"rgb": r["rgb"], "depth": r["depth"].astype(np.float32), "K": r["K"].astype(np.float32),
           "T_wc": r["T_wc"].astype(np.float32),
           "obj_pos": np.concatenate([pos, np.zeros((O - n, 3))]).astype(np.float32),
           "obj_quat": np.concatenate([quat, np.tile([1.0, 0, 0, 0], (O - n, 1))]).astype(np.float32),
           "obj_valid": np.arange(O) < n}
    return obs
