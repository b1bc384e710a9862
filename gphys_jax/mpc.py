"""Sampling-based receding-horizon control (paper section 3, "Model-based control"; Table 4).

The planner is a pure function of (rollout_fn, params, state, goal, key, cfg) -> (action, info), one
`jax.jit` with `rollout_fn` and `cfg` static (hydrax style: sample, vmap rollouts, score, refit):

    action, info = plan(rollout_fn, params, state, goal, key, PlannerConfig(method='cem'))

* `rollout_fn(params, state, actions f32[H, 4]) -> dict(pos f32[H, O, 3], quat f32[H, O, 4], ...)`:
  any differentiable-or-not pure JAX model. `gphys_jax.model`'s rollout, `rollout_from_predict`
  (chains a one-step `predict(params, state, action) -> (dp, dq)`), `analytic_rollout` (below) and
  `mjx_rollout` (MJX physics from the true state: the simulator-in-the-loop upper bound) all fit.
* `state`: any pytree whose object poses are fields named `obj_pos`/`obj_quat`/`obj_valid` or
  `pos`/`quat`/`valid` (`gphys_jax.model.SceneState`), as attributes or dict keys; optionally
  `obj_radius f32[O]` (footprint radii; else computed from `masks` with `footprint_radius`, else
  `cfg.default_radius`).
* Actions are `envs.push`'s `(x0, y0, x1, y1)`: a straight tip path at a fixed height.

Methods: 'random' (the paper's: N sampled sequences, keep the best), 'cem' (refit a Gaussian over the
flattened sequence to the elites, `lax.scan` over iterations, elites carried so it never gets worse
than its first population), 'grad' (the top-k of the random population refined by Adam on the cost
through the differentiable rollout; the best of before/after is kept). Refined first pushes that
leave the sampler's support (`in_support`: a push that grazes or misses its object) are charged
`infeasible_cost`, so neither method can exploit a learned model where it has never been trained.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax

from . import geometry as geo

Array = jax.Array

__all__ = ["PlannerConfig", "plan", "sample_candidates", "score", "goal_distance", "is_success",
           "footprint_radius", "analytic_rollout", "analytic_params", "rollout_from_predict", "mjx_rollout",
           "state_fields", "feasible", "in_support", "resolve_rollout_chunk", "CPU_ROLLOUT_CHUNK"]

# On a CPU one vmap over all candidates of a learned model holds every candidate's crop activations at
# once (gigabytes at the paper's 1,024); chunks of this many keep the same plans in a fraction of the
# memory, and ran faster there too. A GPU takes them all at once.
CPU_ROLLOUT_CHUNK = 128


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static planner settings (hashable; a static argument of the jitted `plan`). Lengths in metres."""
    num_candidates: int = 1024          # N sampled action sequences
    horizon: int = 1                    # H pushes per sequence (the paper: 1)
    method: str = "random"              # 'random' | 'cem' | 'grad'
    cem_iters: int = 3
    cem_elites: int = 64
    cem_min_std: float = 0.005
    grad_topk: int = 16
    grad_steps: int = 10
    grad_lr: float = 0.005
    travel_range: tuple = (0.02, 0.15)  # push length past the ring (roughly: past first contact)
    ring_margin: float = 0.025          # start this far outside the footprint circle (effector + gap)
    lateral_fraction: float = 0.5       # lateral start offset within this fraction of the radius
    goal_dir_prob: float = 0.8          # fraction of pushes aimed along goal - object (rest: uniform)
    goal_dir_std: float = 0.35          # rad, spread around the goal direction
    target_power: float = 2.0           # P(object) ~ (distance to goal + 1 cm) ** power
    default_radius: float = 0.04        # footprint radius when the state has none
    mask_thresh: float = 0.7            # occupancy above which a mask voxel is the object (radii from masks;
                                        # 0.5 overestimated quickstart radii by ~2.7 cm, docs/RESULTS.md)
    reach_center: tuple = (-0.45, 0.0)  # arm base xy (envs.arm.ARM_BASE_POS)
    reach_radius: tuple = (0.17, 0.69)  # tip reachable within this xy annulus at push height
    bounds: float = 0.33                # |x|, |y| of every tip point
    infeasible_cost: float = 1.0        # added to the cost of unreachable / colliding / unsupported pushes
    support: bool = True                # refined first pushes must stay where the sampler puts pushes
    support_slack: float = 0.01         # m of slack on the sampler's lateral / start / travel ranges
    rollout_chunk: int = -1             # >0: lax.map the rollouts in chunks of this many (memory); 0: all in
                                        # one vmap; -1: auto (`resolve_rollout_chunk`)
    step_cost: str = "final"            # 'final': the goal distance after the last push (the paper);
                                        # 'every': its mean over the H pushes (rewards progress early)

    def __post_init__(self):
        if self.method not in ("random", "cem", "grad"):
            raise ValueError(f"PlannerConfig.method must be 'random', 'cem' or 'grad', got {self.method!r}")
        if self.step_cost not in ("final", "every"):
            raise ValueError(f"PlannerConfig.step_cost must be 'final' or 'every', got {self.step_cost!r}")
        if not 0.0 < self.mask_thresh < 1.0:
            raise ValueError(f"PlannerConfig.mask_thresh must be in (0, 1), got {self.mask_thresh}")
        if self.num_candidates < 1 or self.horizon < 1:
            raise ValueError("PlannerConfig: num_candidates and horizon must be >= 1")
        if self.rollout_chunk < -1:
            raise ValueError(f"PlannerConfig.rollout_chunk must be -1 (auto), 0 (all at once) or > 0, "
                             f"got {self.rollout_chunk}")
        if self.method == "cem" and not 1 <= self.cem_elites <= self.num_candidates:
            raise ValueError(f"PlannerConfig.cem_elites must be in [1, num_candidates], got {self.cem_elites}")
        object.__setattr__(self, "travel_range", tuple(float(x) for x in self.travel_range))
        object.__setattr__(self, "reach_center", tuple(float(x) for x in self.reach_center))
        object.__setattr__(self, "reach_radius", tuple(float(x) for x in self.reach_radius))


