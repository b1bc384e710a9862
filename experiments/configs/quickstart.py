"""quickstart: train a small 'ours' model on this 2-core CPU in about 10 minutes, data included.

    python -m experiments.train --config experiments/configs/quickstart.py --workdir runs/quickstart

Generates data/quickstart first if missing (envs/configs/quickstart.py: 1 object, 8 cameras at
64x64, a 32x32x8 grid of 2 cm voxels; ~5 minutes with 2 workers). Model: 2 input views, a 3-level
2D tower (16, 32, 64), 3-level 3D towers (8, 16, 32), 16 memory channels, 16^3 crops (32 cm at
2 cm voxels); view prediction off (it costs ~30% of a CPU step for little at this budget).

Measured on the shared 2-core CPU under load average 5-12 (other jobs running): 22.5 min end to
end (generation 4.4 min, 400 steps at 1.0-1.8 s/step); held-out translation 45.9 mm vs 60.2 mm
for zero motion (0.76x), rotation 13.2 vs 14.9 deg. The ~10 min target assumes an idle machine.
"""
from experiments.train import default_config, validate_config


def get_config():
    c = default_config()
    c.name = "quickstart"
    d = c.data
    d.path = "data/quickstart"
    d.generator_config = "envs/configs/quickstart.py"
    d.auto_generate = True
    d.workers = 2
    d.image_size = (64, 64)
    d.n_objects = 1
    d.voxel_size = 0.02
    d.grid_shape = (32, 32, 8)
    m = c.model
    m.unet2d_features = (16, 32, 64)
    m.feat2d = 16
    m.unet3d_channels = (8, 16, 32)
    m.feat_view = 16
    m.feat = 16
    m.crop_size = 16
    m.det_features = 16
    m.dyn_channels = (16, 32, 32, 64)
    m.dyn_hidden = 128
    m.view_prediction = False
    t = c.train
    t.steps = 400
    t.batch_size = 4
    t.num_views = 2
    t.log_every = 20
    t.loader_workers = 1
    t.w_view = 0.0
    c.eval.every = 0
    c.eval.num_views = (2, 1)
    c.eval.batch_size = 8
    c.checkpoint.every = 200
    return c


def validate(c):
    validate_config(c)
