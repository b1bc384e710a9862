"""experiments.reproduce's job runner and control's resume: how many processes share the GPU at once,
staggered compiles, and a killed Table 4 shard continuing where it stopped."""
import json
import os
import sys

import numpy as np
import pytest

from experiments import reproduce

# a job: writes its start time, prints MARK after `mark_s`, ends after `end_s` more, writes its end time
JOB = ("import sys, time; d, name, mark_s, end_s = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4]); "
       "open(f'{d}/{name}.start', 'w').write(repr(time.time())); time.sleep(mark_s); "
       "open(f'{d}/{name}.mark', 'w').write(repr(time.time())); print('MARK', flush=True); time.sleep(end_s); "
       "open(f'{d}/{name}.end', 'w').write(repr(time.time()))")


def _jobs(tmp_path, n, mark_s=0.0, end_s=0.6):
    return [([sys.executable, "-c", JOB, str(tmp_path), f"j{i}", str(mark_s), str(end_s)],
             str(tmp_path / "logs" / f"j{i}.log")) for i in range(n)]


def _times(tmp_path, n, what):
    return [float(open(tmp_path / f"j{i}.{what}").read()) for i in range(n)]


def test_run_many_runs_at_most_parallel_jobs_at_once(tmp_path):
    reproduce._run_many(_jobs(tmp_path, 5), parallel=2)
    start, end = _times(tmp_path, 5, "start"), _times(tmp_path, 5, "end")
    # at every job's start, fewer than 2 others are running
    overlap = max(sum(s2 <= s < e2 for s2, e2 in zip(start, end)) for s in start)
    assert overlap <= 2
    assert overlap == 2   # and the pool is used: two did run together


def test_run_many_staggers_each_start_after_the_previous_jobs_mark(tmp_path):
    reproduce._run_many(_jobs(tmp_path, 3, mark_s=0.6, end_s=0.6), stagger="MARK")
    start, mark = _times(tmp_path, 3, "start"), _times(tmp_path, 3, "mark")
    assert start[1] >= mark[0] and start[2] >= mark[1]
    assert start[1] < _times(tmp_path, 3, "end")[0]   # it did not wait for the end: they overlap


def test_run_many_reports_every_failed_job(tmp_path):
    jobs = _jobs(tmp_path, 2) + [([sys.executable, "-c", "raise SystemExit(3)"], str(tmp_path / "logs" / "bad.log"))]
    with pytest.raises(RuntimeError, match="1 of 3 parallel commands failed"):
        reproduce._run_many(jobs, parallel=2)
    assert all(os.path.isfile(tmp_path / f"j{i}.end") for i in range(2))   # the others still ran to the end


# fails while a flag file is absent (making it), succeeds once it is there, and records each attempt's start
FLAKY = ("import os, sys, time; d = sys.argv[1]; open(f'{d}/flaky.tries', 'a').write(repr(time.time()) + '\\n'); "
         "f = f'{d}/flaky.flag'; ok = os.path.exists(f); open(f, 'w').close(); raise SystemExit(0 if ok else 4)")


# fails on its first run (records that run's start and end), then runs as JOB does
FAIL_ONCE = ("import os, sys, time; d, name = sys.argv[1], sys.argv[2]; f = f'{d}/{name}.failed'; "
             "first = not os.path.exists(f); open(f, 'a').close(); "
             "open(f'{d}/{name}.start', 'w').write(repr(time.time())); time.sleep(0.6); "
             "open(f'{d}/{name}.end', 'w').write(repr(time.time())); raise SystemExit(5 if first else 0)")


def test_run_many_retries_the_failed_jobs_a_quarter_as_many_at_a_time(tmp_path):
    """Eight jobs at once that all fail once (as shards that ran the card out of memory do): each is tried
    twice, the retries 2 at a time (8 // 4), and the stage then succeeds."""
    jobs = [([sys.executable, "-c", FAIL_ONCE, str(tmp_path), f"j{i}"], str(tmp_path / "logs" / f"j{i}.log"))
            for i in range(8)]
    reproduce._run_many(jobs, parallel=8, retry=True)
    start, end = _times(tmp_path, 8, "start"), _times(tmp_path, 8, "end")   # the retries' times
    overlap = max(sum(s2 <= s < e2 for s2, e2 in zip(start, end)) for s in start)
    assert overlap == 2
    assert all(open(tmp_path / "logs" / f"j{i}.log").read().count("$ ") == 2 for i in range(8))


