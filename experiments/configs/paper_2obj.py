"""paper_2obj: the paper's two-object setting (Table 2); GPU.

    python -m experiments.train --config experiments/configs/paper_2obj.py --workdir runs/paper_2obj
    python -m experiments.train --config experiments/configs/paper_2obj.py --config.model.boxes=detected

Data: envs/configs/paper_2obj.py (make it first: python -m envs.generate --config
envs/configs/paper_2obj.py --out data/paper_2obj --workers 16). As paper_1obj with O = 2: each
object's crop of the shared scene memory also shows its neighbour.
"""
from experiments.train import default_config, validate_config


def get_config():
    c = default_config()
    c.name = "paper_2obj"
    c.data.path = "data/paper_2obj"
    c.data.generator_config = "envs/configs/paper_2obj.py"
    c.data.n_objects = 2
    c.model.crop_scale = 1.5
    c.model.action_gain = 4.0   # action fields vs memory channels (measured on quickstart: 0.76x -> 0.50x)
    c.train.steps = 30000
    c.train.batch_size = 8
    c.train.num_views = 3
    c.eval.num_views = (3, 1)
    return c


def validate(c):
    validate_config(c)
