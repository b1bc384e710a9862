"""The paper's model: multi-view RGB-D -> 3D scene memory M -> detector + object-centric dynamics.

Public API (pure, jit-able; `predict` vmaps over actions):

    params = init_params(ModelConfig(...), key)          # Params(variables, config)
    state  = perceive(params, observation)               # SceneState for one scene
    dp, dq = predict(params, state, action)              # f32[O, 3], f32[O, 4] (eq. 1's targets)

`observation` is a dict for ONE scene (no batch axis): rgb u8/f32[V, H, W, 3], depth f32[V, H, W]
(metres, 0 = no return), K f32[V, 3, 3], T_wc f32[V, 4, 4], and optionally gt objects obj_pos
f32[O, 3], obj_quat f32[O, 4], obj_valid bool[O] (needed when `boxes='gt'`, the default, and by
'xyz'), obj_box f32[O, 2, 3], obj_occ u8[O, X, Y, Z] (gt occupancy on the model grid: then the
object masks are the gt occupancy resampled), obj_radius f32[O] (gt footprint radii: kept in the
state by kinds without object masks, 'xyz' and '2d-multiview', for the planner's push placement),
view_valid bool[V] (padding views). Any number of views V >= 1 works with the same parameters.

Model kinds (`MODEL_KINDS`, a registry: add an entry to plug in another baseline):
  'ours'        Figure 1 A-D: per-view UNet2D over RGB-D at output stride 2, `unproject` into the
                world grid + `depth_occupancy` channels, per-view UNet3D, visibility-masked average
                over views, aggregate UNet3D -> M f32[X, Y, Z, F]; Detector3D on M; a 16^3 crop of M
                around each object + the action's gripper mask and flow (`action.py`) -> DynamicsHead.
  'ours-depth'  the same with depth only as 2D input.
  'xyz'         XYZMLP on the object pose (+ nearest neighbour's pose) and the action; perceive just
                packs the gt poses.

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

import dataclasses
import functools
from typing import Any, Callable, Mapping, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import action as action_lib
from . import geometry as geo
from . import losses as L
from . import nets

Array = jax.Array

__all__ = ["ModelConfig", "Params", "SceneState", "ModelKind", "MODEL_KINDS", "register_kind",
           "init_params", "perceive", "predict", "perceive_batch", "predict_batch", "model_losses",
           "check_observation", "decode_detections", "instance_masks", "detection_metrics",
           "param_count", "push_vector", "push_frame", "turn_crops", "from_push_frame"]


# ----------------------------------------------------------------------------------------------
# configuration and state


ROLLOUT_COMPOSE_DTYPES = ("float32", "compute")   # `ModelConfig.rollout_compose_dtype`'s values


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static model configuration (hashable: it rides in `Params` as a non-pytree field)."""
    kind: str = "ours"                         # a key of MODEL_KINDS
    grid: geo.GridSpec = geo.DEFAULT_GRID
    image_hw: tuple = (128, 128)               # input image size (all views)
    num_objects: int = 2                       # O_max: most objects per scene / detections (a padding size:
                                               # no parameter depends on it, `check_observation`)
    norm: str = "group"                        # 'group' | 'batch' | 'none' (see module docstring)
    unet2d_features: tuple = (32, 64, 128)
    feat2d: int = 32                           # 2D tower output channels (unprojected)
    out_stride: int = 2
    unet3d_channels: tuple = (8, 16, 32, 64)   # appendix A.3, both 3D towers
    feat_view: int = 32                        # per-view 3D tower output channels
    feat: int = 32                             # F: scene memory channels
    crop_size: int = 16                        # S: object crop (appendix: 16)
    crop_scale: float = 1.0                    # crop voxel = crop_scale * scene voxel
    boxes: str = "gt"                          # 'gt' | 'detected': where perceive crops
    det_features: int = 32
    det_topk: int = 32                         # heatmap peaks considered before NMS
    det_nms_iou: float = 0.1
    det_score_thresh: float = 0.1              # sigmoid(heatmap) a detection needs to be valid
    dyn_channels: tuple = (32, 32, 64, 64)
    dyn_strides: tuple = (1, 2, 2, 2)
    dyn_hidden: int = 256
    dyn_fc_norm: bool = False                 # LayerNorm before the dynamics head's dense ReLU (not in the paper)
    dyn_push_vector: bool = False              # also give the head the push as 4 numbers (start/end relative
                                               # to the object, dm; 'xyz''s encoding) at its dense layer (not in the paper)
    dyn_push_frame: bool = False               # the head works in the push's frame: crop and push turned about
                                               # the object so every push runs along +x, motion turned back
                                               # (`push_frame`; not in the paper; docs/RESULTS.md)
    dyn_mask_input: bool = False               # the detector's object-occupancy probability (sigmoid of its mask
                                               # logits, gradient stopped) as one more memory channel, so the
                                               # head's crops carry it (not in the paper; docs/ARCHITECTURE.md)
    rollout_background: bool = False           # rollouts keep the static scene around the objects in the crops
                                               # (`unroll.background_crops`; eq. 3 drops it; not in the paper)
    dp_scale: float = 0.05                     # metres per unit of the raw translation output
    effector_radius: float = 0.01              # rod capsule radius (envs/arm.py)
    effector_length: float = 0.10              # the effector prism's height above its tip (envs/arm.py)
    push_height: float = 0.02                  # tip height above the table (envs/push.py)
    action_softness: float = 0.0               # metres; 0 = half the scene voxel
    flow_scale: float = 10.0                   # flow channels in decimetres
    action_gain: float = 1.0                   # the 4 action channels x this at the dynamics head's input
                                               # (1.0: runs saved before it existed; quickstart uses 4.0)
    view_prediction: bool = True               # build the view decoder (eq.-free auxiliary loss)
    view_hw: tuple = (32, 32)                  # view-prediction output size (target RGB pooled to it)
    view_planes: int = 16                      # D depth planes of project_to_view
    view_depth: tuple = (0.5, 1.5)             # metres, first and last plane
    view_features: tuple = (64, 32)
    xyz_hidden: tuple = (32, 32, 32, 32)
    xyz_neighbour: bool = True
    xyz_push_frame: bool = False               # 'xyz' in the push's frame, as `dyn_push_frame` for ours (not in the paper)
    mv_push_frame: bool = False                # '2d-multiview' in the push's frame: camera poses and push turned
                                               # about the object (`baselines.turn_poses`; not in the paper)
    compute_dtype: str = "float32"             # 'float32' | 'bfloat16' (params and losses stay f32)
    rollout_compose_dtype: str = "float32"     # the dtype a rollout's warps and composition (eqs. 2-4) keep the
                                               # crops in: 'float32' (the perceived crops') or 'compute' (the
                                               # compute dtype: a bf16 model composes bf16 crops; an MPC speed
                                               # option, `gphys_jax.rollout`). No parameter depends on it.

    def __post_init__(self):
        for k in ("image_hw", "unet2d_features", "unet3d_channels", "dyn_channels", "dyn_strides",
                  "view_hw", "view_depth", "view_features", "xyz_hidden"):
            object.__setattr__(self, k, tuple(getattr(self, k)))
        if self.kind not in MODEL_KINDS:
            raise ValueError(f"ModelConfig.kind must be one of {sorted(MODEL_KINDS)}, got {self.kind!r}")
        if self.boxes not in ("gt", "detected"):
            raise ValueError(f"ModelConfig.boxes must be 'gt' or 'detected', got {self.boxes!r}")
        if self.norm not in ("group", "batch", "none"):
            raise ValueError(f"ModelConfig.norm must be 'group', 'batch' or 'none', got {self.norm!r}")
        if not 2 <= self.crop_size <= 64:
            raise ValueError(f"ModelConfig.crop_size = {self.crop_size!r} is out of range [2, 64]")
        if not 0.1 <= self.crop_scale <= 8.0:   # also false for NaN
            raise ValueError(f"ModelConfig.crop_scale = {self.crop_scale!r} is out of range [0.1, 8.0]")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"ModelConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.rollout_compose_dtype not in ROLLOUT_COMPOSE_DTYPES:
            raise ValueError(f"ModelConfig.rollout_compose_dtype must be one of {ROLLOUT_COMPOSE_DTYPES}, "
                             f"got {self.rollout_compose_dtype!r}")

    @property
    def dtype(self):
        return jnp.bfloat16 if self.compute_dtype == "bfloat16" else jnp.float32

    @property
    def softness(self) -> float:
        return self.action_softness or 0.5 * min(self.grid.voxel_size)


