"""Tests for the training library and CLI on the real `tiny` dataset: one jitted step end to end,
the loss falls, the model learns (translation error well under zero motion), checkpoint/config
mismatch and missing-data errors are clear. Kill -9 + resume with identical losses is
tests/reliability/test_training_faults.py's chain; the CLI's outputs (final metrics, TensorBoard,
keep-last-k) are checked by tests/experiments/test_evaluate.py's `tiny_run`."""
import json
import os
import time

import jax
import numpy as np
import pytest

from envs import cli
from envs.cli import ConfigError
from envs.dataset import Dataset
from experiments import train as T
from experiments.checkpoint import Checkpointer, CheckpointMismatch
from gphys_jax import train as TL

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))



@pytest.fixture(scope="module")
def data(tiny_model_data):
    return tiny_model_data


def tiny_config(data, **over):
    cfg, validate = cli.load_config_file(os.path.join(REPO, "experiments/configs/tiny.py"))
    cfg.data.path = str(data)
    cfg.eval.num_views = (2,)
    for k, v in over.items():
        cli.apply_override(cfg, k, str(v))
    validate(cfg)
    return cfg


@pytest.fixture(scope="module")
def trained(data):
    """One compiled step, trained on tiny's training split; records every loss. On experiments.train's mesh
    (`make_mesh`: every device, one here), so the step is the program `experiments.train.train` compiles for
    the tiny config: the session's compilation cache gives it to later runs of the CLI and of `train`."""
    cfg = tiny_config(data)
    mcfg, tcfg = T.build_model_config(cfg), T.build_train_config(cfg)
    mesh = T.make_mesh(cfg)
    state = TL.create_train_state(mcfg, tcfg, 0, mesh=mesh)
    step = TL.make_train_step(tcfg, mesh)
    ds = Dataset(data, "train")
    it = TL.device_prefetch(ds.batches(2, 2, rng_seed=0, with_view=True), 2, mesh=mesh)
    first = next(it)
    t0 = time.time()
    state, m = step(state, first)
    m = jax.device_get(m)
    compile_s = time.time() - t0
    return {"cfg": cfg, "state": state, "step": step, "it": it, "m0": m, "losses": [float(m["loss"])],
            "motion": [float(m["loss_motion"])], "compile_s": compile_s, "ds": ds}


def test_one_train_step_end_to_end(trained):
    m, state = trained["m0"], trained["state"]
    assert int(state.step) == 1
    assert m["isfinite"] == 1.0 and np.isfinite(m["loss"]) and np.isfinite(m["grad_norm"]) and m["grad_norm"] > 0
    for k in ("loss_motion", "loss_detection", "loss_view", "update_norm", "param_norm"):
        assert k in m and np.isfinite(m[k]), k
    assert state.params.config == T.build_model_config(trained["cfg"])
    print(f"tiny train step compile+run {trained['compile_s']:.1f} s")


def _run(trained, n):
    state, step = trained["state"], trained["step"]
    t0 = time.time()
    for _ in range(n):
        state, m = step(state, next(trained["it"]))
        m = jax.device_get(m)
        trained["losses"].append(float(m["loss"]))
        trained["motion"].append(float(m["loss_motion"]))
    trained["state"] = state
    return (time.time() - t0) / n


def test_loss_decreases_over_100_steps(trained):
    # 100 steps: with the class-balanced mask loss (losses.detection_loss) the detector no longer
    # drops its loss by collapsing to an empty mask, so the total falls more slowly than it did.
    dt = _run(trained, 100)
    L = np.asarray(trained["losses"])
    M = np.asarray(trained["motion"])
    print(f"tiny step {dt * 1e3:.0f} ms; loss first 6 {L[:6].mean():.3f} -> last 6 {L[-6:].mean():.3f}; "
          f"motion {M[:6].mean():.4f} -> {M[-6:].mean():.4f}")
    assert np.all(np.isfinite(L))
    # The total is dominated by the detector, whose class-balanced mask term has a high floor; the
    # motion part (eq. 1), the one this model exists for, must fall by 30%, the total by 20%.
    assert M[-6:].mean() < 0.7 * M[:6].mean()
    assert L[-6:].mean() < 0.8 * L[:6].mean()