def test_run_many_retries_a_failed_job_once_after_the_others(tmp_path):
    flaky = ([sys.executable, "-c", FLAKY, str(tmp_path)], str(tmp_path / "logs" / "flaky.log"))
    reproduce._run_many([flaky] + _jobs(tmp_path, 2, end_s=0.8), parallel=3, retry=True)
    tries = [float(t) for t in open(tmp_path / "flaky.tries").read().split()]
    assert len(tries) == 2 and tries[1] >= max(_times(tmp_path, 2, "end"))   # the second try came after both ended
    with pytest.raises(RuntimeError, match="1 of 3 parallel commands failed"):   # still failing: reported
        bad = ([sys.executable, "-c", "raise SystemExit(3)"], str(tmp_path / "logs" / "bad.log"))
        reproduce._run_many([bad] + _jobs(tmp_path, 2), parallel=3, retry=True)
    assert open(tmp_path / "logs" / "bad.log").read().count("$ ") == 2     # tried twice
    os.remove(tmp_path / "flaky.flag")
    reproduce._run_many([flaky], retry=True)                              # a lone job too
    assert len(open(tmp_path / "flaky.tries").read().split()) == 4


def test_control_run_resumes_a_killed_shard(tmp_path, monkeypatch):
    """A shard killed after 2 of 4 episodes: the rerun keeps those 2, runs episodes 2 and 3 only, and ends
    complete with the same records a run that was never killed writes."""
    from envs import cli
    from experiments import control
    cfg, _ = cli.parse_args(["--config", "experiments/configs/control_1obj.py", "--config.model=analytic",
                             "--config.episodes=4", "--config.first_episode=0"])

    class Model:
        label = "analytic"

    class Killed(Exception):
        pass

    calls, kill = [], [True]

    def episode(c, ep, model, video_dir):
        calls.append(ep)
        if ep == 2 and kill[0]:    # the first run dies in episode 2
            kill[0] = False
            raise Killed
        return dict(episode=ep, success=ep % 2 == 0, final_dist=0.01 * ep, steps=ep + 1, plan_s=[0.1],
                    perceive_s=[], failure=None)

    monkeypatch.setattr(control, "make_model", lambda name, c, ck=None: Model())
    monkeypatch.setattr(control, "run_episode", episode)
    out = str(tmp_path / "shard")
    with pytest.raises(Killed):
        control.run(cfg, out, None, progress=False)
    part = json.load(open(os.path.join(out, "results.json")))
    assert not part["complete"] and [e["episode"] for e in part["episodes"]["analytic"]] == [0, 1]
    res = control.run(cfg, out, None, progress=False)
    assert calls == [0, 1, 2, 2, 3] and res["complete"]
    fresh = control.run(cfg, str(tmp_path / "fresh"), None, progress=False)
    same = lambda a, b: json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)   # NaN medians compare equal
    assert same(res["episodes"], fresh["episodes"]) and same(res["aggregate"], fresh["aggregate"])
    # another checkpoint (or config) in the same folder starts over
    calls.clear()
    json.dump(dict(part, complete=False), open(os.path.join(out, "results.json"), "w"))
    control.run(cfg, out, "runs/other", progress=False)
    assert calls == [0, 1, 2, 3]


def _trained(out, n_obj, seeds=(0,), variants=("ours", "xyz")):
    """Mark runs as trained (their final_metrics.json), which is all the control stages look for."""
    for v in variants:
        for s in seeds:
            (out / "runs" / f"{n_obj}obj_{v}_s{s}").mkdir(parents=True, exist_ok=True)
            (out / "runs" / f"{n_obj}obj_{v}_s{s}" / "final_metrics.json").write_text("{}")


def _control_jobs(monkeypatch, out, stage, sc) -> list:
    """The (command, log) jobs a control stage would run at scale `sc`, none of them run."""
    jobs = []
    monkeypatch.setattr(reproduce, "_run_many", lambda js, **kw: jobs.extend(js))
    monkeypatch.setattr(reproduce, "control_table", lambda *a: None)
    try:
        reproduce.STAGES[stage](str(out), sc)
    except FileNotFoundError:   # merging the shards no job wrote
        pass
    return jobs


