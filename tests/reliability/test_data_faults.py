"""Data generation killed (SIGKILL) at random and at chosen points, then resumed.

tests/envs/test_generate.py kills once, after the first shard is complete. Here the generator is
killed five times in a row on the same out dir: twice at a seeded random delay, inside a shard's write
(after its k-th .npy file), between a complete temporary shard and its rename, and between the
manifest's temporary file and its replace; after each kill everything a reader could take for data
is checked, and the final resumed dataset must equal an uninterrupted run trajectory by trajectory.
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from relutil import REPO, TINY, gen_cli, sub_env, traj_bytes
from envs import generate
from envs.dataset import Dataset, DatasetError

# A child that runs the generator CLI and SIGKILLs itself at a chosen point (argv[1]: hook, argv[2]: n).
_HOOKED = r"""
import os, signal, sys
hook, n = sys.argv[1], int(sys.argv[2])
sys.argv = ["envs.generate"] + sys.argv[3:]
import numpy as np
from envs import generate as g
calls = {"n": 0}
def die():
    os.kill(os.getpid(), signal.SIGKILL)
if hook == "npy":          # die after the n-th .npy file of the run is written (inside a shard.tmp-*)
    orig = np.save
    def save(*a, **k):
        orig(*a, **k)
        calls["n"] += 1
        if calls["n"] == n:
            die()
    g.np.save = save
elif hook in ("rename", "manifest"):
    orig_rename, orig_replace = os.rename, os.replace
    def rename(src, dst, *a, **k):   # a complete, fsynced shard.tmp-* is about to become final
        if hook == "rename" and ".tmp-" in str(src) and os.path.isdir(src):
            calls["n"] += 1
            if calls["n"] == n:
                die()
        return orig_rename(src, dst, *a, **k)
    def replace(src, dst, *a, **k):  # manifest.json.tmp-* written, not yet in place
        if hook == "manifest" and str(dst).endswith("manifest.json"):
            calls["n"] += 1
            if calls["n"] == n:
                die()
        return orig_replace(src, dst, *a, **k)
    g.os.rename, g.os.replace = rename, replace
from envs import cli
cli.run_main(g.main)
"""


def _hooked(out, hook, n):
    return subprocess.Popen([sys.executable, "-c", _HOOKED, hook, str(n), "--config", TINY, "--out", str(out),
                             "--quiet"], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=sub_env())


def _random_kill_state(out):
    """After a kill at a random moment: "finished" when the run had already written its complete
    manifest (the kill landed in its shutdown, nothing partial to check), else `_check_killed_state`.
    The final resume must reproduce the reference either way."""
    mpath = out / "manifest.json"
    if mpath.exists() and json.loads(mpath.read_text()).get("complete"):
        return "finished"
    return _check_killed_state(out)


def _check_killed_state(out) -> dict:
    """What a reader can see in a killed run's out dir is never partial. Returns a summary."""
    mpath = out / "manifest.json"
    seen = {"final_shards": 0, "tmp_dirs": 0}
    if mpath.exists():
        man = json.loads(mpath.read_text())   # atomic replace: always whole JSON
        assert man["complete"] is False
        with pytest.raises(DatasetError, match="incomplete"):
            Dataset(out)
    else:
        man = None
    cfg = generate.config_json(_tiny_cfg())
    plan = {(s, f"shard_{num:05d}"): ind for s, num, ind in generate.plan_shards(_tiny_cfg())}
    for split in ("train", "test"):
        d = out / split
        if not d.is_dir():
            continue
        for name in sorted(os.listdir(d)):
            if ".tmp-" in name:
                seen["tmp_dirs"] += 1
                continue
            # a final-named shard dir exists only complete: meta valid and every checksum right
            meta = generate.read_valid_meta(str(d / name), plan[(split, name)], check_files=True)
            assert meta is not None, f"{split}/{name} is final-named but incomplete"
            seen["final_shards"] += 1
    if man is not None:
        assert man["config"] == cfg
        # open what the (incomplete) manifest lists, as the loader would, through a snapshot marked
        # complete over just those shards: every listed shard verifies eagerly; no tmp name is listed
        snap = out.parent / (out.name + "_snapshot")
        shutil.rmtree(snap, ignore_errors=True)
        snap.mkdir()
        for split, sp in man["splits"].items():
            assert not [s for s in sp["shards"] if ".tmp-" in s["name"]]
            sp["n_shards"] = len(sp["shards"])
            sp["n_trajectories"] = sum(s["n"] for s in sp["shards"])
            if (out / split).is_dir():
                os.symlink(out / split, snap / split)
        man["complete"] = True
        (snap / "manifest.json").write_text(json.dumps(man))
        for split, sp in man["splits"].items():
            if sp["shards"]:
                Dataset(snap, split, verify="eager")
        shutil.rmtree(snap)
    return seen


