"""bench_mpc times the planner with the rollout the closed loop uses (gphys_jax.rollout)."""
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import bench_mpc
from gphys_jax import mpc
from gphys_jax import model as M
from gphys_jax.unroll import rollout


def test_bench_mpc_rolls_out_with_warped_crops():
    """Its learned model's rollout is gphys_jax.rollout: after the first push the crops are the initial ones
    warped by the cumulative motion, so a 3-push rollout differs from chaining `predict` on the perceived
    crops (what bench_mpc timed until 2026-12-20, when `gphys_jax.model.rollout` no longer existed)."""
    params, state, fn, _ = bench_mpc._learned("ours", True)
    assert fn is rollout
    # a freshly initialised head predicts almost no motion; make it move (2 cm and a turn) and see its crops
    v = jax.tree.map(lambda x: x, params.variables)
    raw = v["params"]["dynamics"]["head"]["raw"]
    raw["kernel"] = jax.random.normal(jax.random.PRNGKey(1), raw["kernel"].shape) * 0.5
    raw["bias"] = jnp.array([0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    params = params.replace(variables=v)
    # the bench's random view sees the table: both objects' perceived crops have content (until 2026-12-21 its
    # camera looked away from the table, the memory was all zero and this test put random crops in)
    assert float(jnp.abs(state.crops).mean(axis=(1, 2, 3, 4)).min()) > 0.05
    acts = jnp.asarray(np.random.default_rng(0).uniform(-0.15, 0.15, (3, 4)), jnp.float32)
    ours = jax.jit(fn)(params, state, acts)     # one program (op by op, ours compiles hundreds)
    chained = mpc.rollout_from_predict(M.predict)(params, state, acts)
    np.testing.assert_allclose(ours["pos"][0], chained["pos"][0], atol=1e-5)   # the first push: same crops
    assert float(jnp.abs(ours["pos"][1:] - chained["pos"][1:]).max()) > 1e-5


def test_bench_mpc_times_both_frames_of_the_paper_model():
    """'ours' is paper_2obj's push-frame model; '<name>_world' the same with the paper's world-frame head,
    all else equal, so one run on one machine prices the push frame; an unknown name is refused."""
    import dataclasses
    import pytest
    pf = bench_mpc.model_config("ours", False, (2, 2, 2, 1), "bfloat16")
    world = bench_mpc.model_config("ours", False, (2, 2, 2, 1), "bfloat16", world=True)
    assert pf.dyn_push_frame and not world.dyn_push_frame
    assert dataclasses.replace(world, dyn_push_frame=True) == pf
    assert pf.dyn_strides == (2, 2, 2, 1) and pf.compute_dtype == "bfloat16" and pf.num_objects == 2
    with pytest.raises(SystemExit):
        import sys
        from unittest import mock
        with mock.patch.object(sys, "argv", ["bench_mpc", "--models", "ours_world_s2"]):
            bench_mpc.main()


def test_bench_mpc_times_the_rollout_background_as_the_config_has_it_unless_told():
    """--rollout-background: paper_2obj's setting (on: what a trained model plans with) by default; 'off' is
    eq. 3's crops alone, all else equal; check_speed passes the recorded value back as the flag."""
    import dataclasses
    from benchmarks import check_speed
    pf = bench_mpc.model_config("ours", False, (2, 2, 2, 1), "bfloat16")
    off = bench_mpc.model_config("ours", False, (2, 2, 2, 1), "bfloat16", background=False)
    assert pf.rollout_background and not off.rollout_background
    assert dataclasses.replace(off, rollout_background=True) == pf
    assert check_speed._MPC_FLAGS["rollout_background"] == "--rollout-background"
    assert bench_mpc.parser().parse_args(["--rollout-background", "off"]).rollout_background == "off"
