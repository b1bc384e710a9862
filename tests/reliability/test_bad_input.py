"""Bad input wherever a user types something: one-line causes, never a traceback from deep inside JAX.

tests/envs/test_cli.py covers `envs.cli.parse_args` on a toy config and test_generate.py two
generator typos. Here the real CLIs run as child processes on the real configs (exit code 2, stderr
exactly one line starting 'error:', no 'Traceback'), all launched at once to keep the wall time
down; then the in-process surfaces: `gphys_jax.perceive` observations and checked-mode quaternions.
"""
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

import gphys_jax
import gphys_jax.geometry as g
from envs import cli
from relutil import REPO, TINY, TINY_TRAIN, sub_env

GEN = [sys.executable, "-m", "envs.generate", "--config", TINY, "--quiet"]
CONTROL = REPO + "/experiments/configs/control_1obj.py"
TRAIN = [sys.executable, "-m", "experiments.train", "--config", TINY_TRAIN, "--config.data.auto_generate=false"]

# name -> (argv tail, fragments the one error line must contain)
CASES = {
    "gen_typo_nested": (GEN + ["--out", "{tmp}/g1", "--config.push.sped=0.1"],
                        ["unknown config key 'push.sped'", "did you mean", "push.speed"]),
    "gen_wrong_type": (GEN + ["--out", "{tmp}/g2", "--config.n_trajectories=abc"],
                       ["--config.n_trajectories", "expected an integer", "'abc'"]),
    "gen_range": (GEN + ["--out", "{tmp}/g3", "--config.test_fraction=1.5"], ["test_fraction", "out of range"]),
    "gen_choice": (GEN + ["--out", "{tmp}/g4", "--config.effector=spoon"], ["effector", "spoon", "choose"]),
    "gen_flag_typo": (GEN + ["--out", "{tmp}/g5", "--workerz", "2"], ["unknown flag --workerz", "--workers"]),
    "gen_no_config": ([sys.executable, "-m", "envs.generate", "--config", "{tmp}/nope.py", "--out", "{tmp}/g6"],
                      ["config file not found", "nope.py"]),
    "train_typo": (TRAIN + ["--workdir", "{tmp}/t1", "--config.train.stepz=5"],
                   ["unknown config key 'train.stepz'", "did you mean", "train.steps"]),
    "train_wrong_type": (TRAIN + ["--workdir", "{tmp}/t2", "--config.train.num_views=two"],
                         ["--config.train.num_views", "expected an integer"]),
    "train_choice": (TRAIN + ["--workdir", "{tmp}/t3", "--config.nan_policy=ignore"], ["nan_policy", "'stop' or 'skip'"]),
    "train_shape": (TRAIN + ["--workdir", "{tmp}/t4", "--config.data.image_size=(63,63)"],
                    ["image_size", "divisible"]),
    "train_no_data": (TRAIN + ["--workdir", "{tmp}/t5", "--config.data.path={tmp}/missing"],
                      ["no dataset at", "python -m envs.generate"]),
    "train_other_dataset": (TRAIN + ["--workdir", "{tmp}/t6", "--config.data.path={ref}", "--config.data.n_objects=1"],
                            ["dataset does not match the config", "n_objects", "expected 1"]),
    "train_tuple_elements": (TRAIN + ["--workdir", "{tmp}/t7", "--config.model.unet2d_features=(8,x)"],
                             ["unet2d_features"]),
    "control_mask_thresh": ([sys.executable, "-m", "experiments.control", "--config", CONTROL,
                             "--config.planner.mask_thresh=1.5"], ["planner.mask_thresh", "(0, 1)", "1.5"]),
    "mask_radii_thresholds": ([sys.executable, "-m", "studies.mask_radii", "--config", CONTROL,
                               "--thresholds", "0.5,2"], ["--thresholds", "(0, 1)"]),
}
XFAIL: dict = {}   # all bugs these cases found are fixed


@pytest.fixture(scope="module")
def cli_runs(tiny_ref, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("badcli")
    procs = {}
    for name, (argv, _) in CASES.items():
        argv = [a.replace("{tmp}", str(tmp)).replace("{ref}", str(tiny_ref)) for a in argv]
        procs[name] = subprocess.Popen(argv, cwd=str(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       env=sub_env(PYTHONPATH=REPO))
    return {n: (p.wait(timeout=600), *p.communicate()) for n, p in procs.items()}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=XFAIL[n]))
                                  if n in XFAIL else n for n in CASES])
def test_cli_bad_input_is_one_line(cli_runs, name):
    rc, so, se = cli_runs[name]
    lines = [ln for ln in se.splitlines() if ln.strip()]
    assert rc == 2 and "Traceback" not in se, f"rc={rc}\n{se[-3000:]}"
    assert len(lines) == 1 and lines[0].startswith("error:"), se
    for frag in CASES[name][1]:
        assert frag in lines[0], (frag, lines[0])


def test_unknown_train_key_lists_close_matches_in_process():
    with pytest.raises(cli.ConfigError, match=r"did you mean .*checkpoint\.keep"):
        cli.parse_args(["--config", TINY_TRAIN, "--config.checkpoint.kepe=3"])
    with pytest.raises(cli.ConfigError, match=r"is a group"):
        cli.parse_args(["--config", TINY_TRAIN, "--config.train=3"])


def test_nan_learning_rate_is_rejected():
    with pytest.raises(cli.ConfigError, match="learning_rate"):
        cli.parse_args(["--config", TINY_TRAIN, "--config.train.learning_rate=nan"])


def test_zero_objects_is_rejected():
    with pytest.raises(cli.ConfigError, match="n_objects"):
        cli.parse_args(["--config", TINY_TRAIN, "--config.data.n_objects=0"])