@struct.dataclass
class Params:
    """Model parameters with their static config, so `perceive(params, obs)` needs nothing else."""
    variables: Any
    config: ModelConfig = struct.field(pytree_node=False)

    def with_config(self, **changes) -> "Params":
        """The same variables under a config with `changes` applied, e.g.
        `params.with_config(rollout_background=True)`. Only options that leave the variables'
        shapes alone make sense here (rollout, box source, compute dtype, rollout compose dtype, and
        `num_objects`: the most objects an observation may hold)."""
        return self.replace(config=dataclasses.replace(self.config, **changes))


@struct.dataclass
class SceneState:
    """What `perceive` infers about one scene (leading batch axis inside the library).

    memory  f32[X, Y, Z, F]      scene memory M (F + 1 channels with `dyn_mask_input`; 'xyz': a dummy f32[1, 1, 1, 1])
    pos     f32[O, 3]            object centres (world, metres)
    quat    f32[O, 4]            object orientations (wxyz; identity for detected objects)
    valid   bool[O]
    crops   f32[O, S, S, S, F]   initial object crops of M (M_0^o of eqs. 2-4)
    masks   f32[O, S, S, S]      object occupancy in the crops (m^o, eqs. 2-4), in [0, 1]
    grid, crop_scale: static, the scene grid and crop voxel scale the crops were taken with.
    radius  f32[O] | None        footprint radii (m) where the kind has no masks and the observation
                                 gave `obj_radius`; None: the planner derives them from `masks`.
    """
    memory: Array
    pos: Array
    quat: Array
    valid: Array
    crops: Array
    masks: Array
    grid: geo.GridSpec = struct.field(pytree_node=False, default=geo.DEFAULT_GRID)
    crop_scale: float = struct.field(pytree_node=False, default=1.0)
    radius: Optional[Array] = None


