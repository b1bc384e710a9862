"""paper_1obj: the paper's single-object setting (Table 1, Table 3 with boxes='detected'); GPU.

    python -m experiments.train --config experiments/configs/paper_1obj.py --workdir runs/paper_1obj
    python -m experiments.train --config experiments/configs/paper_1obj.py --config.model.boxes=detected

Data: envs/configs/paper_1obj.py (make it first: python -m envs.generate --config
envs/configs/paper_1obj.py --out data/paper_1obj --workers 16). 3 random views of 128x128 in
training, 3 and 1 at test; a 64x64x16 grid of 1 cm voxels; appendix A.3 towers (8, 16, 32, 64);
16^3 object crops at 1.5 cm (objects reach ~20 cm); Adam 1e-3.
"""
from experiments.train import default_config, validate_config


def get_config():
    c = default_config()
    c.name = "paper_1obj"
    c.model.crop_scale = 1.5
    c.model.action_gain = 4.0   # action fields vs memory channels (docs/RESULTS.md)
    # Every kind works in the push's frame (each push turned to run along +x, the motion turned back:
    # exact on a level table). The paper's world-frame forms: --config.model.dyn_push_frame=False (ours,
    # ours-depth), xyz_push_frame=False (xyz), mv_push_frame=False (2d-multiview).
    c.model.dyn_push_frame = True
    c.model.xyz_push_frame = True
    c.model.mv_push_frame = True
    # Rollouts keep the static scene around the objects in the crops (not in the paper; multi-step only,
    # training and single-step predictions are unchanged). The paper's eq. 4 crops:
    # --config.model.rollout_background=False; experiments.evaluate reports both ('skip_nobg').
    c.model.rollout_background = True
    c.train.steps = 40000      # an upper bound: validation decides when to stop
    c.train.patience = 5        # stop once 5 validation evaluations in a row found no new best
    return c


def validate(c):
    validate_config(c)