def test_model_learns_translation_below_zero_motion(trained):
    """tiny has 6 training examples: after ~200 steps the 3D model must fit their motion far better
    than predicting no motion (a learned outcome, measured on the training split). It trains to step 251
    whatever ran before it on this worker (under `-n 2` without `--dist loadfile` the 100-step test may not
    have)."""
    _run(trained, max(0, 251 - int(jax.device_get(trained["state"].step))))
    ev = TL.make_eval_step()
    res = T.evaluate(trained["state"].params, trained["ds"], ev, num_views=2, batch_size=2)
    ratio = res["trans_mm"] / res["zero_trans_mm"]
    print(f"tiny train split: model {res['trans_mm']:.2f} mm vs zero motion {res['zero_trans_mm']:.2f} mm "
          f"(ratio {ratio:.2f}); rotation {res['rot_deg']:.2f} vs {res['zero_rot_deg']:.2f} deg")
    assert ratio < 0.6


def test_checkpoint_from_another_config_names_shapes(trained, tmp_path):
    cfg, state = trained["cfg"], trained["state"]
    ck = Checkpointer(str(tmp_path / "ck"), save_every=1, keep=1)
    ck.maybe_save(state, force=True)
    other = tiny_config(cfg.data.path, **{"model.feat": 16})
    tmpl = jax.eval_shape(lambda: TL.create_train_state(T.build_model_config(other), T.build_train_config(other), 0))
    with pytest.raises(CheckpointMismatch, match=r"parameter shapes differ: .*\(.*8\).* vs config \(.*16\)"):
        ck.restore(tmpl)
    same = jax.eval_shape(lambda: TL.create_train_state(T.build_model_config(cfg), T.build_train_config(cfg), 0))
    restored = ck.restore(same)
    assert int(restored.step) == int(state.step)
    ck.close()


def test_missing_dataset_prints_the_command(tmp_path):
    cfg, _ = cli.load_config_file(os.path.join(REPO, "experiments/configs/paper_1obj.py"))
    cfg.data.path = str(tmp_path / "nope")
    with pytest.raises(ConfigError, match=r"python -m envs.generate --config envs/configs/paper_1obj.py --out .*nope"):
        T.ensure_dataset(cfg)


def test_dataset_config_mismatch_is_a_config_error(data):
    cfg = tiny_config(data)
    cfg.data.voxel_size = 0.02
    cfg.data.grid_shape = (32, 32, 8)
    with pytest.raises(ConfigError, match="voxel_size|grid_shape"):
        T.open_datasets(cfg)


def test_bad_config_values():
    with pytest.raises(ConfigError, match="nan_policy"):
        cli.parse_args(["--config", os.path.join(REPO, "experiments/configs/tiny.py"), "--config.nan_policy=maybe"])
    with pytest.raises(ConfigError, match="divisible"):
        cli.parse_args(["--config", os.path.join(REPO, "experiments/configs/tiny.py"),
                        "--config.model.unet3d_channels=(8,16,32)"])
    with pytest.raises(ConfigError, match="eval.select"):      # patience (and lr_decays) would be silently unused
        cli.parse_args(["--config", os.path.join(REPO, "experiments/configs/tiny.py"), "--config.eval.every=5",
                        "--config.train.patience=2", "--config.eval.select=False"])


def test_unroll_trains_on_teacher_forced_pushes(trained):
    """train.unroll=2: 'motion' averages eq. 1 over the perceived push and the next one (teacher-forced
    from the perceived scene); 'motion_first' is the perceived push alone, equal to the loss without unroll."""
    from gphys_jax import model as ML
    ds, params = trained["ds"], trained["state"].params
    b = TL.model_batch(ds.make_batch(np.arange(len(ds)), 2, np.random.default_rng(0), with_view=True, unroll=2))

    @jax.jit
    def losses(b):   # one program: with the unroll keys and without them (the plain batch's)
        plain = {k: v for k, v in b.items() if not k.startswith("unroll_")}
        return ML.model_losses(params, b, train=False)[0], ML.model_losses(params, plain, train=False)[0]
    p_u, p_0 = losses(b)
    np.testing.assert_allclose(p_u["motion_first"], p_0["motion"], rtol=1e-5)
    assert np.isfinite(p_u["motion"]) and abs(float(p_u["motion"]) - float(p_0["motion"])) > 1e-6
    # the CLI's config takes it; a value beyond the data's push steps is a clear error
    cfg = tiny_config(trained["cfg"].data.path, **{"train.unroll": 2, "train.steps": 2, "eval.final": False})
    assert cfg.train.unroll == 2
    with pytest.raises(ConfigError, match="unroll"):
        T.train(tiny_config(trained["cfg"].data.path, **{"train.unroll": 3}), str(ds.path) + "_nope", progress=False)


