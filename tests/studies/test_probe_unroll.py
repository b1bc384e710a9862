"""studies.probe_unroll on the tiny data with a freshly initialised 'ours' (wiring and invariants)."""
import jax
import numpy as np
import pytest

from envs import cli
from envs.cli import ConfigError


def test_probe_runs_and_keeps_the_rollouts_invariants(tiny_three_push_data):
    from envs.dataset import Dataset
    from experiments import train
    from studies import probe_unroll
    from gphys_jax import model as M
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py",
                                f"--config.data.path={tiny_three_push_data}"])
    params = M.init_params(train.build_model_config(config), 0)
    ds = Dataset(str(tiny_three_push_data), "test")
    assert ds.n_steps == 3
    res = probe_unroll.probe(params, ds, 2, seed=1, max_trajectories=2, batch_size=2)
    rows = res["pushes"]
    assert len(rows) == 3 and res["n_trajectories"] == min(2, ds.n_trajectories)
    for r in rows:
        assert all(np.isfinite(r[v]) and r[v] >= 0 for v in probe_unroll.VARIANTS), r
        assert r["true_mm"] > 0
    # pushes 1 and 2: one warp of the initial crops either way, so skip == no skip (to rounding: XLA
    # flags other than the default move it off exact 0, e.g. 2e-8 at --xla_backend_optimization_level=0)
    for r in rows[:2]:
        assert r["crop_dist"] < 1e-6 and r["skip"] == pytest.approx(r["no skip"])
    # push 3: no skip resamples twice, skip once from the initial crops
    assert rows[2]["crop_dist"] > 1e-3


def test_probe_refuses_pose_models(tiny_model_data):
    from envs.dataset import Dataset
    from experiments import train
    from studies import probe_unroll
    from gphys_jax import model as M
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={tiny_model_data}",
                                "--config.model.kind=xyz"])
    params = M.init_params(train.build_model_config(config), 0)
    with pytest.raises(ConfigError, match="3D feature model"):
        probe_unroll.probe(params, Dataset(str(tiny_model_data), "test"), 2, seed=1)


def test_probe_cli_without_checkpoint_is_a_usage_error(capsys):
    """Missing --checkpoint/--data: one line on stderr and exit code 2, as every CLI of the project."""
    from studies import probe_unroll
    with pytest.raises(SystemExit) as e:
        cli.run_main(probe_unroll.main, ["--config", "experiments/configs/tiny.py"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "needs --checkpoint RUN and --data DIR" in err and "Traceback" not in err
