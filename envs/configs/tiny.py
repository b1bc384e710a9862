"""tiny: a seconds-long dataset for tests and smoke runs (CPU).

    python -m envs.generate --config envs/configs/tiny.py --out /tmp/gphys_tiny

4 trajectories (3 train, 1 test) x 2 pushes, 2 objects, rod, 4 cameras at 64x64, grid 16x16x4 of
4 cm voxels over the default scene bounds, shards of 2 trajectories, seg stored.
"""
from envs.generate import base_config, validate_config


def get_config():
    c = base_config()
    c.n_trajectories = 4
    c.test_fraction = 0.25
    c.shard_size = 2
    c.n_objects = 2
    c.interact_fraction = 0.5
    c.image_size = (64, 64)
    c.camera_ids = (2, 6, 13, 22)
    c.n_steps = 2
    c.settle_s = 0.2
    c.store_seg = True
    c.voxel_size = 0.04
    c.grid_shape = (16, 16, 4)
    c.push.settle_max_s = 1.0
    return c


def validate(c):
    validate_config(c)