def resolve_rollout_chunk(value: int, backend: str | None = None) -> int:
    """`PlannerConfig.rollout_chunk` resolved: -1 (auto) -> CPU_ROLLOUT_CHUNK on a CPU backend, else 0
    (all candidates in one vmap); any other value as given."""
    if int(value) != -1:
        return int(value)
    return CPU_ROLLOUT_CHUNK if (backend or jax.default_backend()) == "cpu" else 0


# ----------------------------------------------------------------------------------------------
# state access


def _field(state, names, default=None):
    for n in names:
        if isinstance(state, dict):
            if n in state:
                return state[n]
        elif hasattr(state, n):
            return getattr(state, n)
    return default


def state_fields(state, cfg: PlannerConfig | None = None):
    """(obj_pos f32[O, 3], obj_quat f32[O, 4], obj_valid bool[O], obj_radius f32[O]) of a state."""
    cfg = cfg or PlannerConfig()
    pos = jnp.asarray(_field(state, ("obj_pos", "pos")), jnp.float32)
    O = pos.shape[0]
    quat = _field(state, ("obj_quat", "quat"))
    quat = jnp.tile(geo.quat_identity(), (O, 1)) if quat is None else jnp.asarray(quat, jnp.float32)
    valid = _field(state, ("obj_valid", "valid"))
    valid = jnp.ones((O,), bool) if valid is None else jnp.asarray(valid, bool)
    radius = _field(state, ("obj_radius", "radius"))
    if radius is None and _field(state, ("masks",)) is not None and hasattr(state, "grid"):
        vs = float(max(state.grid.voxel_size)) * float(getattr(state, "crop_scale", 1.0))
        off = pos[None, :, :2] - pos[:, None, :2]                               # [O, O, 2]: j's offset from i
        ov = valid[None, :] & ~jnp.eye(O, dtype=bool)
        radius = jax.vmap(lambda m, o, v: footprint_radius(m, vs, cfg.mask_thresh, others=o, others_valid=v))(
            state.masks, off, ov)
        radius = jnp.where(radius > 0, radius, cfg.default_radius)
    if radius is None:
        radius = jnp.full((O,), cfg.default_radius, jnp.float32)
    return pos, quat, valid, jnp.asarray(radius, jnp.float32)


