"""Multi-step model unrolling with temporal skip connections (paper section 3, eqs. 2-4).

    out = rollout(params, state, actions)            # actions f32[T, 4]; one scene's SceneState
    out['pos'] f32[T, O, 3], out['quat'] f32[T, O, 4]   poses AFTER each push
    out['dp'] f32[T, O, 3], out['dq'] f32[T, O, 4]      the per-step predicted motions

Pure and jit-able (a `lax.scan` over T; for 3D feature kinds the first push is taken before the scan),
vmap-able over candidate action sequences:
`jax.vmap(rollout, in_axes=(None, None, 0))(params, state, actions f32[N, T, 4])`. Under that vmap the
first push's crops are the perceived ones, shared by all candidates, so the dynamics head's first conv
over them (`nets.Conv3D`'s split form: crop part + action part) runs once, not N times: 2.7x fewer
FLOPs for an H = 1 plan of ours, 13% fewer at H = 5 (`benchmarks/flops.py --plan`).
`rollout_batch` is the same over a leading batch of scenes.

3D feature kinds (`ModelKind.rollout_mode` 'features': 'ours', 'ours-depth'), per step t:
  1. predict (dp_t, dq_t) per object from its current crop C_t at p_t (the model's own `predict`);
  2. p_{t+1} = p_t + dp_t, q_{t+1} = dq_t q_t; the cumulative rotation relative to the first step
     Q_{t+1} = dq_t Q_t (`geometry.compose_motion`);
  3. skip=True (temporal skip connections): warp the INITIAL object features M_0^o and mask m^o by
     Q_{t+1} about the crop centre (3D spatial transformer, `rotate_crop`): W^o = R(M_0^o, Q),
     w^o = R(m^o, Q) (eq. 2); the scene is the sum of the masked, warped objects drawn at their
     new positions, M_{t+1} = sum_o DRAW(w^o W^o, p^o_{t+1}) (eq. 3, `compose_scene`), and object i's
     next input is C^i_{t+1} = w^i W^i + (1 - w^i) CROP(M_{t+1} without object i, p^i_{t+1}) (eq. 4);
     skip=False (the naive ablation): the same with the previous step's crop C_t, mask m_t and the
     last step's rotation dq_t instead of M_0, m^o and Q_{t+1}, so interpolation blur and context
     errors accumulate step after step.
  Eqs. 3 and 4 are fused: CROP(DRAW(x, p_j), p_i) is evaluated as one trilinear sample of x at
  crop coordinates shifted by (p_i - p_j) / crop voxel (`_shifted`), which is what DRAW then CROP
  compute, minus the clipping at the scene grid's border and one interpolation, and it holds for
  `crop_scale != 1` where DRAW into the scene grid (crop voxel = scene voxel) does not.
  Invalid (padding) objects neither move nor contribute features.
  With `ModelConfig.rollout_background` (not in the paper) the static scene is filled in wherever
  no object is (`background_crops`: the perceived memory with the objects' initial voxels cut out,
  cropped at p_{t+1}), so the head sees the table around the object as it did when perceiving.
Pose kinds (mode 'poses': 'xyz', '2d-multiview'): the predicted poses are fed back as the next
state's poses (for '2d-multiview' that re-projects the patches at the predicted position from the
initial images, see gphys_jax.kinds.multiview); `skip` is ignored.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import geometry as geo
from .kinds import core as M

Array = jax.Array

__all__ = ["rollout", "rollout_batch", "teacher_forced", "rotate_crop", "next_crops", "background_crops", "compose_scene"]


def _crop_voxel(state: M.SceneState) -> Array:
    return jnp.asarray(state.grid.voxel_size, jnp.float32) * state.crop_scale


rotate_crop = geo.rotate_crop   # R(vol, q) of eqs. 2-4; lives in geometry so the model can use it too


def _shifted(vol: Array, shift: Array) -> Array:
    """vol sampled at crop coords k + shift (voxels): f32[S, S, S, C], f32[3] -> f32[S, S, S, C]."""
    S = vol.shape[:3]
    axes = [jnp.arange(n, dtype=jnp.float32) for n in S]
    k = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1)
    return geo.trilinear(vol, k + shift)


def _shifted_window(vol: Array, shift: Array) -> Array:
    """`_shifted` without a per-voxel gather: a translation's trilinear corner weights are the same at every
    voxel, so the result is one whole-voxel window of the zero-padded vol (a dynamic slice of (S + 1)^3 voxels
    at floor(shift)) blended along each axis with the fraction of the shift. f32[S, S, S, C], f32[3] ->
    f32[S, S, S, C]; the same numbers as `_shifted` up to rounding (zero padding outside, zero for a
    non-finite shift), weighed in f32 at least."""
    S = vol.shape[:3]
    n = jnp.asarray(S, jnp.float32)
    cdt = jnp.promote_types(vol.dtype, jnp.float32)
    shift = jnp.asarray(shift, jnp.float32)
    shift = jnp.where(jnp.all(jnp.isfinite(shift)), shift, -(n + 1.0))   # non-finite: a window of padding
    shift = jnp.clip(shift, -(n + 1.0), n)            # beyond that every corner is padding already
    f = jnp.floor(shift)
    t = (shift - f).astype(cdt)
    pad = jnp.pad(vol, [(m + 1, m + 1) for m in S] + [(0, 0)])
    start = f.astype(jnp.int32) + jnp.asarray(S, jnp.int32) + 1
    win = jax.lax.dynamic_slice(pad, (start[0], start[1], start[2], 0), tuple(m + 1 for m in S) + (vol.shape[3],))
    win = win.astype(cdt)
    for a in range(3):                                # lerp along x, then y, then z
        lo = jax.lax.slice_in_dim(win, 0, S[a], axis=a)
        hi = jax.lax.slice_in_dim(win, 1, S[a] + 1, axis=a)
        win = lo + t[a] * (hi - lo)
    return win.astype(vol.dtype)


def _shift_fn(shift: str):
    """How a crop is sampled at a translation (`ModelConfig.rollout_shift_impl`): 'gather' (`_shifted`:
    trilinear, one gather per voxel and corner) or 'window' (`_shifted_window`: one dynamic window and three
    lerps, no per-voxel indices), the same numbers."""
    if shift not in M.ROLLOUT_SHIFT_IMPLS:
        raise ValueError(f"shift impl must be one of {M.ROLLOUT_SHIFT_IMPLS}, got {shift!r}")
    return _shifted_window if shift == "window" else _shifted


def _others(O: int) -> np.ndarray:
    """The static pairs i != j: int32[O, O - 1], row i lists every object but i."""
    return np.array([[j for j in range(O) if j != i] for i in range(O)], np.int32)


def _cross_shifted(vol: Array, pos_at: Array, pos_from: Array, voxel: Array,
                   pairs: np.ndarray | None = None, shift_impl: str = "gather") -> Array:
    """CROP at each pos_at[i] of DRAW(vol[j], pos_from[j]), as one trilinear sample per pair (eqs. 3-4
    fused): vol f32[O, S, S, S, C], pos_at f32[I, 3], pos_from f32[O, 3] -> f32[I, O, S, S, S, C].
    pairs int32[I, K] (static, e.g. `_others`): only the pairs (i, pairs[i, k]) -> f32[I, K, S, S, S, C].
    shift_impl: `_shift_fn`'s."""
    f = _shift_fn(shift_impl)
    if pairs is None:                                                    # every pair: vol is shared
        shift = (pos_at[:, None, :] - pos_from[None, :, :]) / voxel      # [i, j, 3] in crop voxels
        return jax.vmap(lambda sh: jax.vmap(f)(vol, sh))(shift)
    shift = (pos_at[:, None, :] - pos_from[pairs]) / voxel               # [i, k, 3]
    return jax.vmap(jax.vmap(f))(vol[pairs], shift)


