"""Tests for gphys_jax.metrics (hand-made predictions with known errors), experiments.evaluate end to
end on the tiny dataset with a checkpoint trained for two steps, and experiments.report."""
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from gphys_jax import geometry as geo
from gphys_jax import metrics as mx


# ----------------------------------------------------------------------------------------------
# metrics


def test_translation_error_reads_known_offsets():
    p = np.array([[0.1, -0.2, 0.03], [0.0, 0.0, 0.05]])
    np.testing.assert_allclose(mx.translation_error_mm(p + [0.010, 0, 0], p), [10.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(mx.translation_error_mm(p + [0.006, 0.008, 0], p), [10.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(mx.translation_error_mm(np.float32(p) + np.float32([0.003, 0, -0.004]), np.float32(p)),
                               [5.0, 5.0], atol=1e-4)


def test_rotation_error_reads_known_angles_sign_invariant():
    q0 = np.asarray(geo.quat_from_axis_angle(jnp.array([0.2, 0.5, 1.0]), jnp.asarray(1.1)), np.float64)
    dq = np.asarray(geo.quat_from_yaw(jnp.asarray(np.radians(5.0))), np.float64)
    w1, v1 = dq[0], dq[1:]
    w2, v2 = q0[0], q0[1:]
    q1 = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])   # dq * q0
    np.testing.assert_allclose(mx.rotation_error_deg(q1, q0), 5.0, atol=1e-4)
    np.testing.assert_allclose(mx.rotation_error_deg(-q1, q0), 5.0, atol=1e-4)
    np.testing.assert_allclose(mx.rotation_error_deg(q0, q0), 0.0, atol=1e-6)
    big = np.asarray(geo.quat_from_yaw(jnp.asarray(np.radians(170.0))))
    np.testing.assert_allclose(mx.rotation_error_deg(big, [1.0, 0, 0, 0]), 170.0, atol=1e-3)


def test_summaries_and_multistep():
    s = mx.summarize([1.0, 2.0, 3.0, 4.0])
    assert s["n"] == 4 and s["mean"] == 2.5 and s["median"] == 2.5
    np.testing.assert_allclose(s["std"], np.std([1, 2, 3, 4], ddof=1))
    np.testing.assert_allclose(s["ci95"], 1.96 * s["std"] / 2.0)
    assert mx.summarize([7.0])["std"] == 0.0
    assert mx.format_cell(s) == "2.50 ± 1.29" and mx.format_cell(None) == "—"
    N, T, O = 3, 4, 2
    gt = np.zeros((N, T, O, 3))
    pred = gt.copy()
    pred[..., 0] = 0.001 * np.arange(1, T + 1)[None, :, None]        # error grows 1 mm per step
    q = np.broadcast_to([1.0, 0, 0, 0], (N, T, O, 4))
    valid = np.array([[True, False]] * N)
    pred[:, :, 1] = 5.0                                                   # invalid object: ignored
    e = mx.multistep_errors(pred, q, gt, q, valid)
    np.testing.assert_allclose([d["mean"] for d in e["trans_mm"]], [1, 2, 3, 4], atol=1e-9)
    assert [d["n"] for d in e["trans_mm"]] == [N] * T
    np.testing.assert_allclose([d["mean"] for d in e["rot_deg"]], 0.0, atol=1e-9)


def test_displacement_gain_closed_form():
    rng = np.random.default_rng(0)
    t = rng.normal(size=(50, 3))
    t *= (0.01 + 0.05 * rng.random((50, 1))) / np.linalg.norm(t, axis=1, keepdims=True)   # 1-6 cm
    side = np.cross(t, rng.normal(size=(50, 3)))                                          # perpendicular
    side *= 0.003 / np.linalg.norm(side, axis=1, keepdims=True)                           # 3 mm
    g = mx.displacement_gain(0.5 * t + side, t)
    assert g["n"] == 50
    np.testing.assert_allclose(g["gain"], 0.5, atol=1e-9)
    np.testing.assert_allclose(g["across_mm"], 3.0, atol=1e-9)
    np.testing.assert_allclose(g["along_mm"], 0.5 * g["true_mm"], atol=1e-9)
    np.testing.assert_allclose(g["true_mm"], 1000 * np.linalg.norm(t, axis=1).mean(), atol=1e-9)
    # objects that did not move (under min_mm) are left out; the opposite motion has gain -1
    still = np.zeros((5, 3)) + 0.001
    g2 = mx.displacement_gain(np.concatenate([-t, still + 1.0]), np.concatenate([t, still]))
    assert g2["n"] == 50 and abs(g2["gain"] + 1.0) < 1e-9
    assert mx.displacement_gain(t, 0 * t)["n"] == 0


# ----------------------------------------------------------------------------------------------
# evaluate CLI end to end


@pytest.fixture(scope="module")
def tiny_run(tiny_model_data, tmp_path_factory):
    """The tiny dataset and an 'xyz' model trained two steps by the train CLI (which also writes
    its config, TensorBoard events and a final evaluation: checked here)."""
    data = tiny_model_data
    wd = tmp_path_factory.mktemp("eval") / "wd_xyz"
    p = subprocess.run([sys.executable, "-m", "experiments.train", "--config", "experiments/configs/tiny.py",
                        f"--config.data.path={data}", "--config.model.kind=xyz", "--config.train.steps=2",
                        "--config.train.log_every=1", "--config.checkpoint.every=1", "--config.checkpoint.keep=1",
                        "--config.eval.num_views=(2,)", "--workdir", str(wd)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    fm = json.loads((wd / "final_metrics.json").read_text())
    assert {"trans_mm", "zero_motion_trans_mm", "rot_deg", "zero_motion_rot_deg"} <= set(fm), fm
    assert np.isfinite(fm["trans_mm"]) and fm["zero_motion_trans_mm"] > 0
    assert (wd / "config.json").exists() and any(f.startswith("events") for f in os.listdir(wd / "tb"))
    assert sorted(d for d in os.listdir(wd / "checkpoints") if d.isdigit()) == ["2"]   # keep=1
    return data, wd


def test_evaluate_cli_end_to_end(tiny_run, tmp_path):
    data, wd = tiny_run
    out = tmp_path / "eval"
    cmd = [sys.executable, "-m", "experiments.evaluate", "--config", "experiments/configs/tiny.py",
           f"--config.data.path={data}", "--config.model.kind=xyz", "--checkpoint", str(wd), "--out", str(out),
           "--views", "1", "--figures", "1"]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "eval.json").read_text())
    assert res["meta"]["kind"] == "xyz" and res["meta"]["step"] == 2
    d = res["datasets"]["test"]
    from envs.dataset import Dataset
    ds = Dataset(str(data), "test")
    n_obj = int(sum(ds.trajectory(i)["obj_valid"].sum() for i in range(ds.n_trajectories))) * ds.n_steps
    s = d["single_step"]["1"]
    assert s["num_examples"] == len(ds) and s["trans_mm"]["n"] == n_obj        # the whole test split
    assert np.isfinite(s["trans_mm"]["mean"]) and s["rot_deg"]["mean"] >= 0
    ms = d["multistep"]["1"]
    assert len(ms["skip"]["trans_mm"]) == ds.n_steps and ms["pose_model"]
    # the zero-motion baseline after each push: the true distance travelled from the start, computed here
    moved = [np.linalg.norm(ds.trajectory(i)["obj_pos"][1:] - ds.trajectory(i)["obj_pos"][:1], axis=-1)[:, ds.trajectory(i)["obj_valid"]]
             for i in range(ds.n_trajectories)]
    for t in range(ds.n_steps):
        want = 1000 * np.mean(np.concatenate([m[t] for m in moved]))
        assert abs(ms["zero"]["trans_mm"][t]["mean"] - want) < 1e-3 * max(want, 1.0)
    md = (out / "eval.md").read_text()
    assert "Table 2" in md and "position (mm)" in md and "n examples" in md
    # errors.npz: every example's errors, the same numbers the summaries were made of
    z = np.load(out / "errors.npz")
    sha = ds.manifest["trajectories_sha256"]           # the set is named by what it holds (compare pairs by it)
    assert len(sha) == 64 and str(z["sha|test"]) == sha == res["datasets"]["test"]["trajectories_sha256"]
    e1 = z["test|1|single|trans_mm"]
    assert e1.shape == (n_obj,) and z["test|1|single|traj"].shape == (n_obj,)
    np.testing.assert_allclose(e1.mean(), s["trans_mm"]["mean"], rtol=1e-9)
    dpt, dpp = z["test|1|single|dp_true"], z["test|1|single|dp_pred"]         # the raw vectors (metres)
    assert dpt.shape == dpp.shape == (n_obj, 3)
    np.testing.assert_allclose(1000 * np.linalg.norm(dpt, axis=1), z["test|1|single|zero_trans_mm"], rtol=1e-5)
    np.testing.assert_allclose(1000 * np.linalg.norm(dpp - dpt, axis=1), e1, rtol=1e-4, atol=1e-3)
    assert s["gain"] == mx.displacement_gain(dpp, dpt) and "gain along true motion" in md
    em = z["test|1|multi|skip_trans_mm"]
    assert em.shape == (n_obj // ds.n_steps, ds.n_steps)
    np.testing.assert_allclose(em.mean(0), [c["mean"] for c in ms["skip"]["trans_mm"]], rtol=1e-9)
    from experiments import compare
    # against a copy whose every translation error is 1 mm larger (and rotation errors the same): compare pairs
    # this evaluation's examples and reads its arrays (mean_a: the run's own summary), the shift exactly
    shifted = {k: (v + 1.0 if k.count("|") == 3 and k.endswith("trans_mm") and "|zero_" not in k else v)
               for k, v in z.items()}
    np.savez(tmp_path / "shifted.npz", **shifted)
    rows = {r["metric"]: r for r in compare.compare(str(out / "errors.npz"), str(tmp_path / "shifted.npz"))}
    assert rows["test 1v single step trans_mm"]["mean_a"] == pytest.approx(s["trans_mm"]["mean"])
    assert rows["test 1v single step rot_deg"]["diff"] == 0.0
    for m, r in rows.items():
        want = 1.0 if m.split(" (")[0].endswith("trans_mm") else 0.0
        assert r["diff"] == pytest.approx(want) and r["lo"] == pytest.approx(want) == r["hi"], (m, r)
    pngs = sorted(f for f in os.listdir(out) if f.endswith(".png"))
    assert "fig2_test.png" in pngs and "multistep_test_1v.png" in pngs
    for f in pngs:
        assert f"]({f})" in md and (out / f).stat().st_size > 1000

    # report: two evaluations (pretend the second is another model) -> combined tables and figures
    from experiments import report
    other = json.loads((out / "eval.json").read_text())
    other["meta"]["kind"] = "2d-multiview"
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "eval.json").write_text(json.dumps(other))
    report.main(["--results", str(out), str(tmp_path / "b"), "--out", str(tmp_path / "rep")])
    rmd = (tmp_path / "rep" / "results.md").read_text()
    assert "| XYZ | 2D-multiview |" in rmd.replace("Setting | Metric | ", "")
    assert (tmp_path / "rep" / "fig2_test.png").exists()
    # 1- and 2-object evaluations both name their set 'test': each keeps its own multi-step table and figures
    # (the 2026-12-20 GPU report showed the 1-object curves replaced by the 2-object ones)
    two = json.loads((out / "eval.json").read_text())
    n0 = two["meta"]["n_objects"]
    n1 = two["meta"]["n_objects"] = 3 - n0 if n0 in (1, 2) else 1
    two["datasets"]["test"]["n_objects"] = n1                                  # its own test set's count
    for c in two["datasets"]["test"]["multistep"]["1"]["skip"]["trans_mm"]:
        c["mean"] = 777.0
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "eval.json").write_text(json.dumps(two))
    report.main(["--results", str(out), str(tmp_path / "c"), "--out", str(tmp_path / "rep2")])
    rmd = (tmp_path / "rep2" / "results.md").read_text()
    orig = rmd.split(f"### test_{n0}obj: 1 view")[1].split("###")[0]
    changed = rmd.split(f"### test_{n1}obj: 1 view")[1].split("###")[0]
    assert "777.00" in changed and "777.00" not in orig
    for f in (f"multistep_test_{n0}obj_1v.png", f"multistep_test_{n1}obj_1v.png", f"fig2_test_{n0}obj.png",
              f"fig2_test_{n1}obj.png"):
        assert (tmp_path / "rep2" / f).exists(), f


def test_evaluate_cli_bad_input_is_one_line(tiny_run):
    data, wd = tiny_run
    base = [sys.executable, "-m", "experiments.evaluate", "--config", "experiments/configs/tiny.py"]
    p = subprocess.run(base + ["--checkpoint", str(wd), "--boxes", "magic"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--boxes" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--checkpoint" in p.stderr
    from envs.dataset import Dataset
    n_cam = Dataset(str(data), "test").n_cameras
    p = subprocess.run(base + [f"--config.data.path={data}", "--checkpoint", str(wd), "--views", f"{n_cam + 1},1",
                               "--out", str(wd / "eval_too_many_views")], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-2000:]
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert len(err) == 1 and f"--views {n_cam + 1}: the test set" in err[0] and f"has {n_cam} cameras" in err[0], err
    assert not (wd / "eval_too_many_views").exists()


def test_quickstart_headline_is_the_number_eval_md_shows(tiny_run, tmp_path, capsys):
    """The quickstart's last line is eval.md's single-step translation error (first set, first views,
    the same rounding); evaluation draws a progress bar per evaluation."""
    from envs import cli
    from experiments import evaluate as ev
    from experiments import quickstart
    data, wd = tiny_run
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={data}"])
    out = tmp_path / "eval"
    res = ev.evaluate_checkpoint(config, str(wd), str(out), views=[1], multistep=False, n_figure=0,
                                 log=lambda *a: None, progress=True)
    assert "single step, 1 views" in capsys.readouterr().err                     # the tqdm bar
    line = quickstart.headline(res, str(out))
    mean = res["datasets"]["test"]["single_step"]["1"]["trans_mm"]["mean"]
    assert f"translation error {mean:.2f} mm" in line and line.endswith(str(out / "eval.md"))
    row = next(r for r in (out / "eval.md").read_text().splitlines() if "position (mm)" in r)
    assert f"{mean:.2f} ±" in row, row


# Tables 1-3 of the paper as printed (position mm, then orientation degrees; columns XYZ, 2D-multiview,
# ours-depth, ours): the text report.PAPER is transcribed from, to catch a mistyped or misplaced number.
PAPER_TEXT = """
table1 | 3views + gt-bbox             | 17.68 17.72 12.38 9.02  | 6.13 7.68 5.79 5.62
table1 | 1view + gt-bbox              | 17.68 17.60 12.26 9.80  | 6.13 7.85 5.96 5.84
table2 | 3views + gt-bbox             | 13.9 13.9 8.30 7.12     | 10.3 11.7 3.90 3.94
table2 | 3views + gt-bbox + varfinger | 19.4 23.2 13.6 12.5     | 11.4 12.8 4.06 4.07
table3 | 3views + est-bbox            | 18.24 17.88 17.60 14.56 | 10.03 7.62 6.94 6.76
"""


def test_paper_numbers_and_settings():
    from experiments import report
    want = {}
    for line in PAPER_TEXT.strip().splitlines():
        table, row, pos, rot = (x.strip() for x in line.split("|"))
        want.setdefault(table, {})[row] = {k: (float(p), float(r)) for k, p, r in
                                           zip(("xyz", "2d-multiview", "ours-depth", "ours"), pos.split(), rot.split())}
    assert report.PAPER == want
    meta = {"boxes": "gt", "n_objects": 1}
    assert report._setting(meta, "test", "3") == ("table1", "3views + gt-bbox")
    assert report._setting(meta, "test", "1") == ("table1", "1view + gt-bbox")
    assert report._setting({"boxes": "detected", "n_objects": 1}, "test", "3") == ("table3", "3views + est-bbox")
    assert report._setting({"boxes": "gt", "n_objects": 2}, "varfinger", "3") == ("table2", "3views + gt-bbox + varfinger")


def test_figure_rows_of_one_kind_name_their_run():
    """Two seeds of one kind get their run folder in Figure 2's row label; a kind run once keeps its plain label."""
    from experiments import report
    meta = lambda kind, run, boxes="gt": {"kind": kind, "boxes": boxes, "checkpoint": f"/x/runs/{run}/"}
    results = [{"meta": meta("ours", "1obj_ours_s0")}, {"meta": meta("ours", "1obj_ours_s1")},
               {"meta": meta("xyz", "1obj_xyz_s0")}, {"meta": meta("ours", "1obj_ours_s0", "detected")}]
    assert [report._run_tag(r["meta"], results) for r in results] == [" [1obj_ours_s0]", " [1obj_ours_s1]", "", ""]


def test_footprint_image_colours():
    from experiments import report
    pts = [np.stack(np.meshgrid(*[np.arange(-2, 3) * 0.01] * 2, [0.0], indexing="ij"), -1).reshape(-1, 3)]
    ident = np.array([[1.0, 0, 0, 0]])
    img = report.footprint_image(pts, 0.01, np.zeros((1, 3)), ident, np.array([[0.02, 0, 0]]), ident,
                                 (-0.06, 0.06, -0.06, 0.06))
    cols = {tuple(c) for c in img.reshape(-1, 3)}
    assert {(220, 30, 30), (30, 170, 30), (0, 0, 0), (255, 255, 255)} <= cols
    # the predicted footprint is shifted +x: green on the right, red on the left (x to the right)
    red = np.argwhere(np.all(img == (220, 30, 30), -1))[:, 1].mean()
    green = np.argwhere(np.all(img == (30, 170, 30), -1))[:, 1].mean()
    assert green > red


def test_single_step_pads_the_last_batch_one_compilation(tiny_run):
    """A split that is not a multiple of the batch is padded (one shape, one jit trace), and the
    padding is dropped: per-example results equal one big batch's ('xyz' reads no views, so the
    per-batch view draws cannot differ)."""
    from envs import cli
    from envs.dataset import Dataset
    from experiments import evaluate as ev
    data, wd = tiny_run
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={data}",
                                "--config.model.kind=xyz"])
    params, _ = ev.load_checkpoint(config, str(wd))
    ds = Dataset(str(data), "train")                 # the tiny test split is 2 examples
    n = len(ds)
    bs = next(b for b in (3, 4, 5, 7) if n % b)
    assert n > bs, (n, bs)
    before = ev._single_fn._cache_size()
    small = ev.single_step(params, ds, 2, bs)
    assert ev._single_fn._cache_size() - before == 1            # every batch, the short last one included
    big = ev.single_step(params, ds, 2, n)
    assert small["num_examples"] == big["num_examples"] == n
    for k in ("trans_mm", "rot_deg", "zero_trans_mm"):
        assert small[k]["n"] == big[k]["n"]
        np.testing.assert_allclose(small[k]["mean"], big[k]["mean"], rtol=1e-5)
    assert list(ev._pad_rows(np.arange(5, 7), 4)) == [5, 6, 6, 6] and list(ev._pad_rows(np.arange(4), 4)) == [0, 1, 2, 3]


def test_checkpoint_brings_the_model_keys_it_was_trained_with(tiny_run):
    """An evaluation config that differs from the run's config.json in keys that change no parameter
    shape (xyz_push_frame) or in the kind gets the trained values, one log line each; evaluation-time
    keys (boxes, rollout_background) stay as given; so do the image size and object count it was trained on; another
    scene grid is a one-line error."""
    from envs import cli
    from experiments import evaluate as ev
    data, wd = tiny_run                            # trained as kind xyz, xyz_push_frame False
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={data}",
                                "--config.model.xyz_push_frame=True", "--config.model.rollout_background=True"])
    assert config.model.kind == "ours"
    lines = []
    params, step = ev.load_checkpoint(config, str(wd), "gt", log=lines.append)
    assert step == 2 and params.config.kind == "xyz" and params.config.xyz_push_frame is False
    assert params.config.rollout_background is True and params.config.boxes == "gt"
    assert len(lines) == 2 and any("model.kind = 'xyz' as trained" in s for s in lines), lines
    assert ev.adopt_trained_model(config, str(wd / "checkpoints"), log=lines.append) == []   # now in line
    trained_size = tuple(config.data.image_size)
    config.data.image_size = (2 * trained_size[0], 2 * trained_size[1])     # e.g. a 64x64 run, a 128x128 config
    assert ev.adopt_trained_model(config, str(wd), log=lines.append) == ["image_size"]
    assert tuple(config.data.image_size) == trained_size and "data.image_size" in lines[-1], lines[-1]
    trained_n = int(config.data.n_objects)
    config.data.n_objects = trained_n + 1                                    # e.g. a 1-object config, a 2-object run
    assert ev.adopt_trained_model(config, str(wd), log=lines.append) == ["n_objects"]
    assert config.data.n_objects == trained_n and "data.n_objects" in lines[-1], lines[-1]
    config.data.voxel_size = 2 * config.data.voxel_size
    with pytest.raises(cli.ConfigError, match="another scene grid.*data.voxel_size"):
        ev.load_checkpoint(config, str(wd))