_CFG = {}


def _tiny_cfg():
    if not _CFG:
        from envs.cli import load_config_file
        _CFG["c"] = load_config_file(TINY)[0]
    return _CFG["c"]


def _wait_for(path, p, timeout=120):
    t0 = time.time()
    while not path.exists():
        if p.poll() is not None:
            return False
        assert time.time() - t0 < timeout
        time.sleep(0.01)
    return True


def test_repeated_kills_then_resume_is_identical_per_trajectory(tiny_ref, tmp_path):
    out = tmp_path / "killed"
    rng = np.random.default_rng(20261214)
    delays = rng.uniform(0.0, 1.5, size=2)   # seconds after the run's first manifest write
    log = []

    # 1. random point, early (usually inside the first trajectory)
    p = gen_cli(out)
    started = _wait_for(out / "manifest.json", p)
    if started:
        time.sleep(float(delays[0]))
    p.send_signal(signal.SIGKILL)
    p.wait()
    log.append(("random", float(delays[0]), _random_kill_state(out)))

    # 2. inside a shard write: after 7 of the 22 .npy files of the first shard this run writes
    p = _hooked(out, "npy", 7)
    _, se = p.communicate(timeout=300)
    assert p.returncode == -signal.SIGKILL, se
    st = _check_killed_state(out)
    assert st["tmp_dirs"] >= 1   # the half-written shard.tmp-* is there, and nobody took it for data
    log.append(("mid-shard", 7, st))

    # plant a decoy: a complete copy of a reference shard under a tmp name, one file tampered
    decoy = out / "train" / "shard_00001.tmp-999999"
    if not decoy.exists():
        shutil.copytree(tiny_ref / "train" / "shard_00001", decoy)
        with open(decoy / "dp.npy", "r+b") as f:
            f.seek(-4, 2)
            f.write(b"\xff\xff\xff\xff")

    # 3. a whole, fsynced shard.tmp-* not yet renamed
    p = _hooked(out, "rename", 1)
    _, se = p.communicate(timeout=300)
    assert p.returncode == -signal.SIGKILL, se
    log.append(("before-rename", 1, _check_killed_state(out)))

    # 4. manifest.json.tmp-* written, not yet replaced (1st replace is at start-up, 2nd after a shard)
    p = _hooked(out, "manifest", 2)
    _, se = p.communicate(timeout=300)
    killed4 = p.returncode == -signal.SIGKILL
    log.append(("mid-manifest", 2, _check_killed_state(out) if killed4 else "finished"))

    # 5. random point again, then the final uninterrupted resume
    p = gen_cli(out)
    if _wait_for(out / "manifest.json", p):
        time.sleep(float(delays[1]))
    p.send_signal(signal.SIGKILL)
    p.wait()
    if p.returncode == -signal.SIGKILL:
        log.append(("random", float(delays[1]), _random_kill_state(out)))
    p = gen_cli(out)
    so, se = p.communicate(timeout=300)
    assert p.returncode == 0, se
    print("kills:", log)

    assert not [n for s in ("train", "test") for n in os.listdir(out / s) if ".tmp-" in n]
    ref, got = traj_bytes(tiny_ref), traj_bytes(out)
    assert sorted(ref) == sorted(got) == [0, 1, 2, 3]
    for i in ref:
        assert ref[i].keys() == got[i].keys()
        for k in ref[i]:
            assert ref[i][k] == got[i][k], f"trajectory {i} array {k} differs after kill + resume"
    ma = json.loads((tiny_ref / "manifest.json").read_text())
    mb = json.loads((out / "manifest.json").read_text())
    assert mb["complete"] and ma["splits"] == mb["splits"] and ma["counts"] == mb["counts"]
    # at least the three hooked kills landed mid-run
    assert sum(1 for e in log if e[2] != "finished") >= 3
