"""control_1obj: Table 4, row "1 object": 50 episodes of pushing one object to a goal 10-25 cm away.

    python -m experiments.control --config experiments/configs/control_1obj.py --config.model=analytic,mjx --out runs/control_1obj
    python -m experiments.control --config experiments/configs/control_1obj.py --checkpoint WORKDIR   # the run's own kind

Random scene (train objects, rod), random goal, 1 random camera of the 27 (num_views=3: three), 128x128
views, random-shooting MPC with 1024 candidates and horizon 1 (the paper), up to 10 pushes: all of it
`experiments.control.default_config()` (the planner's and the push's settings are
`gphys_jax.mpc.PlannerConfig`'s and `envs.push.PushConfig`'s defaults), so this file changes nothing.
"""
from experiments.control import default_config, validate_config


def get_config():
    return default_config()


def validate(c):
    validate_config(c)