def test_multi_step_variants_of_a_3d_kind(tiny_model_data):
    """A 3D feature kind is unrolled with skip connections, without, with skip + the rollout
    background, and with skip and ground-truth masks; all share the first push (and skip = no skip
    on the second: the first re-crop is the same); eq. 4's masks are the detector's unless the
    ablation says otherwise (the gt-mask rollout is a separate perception with obj_occ, and differs
    from the second push on); a config with the background on has no separate background variant, and
    without gt masks no gt-mask variant."""

    from envs import cli
    from envs.dataset import Dataset
    from experiments import evaluate as ev
    from experiments import train
    from gphys_jax import model as M
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", f"--config.data.path={tiny_model_data}"])
    params = M.init_params(train.build_model_config(config), 0)
    ds = Dataset(str(tiny_model_data), "test")
    res, _ = ev.multi_step(params, ds, 2, 4, n_figure=0)
    assert {"skip", "noskip", "skip_bg", "skip_gtmask"} <= set(res) and not res["pose_model"]
    per = res["_per_example"]
    for v in ("noskip", "skip_bg", "skip_gtmask"):
        np.testing.assert_allclose(per[f"{v}_trans_mm"][:, 0], per["skip_trans_mm"][:, 0], rtol=1e-6)
    np.testing.assert_allclose(per["noskip_trans_mm"][:, 1], per["skip_trans_mm"][:, 1], rtol=1e-5)
    assert np.abs(per["skip_gtmask_trans_mm"][:, 1] - per["skip_trans_mm"][:, 1]).max() > 1e-4   # masks matter
    # the detector's masks: the ground-truth occupancy (emptied here) changes only the ablation's rollout
    a = ds.trajectory(0)
    obs = {k: v[None] for k, v in ev.initial_observation(ds, a, 0, 2, 0).items()}
    acts = np.asarray(a["action"], np.float32)[None]
    variants = ("skip", "noskip", "skip_bg", "skip_gtmask")
    real = ev._multi_fn(params, None, obs, acts, variants)
    empty = ev._multi_fn(params, None, dict(obs, obj_occ=np.zeros_like(obs["obj_occ"])), acts, variants)
    for v, r, e in zip(variants, real, empty):
        same = np.array_equal(np.asarray(r["pos"]), np.asarray(e["pos"]))
        assert same == (v != "skip_gtmask"), v
    on = params.with_config(rollout_background=True)
    res_on, _ = ev.multi_step(on, ds, 2, 4, n_figure=0, gt_masks=False)
    assert "skip_bg" not in res_on and "skip_gtmask" not in res_on
    np.testing.assert_allclose(res_on["_per_example"]["skip_trans_mm"], per["skip_bg_trans_mm"], rtol=1e-5)
    # with the background on in the config, 'skip_nobg' is the paper's eq. 4 form: the other config's skip
    np.testing.assert_allclose(res_on["_per_example"]["skip_nobg_trans_mm"], per["skip_trans_mm"], rtol=1e-5)
    assert np.abs(per["skip_bg_trans_mm"][:, 1:] - per["skip_trans_mm"][:, 1:]).max() > 1e-4   # it changes rollouts


