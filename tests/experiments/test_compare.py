"""experiments.compare: paired differences of two evaluations, bootstrap over trajectories."""
import numpy as np
import pytest
import scipy.stats

from envs.cli import ConfigError
from experiments import compare


def _npz(path, single, multi_skip, multi_noskip, traj, data="/data/x"):
    np.savez(path, **{"test|2|single|trans_mm": single, "test|2|single|traj": traj,
                      "test|2|multi|skip_trans_mm": multi_skip, "test|2|multi|noskip_trans_mm": multi_noskip,
                      "test|2|multi|traj": np.unique(traj), "path|test": np.asarray(data)})


def test_paired_exact_shift():
    a = np.arange(12.0)
    r = compare.paired(a, a - 1.5, np.repeat(np.arange(4), 3))
    assert r["diff"] == pytest.approx(-1.5) and r["lo"] == pytest.approx(-1.5) and r["hi"] == pytest.approx(-1.5)
    assert r["b_better"] == 1.0 and r["n"] == 12 and r["n_traj"] == 4


def test_paired_interval_matches_a_t_interval_over_trajectories():
    """Equal examples per trajectory: the bootstrap 95% interval of the mean difference is close
    to scipy's t interval over the per-trajectory mean differences, and covers the true shift."""
    rng = np.random.default_rng(0)
    n_traj, per = 200, 4
    traj = np.repeat(np.arange(n_traj), per)
    scene = np.repeat(rng.normal(0, 3, n_traj), per)                  # shared within a trajectory
    a = 30 + rng.normal(0, 10, traj.size)
    b = a - 1.0 + scene + rng.normal(0, 2, traj.size)
    r = compare.paired(a, b, traj, n_boot=4000)
    d = (b - a).reshape(n_traj, per).mean(1)
    lo, hi = scipy.stats.t.interval(0.95, n_traj - 1, loc=d.mean(), scale=scipy.stats.sem(d))
    assert r["lo"] < -1.0 < r["hi"]
    assert abs((r["hi"] - r["lo"]) / (hi - lo) - 1) < 0.15
    assert abs(r["lo"] - lo) < 0.1 and abs(r["hi"] - hi) < 0.1



def test_paired_ratio_interval():
    """B / A: exact for b = c * a; otherwise the trajectory bootstrap's percentile interval of
    sum(b) / sum(a) agrees with scipy.stats.bootstrap's (paired over trajectories) within Monte Carlo
    noise, and covers the true ratio."""
    traj = np.repeat(np.arange(4), 3)
    r = compare.paired(np.arange(1.0, 13.0), 0.5 * np.arange(1.0, 13.0), traj)
    assert r["ratio"] == pytest.approx(0.5) and r["ratio_lo"] == pytest.approx(0.5) and r["ratio_hi"] == pytest.approx(0.5)
    rng = np.random.default_rng(1)
    n_traj, per = 150, 5
    traj = np.repeat(np.arange(n_traj), per)
    a = 20 + rng.gamma(2.0, 5.0, traj.size)
    b = 0.5 * a + np.repeat(rng.normal(0, 2, n_traj), per) + rng.normal(0, 3, traj.size)
    r = compare.paired(a, b, traj, n_boot=4000)
    sa, sb = a.reshape(n_traj, per).sum(1), b.reshape(n_traj, per).sum(1)
    ref = scipy.stats.bootstrap((sa, sb), lambda x, y, axis=-1: y.sum(axis) / x.sum(axis), paired=True,
                                vectorized=True, n_resamples=4000, method="percentile", random_state=0)
    lo, hi = ref.confidence_interval
    assert r["ratio"] == pytest.approx(b.sum() / a.sum())
    assert r["ratio_lo"] < 0.5 < r["ratio_hi"]
    assert abs(r["ratio_lo"] - lo) < 0.01 and abs(r["ratio_hi"] - hi) < 0.01

