"""control_2obj: Table 4, row "2 objects": 50 episodes, two objects each with its own goal.

    python -m experiments.control --config experiments/configs/control_2obj.py --config.model=analytic,mjx --out runs/control_2obj --merge runs/control_1obj

As control_1obj (1 random camera, 1024 candidates, horizon 1) with 2 objects and up to 20 pushes
(two objects to move).
"""
from experiments.control import default_config, validate_config


def get_config():
    c = default_config()
    c.n_objects = 2
    c.max_steps = 20
    return c


def validate(c):
    validate_config(c)
