"""Training library: `TrainState`, the one donated jitted train step, the eval step, device prefetch.

    state = create_train_state(model_cfg, train_cfg, seed)
    step = make_train_step(train_cfg)          # jitted, state donated (donate_argnums=0)
    state, metrics = step(state, batch)        # batch: the loader's numpy dict (ARCHITECTURE.md)
    evaluate = make_eval_step(train_cfg)       # jitted: the model's motion, its errors, zero motion's

Data parallel (docs/PARALLEL.md): pass one `mesh = parallel.make_mesh()` to `create_train_state`,
`make_train_step` and `device_prefetch`; the state is replicated, each batch split over 'data'.

Loss = w_motion * eq. 1 (its translation term L1 as in the paper, or L2 with `translation_loss`; its
rotation term the paper's, or that term's square root with `rotation_loss`) + w_detection * detector
losses + w_view * view prediction. The update is skipped (parameters and optimiser state kept) when
any loss part or the gradient is non-finite; `metrics['isfinite']` says so and the caller decides
(`nan_policy` 'stop' or 'skip').
"""
from __future__ import annotations

import collections
import dataclasses
import functools
from typing import Any, Iterable, Iterator, Mapping

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import losses as L
from .augment import AUGMENTS, random_symmetry
from . import model as model_lib
from . import parallel
from .model import ModelConfig, Params

Array = jax.Array

__all__ = ["TrainConfig", "TrainState", "make_optimizer", "create_train_state", "make_train_step",
           "make_eval_step", "device_prefetch", "needs_view", "model_batch", "MODEL_KEYS", "LOSS_PARTS"]

# Loss parts that enter the total (others, e.g. det_heatmap, are logged only).
LOSS_PARTS = ("motion", "detection", "view")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Static optimiser and loss settings of the train step (hashable: a static argument of its jit)."""
    learning_rate: float = 1e-3
    grad_clip: float = 0.0            # global-norm clip; 0 = off
    w_motion: float = 1.0
    w_detection: float = 0.1
    w_view: float = 0.1
    translation_loss: str = "l1"      # eq. 1's translation term: 'l1' (the paper) or 'l2' (losses.motion_terms)
    rotation_loss: str = "paper"      # eq. 1's rotation term: 'paper' (1 - <dq, dq*>^2) or 'sin' (its square
                                      # root, a slope that does not vanish at small errors; losses.motion_terms)
    augment: str = "none"             # 'quarter_turns': each batch turned by a random multiple of 90 degrees
                                      # about the grid's vertical centre line; 'dihedral': by one of the
                                      # square grid's 8 symmetries (the turns, and the turns of its mirror
                                      # image, images flipped); `augment.symmetry`; exact; not in the paper

    def __post_init__(self):
        if self.augment not in AUGMENTS:
            raise ValueError(f"TrainConfig.augment must be one of {AUGMENTS}, got {self.augment!r}")
        if self.translation_loss not in L.TRANSLATION_LOSSES:
            raise ValueError(f"TrainConfig.translation_loss must be 'l1' or 'l2', got {self.translation_loss!r}")
        if self.rotation_loss not in L.ROTATION_LOSSES:
            raise ValueError(f"TrainConfig.rotation_loss must be 'paper' or 'sin', got {self.rotation_loss!r}")
        if not 0.0 <= self.learning_rate <= 1.0:   # also false for NaN
            raise ValueError(f"TrainConfig.learning_rate = {self.learning_rate!r} is out of range [0, 1]")
        if not self.grad_clip >= 0.0:
            raise ValueError(f"TrainConfig.grad_clip = {self.grad_clip!r} must be >= 0 (0 = off)")


@struct.dataclass
class TrainState:
    step: Array          # i32[]
    params: Params       # variables + static model config
    opt_state: Any
    rng: Array           # u32[2] (raw PRNGKey, checkpoint-friendly)


def needs_view(model_cfg: ModelConfig, tcfg: TrainConfig) -> bool:
    """Whether the train step reads the loader's held-out view (`Dataset.batches(with_view=True)`): the
    kind has view prediction, the model config builds its decoder and the view loss has a weight."""
    return bool(model_cfg.view_prediction and tcfg.w_view > 0 and model_lib.kind_of(model_cfg).has_view_prediction)


def make_optimizer(tcfg: TrainConfig) -> optax.GradientTransformation:
    opt = optax.adam(tcfg.learning_rate)
    if tcfg.grad_clip and tcfg.grad_clip > 0:
        opt = optax.chain(optax.clip_by_global_norm(tcfg.grad_clip), opt)
    return opt


def create_train_state(model_cfg: ModelConfig, tcfg: TrainConfig, seed: int = 0,
                       mesh: jax.sharding.Mesh | None = None) -> TrainState:
    """Fresh state (one jitted init: parameters, optimiser state, rng); replicated over `mesh` if given
    (built on every device, so it also works across hosts)."""
    seed = jnp.asarray(seed, jnp.uint32)
    if mesh is None:
        return _create(model_cfg, tcfg, seed)
    return jax.jit(_create_impl, static_argnums=(0, 1), out_shardings=parallel.replicated(mesh))(
        model_cfg, tcfg, seed)


def _create_impl(model_cfg, tcfg, seed):
    rng = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    # init draws from the RngBitGenerator PRNG: XLA CPU compiles threefry over a whole network's
    # initialisers very slowly (minutes on a busy 2-core machine)
    params = Params(model_lib.kind_of(model_cfg).init(model_cfg, jax.random.key(seed, impl="unsafe_rbg")),
                    model_cfg)
    opt_state = make_optimizer(tcfg).init(params.variables["params"])
    return TrainState(jnp.zeros((), jnp.int32), params, opt_state, rng)


_create = jax.jit(_create_impl, static_argnums=(0, 1))


# The keys of a loader batch (envs.dataset's layout) the model and its losses read
MODEL_KEYS = ("rgb", "depth", "K", "T_wc", "obj_pos", "obj_quat", "obj_valid", "obj_box", "obj_occ",
              "action", "dp", "dq", "view_rgb", "view_K", "view_T_wc", "unroll_action", "unroll_dp",
              "unroll_dq", "unroll_pos", "unroll_quat", "unroll_valid")


def model_batch(batch: Mapping[str, Any]) -> dict:
    """The subset of a loader batch the model reads (drops bookkeeping keys such as traj, tip_path)."""
    return {k: batch[k] for k in MODEL_KEYS if k in batch}


def _weights(tcfg):
    return {"motion": tcfg.w_motion, "detection": tcfg.w_detection, "view": tcfg.w_view}


def _total(parts, tcfg):
    w = _weights(tcfg)
    return sum(w[k] * parts[k] for k in LOSS_PARTS if k in parts and w[k] != 0)


def tree_norm(tree) -> jax.Array:
    """The global L2 norm of a pytree of arrays (f32[]), as `optax.tree.norm`, computed over ONE vector of all
    leaves (cast to f32) so the compiled step has one reduction kernel for it, not one per leaf. Why: ours'
    paper_1obj step has one parameter array per layer and three such norms in its metrics, and per-leaf
    norms are hundreds of tiny kernels in a launch-bound step (`benchmarks/profile_step.py`; the figures are
    in docs/archive/BENCHMARKS-history.md)."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    flat = jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in leaves])
    return jnp.sqrt(jnp.sum(flat * flat))