def test_compare_two_files_and_one(tmp_path):
    traj = np.repeat(np.arange(5), 2)
    ms = np.tile(np.arange(1.0, 4.0), (5, 1)) * 10                          # [5 objects, 3 pushes]
    _npz(tmp_path / "a.npz", np.full(10, 20.0), ms, ms + 1, traj)
    _npz(tmp_path / "b.npz", np.full(10, 18.0), ms - 2, ms, traj)
    rows = {r["metric"]: r for r in compare.compare(str(tmp_path / "a.npz"), str(tmp_path / "b.npz"))}
    assert rows["test 2v single step trans_mm"]["diff"] == pytest.approx(-2.0)
    assert rows["test 2v push 3 skip_trans_mm"]["mean_a"] == pytest.approx(30.0)
    assert rows["test 2v push 3 skip_trans_mm"]["diff"] == pytest.approx(-2.0)
    one = compare.compare(str(tmp_path / "a.npz"))                              # no skip vs skip
    assert [r["diff"] for r in one] == pytest.approx([1.0, 1.0, 1.0])
    z = dict(np.load(tmp_path / "a.npz"))
    np.savez(tmp_path / "bg.npz", **z, **{"test|2|multi|skip_bg_trans_mm": ms - 3})
    one = {r["metric"]: r["diff"] for r in compare.compare(str(tmp_path / "bg.npz"))}
    assert one["test 2v push 2 trans_mm: skip -> skip + background"] == pytest.approx(-3.0)
    assert one["test 2v push 2 trans_mm: skip -> no skip"] == pytest.approx(1.0) and len(one) == 6
    compare.main([str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), "--out", str(tmp_path / "c.md")])
    assert "| test 2v single step trans_mm | 20.00 | 18.00 | -2.00 |" in (tmp_path / "c.md").read_text()


def test_compare_refuses_other_examples(tmp_path):
    traj = np.repeat(np.arange(5), 2)
    ms = np.ones((5, 3))
    _npz(tmp_path / "a.npz", np.ones(10), ms, ms, traj)
    _npz(tmp_path / "b.npz", np.ones(8), ms, ms, traj[:8])
    with pytest.raises(ConfigError, match="different examples"):
        compare.compare(str(tmp_path / "a.npz"), str(tmp_path / "b.npz"))
    _npz(tmp_path / "c.npz", np.ones(10), ms, ms, traj, data="/data/other")
    with pytest.raises(ConfigError, match="evaluated on"):
        compare.compare(str(tmp_path / "a.npz"), str(tmp_path / "c.npz"))
    z = dict(np.load(tmp_path / "a.npz"))
    np.savez(tmp_path / "s0.npz", **z, **{"meta|seed": np.asarray("0")})
    np.savez(tmp_path / "s1.npz", **z, **{"meta|seed": np.asarray("1")})
    with pytest.raises(ConfigError, match="seed"):
        compare.compare(str(tmp_path / "s0.npz"), str(tmp_path / "s1.npz"))
    with pytest.raises(ConfigError, match="no such file"):
        compare.compare(str(tmp_path / "missing.npz"))


def test_other_paths_with_the_same_pushes_are_one_test_set(tmp_path, capsys):
    """A test set rendered again (another path, e.g. at 128x128) pairs when every example's trajectory
    and true motion are bit-identical; one differing dp* or no dp* at all is refused."""
    traj = np.repeat(np.arange(5), 2)
    ms = np.ones((5, 3))
    dp = np.random.default_rng(0).normal(size=(10, 3))
    off = dp.copy()
    off[7, 0] += 1e-9
    for name, data, d, err in (("a", "/data/x", dp, 20.0), ("b", "/data/x_128", dp, 18.0),
                               ("c", "/data/y", off, 18.0)):
        _npz(tmp_path / f"{name}.npz", np.full(10, err), ms, ms, traj, data=data)
        z = dict(np.load(tmp_path / f"{name}.npz"))
        np.savez(tmp_path / f"{name}.npz", **z, **{"test|2|single|dp_true": d})
    notes = []
    rows = {r["metric"]: r for r in compare.compare(str(tmp_path / "a.npz"), str(tmp_path / "b.npz"), notes)}
    assert rows["test 2v single step trans_mm"]["diff"] == pytest.approx(-2.0)
    assert len(notes) == 1 and "/data/x_128" in notes[0] and "the same pushes" in notes[0]
    compare.main([str(tmp_path / "a.npz"), str(tmp_path / "b.npz")])
    assert "other paths, the same pushes" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="pushes differ"):
        compare.compare(str(tmp_path / "a.npz"), str(tmp_path / "c.npz"))
    _npz(tmp_path / "nodp.npz", np.ones(10), ms, ms, traj, data="/data/x_128")      # no dp_true: path decides
    with pytest.raises(ConfigError, match="evaluated on"):
        compare.compare(str(tmp_path / "a.npz"), str(tmp_path / "nodp.npz"))


