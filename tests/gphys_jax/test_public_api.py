"""The package's public names are its functions however the package and its submodules were imported:
every submodule is imported first (an import of `gphys_jax.NAME` as a module rebinds the package
attribute NAME to that module), then each public function is reached both ways and called on a
tiny untrained model."""

import importlib
import pkgutil

import jax
import jax.numpy as jnp
import numpy as np

import gphys_jax

FUNCTIONS = ("perceive", "predict", "rollout", "rollout_batch", "plan", "init_params")


def _import_every_submodule() -> list[str]:
    names = [m.name for m in pkgutil.walk_packages(gphys_jax.__path__, "gphys_jax.")]
    for n in names:
        importlib.import_module(n)
    return names


def test_no_public_name_is_a_submodule():
    subs = _import_every_submodule()
    assert "gphys_jax.unroll" in subs and "gphys_jax.model" in subs and "gphys_jax.mpc" in subs
    top = {n.split(".")[1] for n in subs}
    assert not top & set(gphys_jax.__all__), sorted(top & set(gphys_jax.__all__))
    for name in gphys_jax.__all__:
        assert not isinstance(getattr(gphys_jax, name), type(gphys_jax)), name


def _tiny_params():
    from gphys_jax import geometry as geo
    grid = geo.GridSpec((-0.16, -0.16, -0.02), (0.16, 0.16, 0.14), (8, 8, 4))
    cfg = gphys_jax.ModelConfig(grid=grid, image_hw=(32, 32), num_objects=2, unet2d_features=(8, 16), feat2d=8,
                                unet3d_channels=(8, 16), feat_view=8, feat=8, crop_size=8, det_features=8,
                                dyn_channels=(16, 16, 32, 32), dyn_hidden=64, view_hw=(16, 16), view_planes=4,
                                view_features=(16, 8))
    return gphys_jax.init_params(cfg, 0)       # an int seed: the fast-compiling RBG PRNG


def _observation(rng):
    """Two views of 32x32 looking down at the table from 0.6 m (camera axes: ARCHITECTURE.md)."""
    K = np.array([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = (0.0, 0.0, 0.6)
    T2 = T.copy()
    T2[:3, 3] = (0.05, 0.0, 0.6)
    return {"rgb": rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8),
            "depth": np.full((2, 32, 32), 0.6, np.float32),
            "K": np.stack([K, K]), "T_wc": np.stack([T, T2]),
            "obj_pos": np.array([[0.0, 0.0, 0.03], [0.08, 0.05, 0.03]], np.float32),
            "obj_quat": np.array([[1, 0, 0, 0], [1, 0, 0, 0]], np.float32),
            "obj_valid": np.array([True, True])}


def test_public_functions_after_every_submodule_import():
    _import_every_submodule()
    from gphys_jax import perceive, plan, predict, rollout, rollout_batch   # the from-import sees the same
    for name in FUNCTIONS:
        f = getattr(gphys_jax, name)
        assert callable(f) and not isinstance(f, type(gphys_jax)), (name, f)
    assert (perceive, predict, rollout, rollout_batch, plan) == tuple(
        getattr(gphys_jax, n) for n in ("perceive", "predict", "rollout", "rollout_batch", "plan"))

    params = _tiny_params()
    state = perceive(params, _observation(np.random.default_rng(0)))
    O = params.config.num_objects
    assert state.pos.shape == (O, 3) and state.crops.shape[0] == O

    action = jnp.array([-0.1, 0.0, 0.05, 0.0])
    dp, dq = predict(params, state, action)
    assert dp.shape == (O, 3) and dq.shape == (O, 4)

    actions = jnp.stack([action, jnp.array([0.1, 0.05, 0.0, 0.05])])                # [T=2, 4]
    out = rollout(params, state, actions)
    assert out["pos"].shape == (2, O, 3) and out["quat"].shape == (2, O, 4)
    np.testing.assert_allclose(out["pos"][0], state.pos + dp, atol=1e-5)           # the first push is predict's
    cands = jnp.stack([actions, actions[::-1], actions * 0.5])                       # [N=3, T=2, 4]
    many = jax.jit(jax.vmap(rollout, in_axes=(None, None, 0)))(params, state, cands)
    assert many["pos"].shape == (3, 2, O, 3)
    np.testing.assert_allclose(many["pos"][0], out["pos"], atol=1e-5)

    batched = jax.tree.map(lambda x: x[None], state)
    np.testing.assert_allclose(rollout_batch(params, batched, actions[None])["pos"][0], out["pos"], atol=1e-5)

    goal = jnp.array([[0.05, 0.0], [0.08, 0.10]])
    a, info = plan(rollout, params, state, goal, jax.random.PRNGKey(1),
                   gphys_jax.PlannerConfig(num_candidates=4, horizon=2))
    assert a.shape == (4,) and bool(jnp.all(jnp.isfinite(a))) and info["best_actions"].shape == (2, 4)