def test_control_without_ablations_runs_only_the_models_own_rows(tmp_path, monkeypatch):
    """`--sizes ablations=0`: Table 4's stages leave out ours' 3-view and true-state rows, in every setting;
    by default they run."""
    out = tmp_path / "repro"
    _trained(out, 2)

    def rows(stage, **sizes):
        jobs = _control_jobs(monkeypatch, out, stage, dict(reproduce.SCALES["paper"], **sizes))
        return sorted({os.path.basename(log).rsplit("_", 1)[0] for _, log in jobs})

    assert rows("control2") == ["control_2obj_ours", "control_2obj_ours_3v", "control_2obj_ours_gt", "control_2obj_xyz"]
    assert rows("control2", ablations=0) == ["control_2obj_ours", "control_2obj_xyz"]
    assert rows("control2_keep", ablations=0) == ["control_2obj_keep_ours", "control_2obj_keep_xyz"]


def test_control_shards_take_the_trained_seeds_in_turn(tmp_path, monkeypatch):
    """Table 4 covers every trained seed at the cost of one: shard i plans with the (i mod n)-th of the n
    trained seeds, the same seed for every model on a shard's episodes; with one seed trained, every shard
    uses it."""
    out = tmp_path / "repro"

    def checkpoints(seeds_trained):
        _trained(out, 2, seeds_trained)
        got = {}
        for cmd, log in _control_jobs(monkeypatch, out, "control2", dict(reproduce.SCALES["paper"], ablations=0)):
            row = os.path.basename(log)[:-4].rsplit("_", 1)[0]   # control_2obj_ours_<shard>.log
            first = int(next(a for a in cmd if a.startswith("--config.first_episode=")).split("=")[1])
            got.setdefault(row, []).append((first, os.path.basename(cmd[cmd.index("--checkpoint") + 1])))
        return {r: sorted(v) for r, v in got.items()}

    one = checkpoints([0])
    assert {c for v in one.values() for _, c in v} == {"2obj_ours_s0", "2obj_xyz_s0"}
    assert len(one["control_2obj_ours"]) == reproduce.SCALES["paper"]["control_shards"]
    two = checkpoints([0, 1])
    ours = [c for _, c in two["control_2obj_ours"]]
    assert ours == ["2obj_ours_s0", "2obj_ours_s1"] * (len(ours) // 2)
    assert [c.replace("xyz", "ours") for _, c in two["control_2obj_xyz"]] == ours   # same seed on the same episodes


def test_train_jobs_take_the_training_settings_from_the_config(tmp_path, monkeypatch):
    """One source per default: at the paper scale a training job overrides none of the training config's step
    cap, batch, validation interval or patience (experiments/configs/paper_<n>obj.py and train's defaults
    hold them); a --sizes value for one is passed on, with checkpoints as often as validation."""
    from envs import cli
    from envs.cli import ConfigError
    jobs = []
    monkeypatch.setattr(reproduce, "_run_many", lambda js, **kw: jobs.extend(js))
    sc = dict(reproduce.SCALES["paper"], name="paper", only="ours,xyz")
    keys = {"train.steps", "train.batch_size", "eval.every", "train.patience", "checkpoint.every"}

    def set_keys(cmd):
        return {a[len("--config."):].split("=")[0]: a.split("=", 1)[1] for a in cmd if a.startswith("--config.")}

    reproduce.STAGES["train2"](str(tmp_path), sc)
    assert len(jobs) == 4 and all(not keys & set(set_keys(cmd)) for cmd, _ in jobs)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    cfg, _ = cli.load_config_file(os.path.join(root, jobs[0][0][jobs[0][0].index("--config") + 1]))
    assert (cfg.train.steps, cfg.train.batch_size, cfg.eval.every, cfg.train.patience) == (40000, 8, 1000, 5)
    jobs.clear()
    reproduce.STAGES["train2"](str(tmp_path), dict(sc, steps=123, eval_every=50))
    got = set_keys(jobs[0][0])
    assert (got["train.steps"], got["eval.every"], got["checkpoint.every"]) == ("123", "50", "50")
    assert "train.batch_size" not in got and "train.patience" not in got
    jobs.clear()
    reproduce.STAGES["train1"](str(tmp_path), dict(reproduce.SCALES["smoke"], name="smoke", only="ours"))
    assert set_keys(jobs[0][0])["train.steps"] == str(reproduce.SCALES["smoke"]["steps"])
    with pytest.raises(ConfigError, match="steps='many' is not an integer"):   # a size, though None by default
        reproduce.main(["--out", str(tmp_path / "x"), "--stages", "tables", "--sizes", "steps=many"])
    # frames=2 asked for while --models keeps no world-frame variant: refused before any stage runs
    with pytest.raises(ConfigError, match="--models keeps none of them; name them \\(e.g. ours_world\\)"):
        reproduce.main(["--out", str(tmp_path / "x"), "--stages", "tables", "--models", "ours,xyz", "--sizes", "frames=2"])
    with pytest.raises(ConfigError, match="precisions=2 adds the '\\*_bf16' variants"):
        reproduce.main(["--out", str(tmp_path / "x"), "--stages", "tables", "--models", "ours", "--sizes", "precisions=2"])
    reproduce.main(["--out", str(tmp_path / "x"), "--stages", "tables", "--models", "ours,xyz_world", "--sizes", "frames=2"])


def test_init_from_starts_each_run_from_its_namesake_at_the_decayed_rate(tmp_path, monkeypatch):
    """--init-from SRC: every training job starts from SRC's run of its own name at a tenth of the paper
    configs' learning rate (1e-3, lr_decay_factor 0.1); a run SRC lacks is named before any job starts."""
    from envs.cli import ConfigError
    jobs = []
    monkeypatch.setattr(reproduce, "_run_many", lambda js, **kw: jobs.extend(js))
    src = tmp_path / "src"
    for name in ("1obj_ours_s0", "1obj_ours_s1", "1obj_xyz_s0"):
        (src / "runs" / name).mkdir(parents=True)
    sc = dict(reproduce.SCALES["paper"], name="paper", only="ours", init_from=str(src))
    reproduce.STAGES["train1"](str(tmp_path / "out"), sc)
    got = [{a.split("=")[0]: a.split("=", 1)[1] for a in cmd if a.startswith("--config.train.")} for cmd, _ in jobs]
    assert [g["--config.train.init_from"] for g in got] == [str(src / "runs" / f"1obj_ours_s{s}") for s in (0, 1)]
    assert all(float(g["--config.train.learning_rate"]) == pytest.approx(1e-4) for g in got)
    with pytest.raises(ConfigError, match="no run 1obj_xyz_s1 in .* to start 1obj xyz seed 1 from"):
        reproduce.STAGES["train1"](str(tmp_path / "out"), dict(sc, only="xyz"))
    with pytest.raises(ConfigError, match="no runs/ folder there"):
        reproduce.main(["--out", str(tmp_path / "x"), "--stages", "tables", "--init-from", str(tmp_path / "none")])


def test_paper_training_sets_take_their_size_from_the_generator_configs(tmp_path, monkeypatch):
    """The paper scale's training sets are the generator configs' own size (1,000 one-object and 600
    two-object trajectories, the sizes of the reported tables); --sizes n1=N still sets one."""
    from envs import cli
    ran = []
    monkeypatch.setattr(reproduce, "_run", lambda cmd, log, env=None, timeout=None: ran.append(cmd))
    sc = dict(reproduce.SCALES["paper"])
    reproduce.stage_data(str(tmp_path), sc, ["paper_1obj", "paper_2obj"])
    assert len(ran) == 2 and not [a for cmd in ran for a in cmd if a.startswith("--config.n_trajectories")]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    sizes = [cli.load_config_file(os.path.join(root, cmd[cmd.index("--config") + 1]))[0].n_trajectories for cmd in ran]
    assert sizes == [1000, 600]
    ran.clear()
    reproduce.stage_data(str(tmp_path), dict(sc, n1=256), ["paper_1obj"])
    assert "--config.n_trajectories=256" in ran[0]


def test_control_views_and_episodes_are_the_control_configs_unless_given(tmp_path, monkeypatch):
    """Table 4's perceiving agent uses experiments.control's own number of views and of episodes (its default
    config, the one source); --sizes control_views=N sets the views; the 3-view row asks for 3 either way."""
    out = tmp_path / "repro"
    _trained(out, 1)
    jobs = []

    def views(sc):
        jobs[:] = _control_jobs(monkeypatch, out, "control1", sc)
        got = {}
        for cmd, log in jobs:
            row = os.path.basename(log)[:-4].rsplit("_", 1)[0]
            got.setdefault(row, set()).update(a.split("=")[1] for a in cmd if a.startswith("--config.num_views="))
        return got

    paper = dict(reproduce.SCALES["paper"])
    assert views(paper) == {"control_1obj_ours": set(), "control_1obj_ours_3v": {"3"}, "control_1obj_ours_gt": set(),
                            "control_1obj_xyz": set()}
    assert views(dict(paper, control_views=2))["control_1obj_ours"] == {"2"}
    from experiments.control import default_config
    counts = [int(next(a for a in cmd if a.startswith("--config.episodes=")).split("=")[1])
              for cmd, log in jobs if os.path.basename(log).startswith("control_1obj_xyz_")]
    assert sum(counts) == default_config().episodes == 50     # Table 4's 50 episodes, from control's config


def test_tables_draw_every_models_single_step_error(tmp_path):
    """`tables` draws one bar per evaluated variant: the seed mean of its per-example errors on the test set
    with the most views, an interval around it, the per-seed means; a variant without an evaluation has none."""
    traj = np.repeat(np.arange(6), 4)
    rng = np.random.default_rng(0)
    for v, base in (("ours", 10.0), ("xyz_world", 20.0)):
        for seed in (0, 1):
            d = tmp_path / "eval" / f"1obj_{v}_s{seed}_gt"
            d.mkdir(parents=True)
            err = base + seed + rng.random(24)
            np.savez(d / "errors.npz", **{"test|3|single|trans_mm": err, "test|1|single|trans_mm": err + 5,
                                          "test|3|single|traj": traj, "test|1|single|traj": traj,
                                          "path|test": np.asarray("/data/t")})
    for run in ("ours_s0", "ours_s1", "xyz_world_s0", "xyz_world_s1", "xyz_s0"):   # xyz: trained, not evaluated
        (tmp_path / "runs" / f"1obj_{run}").mkdir(parents=True)
    bars = {b["label"]: b for b in reproduce._single_step_bars(str(tmp_path), 1, ["ours", "xyz", "xyz_world"])}
    assert sorted(bars) == ["ours", "xyz_world"] and bars["xyz_world"]["world"] and not bars["ours"]["world"]
    for v, b in bars.items():
        per = [np.load(tmp_path / "eval" / f"1obj_{v}_s{s}_gt" / "errors.npz")["test|3|single|trans_mm"].mean()
               for s in (0, 1)]
        assert b["views"] == 3 and b["seeds"] == pytest.approx(per) and b["mean"] == pytest.approx(np.mean(per))
        assert b["lo"] < b["mean"] < b["hi"]
    reproduce.tables(str(tmp_path), 1)
    assert (tmp_path / "report" / "single_step_1obj.png").stat().st_size > 5000
    assert "](single_step_1obj.png)" in (tmp_path / "report" / "tables_1obj.md").read_text()


@pytest.mark.parametrize("n_bars", [2, 6])
def test_model_bars_title_fits_the_figure(tmp_path, monkeypatch, n_bars):
    """The bars' title (as long as the tables' one) is wrapped to lie inside the figure, not cut at its edges."""
    from experiments import report
    figs = []
    real_save = report.save_png
    monkeypatch.setattr(report, "save_png", lambda plt, fig, path, **kw: (figs.append(fig), real_save(plt, fig, path, **kw))[1])
    bars = [dict(label=f"model {i}", mean=10.0 + i, lo=9.0 + i, hi=11.0 + i, seeds=[9.5 + i, 10.5 + i]) for i in range(n_bars)]
    title = ("1 object(s), held-out test set, 3 views, ground-truth boxes: mean of the seeds (dots) and its 95% "
             "interval (the paired intervals above are tighter)")
    report.plot_models(bars, str(tmp_path / "bars.png"), title)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    fig = figs[0]
    box = fig.axes[0].title.get_window_extent(FigureCanvasAgg(fig).get_renderer())
    assert 0 <= box.x0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height
    assert "".join(fig.axes[0].get_title().split()) == "".join(title.split())
