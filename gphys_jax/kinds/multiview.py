"""The kind '2d-multiview': the paper's image-patch baseline (section 4, ii).

Object-centred 2D image patches, one per view: the object's centre is projected with each view's K and
T_wc and a P x P patch of RGB-D (P = H / 4: 32 at 128^2, 16 at 64^2, at the image's own pixel
spacing) is bilinearly sampled around it (jit-able, `extract_patches`). `nets.MultiView2DNet` embeds
each patch with the appendix's seven-layer CNN (16, 32, 32, 64, 64, 128, 128; kernels 3, 5, 3, 5, 3, 5,
3; weights shared across views), tiles the embedding with the action and the camera pose, concatenates
across views and maps it through two dense layers to (dp, dq) per object (the first followed by a
LayerNorm before its ReLU, our addition: see `nets.MultiView2DNet`).

The dense layer fixes the number of view slots (`MV_VIEWS` = 3, the paper's training views). An
observation with fewer views fills the slots cyclically (1 view: that view three times; 2 views:
v0, v1, v0), padding views (`view_valid` False) are replaced by valid ones the same way, more views
than slots use the first `MV_VIEWS`. The action enters relative to the object's centre, in
decimetres (translation-invariant, as in the 'xyz' baseline); the camera pose is absolute, or with
`mv_push_frame` that of the scene turned about the object so that the push runs along +x.

State (`SceneState`, per scene): `memory` holds the observation itself, packed per view as
f32[V, 26 + H*W*4] = (K 9, T_wc 16, view_valid 1, RGB-D H*W*4) (`pack_views` / `unpack_views`), so that
`predict` can re-extract patches at any object position; `crops` holds the initial patches
f32[O, V, P, P, 4] (for inspection), `masks` a dummy f32[O, 1, 1, 1]. In a multi-step rollout the
model can only see its initial images: `gphys_jax.rollout` feeds the predicted poses back and the
patches are re-projected at the predicted position from the t = 0 images (the object is not moved
in them: that is what a 2D patch model without a renderer can do).

Normalisation: `config.norm` 'group' or 'none'; 'batch' is mapped to 'group' (a kind's predict has
no training flag, so batch statistics would never be updated). It has no detector (`boxes='detected'`
takes a detector's centres as `obj_pos`: `needs_object_poses`) and no view decoder.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .. import geometry as geo
from .. import nets
from .core import ModelConfig, ModelKind, SceneState, apply_module, mask_invalid, obs_radius, register_kind, to_float_rgb
from .frames import from_push_frame, push_frame

Array = jax.Array

__all__ = ["MV_VIEWS", "patch_size", "extract_patches", "pack_views", "unpack_views", "view_slots",
           "turn_poses", "MultiViewKind"]

MV_VIEWS = 3          # view slots of the dense layer (the paper trains with three views)
_CAM = 26             # packed floats per view before the image: K 9, T_wc 16, view_valid 1


def patch_size(cfg: ModelConfig) -> int:
    """P: 32 at 128x128 input, scaled with the image height (at least 16, so the CNN's /16 leaves 1x1)."""
    return max(16, int(cfg.image_hw[0]) // 4)


def extract_patches(img: Array, K: Array, T_wc: Array, center: Array, size: int) -> Array:
    """Object-centred patch: f32[H, W, C], K f32[3, 3], T_wc f32[4, 4], center f32[3] -> f32[P, P, C].

    Patch pixel (i, j) samples the image (bilinear, `geometry.bilinear_image`) at
    uv = uv_c + (j - (P - 1)/2, i - (P - 1)/2), uv_c the projection of `center`: the projected centre
    sits exactly at the patch's centre (between the middle pixels for even P). Zero outside the image
    or when the centre is behind the camera.
    """
    uv, z = geo.project(K, T_wc, center)
    k = jnp.arange(size, dtype=jnp.float32) - (size - 1) / 2.0
    du, dv = jnp.meshgrid(k, k, indexing="xy")                         # [P, P]: du varies along columns
    pts = uv[None, None, :] + jnp.stack([du, dv], -1)
    out = geo.bilinear_image(img, pts)
    return jnp.where(z > 1e-6, out, jnp.zeros((), out.dtype))


def pack_views(rgb, depth, K, T_wc, view_valid) -> Array:
    """f32[B, V, H, W, 3], f32[B, V, H, W], f32[B, V, 3, 3], f32[B, V, 4, 4], bool[B, V] -> f32[B, V, 26 + H*W*4]."""
    B, V, H, W = depth.shape
    img = jnp.concatenate([rgb, depth[..., None]], -1).reshape(B, V, H * W * 4)
    return jnp.concatenate([K.reshape(B, V, 9), T_wc.reshape(B, V, 16),
                            view_valid.astype(jnp.float32)[..., None], img], -1).astype(jnp.float32)


def unpack_views(mem: Array, image_hw) -> tuple:
    """Inverse of `pack_views`: f32[B, V, 26 + H*W*4] -> (rgbd f32[B, V, H, W, 4], K, T_wc, view_valid bool[B, V])."""
    H, W = image_hw
    B, V = mem.shape[:2]
    return (mem[..., _CAM:].reshape(B, V, H, W, 4), mem[..., :9].reshape(B, V, 3, 3),
            mem[..., 9:25].reshape(B, V, 4, 4), mem[..., 25] > 0.5)


def view_slots(view_valid: Array, n_slots: int = MV_VIEWS) -> Array:
    """Which input view fills each of the dense layer's slots: bool[V] -> i32[n_slots].

    Slot s takes the (s mod n_valid)-th valid view (cyclic fill); with no valid view, view 0.
    """
    V = view_valid.shape[0]
    order = jnp.argsort(~view_valid, stable=True)                       # valid views first, in order
    n = jnp.maximum(jnp.sum(view_valid.astype(jnp.int32)), 1)
    return order[jnp.arange(n_slots) % n] if V else jnp.zeros((n_slots,), jnp.int32)


def _net(cfg: ModelConfig) -> nets.MultiView2DNet:
    norm = "group" if cfg.norm == "batch" else cfg.norm
    return nets.MultiView2DNet(hidden=cfg.dyn_hidden, dp_scale=cfg.dp_scale, norm=norm)


def _init(cfg, key):
    P = patch_size(cfg)
    return _net(cfg).init(key, jnp.zeros((1, MV_VIEWS, P, P, 4)), jnp.zeros((1, 4)),
                          jnp.broadcast_to(jnp.eye(4), (1, MV_VIEWS, 4, 4)))


def _perceive(variables, cfg, obs, train=False, boxes=None):
    boxes = cfg.boxes if boxes is None else boxes
    depth = jnp.asarray(obs["depth"], jnp.float32)
    B, V = depth.shape[:2]
    rgb = to_float_rgb(obs["rgb"])
    vv = jnp.asarray(obs.get("view_valid", jnp.ones((B, V), bool)), bool)
    K = jnp.asarray(obs["K"], jnp.float32)
    T = jnp.asarray(obs["T_wc"], jnp.float32)
    pos = jnp.asarray(obs["obj_pos"], jnp.float32)      # gt centres ('detected': pass a detector's
    quat = jnp.asarray(obs["obj_quat"], jnp.float32)    # centres as obj_pos, experiments.evaluate does)
    valid = jnp.asarray(obs["obj_valid"], bool)
    mem = pack_views(rgb, depth, K, T, vv)
    st = SceneState(mem, pos, quat, valid, jnp.zeros((B, pos.shape[1], 1, 1, 1, 1)),
                      jnp.zeros((B, pos.shape[1], 1, 1, 1)), cfg.grid, cfg.crop_scale, obs_radius(obs))
    st = st.replace(crops=_patches(cfg, st))
    return st, {}, None


def _patches(cfg, state):
    """Patches of every object in its view slots: -> f32[B, O, MV_VIEWS, P, P, 4]."""
    rgbd, K, T, vv = unpack_views(state.memory, cfg.image_hw)
    P = patch_size(cfg)

    def scene(img, k, t, v, ps):
        idx = view_slots(v)
        img, k, t = img[idx], k[idx], t[idx]
        per_view = jax.vmap(lambda im, kk, tt, p: extract_patches(im, kk, tt, p, P), in_axes=(0, 0, 0, None))
        return jax.vmap(lambda p: per_view(img, k, t, p))(ps)

    return jax.vmap(scene)(rgbd, K, T, vv, state.pos)


def _slot_poses(cfg, state):
    _, _, T, vv = unpack_views(state.memory, cfg.image_hw)
    return jax.vmap(lambda t, v: t[view_slots(v)])(T, vv)              # [B, MV_VIEWS, 4, 4]


def turn_poses(T_wc: Array, center: Array, yaw: Array) -> Array:
    """Camera poses of a scene turned by `yaw` about the vertical axis through `center`: T_wc f32[..., 4, 4],
    center f32[..., 3], yaw f32[...] -> f32[..., 4, 4] (A @ T_wc, A the turn as a rigid transform)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    R = jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1), jnp.stack([z, z, o], -1)], -2)
    t = center - jnp.einsum("...ij,...j->...i", R, center)
    A = jnp.concatenate([jnp.concatenate([R, t[..., None]], -1),
                         jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), R.shape[:-2] + (1, 4))], -2)
    return A @ T_wc


def _predict(variables, cfg, state, action):
    B, O = state.pos.shape[:2]
    patches = _patches(cfg, state)                                       # [B, O, S, P, P, 4]
    P = patches.shape[3]
    poses = jnp.broadcast_to(_slot_poses(cfg, state)[:, None], (B, O, MV_VIEWS, 4, 4))
    xy = state.pos[..., :2]
    if cfg.mv_push_frame:
        # The scene turned about each object's vertical axis so that its push runs along +x: the same
        # images, seen by cameras turned by minus the push's yaw (exact: physics on a level table is
        # the same under any yaw), the push turned likewise, the motion turned back.
        yaw, action = push_frame(state.pos, action)                   # f32[B], f32[B, O, 4]
        ctr = jnp.broadcast_to(state.pos[:, :, None], (B, O, MV_VIEWS, 3))
        poses = turn_poses(poses, ctr, jnp.broadcast_to(-yaw[:, None, None], (B, O, MV_VIEWS)))
    a = action if action.ndim == 3 else action[:, None, :]
    rel_a = 10.0 * (a - jnp.concatenate([xy, xy], -1))                  # [B, O, 4], decimetres
    (dp, dq), _ = apply_module(_net(cfg), variables, cfg, patches.reshape(B * O, MV_VIEWS, P, P, 4).astype(cfg.dtype),
                           rel_a.reshape(B * O, 4), poses.reshape(B * O, MV_VIEWS, 4, 4))
    dp, dq = dp.reshape(B, O, 3).astype(jnp.float32), dq.reshape(B, O, 4).astype(jnp.float32)
    if cfg.mv_push_frame:
        dp, dq = from_push_frame(dp, dq, yaw[:, None])
    return mask_invalid(dp, dq, state.valid)


MultiViewKind = ModelKind(_init, _perceive, _predict, lambda cfg, aux, batch: {}, ("rgb", "depth", "K", "T_wc"),
                          rollout_mode="poses", needs_object_poses=True, push_frame_field="mv_push_frame")
register_kind("2d-multiview", MultiViewKind)