def test_comma_separated_files_are_seed_means(tmp_path):
    """`compare A0,A1 B0,B1`: each model's per-example errors averaged over its seeds, then paired."""
    traj = np.repeat(np.arange(5), 2)
    ms = np.ones((5, 3))
    for name, single in (("a0", 20.0), ("a1", 24.0), ("b0", 19.0), ("b1", 17.0)):
        _npz(tmp_path / f"{name}.npz", np.full(10, single), ms, ms, traj)
    a, b = f"{tmp_path}/a0.npz,{tmp_path}/a1.npz", f"{tmp_path}/b0.npz,{tmp_path}/b1.npz"
    rows = {r["metric"]: r for r in compare.compare(a, b)}
    r = rows["test 2v single step trans_mm"]
    assert (r["mean_a"], r["mean_b"], r["diff"]) == pytest.approx((22.0, 18.0, -4.0))
    assert {r["metric"]: r for r in compare.compare_groups(a.split(","), b.split(","))} == rows
    compare.main([a, b, "--out", str(tmp_path / "c.md")])
    assert "| test 2v single step trans_mm | 22.00 | 18.00 | -4.00 |" in (tmp_path / "c.md").read_text()


def test_a_test_set_is_known_by_its_fingerprint_not_its_path(tmp_path):
    """Every GPU session regenerates its sets at one path: equal fingerprints pair across paths, different
    ones are refused at the same path (even with equal pushes), for two models and for one model's seeds;
    without fingerprints, the same path with other pushes is refused too."""
    traj = np.repeat(np.arange(5), 2)
    ms = np.ones((5, 3))
    dp = np.random.default_rng(1).normal(size=(10, 3))

    def save(name, data, sha, d=dp, err=20.0):
        _npz(tmp_path / f"{name}.npz", np.full(10, err), ms, ms, traj, data=data)
        z = dict(np.load(tmp_path / f"{name}.npz"))
        extra = {"test|2|single|dp_true": d} | ({"sha|test": np.asarray(sha)} if sha else {})
        np.savez(tmp_path / f"{name}.npz", **z, **extra)
        return str(tmp_path / f"{name}.npz")

    a = save("a", "/tmp/repro/data/test_1obj", "704ca02a556695ce" + "0" * 48)
    here = save("here", "/home/u/data/test_1obj", "704ca02a556695ce" + "0" * 48, dp + 1.0, 18.0)
    notes = []
    rows = {r["metric"]: r for r in compare.compare(a, here, notes)}
    assert rows["test 2v single step trans_mm"]["diff"] == pytest.approx(-2.0)
    assert len(notes) == 1 and "the same trajectories fingerprint 704ca02a556695ce" in notes[0]
    other = save("other", "/tmp/repro/data/test_1obj", "1" * 64)        # another session's draw, same path
    with pytest.raises(ConfigError, match="different test sets"):
        compare.compare(a, other)
    with pytest.raises(ConfigError, match="different test sets"):
        compare.seed_mean([a, other])                                   # one model's seeds on two sets
    old = save("old", "/tmp/repro/data/test_1obj", "", dp + 1e-6)       # no fingerprint: the pushes decide
    with pytest.raises(ConfigError, match="pushes differ"):
        compare.compare(a, old)
    assert compare.compare(a, save("old_same", "/tmp/repro/data/test_1obj", "", dp))
