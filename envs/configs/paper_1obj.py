"""paper_1obj: the paper's 1-object push data (section 4, appendix A.1), for the GPU machine.

    python -m envs.generate --config envs/configs/paper_1obj.py --out data/paper_1obj --workers 16

1,000 trajectories (900 train, 100 test: the split training validates on; experiments.reproduce makes
the held-out test sets apart) x 5 pushes, 1 object from TRAIN_OBJECTS, rod effector, all 27 cameras at
128x128, grid 64x64x16 of 1 cm voxels. Disk: ~13.4 MB per trajectory (RGB 8.0 MB, depth 5.3 MB),
~13.4 GB in all. Scale n_trajectories with --config.n_trajectories=N.
"""
from envs.generate import base_config, validate_config


def get_config():
    c = base_config()
    c.n_trajectories = 1000   # the size at which the models' ordering shows (docs/RESULTS.md)
    c.test_fraction = 0.1
    c.shard_size = 16
    c.n_objects = 1
    return c


def validate(c):
    validate_config(c)