def test_control_closed_loop_with_a_trained_checkpoint(tiny_run, tmp_path):
    """experiments.control loads a train workdir (its config.json and latest Orbax step: load_model),
    plans with the trained model and executes in MuJoCo; the checkpoints/ folder works as --checkpoint
    too, and a folder that is not a workdir is a ConfigError naming it."""
    from envs.cli import ConfigError
    from experiments import control
    _, wd = tiny_run
    params, _, rollout_fn = control.load_model(str(wd / "checkpoints"))
    assert params.config.kind == "xyz"
    from gphys_jax.unroll import rollout
    assert rollout_fn is rollout   # the skip-connection rollout for H > 1, not a one-step chain
    out = tmp_path / "ctl"
    argv = ["--config", "experiments/configs/control_1obj.py", "--checkpoint", str(wd),   # runs its kind, xyz
            "--config.episodes=1", "--config.num_views=1", "--config.max_steps=2", "--config.num_videos=0",
            "--config.planner.num_candidates=64", "--config.settle_s=0.2", "--out", str(out), "--no_progress"]
    hw = tuple(params.config.image_hw)
    with pytest.raises(ConfigError, match=r"trained on \(%d, %d\) images; the config renders \(40, 40\)" % hw):
        control.main(argv + ["--config.image_size=(40,40)"])
    control.main(argv + [f"--config.image_size=({hw[0]},{hw[1]})"])
    # planner.rollout_background: -1 keeps the trained setting, 0/1 switch it for the rollouts
    from envs import cli
    base = ["--config", "experiments/configs/control_1obj.py", f"--config.image_size=({hw[0]},{hw[1]})"]
    for flag, want in ((-1, params.config.rollout_background), (1, True), (0, False)):
        c, _ = cli.parse_args(base + [f"--config.planner.rollout_background={flag}"])
        assert control.make_model("xyz", c, str(wd)).params.config.rollout_background is want
    with pytest.raises(ConfigError, match="rollout_background"):
        cli.parse_args(base + ["--config.planner.rollout_background=2"])
    res = json.loads((out / "results.json").read_text())
    ep = res["episodes"]["xyz"][0]
    assert res["checkpoint"] == str(wd) and 1 <= ep["steps"] <= 2 and len(ep["plan_s"]) == ep["steps"]
    assert np.isfinite(ep["final_dist"]) and res["aggregate"]["xyz"]["episodes"] == 1
    with pytest.raises(ConfigError, match="no config.json"):
        control.load_model(str(tmp_path))
    bare = tmp_path / "bare"   # a workdir whose checkpoints were deleted: says so, creates nothing
    bare.mkdir()
    (bare / "config.json").write_text((wd / "config.json").read_text())
    with pytest.raises(ConfigError, match="no checkpoint under .*bare.checkpoints"):
        control.load_model(str(bare))
    from experiments import evaluate
    from experiments.checkpoint import run_config
    with pytest.raises(ConfigError, match="no checkpoint in .*bare.checkpoints"):
        evaluate.load_checkpoint(run_config(str(bare)), str(bare), log=lambda *a: None)
    assert sorted(os.listdir(bare)) == ["config.json"]