def next_crops(base: Array, masks: Array, rot: Array, pos: Array, valid: Array, voxel: Array,
               background: Array | None = None, shift_impl: str = "gather"):
    """Eqs. 2-4 for one scene: warped objects composed and re-cropped at their positions.

    base f32[O, S, S, S, F] (M_0^o, or the last crops for skip=False), masks f32[O, S, S, S] (m^o),
    rot f32[O, 4] (rotation applied to base: cumulative Q, or the last dq), pos f32[O, 3] (p_{t+1}),
    valid bool[O], voxel f32[3] -> (crops f32[O, S, S, S, F], warped masks f32[O, S, S, S]).
    background f32[O, S, S, S, F] | None: the static scene (`background_crops`) at each p_{t+1},
    filled in where no object is (not in the paper, `ModelConfig.rollout_background`); None: eq. 4
    as the paper writes it, zero wherever no object is. shift_impl: how the neighbours are sampled at
    their offsets (`ModelConfig.rollout_shift_impl`: 'gather' or 'window', the same numbers).
    """
    vm = valid.astype(base.dtype)
    warp = jax.vmap(lambda v, q: rotate_crop(v, q, voxel))
    W = warp(base, rot)                                                  # R(M_0^o, Q)
    w = warp(masks[..., None], rot)[..., 0] * vm[:, None, None, None]   # eq. 2
    own = w[..., None] * W                                               # m ⊙ R(M_0^o)
    O = base.shape[0]
    # crop at p_i of DRAW(own_j, p_j): own_j sampled at k + (p_i - p_j) / voxel (eqs. 3-4 fused);
    # the mask rides along as one more channel (where the other objects are, for the background)
    both = jnp.concatenate([own, w[..., None]], -1) if background is not None else own
    F = base.shape[-1]
    if O == 1:                                                           # no neighbour
        ctx = jnp.zeros_like(both[0:1])
    else:   # the O (O - 1) pairs i != j only: the diagonal's samples were multiplied by zero
        nb = _others(O)                                                  # [O, O-1], static
        others = _cross_shifted(both, pos, pos, voxel, nb, shift_impl)   # [i, k, S, S, S, F(+1)]
        ctx = jnp.einsum("ik,ik...->i...", vm[nb], others)
    crops = own + (1.0 - w[..., None]) * ctx[..., :F]                     # eq. 4
    if background is not None:                                           # where no object is now
        free = jnp.clip(1.0 - w - ctx[..., F], 0.0, 1.0)
        crops = crops + free[..., None] * background
    return crops, w