def test_tree_norm_is_optax_tree_norm():
    """`gphys_jax.train.tree_norm` (one concatenated vector) against numpy in float64 (f32 and bf16 leaves,
    nested containers) and optax's per-leaf global norm (f32 leaves); an empty tree is 0."""
    import jax.numpy as jnp
    import optax
    rng = np.random.default_rng(0)
    tree = {"a": jnp.asarray(rng.normal(size=(3, 4)), jnp.float32),
            "b": [jnp.asarray(rng.normal(size=(5,)), jnp.bfloat16), jnp.asarray(rng.normal(size=(2, 2, 2)))],
            "c": jnp.asarray(7.0)}
    want = np.sqrt(sum(np.sum(np.asarray(x, np.float64) ** 2) for x in jax.tree.leaves(tree)))
    assert TL.tree_norm(tree).dtype == jnp.float32
    np.testing.assert_allclose(TL.tree_norm(tree), want, rtol=1e-6)
    f32 = {"a": tree["a"], "b": tree["b"][1]}      # optax sums a bf16 leaf's squares in bf16 (3e-5 off here)
    np.testing.assert_allclose(TL.tree_norm(f32), optax.tree.norm(f32), rtol=1e-6)
    assert float(TL.tree_norm({})) == 0.0


def test_validation_selection_and_patience(data, tmp_path):
    """With a zero learning rate every validation error is the same, so the first evaluation stays the
    best one: patience 1 stops at the second, and the kept checkpoint and final metrics are the first's."""
    from experiments.checkpoint import BEST, restore_latest, run_dirs
    cfg = tiny_config(data, **{"model.kind": "xyz", "train.learning_rate": 0.0, "train.steps": 40, "eval.every": 5,
                               "train.patience": 1, "checkpoint.every": 5})
    wd = str(tmp_path / "run")
    logs = []
    final = T.train(cfg, wd, progress=False, log=logs.append)
    assert final["stopped"] == "patience" and final["steps_run"] == 10 and final["step"] == 5
    # an untrained model is no better than zero motion: the run says it did not learn
    assert final["learned"] is False and any("did not learn" in m for m in logs)
    assert sum(m.startswith(T.FIRST_STEP) for m in logs) == 1   # the line experiments.reproduce staggers on
    hist = final["validation_history"]
    assert [h[0] for h in hist] == [5, 10] and hist[0][1] == pytest.approx(hist[1][1])
    work, ckdir = run_dirs(wd)
    assert ckdir == os.path.join(wd, BEST)
    template = TL.create_train_state(T.build_model_config(cfg), T.build_train_config(cfg), 0)
    best = restore_latest(ckdir, template)
    assert int(best.step) == 5

    # the run moves between machines in parts: bounded size, checked, the same arrays back
    from experiments.checkpoint import export_parts, import_parts
    paths = export_parts(wd, str(tmp_path / "parts"), part_mib=0.02)
    parts = [p for p in paths if ".part" in p and not p.endswith(".json")]
    assert len(parts) >= 2 and all(os.path.getsize(p) <= 0.02 * 2 ** 20 for p in parts)
    moved = import_parts(str(tmp_path / "parts"), str(tmp_path / "moved"))
    assert run_dirs(moved)[1] == os.path.join(moved, BEST)
    back = restore_latest(run_dirs(moved)[1], template)
    for x, y in zip(jax.tree.leaves(best.params.variables), jax.tree.leaves(back.params.variables)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    resumed = restore_latest(os.path.join(moved, "checkpoints"), template)   # what training resumes from: whole
    assert int(resumed.step) == 10 and any(np.any(np.asarray(x)) for x in jax.tree.leaves(resumed.opt_state))
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(back.opt_state))   # the selected step: parameters
    with open(parts[1], "r+b") as f:                   # one flipped byte: refused before anything is written
        b = f.read(1)
        f.seek(0)
        f.write(bytes([b[0] ^ 1]))
    with pytest.raises(ConfigError, match="damaged part"):
        import_parts(str(tmp_path / "parts"), str(tmp_path / "moved2"))
    assert not os.path.exists(tmp_path / "moved2")
    assert os.path.isfile(os.path.join(moved, "final_metrics.json"))   # reproduce counts it as trained

    # --eval-only: the selected step's parameters, optimizer state zeroed, smaller; training refuses it
    from experiments.checkpoint import EVAL_ONLY
    ev = [p for p in export_parts(wd, str(tmp_path / "ev"), eval_only=True) if not p.endswith(".json")]
    assert sum(map(os.path.getsize, ev)) < 0.6 * sum(map(os.path.getsize, parts))
    slim = import_parts(str(tmp_path / "ev"), str(tmp_path / "slim"))
    assert os.path.isfile(os.path.join(slim, EVAL_ONLY)) and not os.path.exists(os.path.join(slim, "checkpoints"))
    got = restore_latest(run_dirs(slim)[1], template)
    assert int(got.step) == 5
    for x, y in zip(jax.tree.leaves(best.params.variables), jax.tree.leaves(got.params.variables)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(got.opt_state))
    assert any(np.any(np.asarray(x)) for x in jax.tree.leaves(best.opt_state))
    with pytest.raises(ConfigError, match="evaluation only"):
        T.train(cfg, slim, progress=False, log=lambda *a: None)
    export_parts(slim, str(tmp_path / "again"))         # moved on whole, it stays eval-only
    assert os.path.isfile(os.path.join(import_parts(str(tmp_path / "again"), str(tmp_path / "slim2")), EVAL_ONLY))
    export_parts(wd, str(tmp_path / "full"))
    import_parts(str(tmp_path / "full"), slim)         # a full export over it: resumable again
    assert not os.path.exists(os.path.join(slim, EVAL_ONLY))


