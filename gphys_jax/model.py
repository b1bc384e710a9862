"""The model's public API: parameters, perception, prediction and the training losses, for any kind.

    params = init_params(ModelConfig(...), key)          # Params(variables, config)
    state  = perceive(params, observation)               # SceneState for one scene
    dp, dq = predict(params, state, action)              # f32[O, 3], f32[O, 4] (eq. 1's targets)

Pure and jit-able; `predict` vmaps over actions. `observation` is a dict for ONE scene (no batch axis):
rgb u8/f32[V, H, W, 3], depth f32[V, H, W] (metres, 0 = no return), K f32[V, 3, 3], T_wc f32[V, 4, 4],
and optionally gt objects obj_pos f32[O, 3], obj_quat f32[O, 4], obj_valid bool[O] (needed when
`boxes='gt'`, the default, and by kinds that read object poses, `ModelKind.needs_object_poses`), obj_box
f32[O, 2, 3], obj_occ u8[O, X, Y, Z] (gt occupancy on the model grid: then the object masks are the gt
occupancy resampled), obj_radius f32[O] (gt footprint radii: kept in the state by kinds without object
masks, for the planner's push placement), view_valid bool[V] (padding views). Any number of views
V >= 1 works with the same parameters.

The model kinds ('ours', 'ours-depth', 'xyz', '2d-multiview') are `ModelKind` objects in
`gphys_jax.kinds`, each in its own module; `MODEL_KINDS` is their registry (`register_kind` plugs in
another) and `kind_of(cfg)` says what a kind has. The names of `gphys_jax.kinds.core`, the push-frame
functions (`kinds.frames`), ours' detection decoding (`kinds.ours`) and `metrics.detection_metrics` are
re-exported here.

Normalisation: GroupNorm by default. The paper used batch norm (`norm='batch'` is kept and works in
training through the `batch_stats` collection), but batch statistics make perception depend on the
rest of the batch and make vmapped rollouts / MPC candidates stateful, so we do not default to it.

All internal functions work on a leading batch axis B; the public `perceive`/`predict` add and
remove it. Shapes: grid (X, Y, Z) = `config.grid.shape`, S = `config.crop_size`, O = the observation's
object count (1 to `num_objects`, a padding size: no parameter of any kind depends on it, so a model
trained on O objects runs on scenes of any count up to `params.with_config(num_objects=N)`'s N; with
detected boxes and no gt objects, O = `num_objects` detection slots).
"""
from __future__ import annotations

import functools
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import losses as L
from . import unroll as _unroll
from .kinds.core import (MODEL_KINDS, ROLLOUT_COMPOSE_DTYPES, ModelConfig, ModelKind, Params, SceneState,  # noqa: F401
                         kind_of, param_count, perceive_batch, predict_batch, register_kind)
from .kinds.frames import from_push_frame, push_frame, push_vector, turn_crops  # noqa: F401
from .kinds.ours import decode_detections, instance_masks  # noqa: F401
from .metrics import detection_metrics  # noqa: F401

Array = jax.Array

__all__ = ["ModelConfig", "Params", "SceneState", "ModelKind", "MODEL_KINDS", "register_kind", "kind_of",
           "init_params", "perceive", "predict", "perceive_batch", "predict_batch", "model_losses",
           "check_observation", "decode_detections", "instance_masks", "detection_metrics",
           "param_count", "push_vector", "push_frame", "turn_crops", "from_push_frame"]


def init_params(cfg: ModelConfig, key: Array) -> Params:
    """Fresh parameters for `cfg` (shapes depend on the config only, not on the number of views).

    Jitted: one compile instead of hundreds of eager op compiles (slow on a busy CPU). `key` may be
    any PRNG key; an int seed uses the RngBitGenerator PRNG (XLA CPU compiles threefry over a whole
    network's initialisers slowly)."""
    if isinstance(key, int):
        key = jax.random.key(key, impl="unsafe_rbg")
    return Params(_init_jit(cfg, key), cfg)


