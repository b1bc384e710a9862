"""quickstart: train a small 'ours' model on a 2-core CPU in minutes, data included.

    python -m experiments.train --config experiments/configs/quickstart.py --workdir runs/quickstart

Generates data/quickstart first if missing (envs/configs/quickstart.py: 1 object, 8 cameras at
64x64, a 32x32x8 grid of 2 cm voxels). Model: 2 input views, a 3-level 2D tower (16, 32, 64), 3-level
3D towers (8, 16, 32), 16 memory channels, 16^3 crops (32 cm at 2 cm voxels), a detector trunk of 8
channels, a dynamics head whose first conv has stride 2 and that works in the push's frame
(`dyn_push_frame`, as in the paper configs), action fields x4 (`action_gain`); view prediction off (a
large share of a CPU step for little at this size). `train.max_seconds` caps training on a busy
machine (fewer steps, worse numbers). What it reaches: docs/RESULTS.md, "Quickstart".
"""
from experiments.train import default_config, validate_config


def get_config():
    c = default_config()
    c.name = "quickstart"
    d = c.data
    d.path = "data/quickstart"
    d.generator_config = "envs/configs/quickstart.py"
    d.auto_generate = True
    d.image_size = (64, 64)
    d.voxel_size = 0.02
    d.grid_shape = (32, 32, 8)
    m = c.model
    m.unet2d_features = (16, 32, 64)
    m.feat2d = 16
    m.unet3d_channels = (8, 16, 32)
    m.feat_view = 16
    m.feat = 16
    m.det_features = 8
    m.dyn_channels = (16, 32, 32, 64)
    m.dyn_strides = (2, 2, 2, 1)      # 16^3 -> 8^3 -> 4^3 -> 2^3 -> 2^3: stride 1 first would be a large share of a CPU step
    m.dyn_hidden = 128
    m.action_gain = 4.0
    m.dyn_push_frame = True           # as the paper configs; measured here: docs/results/qs_ablations
    m.view_prediction = False
    t = c.train
    t.steps = 450
    t.max_seconds = 360.0               # caps a loaded machine; an idle 2-core one makes all 450 steps within it
    t.batch_size = 4
    t.num_views = 2
    t.log_every = 20
    t.loader_workers = 1
    t.w_view = 0.0
    c.eval.every = 0
    c.eval.num_views = (2, 1)
    c.checkpoint.every = 200
    return c


def validate(c):
    validate_config(c)
