"""gphys-jax: geometry-aware visual predictive models of intuitive physics, in JAX.

    import gphys_jax
    params = gphys_jax.init_params(gphys_jax.ModelConfig(...), jax.random.PRNGKey(0))
    state = gphys_jax.perceive(params, observation)     # SceneState
    dp, dq = gphys_jax.predict(params, state, action)   # per-object relative motion
    out = gphys_jax.rollout(params, state, actions)     # actions f32[T, 4] -> out['pos'] f32[T, O, 3], ...
    action, info = gphys_jax.plan(gphys_jax.rollout, params, state, goal, key, gphys_jax.PlannerConfig())

Names resolve lazily (importing the package does not import flax or build anything). The rollout lives
in the submodule `gphys_jax.unroll`: no submodule shares a name with a public function, since importing
`gphys_jax.NAME` as a module would rebind `gphys_jax.NAME` to that module.
"""
import importlib

_EXPORTS = {
    "perceive": "model", "predict": "model", "init_params": "model", "ModelConfig": "model",
    "Params": "model", "SceneState": "model", "MODEL_KINDS": "model", "register_kind": "model",
    "rollout": "unroll", "rollout_batch": "unroll",
    "plan": "mpc", "PlannerConfig": "mpc",
    "TrainState": "train", "make_train_step": "train", "make_eval_step": "train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'gphys_jax' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{mod}"), name)


def __dir__():
    return sorted(list(globals()) + __all__)