@dataclasses.dataclass(frozen=True)
class ModelKind:
    """One entry of the model registry. All functions take batched inputs (leading B).

    init(cfg, key) -> variables
    perceive(variables, cfg, obs, train, boxes) -> (SceneState[B], aux dict, batch_stats updates | None)
    predict(variables, cfg, state[B], action f32[B, A]) -> (dp f32[B, O, 3], dq f32[B, O, 4])
    aux_losses(cfg, aux, batch) -> (weighted-ready dict name -> f32[]) ; may be empty
    required: observation keys perceive needs besides the gt-object keys
    """
    init: Callable
    perceive: Callable
    predict: Callable
    aux_losses: Callable
    required: tuple


MODEL_KINDS: dict[str, ModelKind] = {}


def register_kind(name: str, kind: ModelKind) -> None:
    MODEL_KINDS[name] = kind


# ----------------------------------------------------------------------------------------------
# helpers


def _cast_floats(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def _apply(module, variables, cfg, *args, method=None, train=None, **kw):
    """module.apply in the compute dtype; returns (out, batch_stats updates or None).

    `train` is passed on only when given (modules without norm layers take none)."""
    v = variables if cfg.dtype == jnp.float32 else _cast_floats(variables, cfg.dtype)
    if train is not None:
        kw["train"] = train
    if train and cfg.norm == "batch" and "batch_stats" in variables:
        out, upd = module.apply(v, *args, method=method, mutable=["batch_stats"], **kw)
        return out, upd["batch_stats"]
    return module.apply(v, *args, method=method, **kw), None


def _crop_scaled(vol, grid, center, size, scale):
    """geometry.crop with crop voxels `scale` times the scene voxel: f32[X,Y,Z,C], f32[3] -> f32[S,S,S,C]."""
    if scale == 1.0:
        return geo.crop(vol, grid, center, (size,) * 3)
    pts = action_lib.crop_points(center.astype(jnp.float32), size, grid.voxel_size, scale)
    return geo.trilinear(vol, geo.world_to_voxel(grid, pts))


def _crop_objects(vol, grid, pos, size, scale):
    """vol f32[B, X, Y, Z, C], pos f32[B, O, 3] -> f32[B, O, S, S, S, C]."""
    f = lambda v, p: _crop_scaled(v, grid, p, size, scale)
    return jax.vmap(lambda v, ps: jax.vmap(lambda p: f(v, p))(ps))(vol, pos)


def _pool_rgb(rgb, out_hw):
    """Mean-pool f32[B, H, W, 3] to f32[B, h, w, 3] (H, W multiples of h, w)."""
    B, H, W, C = rgb.shape
    h, w = out_hw
    return rgb.reshape(B, h, H // h, w, W // w, C).mean(axis=(2, 4))


def _to_float_rgb(rgb):
    rgb = jnp.asarray(rgb)
    if rgb.dtype == jnp.uint8:
        return rgb.astype(jnp.float32) / 255.0
    return rgb.astype(jnp.float32)


def _occ_float(occ):
    """Occupancy u8 (fraction x 255, the dataset's encoding) or float/bool -> f32 in [0, 1]."""
    occ = jnp.asarray(occ)
    if occ.dtype == jnp.uint8:
        return occ.astype(jnp.float32) / 255.0
    return occ.astype(jnp.float32)


def param_count(variables) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(variables.get("params", variables))))