def test_report_detection_rows_name_objects_and_boxes(tmp_path):
    """The detection table tells a 1-object from a 2-object set and a gt-box from a detected-box evaluation."""
    from experiments import report
    stat = lambda m: {"mean": m, "std": 1.0, "ci95": 0.5, "median": m, "n": 10}
    def res(n_obj, boxes, ap):
        return {"meta": {"kind": "ours", "boxes": boxes, "n_objects": n_obj, "step": 1},
                "datasets": {"test": {"single_step": {"3": {"trans_mm": stat(20.0), "rot_deg": stat(5.0)}},
                                      "detection": {"3": {"num_gt": 10 * n_obj, "ap@0.25": ap, "ap@0.5": ap / 2,
                                                          "mask_iou": 0.5}}}}}
    ms = lambda m: {"trans_mm": [stat(m), stat(m + 1)], "rot_deg": [stat(1.0), stat(2.0)]}
    with_ms = res(1, "gt", 0.7)
    with_ms["datasets"]["test"]["multistep"] = {"3": {"pose_model": False, "skip": ms(10.0), "noskip": ms(11.0),
                                                      "skip_gtmask": ms(8.0)}}
    report.build_report([with_ms], str(tmp_path / "ms"), figures=False)
    md = (tmp_path / "ms" / "results.md").read_text()
    assert "| ours (skip) | mm | 10.00 ± 1.00 | 11.00 ± 1.00 |" in md
    assert "| ours (skip, gt masks) | mm | 8.00 ± 1.00 | 9.00 ± 1.00 |" in md
    report.build_report([res(2, "gt", 0.9), res(1, "detected", 0.8), res(1, "gt", 0.7)], str(tmp_path), figures=False)
    det = (tmp_path / "results.md").read_text().split("## 3D detection")[1].split("## ")[0]
    rows = [r for r in det.splitlines() if r.startswith("| ours")]
    assert rows == ["| ours | 1 | test | 3 | detected boxes | 0.800 | 0.400 | 0.500 | 10 |",
                    "| ours | 1 | test | 3 | gt boxes | 0.700 | 0.350 | 0.500 | 10 |",
                    "| ours | 2 | test | 3 | gt boxes | 0.900 | 0.450 | 0.500 | 20 |"]


