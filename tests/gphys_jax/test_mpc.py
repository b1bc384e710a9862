"""gphys_jax.mpc: sampler geometry, planner methods, one jit per config, success metric, closed loop."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import mpc

R = 0.04


def _state(pos, radius=R):
    pos = jnp.asarray(pos, jnp.float32)
    O = pos.shape[0]
    return {"obj_pos": pos, "obj_quat": jnp.tile(jnp.array([1.0, 0, 0, 0]), (O, 1)),
            "obj_valid": jnp.ones(O, bool), "obj_radius": jnp.full(O, radius)}


def test_success_metric_on_hand_made_states():
    goal = jnp.zeros((2, 2))
    valid = jnp.ones(2, bool)
    fin = jnp.array([[0.03, 0.0, 0.02], [0.0, 0.06, 0.02]])     # 3 cm and 6 cm -> mean 4.5 cm
    assert float(mpc.goal_distance(fin, goal, valid)) == pytest.approx(0.045, abs=1e-6)
    assert bool(mpc.is_success(fin, goal, valid))
    fin2 = jnp.array([[0.06, 0.0, 0.02], [0.0, -0.06, 0.02]])   # 6 and 6 -> failure
    assert not bool(mpc.is_success(fin2, goal, valid))
    # an invalid (padding) object does not count
    assert bool(mpc.is_success(fin2, goal, jnp.array([False, False]) | jnp.array([True, False]), 0.06))


def test_sampler_starts_on_far_side_for_goal_behind():
    obj = jnp.array([[0.0, 0.0, 0.025]])
    goal = jnp.array([[-0.15, 0.0]])           # goal at -x: pushes must start at +x of the object
    cfg = mpc.PlannerConfig()
    acts = np.asarray(mpc.sample_candidates(jax.random.PRNGKey(0), obj, jnp.ones(1, bool), jnp.array([R]),
                                            goal, 2000, 1, cfg))
    assert acts.shape == (2000, 1, 4)
    start, end = acts[:, 0, :2], acts[:, 0, 2:]
    far = start[:, 0] > 0
    assert far.mean() > 0.75, far.mean()
    # every start is on the ring outside the footprint, every push moves toward the object first
    d = np.linalg.norm(start, axis=1)
    assert np.all(d >= R + 0.5 * cfg.ring_margin - 1e-6)
    L = np.linalg.norm(end - start, axis=1)
    assert np.all((L >= cfg.ring_margin + cfg.travel_range[0] - 1e-5) & (L <= cfg.ring_margin + cfg.travel_range[1] + 1e-5))


def test_sampler_prefers_object_far_from_goal():
    obj = jnp.array([[0.0, 0.15, 0.025], [0.0, -0.15, 0.025]])
    goal = jnp.array([[0.0, 0.16], [0.2, -0.15]])    # object 0 is 1 cm from its goal, object 1 20 cm
    acts = np.asarray(mpc.sample_candidates(jax.random.PRNGKey(1), obj, jnp.ones(2, bool), jnp.array([R, R]),
                                            goal, 1000, 1, mpc.PlannerConfig()))
    near1 = np.linalg.norm(acts[:, 0, :2] - np.array([0.0, -0.15]), axis=1) < 0.1
    assert near1.mean() > 0.8


def test_analytic_rollout_contact_and_transfer():
    st = _state([[0.0, 0.0, 0.025]])
    p = mpc.analytic_params(jnp.array([R]), 0.005)
    out = mpc.analytic_rollout(p, st, jnp.array([[-0.1, 0.0, 0.0, 0.0]]))   # contact after 5.5 cm of 10
    np.testing.assert_allclose(np.asarray(out["pos"][0, 0, :2]), [0.045, 0.0], atol=1e-5)
    miss = mpc.analytic_rollout(p, st, jnp.array([[-0.1, 0.1, 0.1, 0.1]]))
    np.testing.assert_allclose(np.asarray(miss["pos"][0, 0]), [0.0, 0.0, 0.025], atol=1e-6)
    # two discs in a row: the first stops on contact, the second takes the rest
    st2 = _state([[0.0, 0.0, 0.025], [0.1, 0.0, 0.025]])
    p2 = mpc.analytic_params(jnp.array([R, R]), 0.005)
    out2 = np.asarray(mpc.analytic_rollout(p2, st2, jnp.array([[-0.1, 0.0, 0.1, 0.0]]))["pos"][0])
    np.testing.assert_allclose(out2[:, 0], [0.02, 0.1 + 0.125], atol=1e-5)


def _closed_loop(method, seed, steps=6, n=256):
    cfg = mpc.PlannerConfig(num_candidates=n, method=method, cem_iters=2, cem_elites=32, grad_steps=5)
    state = _state([[0.05, 0.0, 0.025], [-0.1, 0.15, 0.025]])
    goal = jnp.array([[-0.1, -0.1], [0.05, 0.2]])
    params = mpc.analytic_params(state["obj_radius"])
    key = jax.random.PRNGKey(seed)
    first = None
    for s in range(steps):
        key, k = jax.random.split(key)
        a, info = mpc.plan(mpc.analytic_rollout, params, state, goal, k, cfg)
        if first is None:
            first = (float(info["best_cost"]), float(info["init_best_cost"]))
        state = {**state, "obj_pos": mpc.analytic_rollout(params, state, a[None])["pos"][-1]}   # the 'world'
        d = float(mpc.goal_distance(state["obj_pos"], goal, state["obj_valid"]))
        if d < 0.02:
            return s + 1, d, first
    return steps, d, first


def test_closed_loop_reaches_goal_with_analytic_world():
    used, d, _ = _closed_loop("random", 0)
    assert d < 0.05 and used <= 4, (used, d)


def test_cem_and_grad_no_worse_than_random_same_seeds():
    for seed in (0, 1):
        _, _, (rand_best, rand_init) = _closed_loop("random", seed, steps=1)
        for m in ("cem", "grad"):
            _, _, (best, init) = _closed_loop(m, seed, steps=1)
            assert init == pytest.approx(rand_init)        # same first population
            assert best <= rand_best + 1e-6, (m, seed, best, rand_best)


def test_sampled_pushes_are_in_support_and_misses_are_not():
    obj = jnp.array([[0.0, 0.1, 0.025], [0.1, -0.1, 0.025]])
    valid, rad = jnp.ones(2, bool), jnp.array([R, 0.06])
    cfg = mpc.PlannerConfig()
    acts = mpc.sample_candidates(jax.random.PRNGKey(3), obj, valid, rad, jnp.array([[0.1, 0.2], [-0.1, 0.0]]),
                                 500, 2, cfg)
    assert bool(jax.jit(jax.vmap(lambda a: mpc.in_support(a[0], obj, valid, rad, cfg)))(acts).all())
    one = jax.jit(lambda a: mpc.in_support(a, obj, valid, rad, cfg))
    sup = lambda a: bool(one(jnp.asarray(a, jnp.float32)))
    assert sup([-0.07, 0.1, 0.0, 0.1])               # 6.5 cm start, 3 cm travel past the ring: a sampler push
    assert not sup([-0.07, 0.16, 0.0, 0.16])         # passes 6 cm beside object 0 (r = 4 cm): a miss
    assert not sup([-0.07, 0.1, -0.06, 0.1])         # stops before the object
    assert not sup([-0.3, 0.1, 0.0, 0.1])            # starts 30 cm away


def test_cem_cannot_exploit_a_model_off_the_sampler_support():
    # a 'learned model' that is wrong where it was never trained: a push that misses teleports the
    # object to its goal; a push that hits it leaves it where it is (cost = distance to goal)
    def exploitable(params, state, actions):
        out = mpc.analytic_rollout(params, state, actions)
        moved = jnp.any(jnp.abs(out["pos"][-1] - state["obj_pos"]) > 1e-4)
        goal = jnp.array([[0.15, 0.0, 0.025]])
        return {**out, "pos": jnp.where(moved, state["obj_pos"], goal)[None]}

    st = _state([[0.0, 0.0, 0.025]])
    params = mpc.analytic_params(jnp.array([R]))
    goal = jnp.array([[0.15, 0.0]])
    for support in (False, True):
        cfg = mpc.PlannerConfig(num_candidates=256, method="cem", cem_iters=4, cem_elites=32, support=support)
        a, info = mpc.plan(exploitable, params, st, goal, jax.random.PRNGKey(0), cfg)
        hits = bool(jnp.any(jnp.abs(mpc.analytic_rollout(params, st, a[None])["pos"][-1] - st["obj_pos"]) > 1e-4))
        if not support:   # the exploit exists: unconstrained CEM finds a push that misses
            assert not hits and float(info["best_cost"]) < 0.01, (a, info["best_cost"])
        else:             # with the support check it keeps a push that hits the object
            assert hits and bool(mpc.in_support(a, st["obj_pos"], st["obj_valid"], st["obj_radius"], cfg))


def test_plan_is_one_jit_without_retrace():
    traces = []

    def counting_rollout(params, state, actions):
        traces.append(1)
        return mpc.analytic_rollout(params, state, actions)

    cfg = mpc.PlannerConfig(num_candidates=64)
    params = mpc.analytic_params(jnp.full(1, R))
    for i in range(3):
        st = _state([[0.01 * i, 0.0, 0.025]])
        a, info = mpc.plan(counting_rollout, params, st, jnp.array([[0.1, 0.1]]), jax.random.PRNGKey(i), cfg)
        assert a.shape == (4,) and info["costs"].shape == (64,)
    n = len(traces)
    assert n >= 1
    st = _state([[0.05, 0.02, 0.025]])
    mpc.plan(counting_rollout, params, st, jnp.array([[0.1, 0.1]]), jax.random.PRNGKey(9), cfg)
    assert len(traces) == n      # no retrace for new state values / keys


def test_horizon_and_scene_state_fields():
    # attribute-style state with pos/quat/valid (gphys_jax.model.SceneState's names), H = 3
    from flax import struct

    @struct.dataclass
    class S:
        pos: jax.Array
        quat: jax.Array
        valid: jax.Array

    st = S(jnp.array([[0.0, 0.0, 0.025]]), jnp.array([[1.0, 0, 0, 0]]), jnp.array([True]))
    cfg = mpc.PlannerConfig(num_candidates=128, horizon=3)
    a, info = mpc.plan(mpc.analytic_rollout, mpc.analytic_params(jnp.array([R])), st, jnp.array([[0.2, 0.0]]),
                       jax.random.PRNGKey(0), cfg)
    assert info["best_actions"].shape == (3, 4)
    assert float(info["best_cost"]) < 0.05


def test_rollout_from_predict_chains_and_is_cached():
    def predict(params, state, action):
        O = state["obj_pos"].shape[0]
        return jnp.tile(jnp.array([0.01, 0.0, 0.0]), (O, 1)), jnp.tile(jnp.array([1.0, 0, 0, 0]), (O, 1))

    f = mpc.rollout_from_predict(predict)
    assert f is mpc.rollout_from_predict(predict)
    out = f(None, _state([[0.0, 0.0, 0.025]]), jnp.zeros((3, 4)))
    np.testing.assert_allclose(np.asarray(out["pos"][:, 0, 0]), [0.01, 0.02, 0.03], atol=1e-6)


def test_footprint_radius():
    m = jnp.zeros((16, 16, 4)).at[6:10, 6:10, 1].set(1.0)    # 4 x 4 voxels of 1 cm around the centre
    r = float(mpc.footprint_radius(m, 0.01))
    # farthest voxel centre at (1.5, 1.5) voxels from the crop centre, plus half a voxel
    assert r == pytest.approx((np.hypot(1.5, 1.5) + 0.5) * 0.01, abs=1e-6)
    assert float(mpc.footprint_radius(jnp.zeros((8, 8, 2)), 0.01)) == 0.0
    # a neighbour in the crop (2-object scenes) and a stray voxel are not part of the object
    m2 = m.at[0:4, 12:16, 0].set(1.0).at[15, 0, 2].set(1.0)
    assert float(mpc.footprint_radius(m2, 0.01)) == pytest.approx(r, abs=1e-6)
    # a neighbour touching the object (8-connected) is: the radius reaches its far corner
    m3 = m.at[10:12, 10:12, 0].set(1.0)
    assert float(mpc.footprint_radius(m3, 0.01)) == pytest.approx((np.hypot(3.5, 3.5) + 0.5) * 0.01, abs=1e-6)
    # ... unless the other object's centre is known: voxels nearer it (a Voronoi split) are its own
    # (neighbour centre 4 voxels = 4 cm off along x and y: the bisector cuts the touching block off)
    r3 = mpc.footprint_radius(m3, 0.01, others=jnp.array([[0.04, 0.04], [0.0, 0.0]]),
                              others_valid=jnp.array([True, False]))
    assert float(r3) == pytest.approx(r, abs=1e-6)
    # an object off the crop centre: the occupied voxel nearest the centre seeds the component
    m4 = jnp.zeros((16, 16)).at[9:12, 7:9].set(1.0)
    assert float(mpc.footprint_radius(m4, 0.01)) == pytest.approx((np.hypot(3.5, 0.5) + 0.5) * 0.01, abs=1e-6)


def test_state_fields_sizes_rings_at_the_planner_mask_threshold():
    """A soft mask (core 0.9 over 4 x 4 voxels, a halo of 0.6 one voxel wide around it, the bleed of
    a trained mask head): radii from the masks use PlannerConfig.mask_thresh."""
    from types import SimpleNamespace
    m = jnp.zeros((16, 16, 4)).at[5:11, 5:11, 1].set(0.6).at[6:10, 6:10, 1].set(0.9)
    st = SimpleNamespace(pos=jnp.array([[0.0, 0.0, 0.02]]), quat=jnp.array([[1.0, 0, 0, 0]]),
                         valid=jnp.array([True]), masks=m[None], grid=SimpleNamespace(voxel_size=(0.01,) * 3),
                         crop_scale=1.0)
    core, halo = (np.hypot(1.5, 1.5) + 0.5) * 0.01, (np.hypot(2.5, 2.5) + 0.5) * 0.01
    assert float(mpc.state_fields(st, mpc.PlannerConfig(mask_thresh=0.5))[3][0]) == pytest.approx(halo, abs=1e-6)
    assert float(mpc.state_fields(st, mpc.PlannerConfig(mask_thresh=0.7))[3][0]) == pytest.approx(core, abs=1e-6)
    assert float(mpc.state_fields(st)[3][0]) == pytest.approx(core, abs=1e-6)   # the default, 0.7
    with pytest.raises(ValueError, match="mask_thresh"):
        mpc.PlannerConfig(mask_thresh=1.0)


def test_chunked_scoring_equals_one_vmap():
    """`rollout_chunk` (lax.map in chunks, to bound memory) scores every candidate as one vmap does,
    also when the candidate count is not a multiple of the chunk."""
    st = _state([[0.0, 0.0, 0.025], [0.1, 0.05, 0.025]])
    p = mpc.analytic_params(jnp.array([R, R]))
    goal = jnp.array([[0.1, 0.0], [0.2, 0.1]])
    pos0, _, valid, radius = mpc.state_fields(st, mpc.PlannerConfig())
    acts = mpc.sample_candidates(jax.random.PRNGKey(3), pos0, valid, radius, goal, 100, 2, mpc.PlannerConfig())
    full = mpc.score(mpc.analytic_rollout, p, st, acts, goal, mpc.PlannerConfig(rollout_chunk=0))
    for chunk in (16, 32):
        part = mpc.score(mpc.analytic_rollout, p, st, acts, goal, mpc.PlannerConfig(rollout_chunk=chunk))
        np.testing.assert_allclose(np.asarray(part[0]), np.asarray(full[0]), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(np.asarray(part[1]), np.asarray(full[1]), rtol=1e-6, atol=1e-7)
    # the candidates differ, so equal scores are not trivially equal
    assert float(jnp.std(full[0])) > 1e-3



def test_step_cost_every_is_the_mean_goal_distance_over_the_pushes():
    """step_cost 'every' scores a sequence by its mean goal distance over the H pushes, computed here by
    hand from the rollout's own positions and numpy; 'final' by the last; both return the last positions,
    and chunked scoring agrees. A bad value is a clear error."""
    st = _state([[0.0, 0.0, 0.025], [0.1, 0.05, 0.025]])
    p = mpc.analytic_params(jnp.array([R, R]))
    goal = jnp.array([[0.1, 0.0], [0.2, 0.1]])
    pos0, _, valid, radius = mpc.state_fields(st, mpc.PlannerConfig())
    acts = mpc.sample_candidates(jax.random.PRNGKey(4), pos0, valid, radius, goal, 40, 3, mpc.PlannerConfig())
    pos = np.stack([np.asarray(mpc.analytic_rollout(p, st, a)["pos"]) for a in acts])        # [N, H, O, 3]
    d = np.linalg.norm(pos[..., :2] - np.asarray(goal)[None, None], axis=-1).mean(-1)        # [N, H]
    cfg_f, cfg_e = mpc.PlannerConfig(support=False), mpc.PlannerConfig(support=False, step_cost="every")
    ok = np.asarray(jax.vmap(lambda a: mpc.feasible(a, pos0, valid, radius, cfg_f))(acts))
    pen = np.where(ok, 0.0, cfg_f.infeasible_cost)
    cf, ff = mpc.score(mpc.analytic_rollout, p, st, acts, goal, cfg_f)
    ce, fe = mpc.score(mpc.analytic_rollout, p, st, acts, goal, cfg_e)
    np.testing.assert_allclose(np.asarray(cf), d[:, -1] + pen, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(ce), d.mean(1) + pen, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fe), pos[:, -1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(ff), pos[:, -1], atol=1e-6)
    assert np.abs(d.mean(1) - d[:, -1]).max() > 1e-3          # the two costs do differ here
    chunked = mpc.score(mpc.analytic_rollout, p, st, acts, goal,
                        mpc.PlannerConfig(support=False, step_cost="every", rollout_chunk=16))
    np.testing.assert_allclose(np.asarray(chunked[0]), np.asarray(ce), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="step_cost"):
        mpc.PlannerConfig(step_cost="sum")

@pytest.mark.parametrize("method", ["random", "cem", "grad"])
def test_best_final_pos_is_the_best_sequences_rollout(method):
    """info['best_final_pos'] is the model's prediction for info['best_actions'] (random shooting takes
    it from the population's rollouts, CEM and grad roll it out again), and its cost is best_cost."""
    p = mpc.analytic_params(jnp.array([R, R]))
    st = _state([[0.0, 0.0, 0.025], [0.15, 0.1, 0.025]])
    goal = jnp.array([[0.12, -0.05], [0.15, 0.1]])
    cfg = mpc.PlannerConfig(num_candidates=64, horizon=2, method=method)
    _, info = mpc.plan(mpc.analytic_rollout, p, st, goal, jax.random.PRNGKey(3), cfg)
    again = mpc.analytic_rollout(p, st, info["best_actions"])["pos"][-1]
    np.testing.assert_allclose(np.asarray(info["best_final_pos"]), np.asarray(again), atol=1e-6)
    d = np.linalg.norm(np.asarray(again)[:, :2] - np.asarray(goal), axis=-1).mean()
    assert float(info["best_cost"]) == pytest.approx(d, abs=1e-5)   # feasible best: cost = distance
