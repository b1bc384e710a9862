"""paper_2obj: the paper's two-object setting (Table 2); GPU.

    python -m experiments.train --config experiments/configs/paper_2obj.py --workdir runs/paper_2obj
    python -m experiments.train --config experiments/configs/paper_2obj.py --config.model.boxes=detected

Data: envs/configs/paper_2obj.py (make it first: python -m envs.generate --config
envs/configs/paper_2obj.py --out data/paper_2obj --workers 16). As paper_1obj with O = 2: each
object's crop of the shared scene memory also shows its neighbour.
"""
from experiments.configs import paper_1obj
from experiments.train import validate_config


def get_config():
    c = paper_1obj.get_config()      # the same models, frames and training rule, on two objects
    c.name = "paper_2obj"
    c.data.path = "data/paper_2obj"
    c.data.generator_config = "envs/configs/paper_2obj.py"
    c.data.n_objects = 2
    return c


def validate(c):
    validate_config(c)