def test_evaluate_on_more_objects_than_trained(tiny_run, tiny_three_object_data, tmp_path):
    """A 2-object run on a 3-object test set (issue 48): it runs (the object padding is raised to the set's
    count), every valid object of every push is an example, and the pushed object (the dataset's
    `target`) and the others are reported apart, in eval.json, eval.md, errors.npz and the paired
    comparison."""
    from envs.dataset import Dataset
    from experiments import compare
    from experiments import evaluate as ev
    from envs import cli
    data, wd = tiny_run
    config, _ = cli.load_config_file("experiments/configs/tiny.py")
    config.data.path = str(data)
    config.model.kind = "xyz"
    out = tmp_path / "eval3"
    res = ev.evaluate_checkpoint(config, str(wd), str(out), data=str(tiny_three_object_data), views=(1,),
                                 n_figure=0, progress=False, gt_masks=False, log=lambda *a: None)
    ds = Dataset(str(tiny_three_object_data), "test")
    assert ds.n_objects == 3 and res["meta"]["n_objects"] == 2
    d = res["datasets"]["test"]
    assert d["n_objects"] == 3
    s = d["single_step"]["1"]
    assert s["trans_mm"]["n"] == 3 * len(ds)
    assert s["pushed_trans_mm"]["n"] == len(ds) and s["others_trans_mm"]["n"] == 2 * len(ds)
    z = np.load(out / "errors.npz")
    e, pushed = z["test|1|single|trans_mm"], z["test|1|single|pushed"]
    tgt = [ds.trajectory(i)["target"] for i in range(ds.n_trajectories)]
    assert pushed.sum() == sum(len(t) for t in tgt)
    np.testing.assert_allclose(e[pushed].mean(), s["pushed_trans_mm"]["mean"], rtol=1e-9)
    np.testing.assert_allclose(e[~pushed].mean(), s["others_trans_mm"]["mean"], rtol=1e-9)
    ms = d["multistep"]["1"]["skip"]
    assert len(ms["pushed_trans_mm"]) == ds.n_steps and ms["others_trans_mm"][0]["n"] >= 1
    md = (out / "eval.md").read_text()
    assert "Tested on another number of objects" in md and "trained on 2, tested on 3 objects" in md
    assert "pushed object (mm)" in md and "other objects (mm)" in md and "mm, pushed" in md
    rows = {r["metric"] for r in compare.compare(str(out / "errors.npz"), str(out / "errors.npz"))}
    assert "test 1v single step trans_mm (pushed object)" in rows and "test 1v push 1 skip_trans_mm (other objects)" in rows