def background_crops(memory: Array, masks0: Array, pos0: Array, pos: Array, valid: Array,
                     grid: geo.GridSpec, crop_scale: float, shift_impl: str = "gather",
                     crop_impl: str = "gather") -> Array:
    """The scene without its objects, cropped at new object positions (one scene).

    memory f32[X, Y, Z, F] (M), masks0 f32[O, S, S, S] (m^o at the perceived positions), pos0
    f32[O, 3] (those positions), pos f32[O, 3] (where to crop), valid bool[O] ->
    f32[O, S, S, S, F]: CROP(M, p_i) ⊙ (1 - sum_j DRAW(m^j, p0_j)), i.e. the table and everything
    that does not move, with a hole where the objects were. Eq. 3 composes the next scene from the
    objects alone, so without it the crops a rollout feeds the head after the first push are zero
    away from the objects while the perceived ones are not (`ModelConfig.rollout_background`).
    shift_impl: as `next_crops`'; crop_impl: how CROP(M, p_i) samples M (`ModelConfig.crop_impl`).
    """
    S = masks0.shape[1]
    voxel = jnp.asarray(grid.voxel_size, jnp.float32) * crop_scale
    raw = jax.vmap(lambda p: M.crop_scaled(memory, grid, p, S, crop_scale, crop_impl))(pos)  # [O, S, S, S, F]
    m0 = _cross_shifted(masks0[..., None], pos, pos0, voxel, None, shift_impl)[..., 0]         # [i, j, S, S, S]
    hole = jnp.einsum("j,ij...->i...", valid.astype(m0.dtype), m0)
    return raw * jnp.clip(1.0 - hole, 0.0, 1.0)[..., None].astype(raw.dtype)