def footprint_radius(mask: Array, voxel_size: float, thresh: float = 0.5, others: Array | None = None,
                     others_valid: Array | None = None) -> Array:
    """Radius (m) of the xy circle around the crop centre that holds an object mask's footprint.

    mask f32[X, Y, Z] (or f32[X, Y]) centred on the object (`SceneState.masks`), voxel_size: m per
    voxel. The footprint is the mask's max over z, thresholded; only its 8-connected component that
    holds the occupied voxel nearest the crop centre counts, so a neighbour seen in the crop (the
    2-object crops contain it) or a stray voxel does not inflate the radius. The radius reaches the
    far edge of that component's farthest voxel (circumscribed, so pushes started outside it do not
    start inside the object). `others` f32[K, 2] (with `others_valid` bool[K]): xy offsets (m) of the
    other objects' centres from this crop's centre; voxels nearer one of them than this centre are
    theirs (a Voronoi split: two masks that bleed into each other do not merge). Returns f32[]; 0
    for an empty mask.
    """
    m = jnp.asarray(mask, jnp.float32)
    fp = (m.max(-1) if m.ndim == 3 else m) > thresh
    X, Y = fp.shape
    ix = (jnp.arange(X) - (X - 1) / 2.0)[:, None]
    iy = (jnp.arange(Y) - (Y - 1) / 2.0)[None, :]
    d = jnp.sqrt(ix ** 2 + iy ** 2)
    if others is not None:
        o = jnp.asarray(others, jnp.float32) / voxel_size                       # [K, 2] in voxels
        ov = jnp.ones(o.shape[:1], bool) if others_valid is None else jnp.asarray(others_valid, bool)
        d_o = jnp.sqrt((ix[None] - o[:, 0, None, None]) ** 2 + (iy[None] - o[:, 1, None, None]) ** 2)
        fp &= ~jnp.any(ov[:, None, None] & (d_o < d[None]), axis=0)
    dmin = jnp.min(jnp.where(fp, d, jnp.inf))
    seed = fp & (d <= dmin + 1e-6)

    def grow(_, comp):      # one 3x3 dilation, kept inside the footprint
        nb = jax.lax.reduce_window(comp.astype(jnp.float32), 0.0, jax.lax.max, (3, 3), (1, 1), "SAME")
        return fp & (nb > 0)

    comp = jax.lax.fori_loop(0, X + Y, grow, seed)
    return jnp.max(jnp.where(comp, (d + 0.5) * voxel_size, 0.0))


# ----------------------------------------------------------------------------------------------
# candidates


