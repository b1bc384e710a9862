"""control_1obj: Table 4, row "1 object": 50 episodes of pushing one object to a goal 10-25 cm away.

    python -m experiments.control --config experiments/configs/control_1obj.py --config.model=analytic,mjx --out runs/control_1obj
    python -m experiments.control --config experiments/configs/control_1obj.py --checkpoint WORKDIR   # the run's own kind

Random scene (train objects, rod), random goal, 1 random camera of the 27 (num_views=3: three), 128x128
views, random-shooting MPC with 1024 candidates and horizon 1 (the paper), up to 10 pushes.
"""
import ml_collections

from experiments.control import validate_config


def base():
    c = ml_collections.ConfigDict()
    c.model = "analytic"            # analytic | mjx | ours | xyz | ... (comma-separated: several)
    c.seed = 0
    c.episodes = 50
    c.first_episode = 0             # episodes first_episode .. first_episode + episodes - 1 (shards merge)
    c.max_steps = 10
    c.success_dist = 0.05           # m, mean over objects (section 4.3)
    c.n_objects = 1
    c.object_pool = "train"
    c.effector = "rod"
    c.image_size = (128, 128)
    c.num_views = 1
    c.settle_s = 0.5
    c.goal_dist = (0.10, 0.25)      # m from the object's start
    c.goal_margin = 0.05            # goals inside |x|, |y| <= 0.3 - this
    c.goal_separation = 0.12        # m between goals of different objects
    c.num_videos = 2
    p = ml_collections.ConfigDict()
    p.num_candidates = 1024
    p.horizon = 1
    p.step_cost = "final"          # final | every: goal distance after the last push, or its mean over the pushes
    p.method = "random"             # random | cem | grad
    p.cem_iters = 3
    p.cem_elites = 64
    p.grad_topk = 16
    p.grad_steps = 10
    p.grad_lr = 0.005
    p.support = True                # cem/grad: charge first pushes the sampler could not draw (mpc.in_support)
    p.support_slack = 0.01
    p.mask_thresh = 0.7             # ours: mask occupancy counted as the object when sizing push rings
    p.travel_range = (0.02, 0.15)
    p.ring_margin = 0.025
    p.lateral_fraction = 0.5
    p.goal_dir_prob = 0.8
    p.goal_dir_std = 0.35
    p.rollout_chunk = -1            # -1: auto (CPU_ROLLOUT_CHUNK on a CPU, all at once on a GPU); 0: all at once
    p.rollout_background = -1       # trained models' rollouts keep the static scene: -1 as trained, 0 no, 1 yes
    p.compute_dtype = ""            # trained models' perception and rollouts: "" as trained, or float32 / bfloat16
    p.rollout_compose_dtype = ""    # their rollouts' crop composition: "" as trained, float32, or compute (the compute dtype)
    p.reach_radius = (0.17, 0.69)
    c.planner = p
    push = ml_collections.ConfigDict()   # envs.push.PushConfig fields
    push.push_height = 0.02
    push.speed = 0.1
    push.settle_max_s = 2.0
    push.workspace_margin = 0.05
    c.push = push
    m = ml_collections.ConfigDict()      # the 'mjx' model (simulator in the loop)
    m.num_candidates = 256               # > 0: overrides planner.num_candidates for mjx (CPU cost)
    m.timestep = 0.005
    m.collision = "hull"
    m.settle_time = 0.3
    m.max_push_length = 0.2
    c.mjx = m
    return c


def get_config():
    return base()


def validate(c):
    validate_config(c)