def compose_scene(crops0: Array, masks0: Array, rot: Array, pos: Array, valid: Array, grid: geo.GridSpec) -> Array:
    """Eq. 3 literally: M = sum_o DRAW(R(m^o, Q^o) ⊙ R(M_0^o, Q^o), p^o) on the scene grid (crop voxel =
    scene voxel, i.e. crop_scale 1). f32[O, S, S, S, F], f32[O, S, S, S], f32[O, 4], f32[O, 3], bool[O]
    -> f32[X, Y, Z, F]. For visualisation and tests; `rollout` uses the fused form in `next_crops`."""
    voxel = jnp.asarray(grid.voxel_size, jnp.float32)
    warp = jax.vmap(lambda v, q: rotate_crop(v, q, voxel))
    W = warp(crops0, rot)
    w = warp(masks0[..., None], rot)
    return geo.draw_objects(W, grid, pos, w, valid)


def _identity_like(q):
    return jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0, 0.0], q.dtype), q.shape)


def _backgrounds(params: M.Params, state: M.SceneState, pos: Array):
    """`background_crops` for a batch of scenes at positions pos f32[B, O, 3] -> f32[B, O, S, S, S, F],
    or None where the model config does not ask for it (`rollout_background`)."""
    if not params.config.rollout_background:
        return None
    f = functools.partial(background_crops, grid=state.grid, crop_scale=state.crop_scale,
                          shift_impl=params.config.rollout_shift_impl, crop_impl=params.config.crop_impl)
    return jax.vmap(f)(state.memory, state.masks, state.pos, pos, state.valid).astype(state.crops.dtype)


def rollout_batch(params: M.Params, state: M.SceneState, actions: Array, skip: bool = True) -> dict:
    """`rollout` over a leading batch: SceneState[B], actions f32[B, T, 4] -> dict of f32[B, T, O, ...]."""
    cfg = params.config
    mode = M.kind_of(cfg).rollout_mode
    actions = jnp.asarray(actions, jnp.float32)
    if actions.ndim != 3 or actions.shape[-1] != 4:
        raise ValueError(f"rollout_batch: actions must be f32[B, T, 4], got shape {actions.shape}")
    valid = state.valid
    if mode == "poses":
        def step(carry, a):
            pos, quat = carry
            dp, dq = M.predict_batch(params, state.replace(pos=pos, quat=quat), a)
            pos, quat = geo.compose_motion(pos, quat, dp, dq)
            return (pos, quat), (pos, quat, dp, dq)

        _, (P, Q, DP, DQ) = jax.lax.scan(step, (state.pos, state.quat), jnp.swapaxes(actions, 0, 1))
    else:
        voxel = _crop_voxel(state)
        nxt = jax.vmap(functools.partial(next_crops, voxel=voxel, shift_impl=cfg.rollout_shift_impl))
        if cfg.rollout_compose_dtype == "compute" and jnp.dtype(cfg.dtype) != state.crops.dtype:
            state = state.replace(crops=state.crops.astype(cfg.dtype), masks=state.masks.astype(cfg.dtype),
                                  memory=state.memory.astype(cfg.dtype))

        def step(carry, a, crop_next=True):
            pos, quat, cum, crops, masks = carry
            dp, dq = M.predict_batch(params, state.replace(pos=pos, quat=quat, crops=crops, masks=masks), a)
            pos, quat = geo.compose_motion(pos, quat, dp, dq)
            cum = geo.quat_mul(dq, cum)                                  # rotation since t = 0
            if crop_next:                                                # not after the last push
                bg = _backgrounds(params, state, pos)
                if skip:
                    crops, masks = nxt(state.crops, state.masks, cum, pos, valid, background=bg)
                else:
                    crops, masks = nxt(crops, masks, dq, pos, valid, background=bg)
            return (pos, quat, cum, crops, masks), (pos, quat, dp, dq)

        init = (state.pos, state.quat, _identity_like(state.quat), state.crops, state.masks)
        # the first push outside the scan: its crops are the perceived ones, not yet per-candidate, so
        # under a vmap over candidate actions (MPC) the head's crop half of its first conv runs once.
        # The last push outside it too: nothing reads the crops after it, so they are not composed
        # (with one push, MPC's default horizon, there is no scan and no composition at all)
        T = actions.shape[1]
        carry, first = step(init, actions[:, 0], crop_next=T > 1)
        outs = [jax.tree_util.tree_map(lambda x: x[None], first)]
        if T > 2:
            carry, rest = jax.lax.scan(step, carry, jnp.swapaxes(actions[:, 1:T - 1], 0, 1))
            outs.append(rest)
        if T > 1:
            _, last = step(carry, actions[:, T - 1], crop_next=False)
            outs.append(jax.tree_util.tree_map(lambda x: x[None], last))
        P, Q, DP, DQ = (jnp.concatenate(parts, 0) for parts in zip(*outs))
    sw = lambda x: jnp.swapaxes(x, 0, 1)
    return {"pos": sw(P), "quat": sw(Q), "dp": sw(DP), "dq": sw(DQ)}


