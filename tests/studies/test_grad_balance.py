"""studies/grad_balance: each training-loss term's gradient per module, on the tiny 'ours' model."""
import json
import math
import os

import numpy as np

from studies import grad_balance as G


def test_rotation_slope_is_the_derivative_of_eq1s_rotation_term():
    f = lambda t: math.sin(t / 2) ** 2           # 1 - <dq, dq*>^2 at an error of angle t  # noqa: E731
    for deg in (1.0, 6.0, 30.0):
        t, h = math.radians(deg), 1e-6
        assert abs(G.rotation_slope(deg) - (f(t + h) - f(t - h)) / (2 * h)) < 1e-6
        g = lambda t: abs(math.sin(t / 2))          # rotation_loss='sin'  # noqa: E731
        assert abs(G.rotation_slope(deg, "sin") - (g(t + h) - g(t - h)) / (2 * h)) < 1e-6


def test_terms_add_up_to_the_training_loss_and_reach_only_their_modules(tiny_model_data, tmp_path):
    """translation + rotation is w_motion * eq. 1 as gphys_jax.model computes it, and the terms sum to
    the trainer's loss; through the CLI on a run: the motion reaches no detector weight and the
    detector's loss no dynamics weight (they share only the encoder), cosines are cosines."""
    from envs import cli
    from experiments import train as T
    from experiments.checkpoint import Checkpointer
    from gphys_jax import train as TL
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", "--config.model.kind=ours",
                                f"--config.data.path={tiny_model_data}"])
    mcfg, tcfg = T.build_model_config(config), T.build_train_config(config)
    state = TL.create_train_state(mcfg, tcfg, 0)
    wd = tmp_path / "wd"
    os.makedirs(wd)
    (wd / "config.json").write_text(config.to_json(indent=2))
    ck = Checkpointer(str(wd / "checkpoints"), 1, 1)
    ck.maybe_save(state, force=True)
    ck.close()
    G.main(["--checkpoint", str(wd), "--batches", "2", "--batch-size", "2", "--out", str(tmp_path / "b.json")])
    res = json.load(open(tmp_path / "b.json"))
    mods = res["modules"]
    assert res["batches"] == 2 and res["rot_deg"] >= 0
    terms, parts = res["losses"], res["model_parts"]
    np.testing.assert_allclose(terms["translation"] + terms["rotation"], tcfg.w_motion * parts["motion"], rtol=1e-5)
    np.testing.assert_allclose(sum(terms.values()), float(TL._total(parts, tcfg)), rtol=1e-5)
    assert set(res["terms"]) >= {"translation", "rotation", "detection"}
    det = [m for m in mods if "det" in m]
    dyn = [m for m in mods if "dyn" in m]
    assert det and dyn, sorted(mods)
    for m in det:
        assert mods[m]["translation"] == 0 and mods[m]["rotation"] == 0 and mods[m]["detection"] > 0
    for m in dyn:
        assert mods[m]["detection"] == 0 and mods[m]["translation"] > 0
    assert res["encoder"] and not set(res["encoder"]) & set(det + dyn)
    assert all(-1 <= c <= 1 for c in res["cosine"].values())
