"""varfinger: a test set of 2-object pushes with each trajectory's effector drawn from all six
(rod, hexagon, circle, ellipse, square, triangle) -- Table 2 row 2 of the paper.

    python -m envs.generate --config envs/configs/varfinger.py --out data/varfinger --workers 16

200 trajectories x 5 pushes, all in the test split (test_fraction = 1), 27 cameras at 128x128,
grid 64x64x16 of 1 cm, a different seed from the training sets. ~2.7 GB.
"""
from envs.generate import base_config, validate_config


def get_config():
    c = base_config()
    c.seed = 1001
    c.n_trajectories = 200
    c.test_fraction = 1.0
    c.n_objects = 2
    c.interact_fraction = 0.5
    c.effectors = ("rod", "hexagon", "circle", "ellipse", "square", "triangle")
    return c


def validate(c):
    validate_config(c)
