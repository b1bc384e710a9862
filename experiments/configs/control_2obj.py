"""control_2obj: Table 4, row "2 objects": 50 episodes, two objects each with its own goal.

    python -m experiments.control --config experiments/configs/control_2obj.py --config.model=analytic,mjx --out runs/control_2obj --merge runs/control_1obj

As control_1obj (1 random camera, 1024 candidates, horizon 1) with 2 objects and up to 20 pushes
(two objects to move).
"""
import importlib.util
import os

from experiments.control import validate_config


def _base():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "control_1obj.py")
    spec = importlib.util.spec_from_file_location("_control_1obj", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.base()


def get_config():
    c = _base()
    c.n_objects = 2
    c.max_steps = 20
    return c


def validate(c):
    validate_config(c)