def sample_candidates(key: Array, obj_pos: Array, obj_valid: Array, obj_radius: Array, goal: Array,
                      N: int, H: int, cfg: PlannerConfig) -> Array:
    """N push sequences placed around the objects -> f32[N, H, 4].

    obj_pos f32[O, 3], obj_valid bool[O], obj_radius f32[O], goal f32[O, 2 or 3].
    Per push: an object (P ~ (distance to goal + 1 cm)^target_power over valid objects, so the one
    farthest from its goal is pushed most often), a direction (with prob goal_dir_prob along
    goal - object + N(0, goal_dir_std), else uniform: a goal behind the object gets pushes started on
    the far side), a start on the ring radius + ring_margin upstream of the centre (lateral offset
    within lateral_fraction of the radius) and a length ring_margin + U(travel_range). Within a
    sequence the pushed object's expected position advances by the travel, so later pushes follow it.
    """
    xy0 = obj_pos[:, :2]
    g = goal[:, :2]
    lo, hi = cfg.travel_range

    def one(k):
        def step(xy, k):
            ko, kd, kp, kn, ks, kt = jax.random.split(k, 6)
            d = jnp.linalg.norm(g - xy, axis=-1)
            logits = jnp.where(obj_valid, cfg.target_power * jnp.log(d + 0.01), -jnp.inf)
            o = jax.random.categorical(ko, logits)
            to_goal = g[o] - xy[o]
            toward = jnp.arctan2(to_goal[1], to_goal[0]) + cfg.goal_dir_std * jax.random.normal(kn)
            ang = jnp.where(jax.random.uniform(kd) < cfg.goal_dir_prob, toward,
                            jax.random.uniform(kp, minval=-math.pi, maxval=math.pi))
            u = jnp.stack([jnp.cos(ang), jnp.sin(ang)])
            n = jnp.stack([-u[1], u[0]])
            r = obj_radius[o]
            s = jax.random.uniform(ks, minval=-1.0, maxval=1.0) * cfg.lateral_fraction * r
            start = xy[o] - u * (r + cfg.ring_margin) + n * s
            travel = jax.random.uniform(kt, minval=lo, maxval=hi)
            end = start + u * (cfg.ring_margin + travel)
            return xy.at[o].add(u * travel), jnp.concatenate([start, end])

        _, acts = jax.lax.scan(step, xy0, jax.random.split(k, H))
        return acts

    return jax.vmap(one)(jax.random.split(key, N)).astype(jnp.float32)


def feasible(actions: Array, obj_pos: Array, obj_valid: Array, obj_radius: Array, cfg: PlannerConfig) -> Array:
    """bool[]: every tip point of actions f32[H, 4] within bounds and the arm's reach annulus, and the
    first start outside every object's footprint circle + effector (the tip is teleported there)."""
    pts = actions.reshape(-1, 2)
    rc = jnp.asarray(cfg.reach_center, jnp.float32)
    dr = jnp.linalg.norm(pts - rc, axis=-1)
    ok = jnp.all((dr >= cfg.reach_radius[0]) & (dr <= cfg.reach_radius[1]))
    ok &= jnp.all(jnp.abs(pts) <= cfg.bounds)
    gap = jnp.linalg.norm(actions[0, :2] - obj_pos[:, :2], axis=-1) - obj_radius - 0.5 * cfg.ring_margin
    return ok & jnp.all(jnp.where(obj_valid, gap > 0, True))


def in_support(action: Array, obj_pos: Array, obj_valid: Array, obj_radius: Array, cfg: PlannerConfig) -> Array:
    """bool[]: push action f32[4] is one `sample_candidates` could have drawn (up to support_slack m).

    True when some valid object (obj_pos f32[O, 3], obj_radius f32[O]) has the push start upstream of
    its centre on the ring (along-distance in [r + ring_margin / 2, r + ring_margin + slack]), within
    lateral_fraction * r + slack of the push line, and a travel past the ring in travel_range +- slack.
    CEM and gradient refinement leave the sampler's distribution; a learned model is only trained on
    pushes that hit their object, and readily predicts motion for a push that grazes or misses it
    (measured: xyz, 1 object, CEM without this check 6/20 successes vs 16/20 for random shooting, its
    chosen pushes moving nothing). The planner adds infeasible_cost to unsupported first pushes.
    """
    p, e = action[:2], action[2:4]
    L = jnp.sqrt(jnp.sum((e - p) ** 2) + 1e-12)
    u = (e - p) / L
    n = jnp.stack([-u[1], u[0]])
    w = obj_pos[:, :2] - p
    along, lat = w @ u, jnp.abs(w @ n)
    r, m, sl = obj_radius, cfg.ring_margin, cfg.support_slack
    lo, hi = cfg.travel_range
    travel = L - (along - r)
    ok = ((lat <= cfg.lateral_fraction * r + sl) & (along >= r + 0.5 * m) & (along <= r + m + sl)
          & (travel >= lo - sl) & (travel <= hi + sl))
    return jnp.any(ok & obj_valid)