@functools.partial(jax.jit, static_argnums=0)
def _init_jit(cfg, key):
    return kind_of(cfg).init(cfg, key)


_GT_KEYS = {"obj_pos": (3,), "obj_quat": (4,), "obj_valid": ()}       # required with gt boxes
_GT_SHAPES = {**_GT_KEYS, "obj_radius": ()}                               # shape-checked when given


def check_observation(cfg: ModelConfig, obs: Mapping[str, Any], batched: bool = False,
                      boxes: Optional[str] = None) -> None:
    """Raise ValueError naming the key and shape if `obs` does not fit `cfg` (call before tracing)."""
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation must be a dict, got {type(obs).__name__}")
    kind = kind_of(cfg)
    boxes = cfg.boxes if boxes is None else boxes
    need = list(kind.required)
    if kind.needs_object_poses or boxes == "gt":
        need += list(_GT_KEYS)
    for k in need:
        if k not in obs:
            raise ValueError(f"observation is missing key {k!r} (model kind {cfg.kind!r}, boxes={boxes!r} "
                             f"needs {sorted(need)})")
    lead = 2 if batched else 1
    pre = "[B, " if batched else "["
    shp = {k: tuple(np.shape(v)) for k, v in obs.items()}
    H, W = cfg.image_hw
    V = None
    expect = {"rgb": (H, W, 3), "depth": (H, W), "K": (3, 3), "T_wc": (4, 4)}
    for k, tail in expect.items():
        if k not in obs:
            continue
        s = shp[k]
        if len(s) != lead + len(tail) or s[lead:] != tail:
            raise ValueError(f"observation[{k!r}] has shape {s}, expected {pre}V, {', '.join(map(str, tail))}]"
                             f" (config image_hw={cfg.image_hw})")
        if V is None:
            V = s[lead - 1]
        elif s[lead - 1] != V:
            raise ValueError(f"observation[{k!r}] has {s[lead - 1]} views (shape {s}), other keys have {V}")
    if V is not None and V < 1:
        raise ValueError("observation has zero views")
    if "view_valid" in obs and V is not None and shp["view_valid"][lead - 1:] != (V,):
        raise ValueError(f"observation['view_valid'] has shape {shp['view_valid']}, expected {pre}{V}]")
    # the object count comes from the observation: any O in [1, num_objects] (a padding size, no parameter
    # depends on it); every object key must agree on it
    Omax, O = cfg.num_objects, None
    for k, tail in _GT_SHAPES.items():
        if k in obs:
            s = shp[k]
            if len(s) != lead + len(tail) or s[lead:] != tail:
                raise ValueError(f"observation[{k!r}] has shape {s}, expected {pre}O, {', '.join(map(str, tail))}]"
                                 .replace(", ]", "]") + f" with O <= config num_objects={Omax}")
            if O is None:
                O, first = s[lead - 1], k
                if not 1 <= O <= Omax:
                    raise ValueError(f"observation[{k!r}] has shape {s}: {O} objects, config num_objects={Omax} "
                                     f"allows 1 to {Omax} (a padding size: params.with_config(num_objects={max(O, 1)}) "
                                     "raises it without retraining)")
            elif s[lead - 1] != O:
                raise ValueError(f"observation[{k!r}] has {s[lead - 1]} objects (shape {s}), {first!r} has {O}")
    O = Omax if O is None else O
    if "obj_occ" in obs and shp["obj_occ"][lead - 1:] != (O,) + tuple(cfg.grid.shape):
        raise ValueError(f"observation['obj_occ'] has shape {shp['obj_occ']}, expected {pre}{O}, "
                         f"{', '.join(map(str, cfg.grid.shape))}] (the model grid)")
    if batched:
        bs = {s[0] for k, s in shp.items() if k in expect or k in _GT_SHAPES}
        if len(bs) > 1:
            raise ValueError(f"observation arrays disagree on the batch size: {sorted(bs)}")


_OBS_KEYS = ("rgb", "depth", "K", "T_wc", "view_valid", "obj_pos", "obj_quat", "obj_valid", "obj_box", "obj_occ",
             "obj_radius")


