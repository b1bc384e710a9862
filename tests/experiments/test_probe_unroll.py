"""experiments.probe_unroll on the tiny data with a freshly initialised 'ours' (wiring and invariants)."""
import jax
import numpy as np
import pytest

from envs import cli
from envs.cli import ConfigError


def test_probe_runs_and_keeps_the_rollouts_invariants(tiny_model_data):
    from envs.dataset import Dataset
    from experiments import probe_unroll, train
    from gphys_jax import model as M
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={tiny_model_data}"])
    params = M.init_params(train.build_model_config(config), 0)
    ds = Dataset(str(tiny_model_data), "test")
    res = probe_unroll.probe(params, ds, 2, seed=1, max_trajectories=2, batch_size=2)
    rows = res["pushes"]
    assert len(rows) == ds.n_steps and res["n_trajectories"] == min(2, ds.n_trajectories)
    for r in rows:
        assert all(np.isfinite(r[v]) and r[v] >= 0 for v in probe_unroll.VARIANTS), r
        assert r["true_mm"] > 0
    # the rollout's crops for pushes 1 and 2 are the same with or without skip connections
    for r in rows[:2]:
        assert r["crop_dist"] == 0.0 and r["skip"] == pytest.approx(r["no skip"])
    if ds.n_steps > 2:
        assert rows[2]["crop_dist"] > 0.0


def test_probe_refuses_pose_models(tiny_model_data):
    from envs.dataset import Dataset
    from experiments import probe_unroll, train
    from gphys_jax import model as M
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={tiny_model_data}",
                                "--config.model.kind=xyz"])
    params = M.init_params(train.build_model_config(config), 0)
    with pytest.raises(ConfigError, match="3D feature model"):
        probe_unroll.probe(params, Dataset(str(tiny_model_data), "test"), 2, seed=1)


def test_probe_cli_without_checkpoint_is_a_usage_error(capsys):
    """Missing --checkpoint/--data: one line on stderr and exit code 2, as every CLI of the project."""
    from experiments import probe_unroll
    with pytest.raises(SystemExit) as e:
        cli.run_main(probe_unroll.main, ["--config", "experiments/configs/tiny.py"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "needs --checkpoint RUN and --data DIR" in err and "Traceback" not in err
