"""What every model kind shares: the config, the parameters, the scene state, the kind object and its
registry, batched dispatch to a kind, and small helpers the kinds use.

    cfg = ModelConfig(kind="ours", ...)
    kind = kind_of(cfg)                  # the registered ModelKind: its functions and what it has
    state, aux, upd = perceive_batch(params, obs)        # every key with a leading batch axis B
    dp, dq = predict_batch(params, state, action)

Callers ask the kind what it has (`kind_of(cfg).has_detector`, `.rollout_mode`, ...) instead of naming
kinds. The kinds themselves live in the modules beside this one (`ours`, `xyz`, `multiview`) and register
on import of the package `gphys_jax.kinds`, which every import of this module goes through.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .. import action as action_lib
from .. import geometry as geo
from .. import nets
from .frames import TURN_IMPLS

Array = jax.Array

__all__ = ["ModelConfig", "Params", "SceneState", "ModelKind", "MODEL_KINDS", "ROLLOUT_MODES", "register_kind",
           "kind_of", "perceive_batch", "predict_batch", "param_count", "ROLLOUT_COMPOSE_DTYPES", "ROLLOUT_SHIFT_IMPLS",
           "CROP_IMPLS"]


# ----------------------------------------------------------------------------------------------
# configuration and state

ROLLOUT_COMPOSE_DTYPES = ("float32", "compute")   # `ModelConfig.rollout_compose_dtype`'s values
ROLLOUT_SHIFT_IMPLS = ("gather", "window")         # `ModelConfig.rollout_shift_impl`'s values
CROP_IMPLS = ("gather", "columns")                 # `ModelConfig.crop_impl`'s values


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
                                               # about the object (`kinds.multiview.turn_poses`; not in the paper)
    compute_dtype: str = "float32"             # 'float32' | 'bfloat16' (params and losses stay f32)
    rollout_compose_dtype: str = "float32"     # the dtype a rollout's warps and composition (eqs. 2-4) keep the
                                               # crops in: 'float32' (the perceived crops') or 'compute' (the
                                               # compute dtype: a bf16 model composes bf16 crops; an MPC speed
                                               # option, `gphys_jax.rollout`). No parameter depends on it.
    # Implementation switches: the same numbers up to summation order, no parameter depends on them; config
    # fields so that they are in the jit cache key and saved with a run. `nets.ConvImpl` / `nets.conv3d`:
    conv_impl_cpu: str = "fold"                # 3D convs on the CPU backend: 'fold' (as 2D convs) | 'xla'
    conv_impl_gpu: str = "fold"                # off the CPU: 'fold' (F >= nets.FOLD_MIN_FEATURES) | 'fold-all' | 'xla'
    conv_fold_s2: str = "auto"                 # a folded stride-2 x axis: 'auto' ('stack' on the CPU, 'pair'
                                               # off it) | 'stack' | 'pair'
    conv_pad_channels: int = 0                 # > 0: 'xla' convs pad input channels to a multiple of it
    conv_stride2: str = "auto"                 # 3^3 stride-2 convs of even sizes: 'auto' ('s2d-small' off the
                                               # CPU, 'default' on it) | 'default' (the rules above) |
                                               # 's2d' (all as space-to-depth + one matmul, `nets._conv3d_s2d`) |
                                               # 's2d-small' (only those with F < nets.FOLD_MIN_FEATURES)
    scene_blocks: bool = True                  # 'ours' / 'ours-depth': the per-view and aggregate towers and their
                                               # inputs at full resolution in the 'blocks' layout (voxel order
                                               # `geometry.voxel_points(order='blocks')`, `nets.UNet3D(blocks=True)`):
                                               # no full-resolution transposes; M back to grid order once.
                                               # False: the same towers in grid order
    rollout_shift_impl: str = "gather"         # how eq. 4's neighbour term (and the rollout background) samples a
                                               # crop at a translation: 'gather' (trilinear, `unroll._shifted`) |
                                               # 'window' (one window and three lerps, `unroll._shifted_window`)
    turn_impl: str = "columns"                 # how the push-frame head's crops are turned (`frames.turn_crops`):
                                               # 'columns' (4 gathers of whole z columns; the fastest in a GPU
                                               # plan and on the CPU) | 'gather' (trilinear) | 'matmul' (tent-
                                               # weight matrices)
    crop_impl: str = "gather"                  # how an object's axis-aligned crop of the scene memory (and of
                                               # its occupancy, and the rollout background's) samples the grid
                                               # at crop_scale != 1 (`crop_scaled`): 'gather' (trilinear, 8
                                               # gathers of C values per crop voxel) | 'columns' (4 gathers of
                                               # whole z-columns per crop column, `geometry.trilinear_lattice`)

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
        for k, allowed in (("conv_impl_cpu", nets.CPU_CONV_IMPLS), ("conv_impl_gpu", nets.GPU_CONV_IMPLS),
                           ("conv_fold_s2", nets.FOLD_S2_MODES), ("conv_stride2", nets.STRIDE2_IMPLS),
                           ("rollout_shift_impl", ROLLOUT_SHIFT_IMPLS),
                           ("turn_impl", TURN_IMPLS),
                           ("crop_impl", CROP_IMPLS)):
            if getattr(self, k) not in allowed:
                raise ValueError(f"ModelConfig.{k} must be one of {allowed}, got {getattr(self, k)!r}")
        if not isinstance(self.conv_pad_channels, int) or self.conv_pad_channels < 0:
            raise ValueError(f"ModelConfig.conv_pad_channels must be an int >= 0, got {self.conv_pad_channels!r}")

    @property
    def dtype(self):
        return jnp.bfloat16 if self.compute_dtype == "bfloat16" else jnp.float32

    @property
    def softness(self) -> float:
        return self.action_softness or 0.5 * min(self.grid.voxel_size)

    @property
    def conv(self) -> nets.ConvImpl:
        """How the networks compute their 3D convolutions (the conv_* fields)."""
        return nets.ConvImpl(self.conv_impl_cpu, self.conv_impl_gpu, self.conv_fold_s2, self.conv_pad_channels,
                             self.conv_stride2)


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


ROLLOUT_MODES = ("features", "poses")           # `ModelKind.rollout_mode`'s values


@dataclasses.dataclass(frozen=True)
class ModelKind:
    """One model kind: its functions and what it has. All functions take batched inputs (leading B).

    init(cfg, key) -> variables
    perceive(variables, cfg, obs, train, boxes) -> (SceneState[B], aux dict, batch_stats updates | None)
    predict(variables, cfg, state[B], action f32[B, A]) -> (dp f32[B, O, 3], dq f32[B, O, 4])
    aux_losses(cfg, aux, batch) -> (weighted-ready dict name -> f32[]) ; may be empty
    required: observation keys perceive needs besides the gt-object keys (`input` reads them)

    What it has, for callers to ask instead of naming kinds:
    rollout_mode: how `gphys_jax.rollout` unrolls it: 'features' (eqs. 2-4 on object crops of a 3D scene
        memory, `unroll.next_crops`) or 'poses' (the predicted poses fed back as the next state's).
    has_detector: perceive decodes 3D boxes and object masks (aux 'det', 'det_boxes', 'det_scores',
        'det_valid'): it crops at detected boxes with `boxes='detected'` and is scored for detection.
    has_view_prediction: it builds the view decoder (with `ModelConfig.view_prediction`) and has a 'view'
        loss on the loader's held-out view (`with_view` batches).
    needs_object_poses: perceive reads the objects' poses from the observation whatever `boxes` says (the
        true poses, or a detector's centres passed as `obj_pos`).
    push_frame_field: the ModelConfig field that makes it work in the push's frame ('' if it has none).
    """
    init: Callable
    perceive: Callable
    predict: Callable
    aux_losses: Callable
    required: tuple
    rollout_mode: str = "poses"
    has_detector: bool = False
    has_view_prediction: bool = False
    needs_object_poses: bool = False
    push_frame_field: str = ""

    def __post_init__(self):
        if self.rollout_mode not in ROLLOUT_MODES:
            raise ValueError(f"ModelKind.rollout_mode must be one of {ROLLOUT_MODES}, got {self.rollout_mode!r}")

    @property
    def input(self) -> str:
        """What perception reads of the images, from `required`: 'rgbd', 'depth' (depth only) or 'poses' (none)."""
        return "rgbd" if "rgb" in self.required else "depth" if "depth" in self.required else "poses"


MODEL_KINDS: dict[str, ModelKind] = {}


def register_kind(name: str, kind: ModelKind) -> None:
    """Add (or replace) the model kind `name`: `ModelConfig(kind=name)` then builds it."""
    MODEL_KINDS[name] = kind


def kind_of(cfg: ModelConfig | str) -> ModelKind:
    """The registered ModelKind of a ModelConfig (or of a kind's name); ValueError for an unknown name."""
    name = cfg if isinstance(cfg, str) else cfg.kind
    if name not in MODEL_KINDS:
        raise ValueError(f"unknown model kind {name!r}; registered: {sorted(MODEL_KINDS)}")
    return MODEL_KINDS[name]


def perceive_batch(params: Params, obs, train: bool = False, boxes: Optional[str] = None):
    """Batched perceive (leading B on every key): -> (SceneState[B], aux, batch_stats updates | None)."""
    cfg = params.config
    return kind_of(cfg).perceive(params.variables, cfg, obs, train, boxes)


def predict_batch(params: Params, state: SceneState, action: Array):
    """Batched predict: SceneState[B], action f32[B, A] -> (dp f32[B, O, 3], dq f32[B, O, 4])."""
    cfg = params.config
    return kind_of(cfg).predict(params.variables, cfg, state, jnp.asarray(action, jnp.float32))


# ----------------------------------------------------------------------------------------------
# helpers


def _cast_floats(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def apply_module(module, variables, cfg, *args, method=None, train=None, **kw):
    """module.apply in the compute dtype; returns (out, batch_stats updates or None).

    `train` is passed on only when given (modules without norm layers take none)."""
    v = variables if cfg.dtype == jnp.float32 else _cast_floats(variables, cfg.dtype)
    if train is not None:
        kw["train"] = train
    if train and cfg.norm == "batch" and "batch_stats" in variables:
        out, upd = module.apply(v, *args, method=method, mutable=["batch_stats"], **kw)
        return out, upd["batch_stats"]
    return module.apply(v, *args, method=method, **kw), None


def crop_scaled(vol, grid, center, size, scale, impl: str = "gather"):
    """geometry.crop with crop voxels `scale` times the scene voxel: f32[X,Y,Z,C], f32[3] -> f32[S,S,S,C].
    impl (`ModelConfig.crop_impl`, used where scale != 1): 'gather' samples the crop's points
    (`action.crop_points`) with `geometry.trilinear`; 'columns' the same lattice with
    `geometry.trilinear_lattice` (the same numbers up to summation order)."""
    if scale == 1.0:
        return geo.crop(vol, grid, center, (size,) * 3)
    if impl == "columns":
        k0 = -(size - 1) / 2.0 * scale                                   # crop voxel 0's offset, in scene voxels
        return geo.trilinear_lattice(vol, geo.world_to_voxel(grid, center.astype(jnp.float32)) + k0, scale,
                                     (size,) * 3)
    if impl != "gather":
        raise ValueError(f"crop_scaled: impl must be one of {CROP_IMPLS}, got {impl!r}")
    pts = action_lib.crop_points(center.astype(jnp.float32), size, grid.voxel_size, scale)
    return geo.trilinear(vol, geo.world_to_voxel(grid, pts))


def crop_objects(vol, grid, pos, size, scale, impl: str = "gather"):
    """vol f32[B, X, Y, Z, C], pos f32[B, O, 3] -> f32[B, O, S, S, S, C]; impl: `crop_scaled`'s."""
    f = lambda v, p: crop_scaled(v, grid, p, size, scale, impl)
    return jax.vmap(lambda v, ps: jax.vmap(lambda p: f(v, p))(ps))(vol, pos)


def to_float_rgb(rgb):
    """RGB u8 (0-255) or float -> f32 in [0, 1] (floats kept as given)."""
    rgb = jnp.asarray(rgb)
    if rgb.dtype == jnp.uint8:
        return rgb.astype(jnp.float32) / 255.0
    return rgb.astype(jnp.float32)


def occ_float(occ):
    """Occupancy u8 (fraction x 255, the dataset's encoding) or float/bool -> f32 in [0, 1]."""
    occ = jnp.asarray(occ)
    if occ.dtype == jnp.uint8:
        return occ.astype(jnp.float32) / 255.0
    return occ.astype(jnp.float32)


def param_count(variables) -> int:
    """The number of trainable parameters (the 'params' collection) of a kind's variables."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(variables.get("params", variables))))


def obs_radius(obs) -> Optional[Array]:
    """The observation's gt footprint radii f32[B, O] (`obj_radius`), or None."""
    r = obs.get("obj_radius")
    return None if r is None else jnp.asarray(r, jnp.float32)


def mask_invalid(dp, dq, valid):
    """Zero motion for invalid (padding) objects: dp f32[B, O, 3] -> 0, dq f32[B, O, 4] -> identity."""
    dp = jnp.where(valid[..., None], dp, 0.0)
    dq = jnp.where(valid[..., None], dq, jnp.array([1.0, 0.0, 0.0, 0.0], dq.dtype))
    return dp, dq