def test_control_on_more_objects_than_trained(tiny_run, tmp_path):
    """experiments.control with a 2-object checkpoint in a 3-object scene (issue 48): the model's object
    padding is raised to the scene's count, and the episode plans and pushes every object's goal."""
    from experiments import control
    _, wd = tiny_run
    params, _, _ = control.load_model(str(wd))
    assert params.config.num_objects == 2
    hw = tuple(params.config.image_hw)
    out = tmp_path / "ctl3"
    control.main(["--config", "experiments/configs/control_1obj.py", "--checkpoint", str(wd), "--config.n_objects=3",
                  "--config.episodes=1", "--config.num_views=1", "--config.max_steps=1", "--config.num_videos=0",
                  "--config.planner.num_candidates=16", "--config.settle_s=0.2", f"--config.image_size=({hw[0]},{hw[1]})",
                  "--out", str(out), "--no_progress"])
    res = json.loads((out / "results.json").read_text())
    assert res["n_objects"] == 3 and res["complete"]
    (ep,) = res["episodes"]["xyz"]
    assert ep["failure"] is None and ep["steps"] == 1 and len(ep["goals"]) == len(ep["objects"]) == 3, ep
    assert np.isfinite(ep["final_dist"]) and ep["final_dist"] != ep["initial_dist"]    # it pushed something