def make_train_step(tcfg: TrainConfig, mesh: jax.sharding.Mesh | None = None):
    """-> jitted `step(state, batch, lr_scale=None) -> (state, metrics)`, the state donated.

    `lr_scale` (f32[], optional): the optimiser's update is multiplied by it, which for Adam is the
    learning rate times `lr_scale` (`experiments.train`'s `train.lr_decays` lowers it on a plateau). A
    traced scalar, so changing it compiles nothing; None (the default) is the step without it.

    With `mesh`: state and metrics replicated, batch split along its leading axis over 'data'
    (`device_prefetch(..., mesh=mesh)` puts it so); XLA all-reduces the gradients. The math is the
    1-device math on the global batch. Without: a plain jit on the default device.

    metrics: loss, every loss part, grad_norm, param_norm, update_norm, isfinite (f32 0/1) and
    finite_<part> flags so a NaN guard can name the offending part.
    """
    opt = make_optimizer(tcfg)

    def loss_fn(p, variables, cfg, batch, rng):
        params = Params({**variables, "params": p}, cfg)
        parts, out = model_lib.model_losses(params, batch, train=True, translation=tcfg.translation_loss,
                                            rotation=tcfg.rotation_loss)
        return _total(parts, tcfg), (parts, out["batch_stats"])

    def step(state: TrainState, batch, lr_scale=None):
        rng = jax.random.fold_in(state.rng, state.step)
        variables, cfg = state.params.variables, state.params.config
        if tcfg.augment != "none":
            batch = random_symmetry(batch, jax.random.fold_in(rng, 1), cfg.grid, tcfg.augment)
        (loss, (parts, new_bs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            variables["params"], variables, cfg, batch, rng)
        updates, opt_state = opt.update(grads, state.opt_state, variables["params"])
        if lr_scale is not None:
            updates = jax.tree.map(lambda u: u * jnp.asarray(lr_scale, u.dtype), updates)
        new_p = optax.apply_updates(variables["params"], updates)
        gnorm = tree_norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, old)
        new_vars = dict(variables, params=keep(new_p, variables["params"]))
        if new_bs is not None:
            new_vars["batch_stats"] = keep(new_bs, variables["batch_stats"])
        new_state = TrainState(state.step + 1, Params(new_vars, cfg), keep(opt_state, state.opt_state),
                               state.rng)
        metrics = {"loss": loss, "grad_norm": gnorm, "param_norm": tree_norm(variables["params"]),
                   "update_norm": tree_norm(updates), "isfinite": finite.astype(jnp.float32)}
        metrics.update({f"loss_{k}": v for k, v in parts.items()})
        metrics.update({f"finite_{k}": jnp.isfinite(v).astype(jnp.float32) for k, v in parts.items()})
        return new_state, metrics

    if mesh is None:
        return jax.jit(step, donate_argnums=0)
    rep = parallel.replicated(mesh)
    sharded = jax.jit(step, donate_argnums=0, in_shardings=(rep, parallel.data_sharding(mesh), rep),
                      out_shardings=(rep, rep))

    def step_on_mesh(state: TrainState, batch, lr_scale=None):   # jit's shardings name every argument
        return sharded(state, batch, lr_scale)

    step_on_mesh.lower = lambda state, batch, lr_scale=None: sharded.lower(state, batch, lr_scale)
    return step_on_mesh


