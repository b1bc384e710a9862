"""Generation of 3- and 4-object scenes (physics only, the trajectories `envs.generate` stores): the
objects start apart and reachable, pushes touch their targets, and trajectories aimed at an interaction
(`interact_fraction`) push the target into another object.

What is checked against an independent reference: the starting footprints (shapely polygons from the
stored poses and the object meshes' half extents), reachability (`envs.arm.tip_reachable`), and the
contact flags, which MuJoCo's own contact list sets."""
import numpy as np
import pytest
import shapely.geometry as sg
from scipy.spatial.transform import Rotation

from envs import arm as arm_mod
from envs import push
from envs import scene as scene_mod
from envs.cli import load_config_file


def _footprint(pos, quat, half):
    R = Rotation.from_quat([quat[1], quat[2], quat[3], quat[0]]).as_matrix()
    c = np.array([[sx * half[0], sy * half[1], 0] for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))])
    return sg.Polygon((c @ R.T + pos)[:, :2])


def _trajectories(n_objects, n, interact=1.0, steps=2):
    cfg, _ = load_config_file("envs/configs/tiny.py")
    cfg.n_objects, cfg.interact_fraction, cfg.n_steps = n_objects, interact, steps
    out = []
    for i in range(40):
        try:
            out.append((cfg, (0, i, 0), push.simulate_trajectory(cfg, (0, i, 0), render=False)))
        except push.Rejected:
            continue
        if len(out) == n:
            return out
    raise AssertionError(f"{n_objects} objects: only {len(out)} of 40 trajectories kept")


@pytest.mark.parametrize("n_objects", (3, 4))
def test_many_object_scenes_are_valid_and_pushes_reach_a_second_object(n_objects):
    trajs = _trajectories(n_objects, 3)
    touched, contact = [], []
    for cfg, seed, a in trajs:
        O = n_objects
        assert a["obj_pos"].shape == (cfg.n_steps + 1, O, 3) and a["obj_valid"].all()
        assert a["target"].shape == (cfg.n_steps,) and np.all((0 <= a["target"]) & (a["target"] < O))
        # the same scene the trajectory started from (the generator's first draws), for the meshes' sizes
        rng = np.random.default_rng(seed)
        sc = scene_mod.build_scene(push.scene_config_from(cfg, cfg.effector), rng)
        polys = [_footprint(a["obj_pos"][0, i], a["obj_quat"][0, i], sc.object_assets[i].half_extents)
                 for i in range(O)]
        for i in range(O):
            assert arm_mod.tip_reachable(np.array([*a["obj_pos"][0, i, :2], sc.config.reach_height]))
            for j in range(i + 1, O):
                assert polys[i].distance(polys[j]) > 0.0, (seed, i, j)       # settled apart, not overlapping
        assert bool(a["interact"])                                             # interact_fraction = 1
        assert len(set(a["target"].tolist())) == 1                             # one target, aimed at another object
        touched.append(a["touched_other"])
        contact.append(a["contact"])
    assert np.mean(contact) >= 0.5, contact                                    # pushes reach their targets
    assert np.any(touched), touched                                            # some push moves a second object
    # with interact_fraction = 0 no trajectory is aimed at an interaction
    assert not any(bool(a["interact"]) for _, _, a in _trajectories(n_objects, 2, interact=0.0, steps=1))
