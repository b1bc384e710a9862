"""The kinds 'ours' and 'ours-depth': the paper's geometry-aware model (Figure 1 A-D).

'ours': a per-view UNet2D over RGB-D at output stride 2, `unproject` into the world grid +
`depth_occupancy` channels, a per-view UNet3D, a visibility-masked average over views, an aggregate
UNet3D -> scene memory M f32[X, Y, Z, F]; a Detector3D on M; a 16^3 crop of M around each object + the
action's gripper mask and flow (`action.py`) -> DynamicsHead. 'ours-depth': the same with depth only as
the 2D tower's input (`ModelKind.input`). Both unroll on their crops (eqs. 2-4, `rollout_mode`
'features'), have the detector and the view decoder.
"""
from __future__ import annotations

from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from .. import action as action_lib
from .. import geometry as geo
from .. import losses as L
from .. import nets
from .core import (ModelConfig, ModelKind, SceneState, apply_module, crop_objects, crop_scaled, kind_of,
                   mask_invalid, occ_float, register_kind, to_float_rgb)
from .frames import from_push_frame, push_frame, push_vector, turn_crops

Array = jax.Array

__all__ = ["GeometryAwareNet", "decode_detections", "instance_masks", "OURS", "OURS_DEPTH"]


class GeometryAwareNet(nn.Module):
    """All trainable parts of 'ours': towers, detector, dynamics head, view decoder."""
    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        self.unet2d = nets.UNet2D(c.unet2d_features, c.feat2d, c.out_stride, c.norm)
        self.view3d = nets.UNet3D(c.unet3d_channels, c.feat_view, c.norm, conv=c.conv, blocks=c.scene_blocks)
        self.agg3d = nets.UNet3D(c.unet3d_channels, c.feat, c.norm, conv=c.conv, blocks=c.scene_blocks)
        self.detector = nets.Detector3D(c.det_features, c.norm, conv=c.conv)
        self.dynamics = nets.DynamicsHead(c.dyn_channels, c.dyn_strides, c.dyn_hidden, c.dp_scale,
                                          fc_norm=c.dyn_fc_norm, conv=c.conv)
        if c.view_prediction:
            self.view_decoder = nets.ViewDecoder2D(c.view_features, c.norm)

    def scene(self, rgb, depth, K, T_wc, view_valid, view_K=None, view_T_wc=None, train=False):
        """Figure 1 A-C. rgb f32[B, V, H, W, 3], depth f32[B, V, H, W], K, T_wc, view_valid bool[B, V]
        -> (M f32[B, X, Y, Z, F] (F + 1 with `dyn_mask_input`), detector dict, predicted view f32[B, h, w, 3] | None)."""
        c, grid = self.cfg, self.cfg.grid
        B, V, H, W = depth.shape
        dt = c.dtype
        x = depth[..., None] if kind_of(c).input == "depth" else jnp.concatenate([rgb, depth[..., None]], -1)
        f2 = self.unet2d(x.reshape(B * V, H, W, x.shape[-1]).astype(dt), train)
        h, w = f2.shape[1:3]
        f2 = f2.reshape(B, V, h, w, -1)
        # voxel axes: (X, Y, Z), or with `scene_blocks` (X / 2, Y / 2, Z / 2, 8): each 2^3 block's sub-voxels
        # as one axis, so the towers read and write blocks (`nets.UNet3D(blocks=True)`) with no transpose
        order = "blocks" if c.scene_blocks else "grid"
        vax = geo.voxel_axes(grid, order)
        unp = jax.vmap(lambda f, k, t: geo.unproject(f, k, t, grid, image_hw=(H, W), order=order))
        vox = unp(f2, K, T_wc).reshape((B, V) + vax + (-1,))                        # [B, V, *vax, C2]
        vis = jax.vmap(lambda k, t: geo.frustum_mask(k, t, grid, (h, w), image_hw=(H, W), order=order))(K, T_wc)
        vis = vis[..., None].astype(dt)                                             # in the view frustum
        occ = jax.vmap(lambda d, k, t: geo.depth_occupancy(d, k, t, grid, order=order))(depth, K, T_wc)
        occ = occ.reshape((B, V) + vax + (2,))
        # a tower's input: [n, X, Y, Z, C], or the blocks [n, X / 2, Y / 2, Z / 2, 8C] (the last two axes as one)
        net_in = lambda t, n: t.reshape((n,) + vax[:3] + (-1,))
        x3 = jnp.concatenate([vox, occ.astype(dt)], -1)
        f3 = self.view3d(net_in(x3, B * V), train).reshape((B, V) + vax + (-1,))
        wgt = vis * view_valid.reshape((B, V) + (1,) * (len(vax) + 1)).astype(dt)
        cnt = jnp.sum(wgt, axis=1)
        mean = jnp.sum(f3 * wgt, axis=1) / jnp.maximum(cnt, 1.0)                  # masked view average
        seen = jnp.minimum(cnt, 1.0)
        m = self.agg3d(net_in(jnp.concatenate([mean, seen], -1), B), train)
        if order == "blocks":
            m = nets.depth_to_space_3d(m)                                           # M in grid order
        det = self.detector(m, train)
        view = None
        if c.view_prediction and view_K is not None:
            n_up = 2 ** (len(c.view_features) - 1)
            out_hw = (c.view_hw[0] // n_up, c.view_hw[1] // n_up)
            depths = jnp.linspace(c.view_depth[0], c.view_depth[1], c.view_planes)
            feats = jax.vmap(lambda v, k, t: geo.project_to_view(v, k, t, grid, out_hw, depths,
                                                                 image_hw=(H, W)))(m, view_K, view_T_wc)
            view = self.view_decoder(feats, train)
        if c.dyn_mask_input:    # M gets channel F: what the detector thinks is object (crops, rollouts warp it)
            m = jnp.concatenate([m, jax.lax.stop_gradient(jax.nn.sigmoid(det["mask"])).astype(m.dtype)[..., None]], -1)
        return m, det, view

    def dyn(self, crops, fields, push=None):
        """crops f32[N, S, S, S, F], fields f32[N, S, S, S, 4], push f32[N, 4] (with `dyn_push_vector`)
        -> (dp f32[N, 3], dq f32[N, 4])."""
        return self.dynamics(crops, fields.astype(crops.dtype), push if self.cfg.dyn_push_vector else None)

    def init_all(self, rgb, depth, K, T_wc, view_valid, train=False):
        m, det, view = self.scene(rgb, depth, K, T_wc, view_valid, K[:, 0], T_wc[:, 0], train)
        S = self.cfg.crop_size
        crops = jnp.zeros((1, S, S, S, m.shape[-1]), m.dtype)
        return self.dyn(crops, jnp.zeros((1, S, S, S, 4), m.dtype), jnp.zeros((1, 4), m.dtype))



def _pool_rgb(rgb, out_hw):
    """Mean-pool f32[B, H, W, 3] to f32[B, h, w, 3] (H, W multiples of h, w)."""
    B, H, W, C = rgb.shape
    h, w = out_hw
    return rgb.reshape(B, h, H // h, w, W // w, C).mean(axis=(2, 4))


def _dummy_obs(cfg: ModelConfig, V: int = 1):
    H, W = cfg.image_hw
    K = geo.intrinsics_from_fovy(H, W, 45.0)
    T = jnp.eye(4).at[:3, 3].set(jnp.array([0.0, 0.0, 1.0]))
    return (jnp.zeros((1, V, H, W, 3)), jnp.ones((1, V, H, W)), jnp.broadcast_to(K, (1, V, 3, 3)),
            jnp.broadcast_to(T, (1, V, 4, 4)), jnp.ones((1, V), bool))


def _init(cfg, key):
    return GeometryAwareNet(cfg).init(key, *_dummy_obs(cfg), method=GeometryAwareNet.init_all)


def decode_detections(det: Mapping[str, Array], cfg: ModelConfig):
    """Detector3D output (batched) -> boxes f32[B, O, 2, 3], scores f32[B, O], valid bool[B, O].

    Peaks of sigmoid(heatmap) (3^3 local maxima), the `det_topk` strongest, boxes from the offset and
    size heads (voxel units -> metres), then `nms_3d` down to O = num_objects; valid = kept by NMS
    and score > det_score_thresh.
    """
    grid = cfg.grid
    vs = jnp.asarray(grid.voxel_size, jnp.float32)

    def one(heat_logit, size, offset):
        heat = jax.nn.sigmoid(heat_logit.astype(jnp.float32))
        mx = jax.lax.reduce_window(heat, -jnp.inf, jax.lax.max, (3, 3, 3), (1, 1, 1), "SAME")
        s = jnp.where(heat >= mx, heat, 0.0).reshape(-1)
        k = min(cfg.det_topk, s.shape[0])
        top_s, top_i = jax.lax.top_k(s, k)
        ijk = jnp.stack(jnp.unravel_index(top_i, grid.shape), -1).astype(jnp.float32)
        off = offset.reshape(-1, 3)[top_i].astype(jnp.float32)
        sz = jnp.abs(size.reshape(-1, 3)[top_i].astype(jnp.float32)) * vs
        ctr = geo.voxel_to_world(grid, ijk + off)
        boxes = jnp.stack([ctr - sz / 2, ctr + sz / 2], axis=1)
        idx, ok = geo.nms_3d(boxes, top_s, cfg.det_nms_iou, cfg.num_objects, cfg.det_score_thresh)
        return boxes[idx], top_s[idx], ok

    return jax.vmap(one)(det["heatmap"], det["size"], det["offset"])


def instance_masks(det_mask_logits: Array, boxes: Array, valid: Array, grid: geo.GridSpec) -> Array:
    """Per-object scene masks: occupied voxels (sigmoid > 0.5) inside a detected box (padded by one
    voxel), each assigned to the nearest such box centre. f32[B, X, Y, Z], f32[B, O, 2, 3], bool[B, O]
    -> bool[B, O, X, Y, Z]."""
    pts = grid.centres(jnp.float32)                                    # [X, Y, Z, 3]
    pad = jnp.asarray(grid.voxel_size, jnp.float32)

    def one(logit, b, v):
        occ = logit > 0.0
        inside = jnp.all((pts[None] >= b[:, None, None, None, 0] - pad) &
                         (pts[None] <= b[:, None, None, None, 1] + pad), -1) & v[:, None, None, None]
        ctr = 0.5 * (b[:, 0] + b[:, 1])
        d2 = jnp.sum((pts[None] - ctr[:, None, None, None]) ** 2, -1)
        d2 = jnp.where(inside, d2, jnp.inf)
        near = jnp.argmin(d2, axis=0)
        onehot = jnp.arange(b.shape[0])[:, None, None, None] == near[None]
        return onehot & inside & occ[None]

    return jax.vmap(one)(det_mask_logits, boxes, valid)


def _match_to_gt(det_ctr, gt_pos):
    """For each gt object, the nearest of the decoded detections (valid or not). [B, D, 3], [B, O, 3] -> [B, O, 3]."""
    d2 = jnp.sum((gt_pos[:, :, None] - det_ctr[:, None]) ** 2, -1)
    j = jnp.argmin(d2, axis=-1)
    return jnp.take_along_axis(det_ctr, j[..., None], axis=1)


def _perceive(variables, cfg, obs, train=False, boxes=None):
    boxes = cfg.boxes if boxes is None else boxes
    net = GeometryAwareNet(cfg)
    depth = jnp.asarray(obs["depth"], jnp.float32)
    B, V = depth.shape[:2]
    rgb = to_float_rgb(obs["rgb"]) if "rgb" in obs else jnp.zeros(depth.shape + (3,), jnp.float32)
    vv = jnp.asarray(obs.get("view_valid", jnp.ones((B, V), bool)), bool)
    (m, det, view), upd = apply_module(net, variables, cfg, rgb, depth, obs["K"], obs["T_wc"], vv,
                                 obs.get("view_K"), obs.get("view_T_wc"),
                                 method=GeometryAwareNet.scene, train=train)
    m = m.astype(jnp.float32)
    det = jax.tree.map(lambda x: x.astype(jnp.float32), det)
    dboxes, dscores, dvalid = decode_detections(det, cfg)
    dctr = 0.5 * (dboxes[:, :, 0] + dboxes[:, :, 1])
    O = cfg.num_objects
    if boxes == "gt":
        pos = jnp.asarray(obs["obj_pos"], jnp.float32)
        quat = jnp.asarray(obs["obj_quat"], jnp.float32)
        valid = jnp.asarray(obs["obj_valid"], bool)
    elif "obj_pos" in obs:    # detected boxes, evaluated against gt objects: nearest detection each
        pos = _match_to_gt(dctr, jnp.asarray(obs["obj_pos"], jnp.float32))
        quat = jnp.asarray(obs["obj_quat"], jnp.float32)
        valid = jnp.asarray(obs["obj_valid"], bool)
    else:
        pos, valid = dctr, dvalid
        quat = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), (B, O, 4))
    S, sc, ci = cfg.crop_size, cfg.crop_scale, cfg.crop_impl
    crops = crop_objects(m, cfg.grid, pos, S, sc, ci)
    if "obj_occ" in obs:
        occ = occ_float(obs["obj_occ"])                                # [B, O, X, Y, Z]
        masks = jax.vmap(jax.vmap(lambda o, p: crop_scaled(o[..., None], cfg.grid, p, S, sc, ci)[..., 0]))(occ, pos)
    else:
        prob = jax.nn.sigmoid(det["mask"])[..., None]
        masks = crop_objects(prob, cfg.grid, pos, S, sc, ci)[..., 0]
    state = SceneState(m, pos, quat, valid, crops, masks, cfg.grid, cfg.crop_scale)
    aux = {"det": det, "view": view, "det_boxes": dboxes, "det_scores": dscores, "det_valid": dvalid}
    return state, aux, upd