# ------------------------------------------------------------------------------- perceive(obs)

@pytest.fixture(scope="module")
def tiny_params():
    """Params of the tiny model config. perceive validates the observation before touching the
    variables, so the bad-observation cases need no initialised network (and no compile)."""
    from experiments import train as T
    cfg, _ = cli.load_config_file(TINY_TRAIN)
    mc = T.build_model_config(cfg)
    return gphys_jax.model.Params({}, mc)


def _obs(V=2, H=64, W=64, O=2):
    rng = np.random.default_rng(0)
    return {"rgb": rng.integers(0, 255, (V, H, W, 3), np.uint8), "depth": np.ones((V, H, W), np.float32),
            "K": np.tile(np.eye(3, dtype=np.float32), (V, 1, 1)), "T_wc": np.tile(np.eye(4, dtype=np.float32), (V, 1, 1)),
            "obj_pos": np.zeros((O, 3), np.float32), "obj_quat": np.tile([1.0, 0, 0, 0], (O, 1)).astype(np.float32),
            "obj_valid": np.ones(O, bool)}


def _bad_obs():
    o = {}
    for k in ("K", "T_wc", "depth"):
        d = _obs()
        del d[k]
        o[f"missing_{k}"] = (d, [repr(k), "missing"])
    d = _obs()
    d["rgb"] = np.zeros((2, 32, 32, 3), np.uint8)
    o["small_rgb"] = (d, ["'rgb'", "(2, 32, 32, 3)", "image_hw=(64, 64)"])
    d = _obs()
    d["depth"] = np.ones((2, 64, 48), np.float32)
    o["depth_other_size"] = (d, ["'depth'", "(2, 64, 48)"])
    d = _obs()
    d["K"] = np.tile(np.eye(3, dtype=np.float32), (3, 1, 1))
    o["views_disagree"] = (d, ["'K'", "3 views", "2"])
    d = _obs(O=3)
    o["objects"] = (d, ["'obj_pos'", "num_objects=2"])
    o["not_a_dict"] = ([1, 2], ["must be a dict"])
    return o


@pytest.mark.parametrize("case", sorted(_bad_obs()))
def test_perceive_rejects_bad_observation_in_one_line(tiny_params, case):
    obs, frags = _bad_obs()[case]
    with pytest.raises(ValueError) as e:
        gphys_jax.perceive(tiny_params, obs)
    msg = str(e.value)
    assert "\n" not in msg
    for f in frags:
        assert f in msg, (f, msg)
    # raised by the validation, not from inside a trace
    assert e.traceback[-1].name == "check_observation" or "must be a dict" in msg


def test_good_observation_passes_the_check(tiny_params):
    gphys_jax.model.check_observation(tiny_params.config, _obs())
    with pytest.raises(ValueError, match="must be a gphys_jax.model.Params"):
        gphys_jax.perceive({"params": {}}, _obs())


# ------------------------------------------------------------------------- checked quaternions
# tests/gphys_jax/test_geometry.py checks quat_mul and transform_grid; here every checked entry point,
# batched inputs (the index of the bad row is named) and the tolerance.

_Q = np.array([1.0, 0, 0, 0], np.float32)
_BAD = {"nan": (np.array([np.nan, 0, 0, 1.0]), "non-finite"), "inf": (np.array([np.inf, 0, 0, 0]), "non-finite"),
        "long": (np.array([1.0, 1.0, 0, 0]), "norm 1.41421"), "zero": (np.zeros(4), "norm 0")}
_CALLS = {
    "quat_rotate": lambda q: g.quat_rotate(q, np.ones(3, np.float32)),
    "quat_to_mat": lambda q: g.quat_to_mat(q),
    "quat_relative": lambda q: g.quat_relative(_Q, q),
    "quat_angle_deg": lambda q: g.quat_angle_deg(q, _Q),
    "compose_motion": lambda q: g.compose_motion(np.zeros(3), _Q, np.zeros(3), q),
    "inverse_motion": lambda q: g.inverse_motion(np.zeros(3), q, np.zeros(3), _Q),
    "crop_and_transform": lambda q: g.crop_and_transform(jnp.zeros((8, 8, 8, 1)), g.GridSpec((0, 0, 0), (1, 1, 1), (8, 8, 8)),
                                                         np.full(3, 0.5, np.float32), q, (4, 4, 4)),
}


@pytest.mark.parametrize("fn", sorted(_CALLS))
@pytest.mark.parametrize("bad", sorted(_BAD))
def test_checked_quaternions_one_line(fn, bad):
    q, word = _BAD[bad]
    with g.checked_quats(), pytest.raises(ValueError, match=word) as e:
        _CALLS[fn](q.astype(np.float32))
    assert "\n" not in str(e.value) and "quaternion argument" in str(e.value)
    _CALLS[fn](_Q)   # and a unit quaternion passes


def test_checked_quaternions_name_the_row_and_honour_atol():
    qs = np.tile(_Q, (3, 5, 1))
    qs[2, 4] = [1.0, 0.01, 0, 0]          # norm 1.00005: inside the default 1e-3
    g.check_quat(qs)
    qs[1, 3] = [0.9, 0, 0, 0]
    with pytest.raises(ValueError, match=r"index \(1, 3\) has norm 0\.9"):
        g.check_quat(qs)
    with g.checked_quats(atol=1e-6), pytest.raises(ValueError, match=r"index \(2, 4\)"):
        g.quat_to_mat(np.where(np.arange(3)[:, None, None] == 1, _Q, qs))
    with pytest.raises(ValueError, match=r"shape \[\.\.\., 4\]"):
        g.check_quat(np.ones((2, 3)))
