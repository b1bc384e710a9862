"""novel: a test set with novel objects (envs.objects.NOVEL_OBJECTS) seen from novel viewpoints.

    python -m envs.generate --config envs/configs/novel.py --out data/novel --workers 16

200 trajectories x 5 pushes, 1 object from NOVEL_OBJECTS (hex, camera4, mug4, bowl4, bed4), rod,
all in the test split. Cameras: none of the 27; 12 extra cameras xcam0..xcam11 at azimuths
(78.75, 33.75, -11.25, -56.25) deg x elevations (30, 50, 70) deg, 1 m from the look-at point --
azimuths and elevations between/outside the training ones. 128x128, grid 64x64x16 of 1 cm. ~1.2 GB.
"""
from envs.generate import base_config, validate_config


def get_config():
    c = base_config()
    c.seed = 2002
    c.n_trajectories = 200
    c.test_fraction = 1.0
    c.n_objects = 1
    c.object_pool = "novel"
    c.camera_ids = ()
    c.extra_cameras = tuple((az, el, 1.0) for el in (30.0, 50.0, 70.0) for az in (78.75, 33.75, -11.25, -56.25))
    return c


def validate(c):
    validate_config(c)
