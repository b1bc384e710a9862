"""The geometry core on a real MuJoCo render: unprojected depth occupancy lands where the mesh is.

Independent references: the renderer is MuJoCo's own (envs.render), the ground truth is the object
mesh voxelised at its simulated pose (envs.objects.occupancy), the fusion is plain numpy carving.
"""
import numpy as np
import pytest

from envs import gl

gl.configure_gl()

import jax.numpy as jnp  # noqa: E402

from envs import objects, render, scene  # noqa: E402
from gphys_jax import geometry as geo  # noqa: E402


@pytest.mark.parametrize("name", ["rect3", "tri2"])
def test_depth_occupancy_matches_mesh_occupancy(name):
    cfg = scene.SceneConfig(n_objects=1, object_names=(name,), image_size=(128, 128))
    sc = scene.build_scene(cfg, np.random.default_rng(3))
    sc.settle(0.3)
    cams = list(range(27))
    with render.MultiViewRenderer(sc.model, 128, 128) as r:
        obs = r.render(sc.data, cams)
    grid = geo.DEFAULT_GRID
    occ = np.asarray(geo.depth_occupancy(jnp.asarray(obs["depth"]), jnp.asarray(obs["K"]),
                                         jnp.asarray(obs["T_wc"]), grid))          # [V, X, Y, Z, 2]
    seen = (occ[..., 0] > 0) | (occ[..., 1] > 0)
    free_any = (occ[..., 1] > 0).any(0)
    # space carving: a voxel is solid if some view saw it and no view saw through it
    hull = seen.any(0) & ~free_any
    centres = np.asarray(grid.centres())
    hull &= centres[..., 2] > 0.01            # drop the table top
    pos, quat = (a[0] for a in sc.object_poses())
    truth = objects.occupancy(sc.object_assets[0], pos, quat, np.asarray(grid.lo), np.asarray(grid.voxel_size),
                              grid.shape) > 0.5
    truth &= centres[..., 2] > 0.01
    inter, union = np.sum(hull & truth), np.sum(hull | truth)
    iou = inter / union
    c_hull = centres[hull].mean(0)
    c_true = centres[truth].mean(0)
    print(f"{name}: carved-depth vs mesh occupancy IoU {iou:.3f} ({inter} / {union} voxels), "
          f"centroid offset {np.linalg.norm(c_hull - c_true) * 1e3:.1f} mm")
    assert iou > 0.6, iou
    assert np.linalg.norm(c_hull - c_true) < 0.01
