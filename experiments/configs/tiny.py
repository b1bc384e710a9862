"""tiny: seconds-long training on the `tiny` dataset (tests, smoke runs; CPU).

    python -m experiments.train --config experiments/configs/tiny.py --workdir runs/tiny

Generates data/tiny first if missing (envs/configs/tiny.py: 2 objects, 4 cameras at 64x64, a
16x16x4 grid of 4 cm voxels). A deliberately minute model: two-level towers, 8 channels, 8^3 crops.
"""
from experiments.train import default_config, validate_config


def get_config():
    c = default_config()
    c.name = "tiny"
    d = c.data
    d.path = "data/tiny"
    d.generator_config = "envs/configs/tiny.py"
    d.auto_generate = True
    d.workers = 1
    d.image_size = (64, 64)
    d.n_objects = 2
    d.voxel_size = 0.04
    d.grid_shape = (16, 16, 4)
    m = c.model
    m.unet2d_features = (8, 16)
    m.feat2d = 8
    m.unet3d_channels = (8, 16)
    m.feat_view = 8
    m.feat = 8
    m.crop_size = 8
    m.det_features = 8
    m.dyn_channels = (16, 16, 32, 32)
    m.dyn_hidden = 64
    m.view_hw = (16, 16)
    m.view_planes = 4
    m.view_features = (16, 8)
    t = c.train
    t.steps = 20
    t.batch_size = 2
    t.num_views = 2
    t.log_every = 5
    t.loader_workers = 0
    c.eval.every = 0
    c.eval.num_views = (2, 1)
    c.eval.batch_size = 2
    c.checkpoint.every = 10
    c.checkpoint.keep = 2
    return c


def validate(c):
    validate_config(c)