def perceive(params: Params, observation: Mapping[str, Any]) -> SceneState:
    """One scene's observation (no batch axis; see module docstring) -> SceneState.

    Validates keys and shapes in Python first (ValueError naming the key/shape), then runs jitted.
    """
    if not isinstance(params, Params):
        raise ValueError(f"params must be a gphys_jax.model.Params, got {type(params).__name__}")
    check_observation(params.config, observation, batched=False)
    # the batch axis is added inside the jit: an eager `[None]` per key cost ~0.4 ms each (3.6 ms per call)
    obs = {k: _as_array(observation[k]) for k in _OBS_KEYS if k in observation}
    return _perceive_jit(params, obs)


def _as_array(x):
    return x if isinstance(x, (np.ndarray, jax.Array)) else np.asarray(x)


@jax.jit
def _perceive_jit(params, obs):
    obs = {k: jnp.asarray(v)[None] for k, v in obs.items()}
    state, _, _ = perceive_batch(params, obs, train=False)
    return jax.tree.map(lambda x: x[0], state)


def predict(params: Params, state: SceneState, action: Array):
    """SceneState of one scene, action f32[4] = (x0, y0, x1, y1) -> (dp f32[O, 3], dq f32[O, 4]).

    Pure and traceable: `jax.vmap(predict, in_axes=(None, None, 0))(params, state, actions)` scores
    many candidate actions at once.
    """
    st = jax.tree.map(lambda x: x[None], state)
    dp, dq = predict_batch(params, st, jnp.asarray(action)[None])
    return dp[0], dq[0]


def model_losses(params: Params, batch: Mapping[str, Any], train: bool = True, translation: str = "l1",
                 rotation: str = "paper"):
    """Loss parts on a loader batch (ARCHITECTURE.md layout). Crops at gt centres (teacher forcing).
    `translation`, `rotation` pick eq. 1's terms (`losses.motion_terms`: 'l1' and 'paper' as in the
    paper; 'l2', 'sin' not).

    Returns (parts dict name -> f32[], outputs dict(dp, dq, batch_stats, aux, state)). 'motion' is
    eq. 1 over valid objects; 'detection' and 'view' where the kind has them. With the loader's
    `unroll_*` keys (`Dataset.batches(unroll=U)`), 'motion' is eq. 1 over the perceived push and
    the U - 1 teacher-forced pushes after it together (`unroll.teacher_forced`), 'motion_first'
    that of the perceived push alone.
    """
    cfg = params.config
    kind = kind_of(cfg)
    state, aux, upd = kind.perceive(params.variables, cfg, batch, train, "gt")
    dp, dq = kind.predict(params.variables, cfg, state, jnp.asarray(batch["action"], jnp.float32))
    valid = jnp.asarray(batch["obj_valid"], bool)
    parts = {"motion": L.motion_loss(dp, dq, batch["dp"], batch["dq"], valid, translation=translation,
                                      rotation=rotation)}  # eq. 1
    if "unroll_action" in batch:   # eq. 1 over the perceived push and the K after it: [B, 1 + K, O]
        dpk, dqk = _unroll.teacher_forced(params, state, batch["unroll_action"], batch["unroll_pos"], batch["unroll_quat"])
        cat = lambda first, rest: jnp.concatenate([jnp.asarray(first)[:, None], jnp.asarray(rest)], axis=1)
        vk = valid[:, None, :] & jnp.asarray(batch["unroll_valid"], bool)[:, :, None]
        parts["motion_first"] = parts["motion"]
        parts["motion"] = L.motion_loss(cat(dp, dpk), cat(dq, dqk), cat(batch["dp"], batch["unroll_dp"]),
                                        cat(batch["dq"], batch["unroll_dq"]), cat(valid, vk), translation=translation,
                                        rotation=rotation)
    parts.update(kind.aux_losses(cfg, aux, batch))
    return parts, {"dp": dp, "dq": dq, "batch_stats": upd, "aux": aux, "state": state}