# ----------------------------------------------------------------------------------------------
# cost


def goal_distance(final_pos: Array, goal: Array, valid: Array) -> Array:
    """Mean over valid objects of the xy distance to the goal (m): final_pos f32[..., O, 3],
    goal f32[O, 2 or 3], valid bool[O] -> f32[...] (the paper's success criterion averages this)."""
    d = jnp.linalg.norm(final_pos[..., :2] - goal[..., :2], axis=-1)
    w = valid.astype(jnp.float32)
    return jnp.sum(d * w, -1) / jnp.maximum(jnp.sum(w), 1.0)


def is_success(final_pos, goal, valid, thresh: float = 0.05):
    """bool: objects within `thresh` (5 cm, section 4.3) of their goals on average."""
    return goal_distance(final_pos, goal, valid) <= thresh


def score(rollout_fn: Callable, params, state, actions: Array, goal: Array, cfg: PlannerConfig, fields=None):
    """Roll out actions f32[N, H, 4] (one vmapped call) -> (cost f32[N], final pos f32[N, O, 3]).

    cost: `goal_distance` after the last push (`cfg.step_cost` 'final'), or its mean over the H pushes
    ('every'), plus `cfg.infeasible_cost` for infeasible sequences.
    fields: `state_fields(state, cfg)` if the caller already has them (the planner scores one state
    many times; the radii from masks cost a connected-component pass per object).
    """
    pos0, _, valid, radius = state_fields(state, cfg) if fields is None else fields
    one = lambda a: rollout_fn(params, state, a)["pos"]                                  # [H, O, 3]
    chunk = resolve_rollout_chunk(cfg.rollout_chunk)
    if chunk and actions.shape[0] > chunk:
        pos = jax.lax.map(one, actions, batch_size=chunk)
    else:
        pos = jax.vmap(one)(actions)
    ok = jax.vmap(lambda a: feasible(a, pos0, valid, radius, cfg))(actions)
    if cfg.support:
        ok &= jax.vmap(lambda a: in_support(a[0], pos0, valid, radius, cfg))(actions)
    dist = goal_distance(pos, goal, valid)                                               # [N, H]
    dist = dist.mean(-1) if cfg.step_cost == "every" else dist[:, -1]
    return dist + jnp.where(ok, 0.0, cfg.infeasible_cost), pos[:, -1]


# ----------------------------------------------------------------------------------------------
# planner


