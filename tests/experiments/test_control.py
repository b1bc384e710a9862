"""experiments.control: Wilson interval, goal projection, and a 1-episode MuJoCo closed loop end to end."""
import json
import os

import numpy as np
import pytest

from experiments import control


def test_wilson_interval():
    lo, hi = control.wilson_interval(43, 50)
    assert 0.73 < lo < 0.76 and 0.92 < hi < 0.95
    assert control.wilson_interval(0, 10)[0] == 0.0
    assert control.wilson_interval(10, 10)[1] == 1.0


def test_project_points_centre():
    K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0, 0, 1]                         # camera at z = 1 looking down -z
    uv, ok = control.project_points(K, T, np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    np.testing.assert_allclose(uv, [[32, 32], [42, 32]], atol=1e-6)
    assert ok.all()


def test_one_episode_closed_loop_writes_results(tmp_path, capsys):
    out = str(tmp_path / "ctl")
    argv = ["--config", "experiments/configs/control_1obj.py", "--config.model=analytic", "--config.episodes=1",
            "--config.image_size=(64,64)", "--config.num_views=1", "--config.max_steps=3",
            "--config.num_videos=1", "--config.planner.num_candidates=128", "--config.settle_s=0.2",
            "--out", out, "--no_progress"]
    control.main(argv)
    printed = capsys.readouterr().out.splitlines()
    assert f"writing to {out}" in printed[0] and "analytic (reference, no --checkpoint)" in printed[0]
    assert printed[-1] == f"control: wrote {os.path.join(out, 'results.json')} and table4.md"
    res = json.load(open(os.path.join(out, "results.json")))
    agg = res["aggregate"]["analytic"]
    assert agg["episodes"] == 1 and 0.0 <= agg["success_rate"] <= 1.0
    ep = res["episodes"]["analytic"][0]
    assert ep["final_dist"] < ep["initial_dist"]          # the pushes made progress
    assert len(ep["plan_s"]) == ep["steps"] >= 1
    table = open(os.path.join(out, "table4.md")).read()
    assert "success rate, 1 object" in table and "analytic" in table
    assert os.path.isfile(os.path.join(out, ep["video"])) and os.path.isfile(os.path.join(out, ep["paths_png"]))
    from PIL import Image
    gif = Image.open(os.path.join(out, ep["video"]))      # the GIF films the arm's pushes at 256 px
    assert gif.size == (control.VIDEO_SIZE,) * 2 and gif.n_frames > 2 * ep["steps"] + 1


def test_tighter_distances_continue_the_episode_a_5cm_run_makes(tmp_path):
    """report_dists: the episode goes on past success_dist towards 2 cm, and what it records for 5 cm
    (success, pushes, final distance, trace) is the episode a run stopping at 5 cm makes."""
    from experiments import control
    base = ["--config", "experiments/configs/control_1obj.py", "--config.model=analytic", "--config.episodes=1",
            "--config.image_size=(48,48)", "--config.num_views=1", "--config.max_steps=4", "--config.num_videos=0"]
    runs = {}
    for name, extra in (("5cm", []), ("2cm", ["--config.report_dists=(0.02,0.03)"])):
        control.main(base + extra + ["--out", str(tmp_path / name), "--no_progress"])
        runs[name] = json.load(open(tmp_path / name / "results.json"))["episodes"]["analytic"][0]
    short, long = runs["5cm"], runs["2cm"]
    assert set(long["reached"]) == {"2 cm", "3 cm", "5 cm"} and set(short["reached"]) == {"5 cm"}
    for k in ("success", "steps", "final_dist", "initial_dist"):
        assert short[k] == long[k], k
    assert long["trace"][:short["pushes_run"]] == short["trace"]
    assert short["success"] and long["pushes_run"] > short["pushes_run"]   # episode 0 goes on past 5 cm
    r = [v for v in (long["reached"][k] for k in ("2 cm", "3 cm", "5 cm")) if v is not None]
    assert r == sorted(r, reverse=True)          # a tighter distance needs at least as many pushes
    assert control.reached_within(0.06, [0.04, None, 0.01], [0.05, 0.02]) == {"2 cm": 3, "5 cm": 1}
    assert control.reached_within(0.01, [], [0.05]) == {"5 cm": 0}


def test_config_errors():
    from envs.cli import ConfigError
    with pytest.raises(ConfigError):
        control.main(["--config", "experiments/configs/control_1obj.py", "--config.model=ours"])   # no checkpoint
    with pytest.raises(ConfigError):
        control.main(["--config", "experiments/configs/control_2obj.py", "--config.planner.method=foo"])


def _fake_workdir(path, kind):
    """A folder with the config.json an experiments.train run of `kind` writes (enough for the model
    choice; no checkpoint)."""
    os.makedirs(path)
    json.dump({"model": {"kind": kind}, "data": {"image_size": [64, 64]}}, open(os.path.join(path, "config.json"), "w"))
    return str(path)


def _pasted(fix: str) -> list[str]:
    """A suggested fix as bash reads it: a syntax error fails (bash -n), else the words bash passes on."""
    import shlex
    import subprocess
    p = subprocess.run(["bash", "-n", "-c", f"python -m experiments.control {fix}"], capture_output=True, text=True)
    assert p.returncode == 0, (fix, p.stderr)
    return shlex.split(fix)


def test_checkpoint_runs_its_own_kind_and_disagreeing_models_are_errors(tmp_path):
    from envs import cli
    from envs.cli import ConfigError
    wd = _fake_workdir(tmp_path / "xyz_run", "xyz")
    base = ["--config", "experiments/configs/control_1obj.py"]
    cfg, _ = cli.parse_args(base)
    assert cfg.model == "analytic"                                  # the config file's default ...
    assert control.resolve_models(cfg, wd, explicit=False) == ["xyz"] and cfg.model == "xyz"   # ... yields
    cfg, _ = cli.parse_args(base + ["--config.model=analytic,xyz"])
    assert control.resolve_models(cfg, wd, explicit=True) == ["analytic", "xyz"]
    cfg, _ = cli.parse_args(base)
    assert control.resolve_models(cfg, None, explicit=False) == ["analytic"]      # no checkpoint: reference
    cfg, _ = cli.parse_args(base + ["--config.model=ours"])
    with pytest.raises(ConfigError, match=r"names 'ours' but .*xyz_run holds a 'xyz' model") as e:
        control.resolve_models(cfg, wd, explicit=True)
    fix = str(e.value).split("pass ")[1]
    c2, _ = cli.parse_args(base + _pasted(fix))
    assert control.resolve_models(c2, wd, explicit=True) == ["xyz"]
    cfg, _ = cli.parse_args(base + ["--config.model=analytic"])
    with pytest.raises(ConfigError, match="would go unused") as e:
        control.resolve_models(cfg, wd, explicit=True)
    fix = str(e.value).split("pass ")[1].split(" or drop")[0]
    c2, _ = cli.parse_args(base + _pasted(fix))
    assert control.resolve_models(c2, wd, explicit=True) == ["analytic", "xyz"]
    with pytest.raises(ConfigError, match="names 'ours' but"):                   # main checks before any episode
        control.main(base + ["--config.model=ours", "--checkpoint", wd, "--out", str(tmp_path / "o")])
    assert not os.path.exists(tmp_path / "o")


def test_suggested_overrides_paste_into_bash():
    from envs import cli
    flag = control.override_flag("image_size", (64, 64))
    c, _ = cli.parse_args(["--config", "experiments/configs/control_1obj.py", *_pasted(flag)])
    assert tuple(c.image_size) == (64, 64)
    assert _pasted(control.override_flag("model", "xyz")) == ["--config.model=xyz"]
    import subprocess
    bad = subprocess.run(["bash", "-n", "-c", "python -m experiments.control --config.image_size=(64, 64)"],
                         capture_output=True, text=True)
    assert bad.returncode != 0                                      # what the old hint printed


def test_planner_compute_dtype_switch():
    import jax
    import ml_collections
    from envs.cli import ConfigError
    from gphys_jax import model as M
    params = M.init_params(M.ModelConfig(kind="xyz", num_objects=1), jax.random.PRNGKey(0))
    p = ml_collections.ConfigDict(dict(rollout_background=-1, compute_dtype="bfloat16"))
    bf = control.planner_model_overrides(params, p)
    assert bf.config.compute_dtype == "bfloat16" and params.config.compute_dtype == "float32"
    assert jax.tree.leaves(bf.variables)[0].dtype == jax.numpy.float32        # the weights are not cast
    p.compute_dtype = ""
    assert control.planner_model_overrides(params, p).config.compute_dtype == "float32"   # as trained
    with pytest.raises(ConfigError, match="compute_dtype"):
        control.main(["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
                      "--config.planner.compute_dtype=float16"])
    p.rollout_compose_dtype = "compute"                                       # bf16 crop composition
    assert control.planner_model_overrides(params, p).config.rollout_compose_dtype == "compute"
    p.rollout_compose_dtype = ""
    assert control.planner_model_overrides(params, p).config.rollout_compose_dtype == "float32"   # as trained
    with pytest.raises(ConfigError, match="rollout_compose_dtype"):
        control.main(["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
                      "--config.planner.rollout_compose_dtype=bf16"])


def test_rollout_chunk_auto_is_chunked_on_a_cpu_only():
    from gphys_jax import mpc
    assert mpc.resolve_rollout_chunk(-1, "cpu") == mpc.CPU_ROLLOUT_CHUNK
    assert mpc.resolve_rollout_chunk(-1, "gpu") == 0
    assert mpc.resolve_rollout_chunk(0, "cpu") == 0 and mpc.resolve_rollout_chunk(256, "gpu") == 256
    from envs.cli import ConfigError
    with pytest.raises(ConfigError, match="rollout_chunk"):
        control.main(["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
                      "--config.planner.rollout_chunk=-2"])


def test_sharded_episodes_merge_to_the_unsharded_run(tmp_path):
    """Episodes 0-1 run as two processes' shards (first_episode) and merged equal one run of both."""
    base = ["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
            "--config.image_size=(48,48)", "--config.num_views=1", "--config.max_steps=2",
            "--config.num_videos=1", "--config.planner.num_candidates=64", "--config.settle_s=0.2", "--no_progress"]
    control.main(base + ["--config.episodes=2", "--out", str(tmp_path / "all")])
    for i in range(2):
        control.main(base + ["--config.episodes=1", f"--config.first_episode={i}", "--out", str(tmp_path / f"s{i}")])
    parts = [json.load(open(tmp_path / f"s{i}" / "results.json")) for i in (1, 0)]   # any order
    os.makedirs(tmp_path / "merged")
    merged = control.merge_results(parts, str(tmp_path / "merged"))
    whole = json.load(open(tmp_path / "all" / "results.json"))
    a, b = merged["episodes"]["analytic"], whole["episodes"]["analytic"]
    assert [e["episode"] for e in a] == [0, 1]
    for x, y in zip(a, b):
        assert x["objects"] == y["objects"] and x["goals"] == y["goals"]
        np.testing.assert_allclose(x["final_dist"], y["final_dist"], atol=1e-6)
        assert x["success"] == y["success"]
    assert merged["aggregate"]["analytic"]["episodes"] == 2
    assert merged["aggregate"]["analytic"]["successes"] == whole["aggregate"]["analytic"]["successes"]
    # the video of episode 0 (made by shard 0) is reachable from the merged directory
    assert os.path.isfile(os.path.join(merged["out"], a[0]["video"]))
    with pytest.raises(ValueError, match="repeated"):
        control.merge_results([parts[0], parts[0]], str(tmp_path / "bad"))
    assert merged["labels"] == {"analytic": "analytic (gt state)"}
    with pytest.raises(ValueError, match="different settings"):          # e.g. another state or view count
        control.merge_results([parts[0], dict(parts[1], labels={"analytic": "analytic, 3 views"})], str(tmp_path / "bad"))
    assert whole["complete"] and merged["complete"]
    # shards of two seeds' checkpoints (reproduce's control stages take the seeds in turn): each episode
    # keeps its own, and Table 4 says which run planned how many episodes
    seeded = [dict(p, checkpoint=f"runs/2obj_ours_s{1 - i}") for i, p in enumerate(parts)]   # parts: shard 1, 0
    m2 = control.merge_results(seeded, str(tmp_path / "merged"))
    assert m2["checkpoints"] == ["runs/2obj_ours_s0", "runs/2obj_ours_s1"]
    assert [e["checkpoint"] for e in m2["episodes"]["analytic"]] == ["runs/2obj_ours_s0", "runs/2obj_ours_s1"]
    t4 = control.write_table4(str(tmp_path / "merged" / "t4.md"), [m2])
    assert "analytic (gt state): 2obj_ours_s0 (1 episode), 2obj_ours_s1 (1 episode)" in t4
    assert "Checkpoints:" not in control.write_table4(str(tmp_path / "merged" / "t4b.md"), [whole])
    # a shard cut off part-way (results.json written after each episode, complete=False): the
    # reproduction's Table 4 still shows the episodes it finished, and the stage would rerun it
    from experiments import reproduce
    shard = tmp_path / "repro" / "control" / "1obj_ours" / "shard0"
    os.makedirs(shard)
    json.dump(dict(parts[1], complete=False), open(shard / "results.json", "w"))
    assert not reproduce._complete_json(str(shard / "results.json"))
    reproduce.control_table(str(tmp_path / "repro"), 1)
    table = open(tmp_path / "repro" / "control" / "1obj" / "table4.md").read()
    assert "(1) |" in table


def test_reproduce_sizes_override_errors():
    from envs.cli import ConfigError
    from experiments import reproduce
    with pytest.raises(ConfigError, match="not an integer size"):
        reproduce.main(["--out", "/nonexistent/x", "--stages", "", "--sizes", "nope=3"])
    with pytest.raises(ConfigError, match="not an integer"):
        reproduce.main(["--out", "/nonexistent/x", "--stages", "", "--sizes", "train_s=abc"])


def test_reproduce_sizes_given_twice_merge_and_reach_training(tmp_path, monkeypatch):
    """--sizes twice (scripts/device/run.sh adds leave_at to the caller's): both apply, later wins."""
    from experiments import reproduce
    jobs = []
    monkeypatch.setattr(reproduce, "_run_many", lambda js, **kw: jobs.extend(js))
    reproduce.main(["--out", str(tmp_path), "--stages", "train1", "--models", "xyz", "--sizes", "seeds=1,chunk_s=5",
                    "--sizes", "leave_at=123,chunk_s=7"])
    cmd = jobs[0][0]
    assert "--config.train.leave_at=123" in cmd and "--config.train.chunk_seconds=7" in cmd and len(jobs) == 1


def test_reproduce_push_frame_overrides_build_the_models():
    """Every kind trains in the push's frame by default (the paper configs); its "<kind>_world" variant
    turns that kind's own flag off and no other; each override list parses into a model config."""
    from envs import cli
    from experiments import reproduce, train
    sc = reproduce.SCALES["paper"]
    flags = ("dyn_push_frame", "xyz_push_frame", "mv_push_frame")
    frame = {"ours": "dyn_push_frame", "ours-depth": "dyn_push_frame", "xyz": "xyz_push_frame",
             "2d-multiview": "mv_push_frame"}        # each kind's `push_frame_field`
    for kind in reproduce.MODELS:
        for world in (False, True):
            ov = reproduce._model_overrides("/tmp/r", sc, 1, kind, world)
            config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py", *ov])
            mc = train.build_model_config(config)
            assert mc.kind == kind
            for f in flags:
                assert getattr(mc, f) == (not (world and f == frame[kind])), (kind, world, f)
    names = [v for v, _, _ in reproduce.variants(sc)]
    assert sorted(set(names)) == sorted(list(reproduce.MODELS) + [f"{k}_world" for k in reproduce.WORLD_KINDS])
    assert len(names) == len(set(names)) * int(sc["seeds"])
    assert [(v, k, s) for v, k, s in reproduce.variants(sc, "xyz_world")] == [("xyz_world", "xyz", i)
                                                                            for i in range(int(sc["seeds"]))]
    # precisions=2: ours also in bf16, the same model otherwise, paired against f32 in the tables
    sc2 = dict(sc, precisions=2)
    assert [v for v, _, s in reproduce.variants(sc2) if s == 0 and v.endswith("_bf16")] == ["ours_bf16"]
    for v, dtype in (("ours", "float32"), ("ours_bf16", "bfloat16"), ("ours_world", "float32")):
        ov = reproduce._model_overrides("/tmp/r", sc2, 1, "ours", *reproduce._variant_parts(v)[1:])
        mc = train.build_model_config(cli.parse_args(["--config", "experiments/configs/paper_1obj.py", *ov])[0])
        assert (mc.compute_dtype, mc.dyn_push_frame, f"--config.name=paper_1obj_{v}" in ov) == (
            dtype, v != "ours_world", True), v
    assert ("ours", "ours_bf16") in reproduce.PAIRS
    from envs.cli import ConfigError
    with pytest.raises(ConfigError, match="unknown variant"):
        reproduce.variants(sc, "ours,nope")
    # --sizes mask_input=1: the 3D feature kinds get the detector's mask as a memory channel
    sc = dict(reproduce.SCALES["paper"], mask_input=1)
    for kind in reproduce.MODELS:
        config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                    *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
        assert train.build_model_config(config).dyn_mask_input == (kind in ("ours", "ours-depth"))
    # --sizes head_s2=1: the 3D feature kinds' head gets a stride-2 first conv
    sc = dict(reproduce.SCALES["paper"], head_s2=1)
    for kind in reproduce.MODELS:
        config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                    *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
        want = (2, 2, 2, 1) if kind in ("ours", "ours-depth") else (1, 2, 2, 2)
        assert tuple(train.build_model_config(config).dyn_strides) == want, kind
    # --sizes bf16=1: the 3D feature kinds compute in bf16, the pose baselines stay f32
    sc = dict(reproduce.SCALES["paper"], bf16=1)
    for kind in reproduce.MODELS:
        config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                    *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
        want = "bfloat16" if kind in ("ours", "ours-depth") else "float32"
        assert train.build_model_config(config).compute_dtype == want, kind
    assert not any("compute_dtype" in o for o in reproduce._model_overrides("/tmp/r", reproduce.SCALES["paper"], 1, "ours"))
    # --sizes unroll=5: the 3D feature kinds train on teacher-forced unrolls, the pose baselines do not
    sc = dict(reproduce.SCALES["paper"], unroll=5)
    for kind in reproduce.MODELS:
        config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                    *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
        assert config.train.unroll == (5 if kind in ("ours", "ours-depth") else 1), kind
    assert not any("unroll" in o for o in reproduce._model_overrides("/tmp/r", reproduce.SCALES["paper"], 1, "ours"))
    # the paper configs' rollouts keep the static scene (evaluate reports eq. 4's crops as 'skip_nobg')
    for n_obj in (1, 2):
        config, _ = cli.parse_args(["--config", f"experiments/configs/paper_{n_obj}obj.py",
                                    *reproduce._model_overrides("/tmp/r", reproduce.SCALES["paper"], n_obj, "ours")])
        assert train.build_model_config(config).rollout_background is True
    # --sizes l2=1: every model's translation loss squared
    for sc, want in ((dict(reproduce.SCALES["paper"], l2=1), "l2"), (reproduce.SCALES["paper"], "l1")):
        for kind in reproduce.MODELS:
            config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                        *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
            assert train.build_train_config(config).translation_loss == want, kind
    # --sizes rot_sin=1 and augment=1: every model's rotation term and augmentation
    for sc, rot, aug in ((dict(reproduce.SCALES["paper"], rot_sin=1, augment=1), "sin", "quarter_turns"),
                         (dict(reproduce.SCALES["paper"], augment=2), "paper", "dihedral"),
                         (reproduce.SCALES["paper"], "paper", "none")):
        for kind in reproduce.MODELS:
            config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                        *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
            tc = train.build_train_config(config)
            assert (tc.rotation_loss, tc.augment) == (rot, aug), kind


def test_reproduce_shards_cover_all_episodes():
    from experiments.reproduce import _shards
    for n, k in [(48, 6), (50, 4), (3, 8), (1, 1)]:
        sh = _shards(n, k)
        assert [i for f, c in sh for i in range(f, f + c)] == list(range(n))
        assert max(c for _, c in sh) - min(c for _, c in sh) <= 1


def test_reproduce_bench_runs_owed_figures_first_and_skips_finished(tmp_path, monkeypatch):
    """The bench stage runs train, mpc, mjx first (a call cut at its limit keeps those), skips a benchmark
    whose JSON is complete, reruns one a cut left incomplete, and hands every child the shared
    persistent compilation cache."""
    from experiments import reproduce
    ran = []
    monkeypatch.setattr(reproduce, "gpu_processes", lambda: [])
    monkeypatch.setattr(reproduce, "_run", lambda cmd, log, env=None, timeout=None: ran.append(
        (cmd[1], cmd[cmd.index("--out") + 1], os.environ.get("JAX_COMPILATION_CACHE_DIR"))))
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    out = tmp_path / "repro"
    (out / "bench").mkdir(parents=True)
    (out / "bench" / "mjx.json").write_text('{"complete": true, "rows": []}')
    (out / "bench" / "mpc.json").write_text('{"complete": false, "rows": []}')   # cut part-way
    reproduce.main(["--out", str(out), "--stages", "bench"])
    names = [os.path.basename(o)[:-5] for _, o, _ in ran]
    assert names == ["train", "mpc", "encoder", "train_kinds", "train_unroll", "geometry", "flops"]
    assert {c for _, _, c in ran} == {str(out / "jax_cache")}
    assert all(os.path.isfile(out / "bench" / f"{n}.context.json") for n in names)
    assert all(os.path.isfile(script) for script, _, _ in ran), [s for s, _, _ in ran]   # the scripts it names exist


def test_reproduce_evaluates_on_the_heldout_sets_where_made(tmp_path, monkeypatch):
    """Tables 1-3 and the multi-step errors run on data/test_Nobj (a held-out set of t1/t2 trajectories, all test,
    from the training set's generator with another seed) once it is complete, and on the training set's own test
    split before; a size of 0 makes no set."""
    import json as _json
    from experiments import reproduce
    out = tmp_path / "repro"
    for kind in reproduce.MODELS:
        for n in (1, 2):
            (out / "runs" / f"{n}obj_{kind}_s0").mkdir(parents=True)
            (out / "runs" / f"{n}obj_{kind}_s0" / "final_metrics.json").write_text("{}")
    jobs = []
    monkeypatch.setattr(reproduce, "_run_many", lambda js, **kw: jobs.extend(js))
    sc = dict(reproduce.SCALES["paper"], seeds=1, frames=1)
    reproduce.stage_eval(str(out), sc, (1, 2))
    assert len(jobs) == 12 and not any("--data" in cmd for cmd, _ in jobs)
    for n in (1, 2):
        (out / "data" / f"test_{n}obj").mkdir(parents=True)
        (out / "data" / f"test_{n}obj" / "manifest.json").write_text(_json.dumps({"complete": True}))
    jobs.clear()
    reproduce.stage_eval(str(out), sc, (1, 2))
    assert len(jobs) == 12
    for cmd, _log in jobs:
        n = 1 if "paper_1obj.py" in " ".join(cmd) else 2
        assert cmd[cmd.index("--data") + 1] == str(out / "data" / f"test_{n}obj"), cmd
    # the generator: held-out sets are all test and seeded apart from the training sets; size 0 makes none
    ran = []
    monkeypatch.setattr(reproduce, "_run", lambda cmd, log, env=None, timeout=None: ran.append(cmd))
    reproduce.stage_data(str(tmp_path / "fresh"), sc, ["paper_1obj", "test_1obj"])
    assert "--config.test_fraction=1.0" not in ran[0]
    assert not [a for a in ran[0] if a.startswith("--config.n_trajectories")]   # the generator config's own size
    assert {"--config.test_fraction=1.0", "--config.seed=1", "--config.n_trajectories=96"} <= set(ran[1])
    ran.clear()
    reproduce.stage_data(str(tmp_path / "fresh"), dict(sc, t1=0), ["test_1obj"])
    assert ran == []


# ----------------------------------------------------------------------------------------------
# perceived state (Table 4 from perception)


def test_match_detections_one_to_one_within_the_radius():
    ref = np.array([[0.0, 0.0], [0.2, 0.0]])
    det = np.array([[0.19, 0.01], [0.01, 0.0], [0.5, 0.5], [0.0, 0.02]])
    valid = np.array([True, True, True, False])            # the nearest to object 0 of all is not valid
    np.testing.assert_array_equal(control.match_detections(ref, det, valid, 0.1), [1, 0])
    # one detection between two objects goes to the nearer; the other object is missed
    np.testing.assert_array_equal(control.match_detections(ref, det[:1], [True], 0.1), [-1, 0])
    np.testing.assert_array_equal(control.match_detections(ref, det[2:3], [True], 0.1), [-1, -1])   # too far
    np.testing.assert_array_equal(control.match_detections(ref, det, np.zeros(4, bool), 1.0), [-1, -1])
    # several places to look per object (the prediction and the last sighting): the nearer one counts
    two = np.stack([ref + [0.0, 0.3], ref], 1)                                        # [n, K=2, 2]
    np.testing.assert_array_equal(control.match_detections(two, det, valid, 0.1), [1, 0])


def test_tracker_finds_an_object_its_model_mispredicted():
    """After a push the model predicted 12 cm of motion for, the object barely moved: the tracker still
    finds it near where it was last seen; the planner's state has one slot per goal, in the goals' order."""
    import jax.numpy as jnp
    from gphys_jax.model import SceneState
    def det_state(xy, valid):
        D = len(xy)
        return SceneState(jnp.zeros((1, 1, 1, 1)), jnp.asarray(np.c_[xy, np.full(D, 0.03)], jnp.float32),
                          jnp.tile(jnp.array([1.0, 0, 0, 0]), (D, 1)), jnp.asarray(valid),
                          jnp.arange(D, dtype=jnp.float32)[:, None, None, None, None] * jnp.ones((D, 2, 2, 2, 1)),
                          jnp.ones((D, 2, 2, 2)))
    tr = control.Tracker(np.array([[-0.23, -0.23], [0.1, 0.1]]), 0.1)       # clicks on two objects
    st, idx = tr.observe(det_state([[0.11, 0.1], [-0.24, -0.21], [0.3, -0.3]], [True, True, True]))
    np.testing.assert_array_equal(idx, [1, 0])
    np.testing.assert_allclose(np.asarray(st.pos)[:, :2], [[-0.24, -0.21], [0.11, 0.1]], atol=1e-6)
    assert np.asarray(st.crops)[:, 0, 0, 0, 0].tolist() == [1.0, 0.0] and st.radius is None
    tr.advance(np.array([[-0.15, -0.13, 0.03], [0.11, 0.1, 0.03]]))          # predicted: object 0 moves 12 cm
    st, idx = tr.observe(det_state([[-0.215, -0.21], [0.3, -0.3]], [True, True]))   # it did not; object 1 missed
    np.testing.assert_array_equal(idx, [0, -1])
    assert np.asarray(st.valid).tolist() == [True, False] and np.asarray(st.pos)[1].tolist() == [0.0, 0.0, 0.0]


def test_detection_record_and_summary_name_the_wrong_objects():
    true = np.array([[0.0, 0.0], [0.2, 0.0]])
    det = np.array([[0.005, 0.0], [0.3, 0.3], [0.2, 0.01]])
    r0 = control.detection_record(det, [True, True, True], np.array([0, 2]), true, 0.03)
    assert r0["status"] == ["ok", "ok"] and r0["spurious"] == 1 and len(r0["detections"]) == 3
    assert r0["centre"] == [[0.005, 0.0], [0.2, 0.01]]
    r1 = control.detection_record(det, [True, True, True], np.array([2, 1]), true, 0.03)
    assert r1["status"] == ["swapped", "off"] and r1["err"][1] > 0.3
    r2 = control.detection_record(det, [True, False, False], np.array([0, -1]), true, 0.03)
    assert r2["status"] == ["ok", "missed"] and r2["err"][1] is None and r2["centre"][1] is None and r2["spurious"] == 0
    s = control.detection_summary([r0, r1, r2], ["mug", "bowl"])
    assert s["any_wrong"] and s["spurious_steps"] == [0, 1]
    assert s["wrong"] == [dict(object=0, name="mug", steps=[1], kinds=["swapped"]),
                          dict(object=1, name="bowl", steps=[1, 2], kinds=["missed", "off"])]
    assert not control.detection_summary([r2, r2][:0], ["mug"])["any_wrong"]


@pytest.fixture(scope="module")
def tiny_ours_workdir(tmp_path_factory):
    """An experiments.train workdir of the tiny 'ours' model (experiments/configs/tiny.py; initialised
    weights saved by the trainer's Checkpointer as step 0): what load_model and the loop need."""
    from envs import cli
    from experiments import train as T
    from experiments.checkpoint import Checkpointer
    from gphys_jax.train import create_train_state
    wd = tmp_path_factory.mktemp("ctl_ours") / "wd"
    config, _ = cli.parse_args(["--config", "experiments/configs/tiny.py", "--config.model.kind=ours"])
    os.makedirs(wd)
    (wd / "config.json").write_text(config.to_json(indent=2))
    state = create_train_state(T.build_model_config(config), T.build_train_config(config), 0)
    ck = Checkpointer(str(wd / "checkpoints"), 1, 1)
    ck.maybe_save(state, force=True)
    ck.close()
    return str(wd)


def _ours_cfg(**extra):
    from envs import cli
    cfg, _ = cli.parse_args(["--config", "experiments/configs/control_1obj.py", "--config.model=ours",
                             "--config.image_size=(64,64)", "--config.num_views=1", "--config.max_steps=2",
                             "--config.episodes=1", "--config.num_videos=0", "--config.planner.num_candidates=16", "--config.settle_s=0.2"])
    with cfg.unlocked():
        for k, v in extra.items():
            cfg[k] = v
    return cfg


class _NoScene:
    """A scene whose every attribute is an error: what a perceiving model must not read."""
    def __getattr__(self, name):
        raise AssertionError(f"the perceiving model read scene.{name}")


def test_perceived_state_takes_no_ground_truth(tiny_ours_workdir):
    """Perceived mode: the model sees the views only. True poses, radii, occupancy and boxes poisoned in
    the observation, and a scene that cannot be read, leave the detections, the planner's state and
    the plan unchanged; the footprint radii come from the detector's masks (no radius in the state)."""
    import jax
    import mujoco
    from envs import render as R
    from gphys_jax import mpc
    cfg = _ours_cfg(match_radius=1.0)            # an untrained detector: accept any detection
    model = control.make_model("ours", cfg, tiny_ours_workdir)
    assert model.perceived and model.label == "ours, perceived, 1 view"
    assert model.params.config.boxes == "detected"
    scene, goals, _ = control._scene_for(cfg, 0)
    mujoco.mj_forward(scene.model, scene.data)
    rend = R.MultiViewRenderer(scene.model, 64, 64)
    obs = rend.render(scene.data, scene.camera_ids, seg=False)
    rend.close()
    O, grid = model.params.config.num_objects, model.params.config.grid
    poison = dict(obs, obj_pos=np.full((O, 3), 0.25, np.float32), obj_quat=np.tile([0.0, 1, 0, 0], (O, 1)).astype(np.float32),
                  obj_valid=np.ones(O, bool), obj_radius=np.full(O, 0.3, np.float32),
                  obj_occ=np.full((O,) + tuple(grid.shape), 255, np.uint8), obj_box=np.zeros((O, 2, 3), np.float32))
    clean, bad = model.perceive(scene, obs), model.perceive(_NoScene(), poison)
    for a, b in zip(jax.tree.leaves(clean), jax.tree.leaves(bad)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    pos0, _ = scene.object_poses()
    pcfg = control.planner_config_from(cfg, "ours")
    plans = []
    for st in (clean, bad):
        planned, idx = control.Tracker(pos0[:, :2], 1.0).observe(st)
        assert planned.radius is None and planned.pos.shape == (len(goals), 3) and idx[0] >= 0
        np.testing.assert_array_equal(np.asarray(planned.pos[0]), np.asarray(st.pos[idx[0]]))
        a, info = mpc.plan(model.rollout_fn, model.params, planned, jax.numpy.asarray(goals, jax.numpy.float32),
                           jax.random.PRNGKey(0), pcfg)
        plans.append((np.asarray(a), float(info["best_cost"])))
    np.testing.assert_array_equal(plans[0][0], plans[1][0])
    # the gt-state ablation is a labelled switch (crops at the true centres); xyz keeps the true state
    gt = _ours_cfg(state="gt")
    abl = control.make_model("ours", gt, tiny_ours_workdir)
    assert not abl.perceived and abl.params.config.boxes == "gt" and abl.label == "ours, gt state (ablation), 1 view"
    np.testing.assert_allclose(np.asarray(abl.perceive(scene, obs).pos)[:len(pos0)], pos0, atol=1e-6)
    assert control.model_state("ours", gt) == "gt" and control.model_label("ours", gt) == "ours, gt state (ablation), 1 view"
    assert control.model_state("xyz", cfg) == "gt" and control.model_label("xyz", cfg) == "xyz (gt state)"
    assert control.model_label("ours", _ours_cfg(num_views=3)) == "ours, perceived, 3 views"
    from envs.cli import ConfigError
    with pytest.raises(ConfigError, match="config.state must be one of perceived, gt"):
        control.model_state("ours", _ours_cfg(state="oracle"))


def test_perceived_episode_end_to_end_records_detections(tiny_ours_workdir, tmp_path):
    """A perceived-state episode of the tiny ours checkpoint runs through run() (3 views), writes each
    step's detection record and the episode's summary to results.json, and table4.md labels the column
    and lists a failed episode's wrongly detected objects."""
    cfg = _ours_cfg(match_radius=1.0, num_views=3, num_videos=1)
    out = str(tmp_path / "ctl")
    res = control.run(cfg, out, tiny_ours_workdir, progress=False)
    assert res["labels"]["ours"] == "ours, perceived, 3 views"
    saved = json.load(open(os.path.join(out, "results.json")))
    ep = saved["episodes"]["ours"][0]
    assert ep["state"] == "perceived" and len(ep["cameras"]) == 3 and ep["steps"] >= 1
    recs = ep["detection_steps"]                     # one per perceived step (before each push)
    assert len(recs) == ep["steps"] + (ep["failure"] == "lost_objects") and all(len(r["status"]) == 1 for r in recs)
    assert set(ep["detection"]) == {"wrong", "spurious_steps", "any_wrong"}
    agg = saved["aggregate"]["ours"]
    assert "failures_detection_wrong" in agg
    table = control.write_table4(os.path.join(out, "table4.md"), [saved])
    assert "| Setting | ours, perceived, 3 views |" in table.splitlines()
    if not ep["success"]:
        assert "## Failed episodes: objects detected wrongly" in table and "episode 0 (" in table
    assert os.path.isfile(os.path.join(out, ep["video"])) and "- 1 object, ours, perceived, 3 views, episode 0" in table
    # a failed episode's wrong objects are named in the table (synthetic record: deterministic)
    fake = dict(saved, episodes={"ours": [dict(ep, success=False, failure=None, detection=dict(
        wrong=[dict(object=0, name="mug", steps=[0, 1], kinds=["off"])], spurious_steps=[1], any_wrong=True))]})
    t2 = control.write_table4(str(tmp_path / "t.md"), [fake])
    assert "episode 0 (not within the goal distance" in t2 and "mug off at steps 0,1; spurious detections at steps 1" in t2


def test_filming_an_episode_does_not_change_it(tmp_path):
    """The GIF's frames are rendered during the pushes (a hook on the arm's set_target): the same episode
    with and without a video makes the same pushes and ends in the same place."""
    from envs import cli
    cfg, _ = cli.parse_args(["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
                             "--config.image_size=(48,48)", "--config.num_views=1", "--config.max_steps=2",
                             "--config.planner.num_candidates=64", "--config.settle_s=0.2"])
    model = control.make_model("analytic", cfg)
    filmed = control.run_episode(cfg, 0, model, str(tmp_path / "videos"))
    plain = control.run_episode(cfg, 0, model, None)
    assert [s["action"] for s in filmed["trace"]] == [s["action"] for s in plain["trace"]]
    assert filmed["final_dist"] == plain["final_dist"] and "video" in filmed and "video" not in plain


def test_reproduce_augment_size_turns_on_quarter_turns_for_every_model():
    from envs import cli
    from experiments import reproduce, train
    for sc, want in ((reproduce.SCALES["paper"], "none"), (dict(reproduce.SCALES["paper"], augment=1), "quarter_turns")):
        for kind in reproduce.MODELS:
            config, _ = cli.parse_args(["--config", "experiments/configs/paper_1obj.py",
                                        *reproduce._model_overrides("/tmp/r", sc, 1, kind)])
            assert train.build_train_config(config).augment == want, kind


def test_perceived_model_detects_as_many_objects_as_the_scene_has(tiny_ours_workdir):
    """A 2-object checkpoint perceiving a 3-object scene (issue 48): its detection slots, a padding size and
    no parameter, are raised to the scene's count, so each of the 3 objects can get a detection."""
    import mujoco
    from envs import render as R
    from experiments.checkpoint import run_config
    assert int(run_config(tiny_ours_workdir).data.n_objects) == 2
    cfg = _ours_cfg(match_radius=1.0, n_objects=3)
    model = control.make_model("ours", cfg, tiny_ours_workdir)
    assert model.perceived and model.params.config.num_objects == 3
    scene, goals, _ = control._scene_for(cfg, 0)
    assert scene.n_objects == 3 and len(goals) == 3
    mujoco.mj_forward(scene.model, scene.data)
    rend = R.MultiViewRenderer(scene.model, 64, 64)
    obs = rend.render(scene.data, scene.camera_ids, seg=False)
    rend.close()
    st = model.perceive(scene, obs)
    assert st.pos.shape == (3, 3) and st.valid.shape == (3,)
    assert control.make_model("ours", _ours_cfg(), tiny_ours_workdir).params.config.num_objects == 2   # 1 object: as trained


def test_reproduce_evaluates_more_objects_than_trained_where_made(tmp_path, monkeypatch):
    """data_many's held-out 3- and 4-object sets join every gt evaluation as --extra sets, in one flag."""
    import json as _json
    from experiments import reproduce
    out = tmp_path / "repro"
    (out / "runs" / "1obj_ours_s0").mkdir(parents=True)
    (out / "runs" / "1obj_ours_s0" / "final_metrics.json").write_text("{}")
    for name in ("test_2obj", "test_3obj", "test_4obj"):
        (out / "data" / name).mkdir(parents=True)
        (out / "data" / name / "manifest.json").write_text(_json.dumps({"complete": True}))
    jobs = []
    monkeypatch.setattr(reproduce, "_run_many", lambda js, **kw: jobs.extend(js))
    reproduce.stage_eval(str(out), dict(reproduce.SCALES["paper"], seeds=1, frames=1, only="ours"), (1,))
    gt = [cmd for cmd, _ in jobs if cmd[cmd.index("--boxes") + 1] == "gt"]
    assert len(gt) == 1 and gt[0].count("--extra") == 1
    assert gt[0][gt[0].index("--extra") + 1] == ",".join(f"test_{n}obj={out / 'data' / f'test_{n}obj'}"
                                                         for n in (2, 3, 4))
    ran = []
    monkeypatch.setattr(reproduce, "_run", lambda cmd, log, env=None, timeout=None: ran.append(cmd))
    reproduce.stage_data(str(tmp_path / "fresh"), reproduce.SCALES["paper"], ["test_3obj", "test_4obj"])
    assert [c[c.index("--config") + 1] for c in ran] == ["envs/configs/paper_2obj.py"] * 2
    assert "--config.n_objects=3" in ran[0] and "--config.n_objects=4" in ran[1] and "--config.seed=1" in ran[0]


def test_episode_scene_does_not_depend_on_the_number_of_views():
    """Rows with 1 and 3 views run the same episodes: the same objects, start poses and goals, and the
    one-view camera among the three views'; the one-view draw is the scene stream's first draw."""
    from envs import scene as S
    for ep in (0, 3):
        one, three = _ours_cfg(settle_s=0.0, num_views=1), _ours_cfg(settle_s=0.0, num_views=3)
        s1, g1, c1 = control._scene_for(one, ep)
        s3, g3, c3 = control._scene_for(three, ep)
        assert len(c1) == 1 and len(c3) == 3 and len(set(c3)) == 3 and c1[0] in c3
        assert s1.object_names == s3.object_names
        np.testing.assert_array_equal(s1.object_poses()[0], s3.object_poses()[0])
        np.testing.assert_array_equal(g1, g3)
        rng = np.random.default_rng([int(one.seed), ep])
        assert c1[0] == int(rng.choice(S.N_CAMERAS, size=1, replace=False)[0])


def test_table4_pairs_models_on_their_common_episodes(tmp_path):
    """The paired section compares two models only on episodes of the same scene; its mean difference is
    the plain mean over those episodes, and a model that succeeds wherever the other fails gets an
    interval above 0."""
    def ep(i, success, dist, goal=0.1):
        return dict(episode=i, objects=["a"], goals=[[goal, 0.0]], start=[[0.0, 0.0]], success=success,
                    final_dist=dist, reached={"2 cm": 1 if dist <= 0.02 else None})
    a = [ep(i, i % 2 == 0, 0.01 if i % 2 == 0 else 0.08) for i in range(20)]
    b = [ep(i, True, 0.01) for i in range(20)] + [ep(20, False, 0.5)]
    b[3] = ep(3, False, 0.5, goal=0.2)                 # another scene: left out
    p = control.paired_episodes(a, b)
    common = [i for i in range(20) if i != 3]
    assert p["episodes"] == len(common)
    want = np.mean([(1.0 - (i % 2 == 0)) for i in common])
    assert abs(p["success"]["diff"] - want) < 1e-12 and p["success"]["lo"] > 0
    want_cm = np.mean([100 * (0.01 - (0.01 if i % 2 == 0 else 0.08)) for i in common])
    assert abs(p["final_cm"]["diff"] - want_cm) < 1e-9 and p["final_cm"]["hi"] < 0
    assert p["success_2cm"]["diff"] == p["success"]["diff"]
    assert control.paired_episodes(a, [ep(0, True, 0.0, goal=0.3)]) is None
    def res(name, eps):
        return dict(n_objects=1, setting="", config={}, out=str(tmp_path), episodes={name: eps},
                    aggregate={name: control._aggregate([dict(e, steps=1, failure=None, plan_s=[0.0], perceive_s=[0.0])
                                                         for e in eps])})
    text = control.write_table4(str(tmp_path / "t4.md"), [res("m1", b), res("m2", a)])
    assert "## Paired on the same episodes" in text and "| 1 object | m2 | m1 | 19 |" in text


def test_an_episode_without_reachable_goals_draws_another_scene(monkeypatch):
    """Far goals (20-35 cm) leave no reachable goal in episode 32's first scene (its object near the
    workspace's edge); the episode then runs on a redrawn scene whose goals meet every rule, and an
    episode whose first scene has goals keeps it."""
    from envs import cli
    from envs import scene as S
    cfg, _ = cli.parse_args(["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
                             "--config.goal_dist=(0.20,0.35)"])
    built = []
    real = S.build_scene
    monkeypatch.setattr(S, "build_scene", lambda *a, **k: built.append(1) or real(*a, **k))
    scene, goals, _ = control._scene_for(cfg, 32)
    assert len(built) > 1                                   # the first scene had no reachable goal
    pos, _ = scene.object_poses()
    d = np.linalg.norm(goals - pos[:, :2], axis=1)
    assert np.all((d >= 0.20) & (d <= 0.35))
    assert np.all(np.abs(goals) <= S.WORKSPACE - float(cfg.goal_margin))
    start = pos[:, :2] - (goals - pos[:, :2]) / d[:, None] * (control._radii(scene)[0][:, None] + 0.03)
    assert np.all(control._reachable_xy(np.concatenate([goals, start]), float(cfg.push.push_height)))
    built.clear()
    control._scene_for(cfg, 31)
    assert len(built) == 1


def test_kept_object_setting_goals_and_the_farthest_object_rule(tmp_path):
    """still_objects=1: the second object's goal is where it stands and the first's is goal_dist away and
    goal_separation from it; with success_rule='max' an episode's distance is its farthest object's,
    not the mean; out-of-range settings are one-line errors."""
    from envs import cli
    cfg, _ = cli.parse_args(["--config", "experiments/configs/control_2obj.py", "--config.model=analytic",
                             "--config.still_objects=1", "--config.success_rule=max", "--config.settle_s=0.2",
                             "--config.episodes=1", "--config.max_steps=1", "--config.num_videos=0"])
    for ep in (0, 1):
        scene, goals, _ = control._scene_for(cfg, ep)
        pos, _ = scene.object_poses()
        np.testing.assert_array_equal(goals[1], pos[1, :2])
        d = np.linalg.norm(goals[0] - pos[0, :2])
        assert cfg.goal_dist[0] <= d <= cfg.goal_dist[1]
        assert np.linalg.norm(goals[0] - goals[1]) >= cfg.goal_separation
    res = control.run(cfg, str(tmp_path / "keep"), progress=False)
    e = res["episodes"]["analytic"][0]
    d = np.linalg.norm(np.asarray(e["start"]) - np.asarray(e["goals"]), axis=1)   # (rounded to 0.1 mm)
    assert d[1] == 0 and abs(e["initial_dist"] - d.max()) < 2e-4 and d.max() - d.mean() > 0.04   # not the mean
    with pytest.raises(cli.ConfigError, match="success_rule"):
        cli.parse_args(["--config", "experiments/configs/control_2obj.py", "--config.success_rule=sum"])
    with pytest.raises(cli.ConfigError, match="still_objects"):
        cli.parse_args(["--config", "experiments/configs/control_1obj.py", "--config.still_objects=1"])


def test_table4_counts_each_failure_by_what_ended_it():
    """The detail table's last column: each check that ended a failed episode, most first, and the failures
    that ran out of pushes short of the goals; a row without failures shows '-'."""
    def ep(i, success, failure=None):
        return dict(episode=i, success=success, failure=failure, final_dist=0.01, steps=2, plan_s=[0.01],
                    perceive_s=[])
    eps = [ep(0, True), ep(1, False, "tipped"), ep(2, False, "tipped"), ep(3, False), ep(4, False, "left_workspace")]
    agg = control._aggregate(eps)
    assert control._failure_reasons(agg) == "tipped 2, left_workspace 1, short of the goals 1"
    assert control._failure_reasons(control._aggregate(eps[:1])) == "-"