def make_eval_step(tcfg: TrainConfig | None = None, detection: bool = False):
    """-> jitted `evaluate(params, batch) -> dict` of per-object arrays (numpy-friendly):

    dp f32[B, O, 3], dq f32[B, O, 4] (the model's motion), trans_mm f32[B, O], rot_deg f32[B, O] (its
    errors, in float32), zero_trans_mm, zero_rot_deg (zero motion: dp = 0, dq = identity), valid bool[B, O],
    and the loss parts (means over the batch). The reported errors (`experiments.train`,
    `experiments.evaluate`) are `metrics.single_step_errors` of dp and dq, in float64 on the host.
    Boxes follow `params.config.boxes` ('detected' crops at the nearest detection to each gt object).
    With `detection=True` also det_boxes, det_scores, det_valid, det_masks (instance voxel masks).
    """
    @jax.jit
    def evaluate(params: Params, batch):
        cfg = params.config
        kind = model_lib.kind_of(cfg)
        state, aux, _ = kind.perceive(params.variables, cfg, batch, False, None)
        dp, dq = kind.predict(params.variables, cfg, state, jnp.asarray(batch["action"], jnp.float32))
        valid = jnp.asarray(batch["obj_valid"], bool)
        ident = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0]), dq.shape)
        out = {
            "dp": dp, "dq": dq,
            "trans_mm": L.translation_error_mm(dp, batch["dp"], reduce=False),
            "rot_deg": L.rotation_error_deg(dq, batch["dq"], reduce=False),
            "zero_trans_mm": L.translation_error_mm(jnp.zeros_like(dp), batch["dp"], reduce=False),
            "zero_rot_deg": L.rotation_error_deg(ident, batch["dq"], reduce=False),
            "valid": valid,
            "loss_motion": L.motion_loss(dp, dq, batch["dp"], batch["dq"], valid,
                                         translation=tcfg.translation_loss if tcfg is not None else "l1",
                                         rotation=tcfg.rotation_loss if tcfg is not None else "paper"),
        }
        if tcfg is not None:
            for k, v in kind.aux_losses(cfg, aux, batch).items():
                out[f"loss_{k}"] = v
        if detection and "det" in aux:
            out.update(det_boxes=aux["det_boxes"], det_scores=aux["det_scores"], det_valid=aux["det_valid"],
                       det_masks=model_lib.instance_masks(aux["det"]["mask"], aux["det_boxes"],
                                                          aux["det_valid"], cfg.grid))
        return out

    return evaluate


def device_prefetch(batches: Iterable[Mapping[str, Any]], size: int = 2,
                    mesh: jax.sharding.Mesh | None = None) -> Iterator[dict]:
    """Keep `size` batches in flight on the device (jax.device_put is asynchronous) while the step runs.

    With `mesh`, each batch (this process's rows of the global batch) is split over 'data'
    (`parallel.shard_batch`); without, it goes whole to the default device.
    """
    q: collections.deque = collections.deque()
    it = iter(batches)
    put_fn = jax.device_put if mesh is None else functools.partial(parallel.shard_batch, mesh=mesh)

    def put():
        b = next(it, None)
        if b is not None:
            q.append(put_fn(model_batch(b)))

    for _ in range(size):
        put()
    while q:
        b = q.popleft()
        put()
        yield b
