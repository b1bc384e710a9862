"""The number of objects is a shape, not a trained quantity (`ModelConfig.num_objects` is a padding size).

- No parameter of any kind depends on `num_objects`: the parameter shapes of every kind are the same
  for 1 and for 4 objects.
- A 2-object scene padded to 4 object slots (the extra slots invalid, placed beside the real objects)
  gives the same perception, single-step predictions, rollouts and MPC costs for the real objects as
  the unpadded scene, for 'ours', 'xyz' (whose neighbour feature must skip the padding) and
  '2d-multiview'.
- More objects than the padding size is one clear error that says how to raise it.
- (A 1-object model on 3-object scenes: test_object_count_trained.py.)
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import model as M
from gphys_jax import mpc
from gphys_jax.unroll import rollout

from test_model import observation, tiny_cfg  # noqa: E402 (tests/gphys_jax is on sys.path under pytest)

_KINDS = ("ours", "ours-depth", "xyz", "2d-multiview")

# jitted as the planner and evaluation run them (op by op, the 'ours' model compiles hundreds of
# single-op programs); the config rides in Params' treedef, so 2 and 4 slots are two traces each
_predict = jax.jit(M.predict)
_rollout = jax.jit(rollout)
_score = jax.jit(mpc.score, static_argnums=(0, 5))


@pytest.fixture(scope="module")
def ds(tiny_model_data):
    from envs.dataset import Dataset
    d = Dataset(tiny_model_data, "train")
    assert d.n_objects == 2
    return d


def _loud(p):
    """Output layers x 300 so an untrained model predicts cm-scale motions (differences show)."""
    v = jax.tree.map(lambda x: x, p.variables)
    if p.config.kind in ("ours", "ours-depth"):
        v["params"]["dynamics"]["head"] = jax.tree.map(lambda x: 300.0 * x, v["params"]["dynamics"]["head"])
    return M.Params(v, p.config)


def _pad(obs, n):
    """Object arrays padded to n slots with invalid objects 3 cm beside object 0 (not at the origin, so
    a kind that ignored `obj_valid` would see them as neighbours)."""
    O = obs["obj_pos"].shape[0]
    out = dict(obs)
    extra = obs["obj_pos"][:1] + np.array([[0.03, 0.0, 0.0]], np.float32) * np.arange(1, n - O + 1)[:, None]
    out["obj_pos"] = np.concatenate([obs["obj_pos"], extra.astype(np.float32)])
    out["obj_quat"] = np.concatenate([obs["obj_quat"], np.tile(np.float32([1, 0, 0, 0]), (n - O, 1))])
    out["obj_valid"] = np.concatenate([obs["obj_valid"], np.zeros(n - O, bool)])
    return out


@pytest.mark.parametrize("kind", _KINDS)
def test_no_parameter_depends_on_the_number_of_objects(ds, kind):
    shapes = [jax.tree.map(lambda x: x.shape, jax.eval_shape(
        lambda n=n: M.init_params(tiny_cfg(ds, kind=kind, num_objects=n), jax.random.key(0)).variables))
        for n in (1, 4)]
    assert shapes[0] == shapes[1]


@pytest.mark.parametrize("kind", ("ours", "xyz", "2d-multiview"))
def test_two_objects_padded_to_four_predict_the_same(ds, kind):
    p2 = _loud(M.init_params(tiny_cfg(ds, kind=kind, num_objects=2), 0))   # test_model's config: one init/perceive program
    p4 = p2.with_config(num_objects=4)
    obs, a = observation(ds, [0, 2])
    obs4 = _pad(obs, 4)
    s2, s4 = M.perceive(p2, obs), M.perceive(p4, obs4)
    assert s4.pos.shape == (4, 3) and not bool(jnp.any(s4.valid[2:]))
    np.testing.assert_allclose(s4.crops[:2], s2.crops, rtol=1e-5, atol=1e-6)
    acts = np.asarray(a["action"], np.float32)                              # this scene's true pushes, [T, 4]
    dp2, dq2 = _predict(p2, s2, acts[0])
    dp4, dq4 = _predict(p4, s4, acts[0])
    scale = float(jnp.abs(dp2).max())
    assert scale > 1e-4                                                     # the model predicts a motion
    np.testing.assert_allclose(dp4[:2], dp2, rtol=1e-4, atol=1e-4 * scale)
    np.testing.assert_allclose(dq4[:2], dq2, atol=1e-5)
    np.testing.assert_allclose(dp4[2:], 0.0)                                # padding does not move
    if kind == "xyz":   # the neighbour feature is what would see the padding: the nearest object is a pad
        moved = dict(obs4, obj_valid=np.ones(4, bool))
        d = float(jnp.abs(_predict(p4, M.perceive(p4, moved), acts[0])[0][0] - dp2[0]).max())
        assert d > 1e-3 * scale, "padding placed as neighbours should change xyz's prediction"
    T = np.concatenate([acts, acts[::-1]])                                  # a few pushes (eqs. 2-4 compose)
    r2, r4 = _rollout(p2, s2, T), _rollout(p4, s4, T)
    for k in ("pos", "quat"):
        np.testing.assert_allclose(r4[k][:, :2], r2[k], rtol=1e-4, atol=1e-5)
    # the planner's cost of the same candidate pushes, goals padded alike
    cfg = mpc.PlannerConfig(num_candidates=4, horizon=2)
    goal2 = np.asarray(s2.pos) + np.float32([0.05, 0.0, 0.0])
    goal4 = np.concatenate([goal2, np.asarray(s4.pos[2:])])
    cand = np.stack([T[:2], T[1:3], T[2:4], T[::2][:2]])
    c2, f2 = _score(rollout, p2, s2, jnp.asarray(cand), jnp.asarray(goal2), cfg)
    c4, f4 = _score(rollout, p4, s4, jnp.asarray(cand), jnp.asarray(goal4), cfg)
    np.testing.assert_allclose(c4, c2, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(f4[:, :2], f2, rtol=1e-4, atol=1e-5)
    if kind != "ours":   # the whole planner on padded state (ours' plan shares score's path and costs minutes here)
        action, info = mpc.plan(rollout, p4, s4, jnp.asarray(goal4), jax.random.key(0), cfg)
        assert np.all(np.isfinite(np.asarray(action))) and np.isfinite(float(info["best_cost"]))


def test_more_objects_than_the_padding_is_one_clear_error(ds):
    p = M.Params({}, tiny_cfg(ds, kind="xyz", num_objects=2))
    obs = _pad(observation(ds, [0])[0], 3)
    with pytest.raises(ValueError, match=r"3 objects, config num_objects=2 allows 1 to 2 .*with_config\(num_objects=3\)"):
        M.check_observation(p.config, obs)
    bad = dict(obs, obj_quat=obs["obj_quat"][:2])
    with pytest.raises(ValueError, match=r"'obj_quat'\] has 2 objects .*, 'obj_pos' has 3"):
        M.check_observation(p.with_config(num_objects=4).config, bad)
    M.check_observation(p.with_config(num_objects=4).config, obs)          # 3 of at most 4: fine
