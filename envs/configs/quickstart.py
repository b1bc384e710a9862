"""quickstart: enough data to train a small model on a CPU (a few minutes to generate on 2 cores).

    python -m envs.generate --config envs/configs/quickstart.py --out data/quickstart --workers 2

80 trajectories (72 train, 8 test) x 5 pushes, 1 object, rod, 8 cameras (azimuths 90, 45, 0, -45,
-90 at 40 deg elevation and 67.5, 0, -67.5 at 20/60) at 64x64, grid 32x32x8 of 2 cm voxels over the
default scene bounds ([-0.32, 0.32]^2 x [-0.02, 0.14]). About 400 training examples.
"""
from envs.generate import base_config, validate_config


def get_config():
    c = base_config()
    c.n_trajectories = 80
    c.test_fraction = 0.1
    c.shard_size = 16
    c.n_objects = 1
    c.image_size = (64, 64)
    c.camera_ids = (9, 11, 13, 15, 17, 1, 4, 25)
    c.n_steps = 5
    c.voxel_size = 0.02
    c.grid_shape = (32, 32, 8)
    return c


def validate(c):
    validate_config(c)