def teacher_forced(params: M.Params, state: M.SceneState, actions: Array, pos: Array, quat: Array):
    """The model's motion for pushes after the perceived one, each from the TRUE poses before it.

    state: SceneState[B] perceived at time t; actions f32[B, K, 4] (pushes t+1 .. t+K); pos
    f32[B, K, O, 3], quat f32[B, K, O, 4]: the true poses before each of those pushes. Returns
    (dp f32[B, K, O, 3], dq f32[B, K, O, 4]).

    What `rollout` with skip connections feeds the head at step k, with the true cumulative motion
    in place of the predicted one: 3D feature kinds warp the initial crops and masks by the true
    rotation since t, Q = q_{t+k} q_t^-1, and compose them at the true positions (eqs. 2-4,
    `next_crops`); pose kinds get the true poses. Training on it (`train.unroll`) gives the dynamics
    head K more examples per scene-encoder pass, and examples of the warped features a rollout sees.
    """
    cfg = params.config
    actions = jnp.asarray(actions, jnp.float32)
    pos, quat = jnp.asarray(pos, jnp.float32), jnp.asarray(quat, jnp.float32)
    valid = state.valid
    features = M.kind_of(cfg).rollout_mode == "features"
    nxt = jax.vmap(functools.partial(next_crops, voxel=_crop_voxel(state), shift_impl=cfg.rollout_shift_impl))

    def one(a, p, q):                                                    # f32[B, 4], [B, O, 3], [B, O, 4]
        st = state.replace(pos=p, quat=q)
        if features:
            cum = geo.quat_mul(q, geo.quat_conj(state.quat))
            cum = jnp.where(valid[..., None], cum, _identity_like(cum))
            crops, masks = nxt(state.crops, state.masks, cum, p, valid, background=_backgrounds(params, state, p))
            st = st.replace(crops=crops, masks=masks)
        return M.predict_batch(params, st, a)

    dp, dq = jax.vmap(one, in_axes=(1, 1, 1), out_axes=1)(actions, pos, quat)
    return dp, dq


def rollout(params: M.Params, state: M.SceneState, actions: Array, skip: bool = True) -> dict:
    """Unroll the model over an action sequence from one scene's perceived state.

    params: `gphys_jax.model.Params`; state: `SceneState` of one scene (no batch axis, from
    `gphys_jax.perceive`); actions f32[T, 4] (x0, y0, x1, y1 per push); skip: temporal skip
    connections (default) or the naive re-crop ablation (3D kinds only).
    Returns dict(pos f32[T, O, 3], quat f32[T, O, 4], dp f32[T, O, 3], dq f32[T, O, 4]): the poses
    after each push and the motions predicted for it.
    """
    st = jax.tree.map(lambda x: x[None], state)
    out = rollout_batch(params, st, jnp.asarray(actions)[None], skip)
    return jax.tree.map(lambda x: x[0], out)
