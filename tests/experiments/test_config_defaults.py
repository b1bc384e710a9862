"""One source of each default: the dataclasses hold them, the CLI's config groups are built from them,
and a config file sets only what differs from them (big_vision style)."""
import dataclasses
import glob
import math
import os

import ml_collections
import pytest

from envs import cli
from envs import push as push_lib
from experiments import control, train
from gphys_jax import mpc
from gphys_jax.model import ModelConfig
from gphys_jax.train import TrainConfig

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CONFIGS = sorted(p for p in glob.glob(os.path.join(REPO, "experiments/configs/*.py"))
                 if not p.endswith("__init__.py"))


def _poison(v):
    """A value of `v`'s type that equals no default: what a key a config file leaves alone ends up at."""
    if isinstance(v, bool):
        return not v
    if isinstance(v, int):
        return v + 7919
    if isinstance(v, float):
        return (v + 0.123457) if math.isfinite(v) else 0.123457
    if isinstance(v, str):
        return v + "~unset"
    if isinstance(v, tuple):
        return tuple(_poison(x) for x in v) + (v[-1],) if v else ("~unset",)
    if v is None:
        return "~unset"
    raise TypeError(f"no poison for {v!r}")


def _poisoned(cfg: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    out = ml_collections.ConfigDict()
    for k, v in cfg.items():
        out[k] = _poisoned(v) if isinstance(v, ml_collections.ConfigDict) else _poison(v)
    return out


def _leaves(cfg, prefix=""):
    for k, v in cfg.items():
        if isinstance(v, ml_collections.ConfigDict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _get(cfg, key):
    for p in key.split("."):
        cfg = cfg[p]
    return cfg


def _default_for(path):
    src = open(path).read()
    return (control, control.default_config) if "experiments.control import" in src else (train, train.default_config)


def _load_fresh(path):
    """cli.load_config_file with every config module the file imports (paper_2obj imports paper_1obj)
    imported anew, under the poisoned default, and forgotten afterwards: one kept would hold the
    poisoned default for every later test, one imported earlier would hide it from this one."""
    import sys
    import experiments.configs as pkg
    pre = "experiments.configs."

    def take():
        mods = {n: sys.modules.pop(n) for n in [n for n in sys.modules if n.startswith(pre)]}
        for n in mods:
            pkg.__dict__.pop(n[len(pre):], None)
        return mods
    saved = take()
    try:
        return cli.load_config_file(path)
    finally:
        take()
        sys.modules.update(saved)
        for n, m in saved.items():
            setattr(pkg, n[len(pre):], m)


@pytest.mark.parametrize("path", CONFIGS, ids=os.path.basename)
def test_no_config_restates_a_default(path, monkeypatch):
    """Run the config file on a default config whose every value is changed: a key that comes back
    equal to the real default was set to the default by the file (a restated default); a key the file
    adds is a field no code reads a default for."""
    module, default_config = _default_for(path)
    real = default_config()
    monkeypatch.setattr(module, "default_config", lambda: _poisoned(real))
    got, _ = _load_fresh(path)
    restated = [k for k, v in _leaves(real) if _get(got, k) == v]
    assert not restated, f"{os.path.basename(path)} restates code defaults: {restated}"
    added = sorted(set(dict(_leaves(got))) - set(dict(_leaves(real))))
    assert not added, f"{os.path.basename(path)} sets keys the default config lacks: {added}"


def test_the_poison_catches_a_restated_default(monkeypatch, tmp_path):
    """The check above can fail: of a file that sets one key to its default and another to something
    else, the first is caught and the second is not."""
    p = tmp_path / "restating.py"
    p.write_text("from experiments.train import default_config\n\n"
                 "def get_config():\n    c = default_config()\n    c.model.det_topk = 32\n"
                 "    c.train.w_view = 0.5\n    return c\n")
    real = train.default_config()
    assert real.model.det_topk == 32 and real.train.w_view != 0.5
    monkeypatch.setattr(train, "default_config", lambda: _poisoned(real))
    got, _ = cli.load_config_file(str(p))
    assert [k for k, v in _leaves(real) if _get(got, k) == v] == ["model.det_topk"]


def _field_defaults(cls, exclude=()):
    return {f.name: f.default for f in dataclasses.fields(cls) if f.name not in exclude}


def test_config_groups_are_the_dataclass_defaults():
    """The CLI's groups hold exactly the dataclasses' fields at their defaults (plus the command's own
    keys), and building them from an untouched default config gives the dataclasses' defaults."""
    c = train.default_config()
    assert c.model.to_dict() == _field_defaults(ModelConfig, train.MODEL_FROM_DATA)
    assert c.train.to_dict() == {**_field_defaults(TrainConfig), **train.TRAIN_KEYS}
    mc = train.build_model_config(c)
    assert mc == ModelConfig(grid=mc.grid, image_hw=tuple(c.data.image_size), num_objects=c.data.n_objects)
    assert train.build_train_config(c) == TrainConfig()
    k = control.default_config()
    assert k.planner.to_dict() == {**_field_defaults(mpc.PlannerConfig), **control.PLANNER_KEYS}
    assert k.push.to_dict() == _field_defaults(push_lib.PushConfig)
    assert control.planner_config_from(k, "analytic") == mpc.PlannerConfig()
    assert push_lib.push_config_from(k) == push_lib.PushConfig()
    # the planner's reach annulus is centred on the arm the control runs (gphys_jax cannot import envs)
    from envs import arm
    assert mpc.PlannerConfig().reach_center == tuple(float(x) for x in arm.ARM_BASE_POS[:2])


def test_settled_planner_defaults():
    """The drifted planner defaults, settled on what the control runs used: pushes 2-15 cm past the
    ring, and rollouts chunked automatically (CPU_ROLLOUT_CHUNK on a CPU, all at once elsewhere)."""
    p = mpc.PlannerConfig()
    assert p.travel_range == (0.02, 0.15) and p.rollout_chunk == -1
    assert mpc.resolve_rollout_chunk(p.rollout_chunk, "cpu") == mpc.CPU_ROLLOUT_CHUNK
    assert mpc.resolve_rollout_chunk(p.rollout_chunk, "gpu") == 0


def test_every_field_is_a_flag_and_a_typo_names_the_field():
    """Fields no config file ever named are flags too; a mistyped one is a one-line error naming it."""
    tiny = os.path.join(REPO, "experiments/configs/tiny.py")
    ctl = os.path.join(REPO, "experiments/configs/control_1obj.py")
    c, _ = cli.parse_args(["--config", tiny, "--config.model.det_topk=8", "--config.model.view_depth=(0.4,1.2)"])
    mc = train.build_model_config(c)
    assert mc.det_topk == 8 and mc.view_depth == (0.4, 1.2)
    k, _ = cli.parse_args(["--config", ctl, "--config.planner.cem_min_std=0.01", "--config.push.max_tries=9"])
    assert control.planner_config_from(k, "analytic").cem_min_std == 0.01
    assert push_lib.push_config_from(k).max_tries == 9
    with pytest.raises(cli.ConfigError, match=r"unknown config key 'model.det_topkk'; did you mean model.det_topk"):
        cli.parse_args(["--config", tiny, "--config.model.det_topkk=8"])
    # a key a config file (or a saved config.json) adds to a group is caught when the group is built
    c.model.actoin_gain = 4.0
    with pytest.raises(cli.ConfigError, match=r"unknown config key 'model.actoin_gain'; did you mean model.action_gain"):
        train.build_model_config(c)
    del c.model["actoin_gain"]
    c.model.num_objects = 3   # comes from config.data, not the model group
    with pytest.raises(cli.ConfigError, match=r"'model.num_objects' is not a config key: the command derives it"):
        train.build_model_config(c)


def test_a_saved_config_without_newer_fields_keeps_their_defaults():
    """A config.json saved before a field existed lacks it: building it gives the field's default."""
    c = train.default_config()
    saved = ml_collections.ConfigDict(c.to_dict())
    del saved.model["det_topk"], saved.train["w_view"]
    assert train.build_model_config(saved) == train.build_model_config(c)
    assert train.build_train_config(saved) == TrainConfig()


@pytest.mark.parametrize("config, flag, words", [
    ("tiny", "--config.model.crop_size=1", ["config.model", "crop_size", "[2, 64]"]),
    ("tiny", "--config.model.norm=layer", ["config.model", "norm", "'layer'"]),
    ("tiny", "--config.model.kind=nope", ["config.model", "kind", "'nope'"]),
    ("tiny", "--config.train.learning_rate=nan", ["config.train.learning_rate", "nan"]),
    ("tiny", "--config.train.grad_clip=-1", ["config.train.grad_clip", ">= 0"]),
    ("tiny", "--config.train.translation_loss=l3", ["config.train.translation_loss", "'l3'"]),
    ("control_1obj", "--config.planner.mask_thresh=1.5", ["config.planner.mask_thresh", "(0, 1)", "1.5"]),
    ("control_1obj", "--config.planner.method=annealing", ["config.planner.method", "'annealing'"]),
    ("control_1obj", "--config.planner.rollout_chunk=-2", ["config.planner.rollout_chunk", "-2"]),
    ("control_1obj", "--config.planner.horizon=0", ["config.planner", "horizon"]),
    ("control_1obj", "--config.planner.rollout_background=2", ["planner.rollout_background", "out of range"]),
])
def test_values_are_checked_once_by_the_dataclasses(config, flag, words):
    """Each bad value is one line naming the key: the dataclasses' checks, turned into ConfigError."""
    with pytest.raises(cli.ConfigError) as e:
        cli.parse_args(["--config", os.path.join(REPO, f"experiments/configs/{config}.py"), flag])
    assert all(w in str(e.value) for w in words) and "\n" not in str(e.value), str(e.value)