# ----------------------------------------------------------------------------------------------
# 'ours' / 'ours-depth'


class GeometryAwareNet(nn.Module):
    """All trainable parts of 'ours': towers, detector, dynamics head, view decoder."""
    cfg: ModelConfig

    def setup(self):
        c = self.cfg
        self.unet2d = nets.UNet2D(c.unet2d_features, c.feat2d, c.out_stride, c.norm)
        self.view3d = nets.UNet3D(c.unet3d_channels, c.feat_view, c.norm)
        self.agg3d = nets.UNet3D(c.unet3d_channels, c.feat, c.norm)
        self.detector = nets.Detector3D(c.det_features, c.norm)
        self.dynamics = nets.DynamicsHead(c.dyn_channels, c.dyn_strides, c.dyn_hidden, c.dp_scale,
                                          fc_norm=c.dyn_fc_norm)
        if c.view_prediction:
            self.view_decoder = nets.ViewDecoder2D(c.view_features, c.norm)

    def scene(self, rgb, depth, K, T_wc, view_valid, view_K=None, view_T_wc=None, train=False):
        """Figure 1 A-C. rgb f32[B, V, H, W, 3], depth f32[B, V, H, W], K, T_wc, view_valid bool[B, V]
        -> (M f32[B, X, Y, Z, F] (F + 1 with `dyn_mask_input`), detector dict, predicted view f32[B, h, w, 3] | None)."""
        c, grid = self.cfg, self.cfg.grid
        B, V, H, W = depth.shape
        dt = c.dtype
        x = depth[..., None] if c.kind == "ours-depth" else jnp.concatenate([rgb, depth[..., None]], -1)
        f2 = self.unet2d(x.reshape(B * V, H, W, x.shape[-1]).astype(dt), train)
        h, w = f2.shape[1:3]
        f2 = f2.reshape(B, V, h, w, -1)
        unp = jax.vmap(lambda f, k, t: geo.unproject(f, k, t, grid, image_hw=(H, W)))
        vox = unp(f2, K, T_wc)                                                      # [B, V, X, Y, Z, C2]
        vis = unp(jnp.ones((B, V, h, w, 1), dt), K, T_wc)                           # in the view frustum
        occ = jax.vmap(lambda d, k, t: geo.depth_occupancy(d, k, t, grid))(depth, K, T_wc)
        X, Y, Z = grid.shape
        x3 = jnp.concatenate([vox, occ.astype(dt)], -1).reshape(B * V, X, Y, Z, -1)
        f3 = self.view3d(x3, train).reshape(B, V, X, Y, Z, -1)
        wgt = vis * view_valid[:, :, None, None, None, None].astype(dt)
        cnt = jnp.sum(wgt, axis=1)
        mean = jnp.sum(f3 * wgt, axis=1) / jnp.maximum(cnt, 1.0)                  # masked view average
        seen = jnp.minimum(cnt, 1.0)
        m = self.agg3d(jnp.concatenate([mean, seen], -1), train)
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


def _dummy_obs(cfg: ModelConfig, V: int = 1):
    H, W = cfg.image_hw
    K = geo.intrinsics_from_fovy(H, W, 45.0)
    T = jnp.eye(4).at[:3, 3].set(jnp.array([0.0, 0.0, 1.0]))
    return (jnp.zeros((1, V, H, W, 3)), jnp.ones((1, V, H, W)), jnp.broadcast_to(K, (1, V, 3, 3)),
            jnp.broadcast_to(T, (1, V, 4, 4)), jnp.ones((1, V), bool))


def _ours_init(cfg, key):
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


