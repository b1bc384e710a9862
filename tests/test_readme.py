"""The README's Python example runs as written (its code block is read from README.md and executed in a
folder where `runs/quickstart` is a tiny experiments.train run), and the helpers it uses
(`experiments.runs`) return what `gphys_jax.perceive` takes: depth in metres, objects padded to the
model's slots, views as asked."""
import os
import re

import numpy as np
import pytest

from envs import cli

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def readme_python_block() -> str:
    """The ```python block of the README's "From Python" paragraph."""
    text = open(os.path.join(REPO, "README.md")).read()
    i = text.index("From Python")
    m = re.compile(r"```python\n(.*?)```", re.S).search(text, i)
    assert m is not None, "README: no python block after 'From Python'"
    return m.group(1)


@pytest.fixture(scope="module")
def tiny_run(tiny_model_data, tmp_path_factory):
    """A model of the tiny config trained one step by experiments.train (config.json and an Orbax
    checkpoint in its workdir, as the CLI writes them). Kind 'xyz': the block's wiring is what is tested
    here, and its compiles are short; tests/gphys_jax/test_public_api.py calls the same functions on a
    3D feature kind."""
    from experiments import train
    config, _ = cli.parse_args(["--config", os.path.join(REPO, "experiments/configs/tiny.py"),
                                f"--config.data.path={tiny_model_data}", "--config.train.steps=1",
                                "--config.checkpoint.every=1", "--config.eval.final=False",
                                "--config.model.kind=xyz"])
    wd = tmp_path_factory.mktemp("readme") / "wd"
    train.train(config, str(wd), log=lambda *a: None, progress=False)
    return wd


def test_readme_python_example_runs_as_written(tiny_run, tmp_path, monkeypatch):
    code = readme_python_block()
    assert 'runs.load_run("runs/quickstart")' in code and "jax.vmap(gphys_jax.rollout" in code
    (tmp_path / "runs").mkdir()
    os.symlink(tiny_run, tmp_path / "runs" / "quickstart")
    monkeypatch.chdir(tmp_path)
    ns = {}
    exec(compile(code, "README.md", "exec"), ns)
    params, state = ns["params"], ns["state"]
    O = params.config.num_objects
    assert ns["run"].step == 1 and params.config.kind == "xyz"
    assert ns["dp"].shape == (O, 3) and ns["out"]["pos"].shape == (1, O, 3)
    N, T = ns["actions"].shape[:2]
    assert ns["rollouts"]["pos"].shape == (N, T, O, 3) and ns["best"].shape == (T, 4)
    np.testing.assert_allclose(ns["out"]["pos"][0], state.pos + ns["dp"], atol=1e-5)
    # the scene's observation, the last one perceived: its objects are the scene's, padded
    pos, _ = ns["scene"].object_poses()
    n = len(pos)
    np.testing.assert_allclose(np.asarray(state.pos[:n]), pos, atol=1e-6)
    assert list(np.asarray(state.valid)) == [True] * n + [False] * (O - n)


def test_dataset_observation_is_in_metres_with_the_asked_views(tiny_model_data):
    from envs.dataset import Dataset
    from experiments import runs
    ds = Dataset(str(tiny_model_data), "test")
    a = ds.trajectory(0)
    obs = runs.dataset_observation(ds, traj=0, t=1, views=[3, 1])
    assert obs["depth"].dtype == np.float32 and obs["rgb"].shape == (2,) + tuple(ds.image_size) + (3,)
    np.testing.assert_allclose(obs["depth"], a["depth"][1, [3, 1]] / 1000.0, rtol=1e-6)   # u16 mm -> m
    assert 0.1 < obs["depth"][obs["depth"] > 0].mean() < 5.0
    np.testing.assert_array_equal(obs["T_wc"], a["T_wc"][[3, 1]])
    np.testing.assert_array_equal(obs["obj_pos"], a["obj_pos"][1])
    assert "obj_occ" not in obs and runs.dataset_observation(ds, gt_masks=True)["obj_occ"].shape[0] == ds.n_objects
    drawn = runs.dataset_observation(ds, views=2, seed=5)
    assert drawn["K"].shape == (2, 3, 3)
    with pytest.raises(ValueError, match=f"views={ds.n_cameras + 1}: the set has {ds.n_cameras} cameras"):
        runs.dataset_observation(ds, views=ds.n_cameras + 1)
    with pytest.raises(ValueError, match="traj=99"):
        runs.dataset_observation(ds, traj=99)


def test_scene_observation_pads_objects_and_renders_metres(tiny_model_data):
    from experiments import runs
    scene = runs.dataset_scene(tiny_model_data, seed=3, n_objects=1)
    assert scene.n_objects == 1
    obs = runs.scene_observation(scene, views=[0, 2], num_objects=3)
    assert obs["rgb"].shape[:2] == (2, scene.config.image_size[0]) and obs["rgb"].dtype == np.uint8
    assert list(obs["obj_valid"]) == [True, False, False] and obs["obj_quat"].shape == (3, 4)
    np.testing.assert_allclose(obs["obj_pos"][0], scene.object_poses()[0][0], atol=1e-6)
    d = obs["depth"][obs["depth"] > 0]
    assert d.size and 0.1 < d.mean() < 5.0                                       # metres, not millimetres
    with pytest.raises(ValueError, match="num_objects=0"):
        runs.scene_observation(scene, num_objects=0)