def test_selection_keeps_the_lowest_validation_error(data, tmp_path):
    """A real (learning) run: the kept checkpoint is the evaluation of lowest recorded error."""
    cfg = tiny_config(data, **{"model.kind": "xyz", "train.steps": 20, "eval.every": 5, "checkpoint.every": 5})
    final = T.train(cfg, str(tmp_path / "run"), progress=False, log=lambda *a: None)
    hist = np.asarray(final["validation_history"])
    assert len(hist) == 4 and final["stopped"] == "steps"
    assert final["step"] == int(hist[np.argmin(hist[:, 1]), 0])
    assert final["trans_mm"] == pytest.approx(hist[:, 1].min(), rel=1e-4)


def test_leave_at_a_past_time_leaves_checkpointed_and_resumes(data, tmp_path):
    """train.leave_at (a device call's end): past it, the run leaves before training, checkpointed and
    unfinished; the same command without it resumes and finishes."""
    import time
    from experiments.checkpoint import Checkpointer
    wd = str(tmp_path / "run")
    logs = []
    cfg = tiny_config(data, **{"model.kind": "xyz", "train.steps": 6, "checkpoint.every": 3,
                               "train.leave_at": time.time() - 1})
    out = T.train(cfg, wd, progress=False, log=logs.append)
    assert out == {"step": 0} and any("leave_at passed" in m for m in logs)
    assert not os.path.exists(os.path.join(wd, "final_metrics.json"))
    final = T.train(tiny_config(data, **{"model.kind": "xyz", "train.steps": 6, "checkpoint.every": 3}), wd,
                    progress=False, log=lambda *a: None)
    assert final["steps_run"] == 6 and Checkpointer(os.path.join(wd, "checkpoints")).latest_step() == 6