def _action_fields(cfg, state, action):
    """Gripper mask + flow in every object's crop, times `cfg.action_gain`: action f32[B, 4] (one push
    per scene) or f32[B, O, 4] (one per object: `push_frame`'s) -> f32[B, O, S, S, S, 4].

    Why the gain: the head sees F GroupNorm'd memory channels beside these 4 channels, which are no
    larger than 1; without a gain the head can stall near zero motion (docs/RESULTS.md, "Action gain").
    """
    vs = state.grid.voxel_size
    pts = jax.vmap(jax.vmap(lambda p: action_lib.crop_points(p, cfg.crop_size, vs, state.crop_scale)))(state.pos)
    f = lambda pt, a: action_lib.action_fields(pt, a, cfg.effector_radius, cfg.push_height, cfg.softness,
                                               cfg.flow_scale, cfg.effector_length)
    action = action.astype(jnp.float32)
    fields = jax.vmap(jax.vmap(f))(pts, action) if action.ndim == 3 else jax.vmap(f)(pts, action)
    return fields if cfg.action_gain == 1.0 else cfg.action_gain * fields


def _predict(variables, cfg, state, action):
    B, O = state.pos.shape[:2]
    S = cfg.crop_size
    crops = state.crops.reshape(B * O, S, S, S, -1).astype(cfg.dtype)
    if cfg.dyn_push_frame:                    # the head sees every push along +x (crop and push turned)
        yaw, action = push_frame(state.pos, action)                            # f32[B], f32[B, O, 4]
        voxel = jnp.asarray(state.grid.voxel_size, jnp.float32) * state.crop_scale
        crops = turn_crops(crops, jnp.repeat(yaw, O), voxel, cfg.turn_impl)
    fields = _action_fields(cfg, state, action)
    push = push_vector(state.pos, action).reshape(B * O, 4) if cfg.dyn_push_vector else None
    (dp, dq), _ = apply_module(GeometryAwareNet(cfg), variables, cfg, crops, fields.reshape(B * O, S, S, S, 4),
                         push, method=GeometryAwareNet.dyn)
    dp = dp.astype(jnp.float32).reshape(B, O, 3)
    dq = dq.astype(jnp.float32).reshape(B, O, 4)
    if cfg.dyn_push_frame:
        dp, dq = from_push_frame(dp, dq, yaw[:, None])
    return mask_invalid(dp, dq, state.valid)


