"""paper_2obj: the paper's 2-object push data, where the pushed object in turn pushes the other.

    python -m envs.generate --config envs/configs/paper_2obj.py --out data/paper_2obj --workers 16

600 trajectories (540 train, 60 test: the split training validates on) x 5 pushes, 2 objects from TRAIN_OBJECTS, rod effector; in
interact_fraction = 0.5 of the trajectories every push drives the target toward the other object
(the summary reports how often it touched it). 27 cameras at 128x128, grid 64x64x16 of 1 cm.
~8.0 GB.
"""
from envs.generate import base_config, validate_config


def get_config():
    c = base_config()
    c.n_trajectories = 600    # the paper scale's two-object size (docs/RESULTS.md)
    c.test_fraction = 0.1
    c.shard_size = 16
    c.n_objects = 2
    c.interact_fraction = 0.5
    return c


def validate(c):
    validate_config(c)