@functools.partial(jax.jit, static_argnames=("rollout_fn", "cfg"))
def plan(rollout_fn: Callable, params: Any, state: Any, goal: Array, key: Array, cfg: PlannerConfig):
    """One MPC step -> (action f32[4], info).

    goal f32[O, 2 or 3] (xy used). info: best_cost f32[], costs f32[N] (the last population),
    best_actions f32[H, 4], best_final_pos f32[O, 3] (predicted), init_best_cost f32[] (the random
    population's best, the same for every method with the same key).
    """
    N, H = cfg.num_candidates, cfg.horizon
    goal = jnp.asarray(goal, jnp.float32)
    fields = state_fields(state, cfg)
    pos0, _, valid, radius = fields
    k_sample, k_refine = jax.random.split(key)
    acts = sample_candidates(k_sample, pos0, valid, radius, goal, N, H, cfg)
    costs, finals = score(rollout_fn, params, state, acts, goal, cfg, fields)
    init_best = jnp.min(costs)

    if cfg.method == "cem":
        K = cfg.cem_elites
        neg, idx = jax.lax.top_k(-costs, K)
        elites, elite_cost = acts[idx], -neg

        def it(carry, k):
            elites, elite_cost, _ = carry
            flat = elites.reshape(K, -1)
            mean, std = flat.mean(0), flat.std(0) + cfg.cem_min_std
            cand = (mean + std * jax.random.normal(k, (N, flat.shape[1]))).reshape(N, H, 4)
            c, _ = score(rollout_fn, params, state, cand, goal, cfg, fields)
            pool = jnp.concatenate([elites, cand])
            pool_c = jnp.concatenate([elite_cost, c])
            neg, idx = jax.lax.top_k(-pool_c, K)
            return (pool[idx], -neg, c), None

        (elites, elite_cost, costs), _ = jax.lax.scan(it, (elites, elite_cost, costs),
                                                      jax.random.split(k_refine, cfg.cem_iters))
        best_actions, best_cost = elites[0], elite_cost[0]
        best_final = rollout_fn(params, state, best_actions)["pos"][-1]   # elites keep no finals
    elif cfg.method == "grad":
        K = min(cfg.grad_topk, N)
        neg, idx = jax.lax.top_k(-costs, K)
        opt = optax.adam(cfg.grad_lr)

        def cost_one(a):
            c, _ = score(rollout_fn, params, state, a[None], goal, cfg, fields)
            return c[0]

        def refine(a0, c0):
            def step(carry, _):
                a, s, best_a, best_c = carry
                c, g = jax.value_and_grad(cost_one)(a)
                better = c < best_c
                best_a, best_c = jnp.where(better, a, best_a), jnp.where(better, c, best_c)
                upd, s = opt.update(g, s, a)
                return (optax.apply_updates(a, upd), s, best_a, best_c), None

            (a, _, best_a, best_c), _ = jax.lax.scan(step, (a0, opt.init(a0), a0, c0), None, cfg.grad_steps)
            c = cost_one(a)
            return jnp.where(c < best_c, a, best_a), jnp.minimum(c, best_c)

        ra, rc = jax.vmap(refine)(acts[idx], -neg)
        j = jnp.argmin(rc)
        best_actions, best_cost = ra[j], rc[j]
        best_final = rollout_fn(params, state, best_actions)["pos"][-1]   # refined: not among `finals`
    else:
        j = jnp.argmin(costs)
        best_actions, best_cost, best_final = acts[j], costs[j], finals[j]

    info = dict(best_cost=best_cost, costs=costs, best_actions=best_actions, best_final_pos=best_final,
                init_best_cost=init_best)
    return best_actions[0], info


# ----------------------------------------------------------------------------------------------
# rollout models


def analytic_params(radius, effector_radius: float = 0.005) -> dict:
    """Parameters of `analytic_rollout`: footprint radii f32[O] and the effector's radius."""
    return {"radius": jnp.asarray(radius, jnp.float32), "effector_radius": jnp.float32(effector_radius)}


def _ray_circle(p, u, c, R):
    """Distance along unit u from p to where the disc (c, R) is entered (0 inside), and whether it is."""
    w = p - c
    b = jnp.dot(w, u)
    cc = jnp.dot(w, w) - R ** 2
    disc = b ** 2 - cc
    t = -b - jnp.sqrt(jnp.maximum(disc, 1e-12))
    inside = cc <= 0
    hit = inside | ((disc > 0) & (t >= 0))
    return jnp.where(inside, 0.0, t), hit


