"""A model trained on one object runs, unretrained, on scenes with three (the object count is a shape,
`ModelConfig.num_objects` a padding size): apart from tests/gphys_jax/test_object_count.py so that the
two long tests can run on different test workers."""
import jax
import numpy as np
import pytest

from gphys_jax import model as M


@jax.jit
def _predict_perceived(params, batch):
    """The pushes' predicted motions dp f32[B, O, 3] from the batch's perception (one program, as
    evaluation runs it: op by op the 'ours' model compiles hundreds of single-op programs)."""
    st, _, _ = M.perceive_batch(params, batch)
    return M.predict_batch(params, st, batch["action"])[0]


def test_one_object_model_runs_on_three_objects_and_beats_zero_motion(tiny_one_object_data, tiny_three_object_data):
    """A tiny 'ours' (the paper configs' push-frame head) trained on 1-object scenes, with no retraining,
    on every push of a 3-object set: its padding raised to 3, it predicts the pushed object's motion
    (the dataset's `target`) far better than predicting no motion."""
    from envs import cli
    from envs.dataset import Dataset
    from experiments import train as T
    from gphys_jax import train as TL
    cfg, _ = cli.load_config_file("experiments/configs/tiny.py")
    cfg.data.path, cfg.data.n_objects = str(tiny_one_object_data), 1
    cfg.model.dyn_push_frame = True
    mcfg, tcfg = T.build_model_config(cfg), T.build_train_config(cfg)
    assert mcfg.num_objects == 1
    state = TL.create_train_state(mcfg, tcfg, 0)
    step = TL.make_train_step(tcfg)
    it = TL.device_prefetch(Dataset(str(tiny_one_object_data), "train").batches(2, 2, rng_seed=0, with_view=True), 2)
    for _ in range(151):
        state, _ = step(state, next(it))
    p3 = state.params.with_config(num_objects=3)
    parts = []
    for split in ("train", "test"):
        d3 = Dataset(str(tiny_three_object_data), split)
        assert d3.n_objects == 3
        parts.append(d3.make_batch(np.arange(len(d3)), 2, np.random.default_rng(0), with_view=False))
    b = {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}   # every push of the set, one batch
    with pytest.raises(ValueError, match="num_objects"):                # the trained padding is too small
        M.check_observation(state.params.config, b, batched=True)
    dp = _predict_perceived(p3, b)
    r = np.arange(len(b["target"]))
    assert np.all(b["target"] >= 0)
    err = np.linalg.norm(np.asarray(dp)[r, b["target"]] - b["dp"][r, b["target"]], axis=-1)
    zero = np.linalg.norm(b["dp"][r, b["target"]], axis=-1)
    print(f"1-object model on 3-object scenes, pushed object: {1000 * err.mean():.1f} mm vs zero motion "
          f"{1000 * zero.mean():.1f} mm over {len(err)} pushes")
    assert err.mean() < 0.8 * zero.mean()
