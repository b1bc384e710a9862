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
    c.model.action_gain = 4.0   # action fields vs memory channels (docs/RESULTS.md)
    # Every kind works in the push's frame (each push turned to run along +x, the motion turned back:
    # exact on a level table). The paper's world-frame forms: --config.model.dyn_push_frame=False (ours,
    # ours-depth), xyz_push_frame=False (xyz), mv_push_frame=False (2d-multiview).
    c.model.dyn_push_frame = True
    c.model.xyz_push_frame = True
    c.model.mv_push_frame = True
    c.train.steps = 40000      # an upper bound: validation decides when to stop
    c.train.patience = 5        # stop once 5 validation evaluations in a row found no new best
    return c


def validate(c):
    validate_config(c)