def analytic_rollout(params: dict, state, actions: Array) -> dict:
    """A kinematic push model: actions f32[H, 4] -> dict(pos f32[H, O, 3], quat f32[H, O, 4]).

    Objects are discs (params['radius'] f32[O]; None -> the state's radii). Per push, the first
    object whose disc (+ effector radius) the straight tip path enters moves along the push by the
    part of the path beyond first contact; if that motion runs its disc into another object's disc,
    it stops there and the other one takes the rest (one level of transfer). Orientation is kept.
    Pure JAX, differentiable in the actions almost everywhere.
    """
    pos0, quat0, valid, radius = state_fields(state)
    if params is not None and "radius" in params:
        radius = params["radius"]
    eff = params.get("effector_radius", 0.005) if params is not None else 0.005
    O = pos0.shape[0]
    big = 1e3

    def step(pos, a):
        p, e = a[:2], a[2:]
        L = jnp.sqrt(jnp.sum((e - p) ** 2) + 1e-12)
        u = (e - p) / L
        t, hit = jax.vmap(lambda c, r: _ray_circle(p, u, c, r + eff))(pos[:, :2], radius)
        t = jnp.where(hit & valid & (t < L), t, big)
        i = jnp.argmin(t)
        travel = jnp.maximum(L - t[i], 0.0) * (t[i] < big)
        # the pushed disc sweeping into another one
        c_i = pos[i, :2]
        t2, hit2 = jax.vmap(lambda c, r: _ray_circle(c_i, u, c, r + radius[i]))(pos[:, :2], radius)
        others = hit2 & valid & (jnp.arange(O) != i) & (t2 < travel)
        t2 = jnp.where(others, t2, big)
        j = jnp.argmin(t2)
        transfer = others[j]
        move_i = jnp.where(transfer, t2[j], travel)
        move_j = jnp.where(transfer, travel - t2[j], 0.0)
        d = jnp.zeros((O, 2)).at[i].add(u * move_i).at[j].add(u * move_j)
        pos = pos.at[:, :2].add(d)
        return pos, pos

    _, traj = jax.lax.scan(step, pos0, jnp.asarray(actions, jnp.float32))
    return {"pos": traj, "quat": jnp.broadcast_to(quat0, (traj.shape[0],) + quat0.shape)}


def _replace(state, **kw):
    if isinstance(state, dict):
        return {**state, **kw}
    return state.replace(**kw)


@functools.lru_cache(maxsize=None)
def rollout_from_predict(predict_fn: Callable) -> Callable:
    """A `rollout_fn` chaining a one-step model `predict_fn(params, state, action f32[4]) -> (dp f32[O, 3],
    dq f32[O, 4])` (`gphys_jax.model.predict`): p <- p + dp, q <- dq * q (ARCHITECTURE.md), fed back as
    the state's poses (`pos`/`quat` or `obj_pos`/`obj_quat`). Crops are not re-warped (the learned
    model's own rollout does eqs. 2-4); exact for H = 1. Cached: the same predict_fn gives the same
    function, so `plan` is not retraced."""
    def rollout(params, state, actions):
        names = ("pos", "quat") if _has(state, "pos") else ("obj_pos", "obj_quat")

        def step(st, a):
            dp, dq = predict_fn(params, st, a)
            p, q = _field(st, (names[0],)), _field(st, (names[1],))
            p1, q1 = geo.compose_motion(p, q, dp, dq)
            return _replace(st, **{names[0]: p1, names[1]: q1}), (p1, q1)

        _, (pos, quat) = jax.lax.scan(step, state, jnp.asarray(actions, jnp.float32))
        return {"pos": pos, "quat": quat}

    return rollout


def _has(state, name):
    return (name in state) if isinstance(state, dict) else hasattr(state, name)


def mjx_rollout(sim) -> Callable:
    """A `rollout_fn` simulating the pushes with MJX (`envs.mjx_push.MJXPusher` `sim`, pure JAX) from the
    state's poses (true poses: the simulator-in-the-loop upper bound). params are ignored. Build it once
    per simulator and reuse it (a new function retraces `plan`)."""

    def rollout(params, state, actions):
        pos, quat, _, _ = state_fields(state)

        def step(pq, a):
            p, q = sim.object_poses(sim.push(sim.init_state(*pq), a))
            return (p, q), (p, q)

        _, (P, Q) = jax.lax.scan(step, (pos, quat), jnp.asarray(actions, jnp.float32))
        return {"pos": P, "quat": Q}

    return rollout
