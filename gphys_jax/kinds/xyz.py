"""The kind 'xyz': the paper's pose baseline (appendix), an MLP on object poses and the action.

`nets.XYZMLP` on the object's pose (+ its nearest neighbour's) and the push, both relative to the object;
perceive just packs the observation's poses (`needs_object_poses`: the true ones, or a detector's
centres), and `gphys_jax.rollout` feeds its predicted poses back (`rollout_mode` 'poses').
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import geometry as geo
from .. import nets
from .core import ModelKind, SceneState, apply_module, mask_invalid, obs_radius, register_kind
from .frames import from_push_frame, push_frame, push_vector

Array = jax.Array

__all__ = ["xyz_own_features", "XYZ"]


def _net(cfg):
    return nets.XYZMLP(cfg.xyz_hidden, cfg.dp_scale)


def _init(cfg, key):
    n = jnp.zeros((1, 7)) if cfg.xyz_neighbour else None
    return _net(cfg).init(key, jnp.zeros((1, 3)), jnp.zeros((1, 4)), jnp.zeros((1, 4)), n)


def _perceive(variables, cfg, obs, train=False, boxes=None):
    pos = jnp.asarray(obs["obj_pos"], jnp.float32)
    B, O = pos.shape[:2]
    state = SceneState(jnp.zeros((B, 1, 1, 1, 1)), pos, jnp.asarray(obs["obj_quat"], jnp.float32),
                       jnp.asarray(obs["obj_valid"], bool), jnp.zeros((B, O, 1, 1, 1, 1)),
                       jnp.zeros((B, O, 1, 1, 1)), cfg.grid, cfg.crop_scale, obs_radius(obs))
    return state, {}, None


def xyz_own_features(pos):
    """The xyz kind's own-object input: pos f32[..., 3] (metres) -> f32[..., 3] = (0, 0, 10 z): the height
    in decimetres; x and y are left out, so the motion it predicts is translation-invariant."""
    return jnp.concatenate([jnp.zeros_like(pos[..., :2]), 10.0 * pos[..., 2:]], -1)


def _predict(variables, cfg, state, action):
    """Inputs in decimetres and relative to the object (translation-invariant): the object's height and
    orientation, the push start/end relative to its centre, the nearest other valid object's relative
    position and orientation (zeros if none). With `xyz_push_frame` all of them in the push's frame
    (`push_frame`: turned by minus the push's yaw) and the motion turned back."""
    B, O = state.pos.shape[:2]
    pos, quat, valid = state.pos, state.quat, state.valid
    if cfg.xyz_push_frame:
        yaw, action = push_frame(pos, action)                                  # f32[B], f32[B, O, 4]
        qz = jnp.broadcast_to(geo.quat_from_yaw(-yaw)[:, None], quat.shape)
        turn = lambda v: geo.quat_rotate(qz, v)                                 # noqa: E731
        quat = geo.quat_mul(qz, quat)
    # q and -q are one rotation: the MLP reads the representative with w >= 0, so that its input (and
    # the push frame's invariance) does not depend on the sign a pose happened to be stored with
    quat = geo.quat_canonical(quat)
    rel_a = push_vector(pos, action)                                                           # [B, O, 4]
    own = xyz_own_features(pos)
    neigh = None
    if cfg.xyz_neighbour:
        d2 = jnp.sum((pos[:, :, None] - pos[:, None]) ** 2, -1)
        ok = valid[:, None, :] & ~jnp.eye(O, dtype=bool)[None]
        j = jnp.argmin(jnp.where(ok, d2, jnp.inf), axis=-1)
        has = jnp.any(ok, axis=-1)
        npos = jnp.take_along_axis(pos, j[..., None], 1)
        nq = jnp.take_along_axis(quat, j[..., None], 1)             # already turned with `quat`
        rel = npos - pos
        rel = turn(rel) if cfg.xyz_push_frame else rel
        neigh = jnp.where(has[..., None], jnp.concatenate([10.0 * rel, nq], -1), 0.0)
        neigh = neigh.reshape(B * O, 7)
    (dp, dq), _ = apply_module(_net(cfg), variables, cfg, own.reshape(B * O, 3), quat.reshape(B * O, 4),
                         rel_a.reshape(B * O, 4), neigh)
    dp, dq = dp.reshape(B, O, 3).astype(jnp.float32), dq.reshape(B, O, 4).astype(jnp.float32)
    if cfg.xyz_push_frame:
        dp, dq = from_push_frame(dp, dq, yaw[:, None])
    return mask_invalid(dp, dq, valid)


XYZ = ModelKind(_init, _perceive, _predict, lambda cfg, aux, batch: {}, (), rollout_mode="poses",
                needs_object_poses=True, push_frame_field="xyz_push_frame")
register_kind("xyz", XYZ)