def _ours_perceive(variables, cfg, obs, train=False, boxes=None):
    boxes = cfg.boxes if boxes is None else boxes
    net = GeometryAwareNet(cfg)
    depth = jnp.asarray(obs["depth"], jnp.float32)
    B, V = depth.shape[:2]
    rgb = _to_float_rgb(obs["rgb"]) if "rgb" in obs else jnp.zeros(depth.shape + (3,), jnp.float32)
    vv = jnp.asarray(obs.get("view_valid", jnp.ones((B, V), bool)), bool)
    (m, det, view), upd = _apply(net, variables, cfg, rgb, depth, obs["K"], obs["T_wc"], vv,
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
    S, sc = cfg.crop_size, cfg.crop_scale
    crops = _crop_objects(m, cfg.grid, pos, S, sc)
    if "obj_occ" in obs:
        occ = _occ_float(obs["obj_occ"])                                # [B, O, X, Y, Z]
        masks = jax.vmap(jax.vmap(lambda o, p: _crop_scaled(o[..., None], cfg.grid, p, S, sc)[..., 0]))(occ, pos)
    else:
        prob = jax.nn.sigmoid(det["mask"])[..., None]
        masks = _crop_objects(prob, cfg.grid, pos, S, sc)[..., 0]
    state = SceneState(m, pos, quat, valid, crops, masks, cfg.grid, cfg.crop_scale)
    aux = {"det": det, "view": view, "det_boxes": dboxes, "det_scores": dscores, "det_valid": dvalid}
    return state, aux, upd


def _action_fields(cfg, state, action):
    """Gripper mask + flow in every object's crop, times `cfg.action_gain`: action f32[B, 4] (one push
    per scene) or f32[B, O, 4] (one per object: `push_frame`'s) -> f32[B, O, S, S, S, 4].

    Why the gain: the head sees F memory channels (std ~0.4-0.6 each, GroupNorm'd) beside these 4
    channels (mask <= 0.73 at 2 cm voxels, flow ~1). Measured on the quickstart data (dynamics head
    alone, 400 Adam steps, batch 8): action channels only -> held-out 28.8 mm vs 60.2 mm zero motion;
    plus 16 fixed N(0, 0.5^2) channels the head stalled near zero motion for ~200 steps (49.5 mm at
    step 200 with std 0.25, 57.2 mm with std 1); gain 4 with std 0.5: 25.8 mm at step 200.
    """
    vs = state.grid.voxel_size
    pts = jax.vmap(jax.vmap(lambda p: action_lib.crop_points(p, cfg.crop_size, vs, state.crop_scale)))(state.pos)
    f = lambda pt, a: action_lib.action_fields(pt, a, cfg.effector_radius, cfg.push_height, cfg.softness,
                                               cfg.flow_scale, cfg.effector_length)
    action = action.astype(jnp.float32)
    fields = jax.vmap(jax.vmap(f))(pts, action) if action.ndim == 3 else jax.vmap(f)(pts, action)
    return fields if cfg.action_gain == 1.0 else cfg.action_gain * fields


def push_vector(pos: Array, action: Array) -> Array:
    """The push relative to each object, as 'xyz' encodes it: pos f32[B, O, 3], action f32[B, 4]
    (x0, y0, x1, y1 in metres) or f32[B, O, 4] (one per object) -> f32[B, O, 4], start and end minus
    the object's xy, in decimetres."""
    a = action.astype(jnp.float32)
    a = a if a.ndim == 3 else a[:, None, :]
    return 10.0 * (a - jnp.concatenate([pos[..., :2], pos[..., :2]], -1))


def push_frame(pos: Array, action: Array):
    """The push frame of each object: yaw about +z that turns the push direction into +x, and the push
    rotated by minus that yaw about the object's centre. pos f32[B, O, 3], action f32[B, 4] (x0, y0,
    x1, y1) -> (yaw f32[B], action f32[B, O, 4]). Physics on a level table is the same under any yaw,
    so a head fed crops rotated by -yaw (`turn_crops`) and these actions sees every push along
    +x; `from_push_frame` turns its prediction back into the world frame."""
    action = action.astype(jnp.float32)
    d = action[:, 2:] - action[:, :2]
    yaw = jnp.arctan2(d[:, 1], d[:, 0])
    c, s = jnp.cos(-yaw)[:, None], jnp.sin(-yaw)[:, None]
    ctr = pos[..., :2]

    def rot(v):                                                  # v f32[B, O, 2] about the centres
        r = v - ctr
        return ctr + jnp.stack([c * r[..., 0] - s * r[..., 1], s * r[..., 0] + c * r[..., 1]], -1)

    return yaw, jnp.concatenate([rot(jnp.broadcast_to(action[:, None, :2], ctr.shape)),
                                 rot(jnp.broadcast_to(action[:, None, 2:], ctr.shape))], -1)


def turn_crops(crops: Array, yaw: Array, voxel: Array) -> Array:
    """Object crops into the push frame: each turned by minus its push's yaw about its centre
    (`geometry.rotate_crop`). crops f32[N, S, S, S, C], yaw f32[N], voxel f32[3] -> f32[N, S, S, S, C]."""
    return jax.vmap(lambda v, q: geo.rotate_crop(v, q, voxel))(crops, geo.quat_from_yaw(-yaw))


def from_push_frame(dp: Array, dq: Array, yaw: Array):
    """Motion predicted in the push frame -> world frame: dp f32[..., 3], dq f32[..., 4], yaw f32[...]
    (broadcast against dp[..., 0]) -> (R_z(yaw) dp, q_z(yaw) dq q_z(yaw)^-1)."""
    q = geo.quat_from_yaw(jnp.broadcast_to(yaw, dp.shape[:-1]))
    return geo.quat_rotate(q, dp), geo.quat_mul(geo.quat_mul(q, dq), geo.quat_conj(q))


def _mask_invalid(dp, dq, valid):
    dp = jnp.where(valid[..., None], dp, 0.0)
    dq = jnp.where(valid[..., None], dq, jnp.array([1.0, 0.0, 0.0, 0.0], dq.dtype))
    return dp, dq


def _ours_predict(variables, cfg, state, action):
    B, O = state.pos.shape[:2]
    S = cfg.crop_size
    crops = state.crops.reshape(B * O, S, S, S, -1).astype(cfg.dtype)
    if cfg.dyn_push_frame:                    # the head sees every push along +x (crop and push turned)
        yaw, action = push_frame(state.pos, action)                            # f32[B], f32[B, O, 4]
        voxel = jnp.asarray(state.grid.voxel_size, jnp.float32) * state.crop_scale
        crops = turn_crops(crops, jnp.repeat(yaw, O), voxel)
    fields = _action_fields(cfg, state, action)
    push = push_vector(state.pos, action).reshape(B * O, 4) if cfg.dyn_push_vector else None
    (dp, dq), _ = _apply(GeometryAwareNet(cfg), variables, cfg, crops, fields.reshape(B * O, S, S, S, 4),
                         push, method=GeometryAwareNet.dyn)
    dp = dp.astype(jnp.float32).reshape(B, O, 3)
    dq = dq.astype(jnp.float32).reshape(B, O, 4)
    if cfg.dyn_push_frame:
        dp, dq = from_push_frame(dp, dq, yaw[:, None])
    return _mask_invalid(dp, dq, state.valid)


def _ours_aux_losses(cfg, aux, batch):
    out = {}
    if "obj_box" in batch:
        tgt = L.detection_targets(jnp.asarray(batch["obj_box"], jnp.float32), jnp.asarray(batch["obj_valid"]),
                                  cfg.grid.lo, cfg.grid.voxel_size, cfg.grid.shape,
                                  None if "obj_occ" not in batch else _occ_float(batch["obj_occ"]) >= 0.5)
        out["detection"], parts = L.detection_loss(aux["det"], tgt)
        out.update({f"det_{k}": v for k, v in parts.items()})
    if aux.get("view") is not None and "view_rgb" in batch:
        target = _pool_rgb(_to_float_rgb(batch["view_rgb"]), cfg.view_hw)
        out["view"] = L.view_loss(aux["view"].astype(jnp.float32), target)
    return out


register_kind("ours", ModelKind(_ours_init, _ours_perceive, _ours_predict, _ours_aux_losses,
                                ("rgb", "depth", "K", "T_wc")))
register_kind("ours-depth", ModelKind(_ours_init, _ours_perceive, _ours_predict, _ours_aux_losses,
                                      ("depth", "K", "T_wc")))


# ----------------------------------------------------------------------------------------------
# 'xyz' baseline


def _xyz_net(cfg):
    return nets.XYZMLP(cfg.xyz_hidden, cfg.dp_scale)


def _xyz_init(cfg, key):
    n = jnp.zeros((1, 7)) if cfg.xyz_neighbour else None
    return _xyz_net(cfg).init(key, jnp.zeros((1, 3)), jnp.zeros((1, 4)), jnp.zeros((1, 4)), n)


def obs_radius(obs) -> Optional[Array]:
    """The observation's gt footprint radii f32[B, O] (`obj_radius`), or None."""
    r = obs.get("obj_radius")
    return None if r is None else jnp.asarray(r, jnp.float32)


def _xyz_perceive(variables, cfg, obs, train=False, boxes=None):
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


def _xyz_predict(variables, cfg, state, action):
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
    (dp, dq), _ = _apply(_xyz_net(cfg), variables, cfg, own.reshape(B * O, 3), quat.reshape(B * O, 4),
                         rel_a.reshape(B * O, 4), neigh)
    dp, dq = dp.reshape(B, O, 3).astype(jnp.float32), dq.reshape(B, O, 4).astype(jnp.float32)
    if cfg.xyz_push_frame:
        dp, dq = from_push_frame(dp, dq, yaw[:, None])
    return _mask_invalid(dp, dq, valid)


register_kind("xyz", ModelKind(_xyz_init, _xyz_perceive, _xyz_predict, lambda cfg, aux, batch: {}, ()))


# ----------------------------------------------------------------------------------------------
# public API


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
    return MODEL_KINDS[cfg.kind].init(cfg, key)


_GT_KEYS = {"obj_pos": (3,), "obj_quat": (4,), "obj_valid": ()}       # required with gt boxes
_GT_SHAPES = {**_GT_KEYS, "obj_radius": ()}                               # shape-checked when given


def check_observation(cfg: ModelConfig, obs: Mapping[str, Any], batched: bool = False,
                      boxes: Optional[str] = None) -> None:
    """Raise ValueError naming the key and shape if `obs` does not fit `cfg` (call before tracing)."""
    if not isinstance(obs, Mapping):
        raise ValueError(f"observation must be a dict, got {type(obs).__name__}")
    kind = MODEL_KINDS[cfg.kind]
    boxes = cfg.boxes if boxes is None else boxes
    need = list(kind.required)
    if cfg.kind == "xyz" or boxes == "gt":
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


def perceive_batch(params: Params, obs, train: bool = False, boxes: Optional[str] = None):
    """Batched perceive (leading B on every key): -> (SceneState[B], aux, batch_stats updates | None)."""
    cfg = params.config
    return MODEL_KINDS[cfg.kind].perceive(params.variables, cfg, obs, train, boxes)


def predict_batch(params: Params, state: SceneState, action: Array):
    """Batched predict: SceneState[B], action f32[B, A] -> (dp f32[B, O, 3], dq f32[B, O, 4])."""
    cfg = params.config
    return MODEL_KINDS[cfg.kind].predict(params.variables, cfg, state, jnp.asarray(action, jnp.float32))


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


def model_losses(params: Params, batch: Mapping[str, Any], train: bool = True, translation: str = "l1"):
    """Loss parts on a loader batch (ARCHITECTURE.md layout). Crops at gt centres (teacher forcing).
    `translation` picks eq. 1's translation term (`losses.motion_loss`: 'l1' as in the paper, or 'l2').

    Returns (parts dict name -> f32[], outputs dict(dp, dq, batch_stats, aux, state)). 'motion' is
    eq. 1 over valid objects; 'detection' and 'view' where the kind has them. With the loader's
    `unroll_*` keys (`Dataset.batches(unroll=U)`), 'motion' is eq. 1 over the perceived push and
    the U - 1 teacher-forced pushes after it together (`unroll.teacher_forced`), 'motion_first'
    that of the perceived push alone.
    """
    cfg = params.config
    kind = MODEL_KINDS[cfg.kind]
    state, aux, upd = kind.perceive(params.variables, cfg, batch, train, "gt")
    dp, dq = kind.predict(params.variables, cfg, state, jnp.asarray(batch["action"], jnp.float32))
    valid = jnp.asarray(batch["obj_valid"], bool)
    parts = {"motion": L.motion_loss(dp, dq, batch["dp"], batch["dq"], valid, translation=translation)}  # eq. 1
    if "unroll_action" in batch:   # eq. 1 over the perceived push and the K after it: [B, 1 + K, O]
        dpk, dqk = _unroll.teacher_forced(params, state, batch["unroll_action"], batch["unroll_pos"], batch["unroll_quat"])
        cat = lambda first, rest: jnp.concatenate([jnp.asarray(first)[:, None], jnp.asarray(rest)], axis=1)
        vk = valid[:, None, :] & jnp.asarray(batch["unroll_valid"], bool)[:, :, None]
        parts["motion_first"] = parts["motion"]
        parts["motion"] = L.motion_loss(cat(dp, dpk), cat(dq, dqk), cat(batch["dp"], batch["unroll_dp"]),
                                        cat(batch["dq"], batch["unroll_dq"]), cat(valid, vk), translation=translation)
    parts.update(kind.aux_losses(cfg, aux, batch))
    return parts, {"dp": dp, "dq": dq, "batch_stats": upd, "aux": aux, "state": state}


# ----------------------------------------------------------------------------------------------
# detection metrics (numpy, for the evaluator)


def _ap(tp: np.ndarray, scores: np.ndarray, n_gt: int) -> float:
    """Area under the interpolated precision-recall curve (all-point interpolation, VOC 2010+)."""
    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(np.float64)
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    rec = ctp / n_gt
    prec = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[0.0], prec, [0.0]])
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    idx = np.where(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def _iou_np(a, b):
    lo = np.maximum(a[:, None, 0], b[None, :, 0])
    hi = np.minimum(a[:, None, 1], b[None, :, 1])
    inter = np.prod(np.clip(hi - lo, 0, None), -1)
    va = np.prod(np.clip(a[:, 1] - a[:, 0], 0, None), -1)
    vb = np.prod(np.clip(b[:, 1] - b[:, 0], 0, None), -1)
    u = va[:, None] + vb[None] - inter
    return np.where(u > 0, inter / np.where(u > 0, u, 1), 0.0)


def _binary_occ(x) -> np.ndarray:
    """bool, u8 occupancy (fraction x 255, the dataset's encoding) or float fraction -> bool at >= 0.5.

    (`astype(bool)` would count any voxel an object grazes, u8 value 1, as occupied.)"""
    x = np.asarray(x)
    if x.dtype == bool:
        return x
    if x.dtype == np.uint8:
        return x >= 128
    return x >= 0.5


def detection_metrics(pred_boxes, pred_scores, pred_valid, gt_boxes, gt_valid, pred_masks=None,
                      gt_occ=None, thresholds=(0.25, 0.5)) -> dict:
    """Box AP at IoU thresholds and mean mask IoU over a set of scenes (numpy).

    pred_boxes f32[N, D, 2, 3], pred_scores f32[N, D], pred_valid bool[N, D]; gt_boxes f32[N, O, 2, 3],
    gt_valid bool[N, O]; optional pred_masks bool[N, D, X, Y, Z], gt_occ u8/bool/f32[N, O, X, Y, Z] on the
    same grid (u8 = fraction x 255 and float fractions are occupied at >= 0.5, as in training).
    AP: detections of all scenes sorted by score; each is a true positive if it has IoU >= t with a
    not-yet-matched gt box of its scene (greedy, highest IoU first), else a false positive; AP is
    the area under the interpolated precision-recall curve. Mask IoU: for every valid gt object, the
    voxel IoU with the mask of the valid detection of highest box IoU (0 if there is none).
    Returns {'ap@0.25': .., 'ap@0.5': .., 'mask_iou': .. (if masks given), 'num_gt': n}.
    """
    pb, ps, pv = np.asarray(pred_boxes), np.asarray(pred_scores), np.asarray(pred_valid, bool)
    gb, gv = np.asarray(gt_boxes), np.asarray(gt_valid, bool)
    n_gt = int(gv.sum())
    out = {"num_gt": n_gt}
    for t in thresholds:
        tps, scs = [], []
        for i in range(pb.shape[0]):
            d = np.where(pv[i])[0]
            g = np.where(gv[i])[0]
            d = d[np.argsort(-ps[i, d], kind="stable")]
            iou = _iou_np(pb[i, d], gb[i, g]) if len(d) and len(g) else np.zeros((len(d), len(g)))
            used = np.zeros(len(g), bool)
            for r in range(len(d)):
                cand = np.where(~used & (iou[r] >= t))[0] if len(g) else np.array([], int)
                if len(cand):
                    used[cand[np.argmax(iou[r, cand])]] = True
                    tps.append(1.0)
                else:
                    tps.append(0.0)
                scs.append(ps[i, d[r]])
        out[f"ap@{t:g}"] = _ap(np.asarray(tps), np.asarray(scs), n_gt)
    if pred_masks is not None and gt_occ is not None:
        pm, go = _binary_occ(pred_masks), _binary_occ(gt_occ)
        if pm.shape[0] != go.shape[0] or pm.shape[2:] != go.shape[2:]:
            raise ValueError(f"detection_metrics: pred_masks {pm.shape} and gt_occ {go.shape} are not on the "
                             "same scenes / grid ([N, D, X, Y, Z] vs [N, O, X, Y, Z])")
        ious = []
        for i in range(pb.shape[0]):
            d = np.where(pv[i])[0]
            for o in np.where(gv[i])[0]:
                if not len(d):
                    ious.append(0.0)
                    continue
                j = d[np.argmax(_iou_np(pb[i, d], gb[i, o][None])[:, 0])]
                inter = np.logical_and(pm[i, j], go[i, o]).sum()
                union = np.logical_or(pm[i, j], go[i, o]).sum()
                ious.append(inter / union if union else 0.0)
        out["mask_iou"] = float(np.mean(ious)) if ious else float("nan")
    return out

from . import baselines as _baselines  # noqa: E402,F401  (registers the 2d-multiview kind)
from . import unroll as _unroll        # noqa: E402  (model_losses' teacher-forced unroll; unroll imports this module)