def test_patience_needs_evaluations(data):
    with pytest.raises(ConfigError, match="eval.every"):
        tiny_config(data, **{"train.patience": 3})



def test_the_model_reads_only_keys_the_loader_makes():
    """The batch contract between envs (which builds batches) and gphys_jax (which reads them): every key
    the model reads is one the loader makes, and `model_batch` keeps exactly those."""
    from envs.dataset import BATCH_KEYS, UNROLL_KEYS, VIEW_KEYS
    loader = BATCH_KEYS + VIEW_KEYS + UNROLL_KEYS
    assert set(TL.MODEL_KEYS) <= set(loader), sorted(set(TL.MODEL_KEYS) - set(loader))
    assert set(TL.model_batch({k: 0 for k in loader})) == set(TL.MODEL_KEYS)


def test_validation_reads_the_batches_it_always_read(data):
    """Training's validation runs `experiments.evaluate.single_step_batches` with views from [seed, 1, 0, b]:
    the batches of `Dataset.batches(shuffle=False, epochs=1, drop_last=False)` it iterated before, key by
    key and value by value (a last batch shorter than the rest included); `max_batches` stops early.
    `single_step`'s [seed, 1, b] draws other views of the same examples."""
    from experiments.evaluate import single_step_batches
    ds = Dataset(str(data), "train")
    bs = next(b for b in (4, 5, 7) if len(ds) % b)
    zero = lambda mb: {"dp": np.zeros_like(mb["dp"]), "dq": np.zeros_like(mb["dq"])}   # noqa: E731
    got = [b for b, _, _ in single_step_batches(ds, 2, bs, zero, (7, 1, 0))]
    want = list(ds.batches(bs, 2, rng_seed=7, shuffle=False, epochs=1, with_view=False, drop_last=False))
    assert len(got) == len(want) == -(-len(ds) // bs) and len(got[-1]["action"]) < bs
    for g, w in zip(got, want):
        assert g.keys() == w.keys()
        for k in w:
            np.testing.assert_array_equal(g[k], w[k], err_msg=k)
    assert len(list(single_step_batches(ds, 2, bs, zero, (7, 1, 0), max_batches=1))) == 1
    other = [b["views"] for b, _, _ in single_step_batches(ds, 2, bs, zero, (7, 1))]
    assert any(not np.array_equal(o, g["views"]) for o, g in zip(other, got))
    b, out, e = next(single_step_batches(ds, 2, bs, zero, (7, 1, 0)))
    np.testing.assert_allclose(e["trans_mm"], e["zero_trans_mm"])         # zero motion predicted: its error


def test_lr_decays_on_a_plateau_then_patience_stops_and_a_resumed_run_keeps_the_rate(data, tmp_path):
    """With a zero learning rate every validation error equals the first, so each evaluation after it is a
    plateau: patience 1 with 2 decays lowers the rate at the second and third evaluations and stops at the
    fourth. A run left at step 12 and resumed goes on at the lowered rate (replayed from its record) and
    ends the same way."""
    over = {"model.kind": "xyz", "train.learning_rate": 0.0, "train.steps": 40, "eval.every": 5,
            "train.patience": 1, "train.lr_decays": 2, "train.lr_decay_factor": 0.5, "checkpoint.every": 5}
    logs = []
    final = T.train(tiny_config(data, **over), str(tmp_path / "run"), progress=False, log=logs.append)
    assert final["stopped"] == "patience" and final["steps_run"] == 20 and final["lr_decays"] == [10, 15]
    assert sum("learning rate x0.25 from step 15" in m for m in logs) == 1
    wd = str(tmp_path / "cut")
    assert T.train(tiny_config(data, **over), wd, progress=False, log=lambda *a: None, max_steps=12) == {"step": 12}
    logs = []
    again = T.train(tiny_config(data, **over), wd, progress=False, log=logs.append)
    assert any("learning rate x0.5 (lowered at steps [10])" in m for m in logs)
    assert (again["steps_run"], again["lr_decays"], again["stopped"]) == (20, [10, 15], "patience")


def test_a_run_with_decays_is_the_run_without_until_its_first(data, tmp_path, monkeypatch):
    """Until its first decay, a run with train.lr_decays calls the very step of one without (no scale: a
    multiply by 1.0 already changes a larger model's rounding on the CPU), then the lowered rate's factor."""
    calls = []
    make = TL.make_train_step

    def recording(tcfg, mesh=None):
        step = make(tcfg, mesh)

        def wrapped(state, batch, lr_scale=None):
            calls.append(None if lr_scale is None else float(lr_scale))
            return step(state, batch, lr_scale)
        return wrapped

    monkeypatch.setattr(TL, "make_train_step", recording)
    over = {"model.kind": "xyz", "train.learning_rate": 0.0, "train.steps": 40, "eval.every": 5,
            "train.patience": 1, "train.lr_decays": 2, "train.lr_decay_factor": 0.5, "checkpoint.every": 5}
    final = T.train(tiny_config(data, **over), str(tmp_path / "run"), progress=False, log=lambda *a: None)
    assert final["lr_decays"] == [10, 15] and len(calls) == 20
    assert calls == [None] * 10 + [0.5] * 5 + [0.25] * 5


def test_plateau_rule_on_a_record():
    """`_plateau` after each `_select`: decays while some are left, each resetting the patience, then stops."""
    sel = {"best_step": None, "best_trans_mm": float("inf"), "best_rot_deg": float("nan"), "since_best": 0,
           "lr_scale": 1.0, "lr_decays": [], "history": []}
    got = []
    for step, err in [(1, 5.0), (2, 6.0), (3, 6.0), (4, 4.0), (5, 4.5), (6, 4.5), (7, 4.5), (8, 4.5)]:
        T._select(sel, step, err, 0.0)
        got.append(T._plateau(sel, 2, 1, 0.1))
    assert got == ["", "", "decay", "", "", "stop", "stop", "stop"]
    assert sel["lr_decays"] == [3] and sel["lr_scale"] == pytest.approx(0.1) and sel["best_step"] == 4
    assert T._plateau(dict(sel, since_best=9), 0, 1, 0.1) == ""         # no patience: never


def test_lr_scale_multiplies_the_update(data):
    """The step's lr_scale is the learning rate's factor: from one state and batch, 1.0 moves every parameter
    exactly as no scale does, 0.25 a quarter as far (Adam's update is linear in the rate)."""
    cfg = tiny_config(data, **{"model.kind": "xyz"})
    mcfg, tcfg = T.build_model_config(cfg), T.build_train_config(cfg)
    step = TL.make_train_step(tcfg)
    batch = next(TL.device_prefetch(Dataset(data, "train").batches(2, 2, rng_seed=0), 1))
    p0 = jax.device_get(TL.create_train_state(mcfg, tcfg, 0).params.variables["params"])
    moved = {}
    for name, scale in (("none", None), ("one", np.float32(1.0)), ("quarter", np.float32(0.25))):
        state, _ = step(TL.create_train_state(mcfg, tcfg, 0), batch, scale)
        moved[name] = jax.tree.map(lambda a, b: np.asarray(a, np.float64) - b, jax.device_get(
            state.params.variables["params"]), p0)
    for a, b, c in zip(*(jax.tree.leaves(moved[k]) for k in ("none", "one", "quarter"))):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(c, 0.25 * a, rtol=1e-4, atol=1e-6)   # f32 parameters: ulps of p + delta
    assert max(np.abs(a).max() for a in jax.tree.leaves(moved["none"])) > 1e-4     # the step moved them


def test_init_from_starts_a_new_run_from_the_selected_parameters(data, tmp_path):
    """train.init_from: a second run starts at step 0 from the first run's selected parameters (its
    validation at step 0 is the first run's best, recorded by that run), with a fresh optimizer; at a zero
    learning rate it keeps them exactly and selects step 0. A run cut right after its step-0 validation and
    resumed does not count that validation twice. A wrong folder or another model's run: one-line errors."""
    from experiments.checkpoint import BEST, restore_latest
    src = str(tmp_path / "src")
    first = T.train(tiny_config(data, **{"model.kind": "xyz", "train.steps": 15, "eval.every": 5,
                                         "checkpoint.every": 5}), src, progress=False, log=lambda *a: None)
    over = {"model.kind": "xyz", "train.init_from": src, "train.learning_rate": 0.0, "train.steps": 10,
            "eval.every": 5, "checkpoint.every": 5}
    wd = str(tmp_path / "second")
    logs = []
    out = T.train(tiny_config(data, **over, **{"train.leave_at": time.time() - 1}), wd, progress=False,
                  log=logs.append)
    assert out == {"step": 0} and any(f"(its step {first['step']})" in m for m in logs)
    final = T.train(tiny_config(data, **over), wd, progress=False, log=lambda *a: None)
    hist = final["validation_history"]
    assert [h[0] for h in hist] == [0, 5, 10] and final["steps_run"] == 10 and final["step"] == 0
    assert hist[0][1] == pytest.approx(first["trans_mm"], rel=1e-5) and final["init_from"] == src
    cfg = tiny_config(data, **{"model.kind": "xyz"})
    template = TL.create_train_state(T.build_model_config(cfg), T.build_train_config(cfg), 0)
    a = restore_latest(os.path.join(src, BEST), template)
    b = restore_latest(os.path.join(wd, "checkpoints"), template)
    assert int(a.step) == first["step"] and int(b.step) == 10
    for x, y in zip(jax.tree.leaves(a.params.variables), jax.tree.leaves(b.params.variables)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ConfigError, match="no run folder there"):
        tiny_config(data, **{"train.init_from": str(tmp_path / "nowhere")})
    with pytest.raises(ConfigError, match=r"^train.init_from=.*does not fit this run's model config: [^\n]*$"):
        T.train(tiny_config(data, **{**over, "model.xyz_hidden": "(16,16)"}), str(tmp_path / "third"),
                progress=False, log=lambda *a: None)


def test_lr_decay_from_best_goes_on_from_the_selected_parameters(data, tmp_path):
    """train.lr_decay_from='best': a decay puts the selected checkpoint's parameters and a fresh Adam into
    the run. A trained start (init_from, validated at step 0) and a rate of 1.0, which makes step 5 worse,
    keep step 0 the best, so patience 1 decays at step 5: the checkpoint written there holds step 0's
    parameters exactly and zero moments, with the step count at 5. With 'last' it holds step 5's own."""
    from experiments.checkpoint import BEST, restore_latest
    src = str(tmp_path / "src")
    T.train(tiny_config(data, **{"model.kind": "xyz", "train.steps": 10, "eval.every": 5, "checkpoint.every": 5}),
            src, progress=False, log=lambda *a: None)
    cfg = tiny_config(data, **{"model.kind": "xyz"})
    template = TL.create_train_state(T.build_model_config(cfg), T.build_train_config(cfg), 0)
    start = restore_latest(os.path.join(src, BEST), template)
    got = {}
    for mode in ("best", "last"):
        over = {"model.kind": "xyz", "train.init_from": src, "train.learning_rate": 1.0, "train.steps": 40,
                "eval.every": 5, "checkpoint.every": 5, "train.patience": 1, "train.lr_decays": 1,
                "train.lr_decay_from": mode}
        wd = str(tmp_path / mode)
        logs = []
        assert T.train(tiny_config(data, **over), wd, progress=False, log=logs.append, max_steps=5) == {"step": 5}
        assert any("learning rate x0.1 from step 5" in m for m in logs)
        with open(os.path.join(wd, "selection.json")) as f:
            assert json.load(f)["best_step"] == 0
        got[mode] = restore_latest(os.path.join(wd, "checkpoints"), template)
        assert int(got[mode].step) == 5
    for x, y in zip(jax.tree.leaves(start.params.variables), jax.tree.leaves(got["best"].params.variables)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert all(not np.any(np.asarray(x)) for x in jax.tree.leaves(got["best"].opt_state))
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in
               zip(jax.tree.leaves(start.params.variables), jax.tree.leaves(got["last"].params.variables)))
    with pytest.raises(ConfigError, match="lr_decay_from = 'first'"):
        tiny_config(data, **{"train.lr_decay_from": "first"})
    with pytest.raises(ConfigError, match="set --config.train.lr_decays=N"):
        tiny_config(data, **{"train.lr_decay_from": "best"})