def _aux_losses(cfg, aux, batch):
    out = {}
    if "obj_box" in batch:
        tgt = L.detection_targets(jnp.asarray(batch["obj_box"], jnp.float32), jnp.asarray(batch["obj_valid"]),
                                  cfg.grid.lo, cfg.grid.voxel_size, cfg.grid.shape,
                                  None if "obj_occ" not in batch else occ_float(batch["obj_occ"]) >= 0.5)
        out["detection"], parts = L.detection_loss(aux["det"], tgt)
        out.update({f"det_{k}": v for k, v in parts.items()})
    if aux.get("view") is not None and "view_rgb" in batch:
        target = _pool_rgb(to_float_rgb(batch["view_rgb"]), cfg.view_hw)
        out["view"] = L.view_loss(aux["view"].astype(jnp.float32), target)
    return out


OURS = ModelKind(_init, _perceive, _predict, _aux_losses, ("rgb", "depth", "K", "T_wc"), rollout_mode="features",
                 has_detector=True, has_view_prediction=True, push_frame_field="dyn_push_frame")
OURS_DEPTH = ModelKind(_init, _perceive, _predict, _aux_losses, ("depth", "K", "T_wc"), rollout_mode="features",
                       has_detector=True, has_view_prediction=True, push_frame_field="dyn_push_frame")
register_kind("ours", OURS)
register_kind("ours-depth", OURS_DEPTH)
