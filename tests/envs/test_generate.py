"""envs.generate: CLI on the tiny config, manifest, determinism under kill + resume, rejections."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs import generate
from envs.cli import load_config_file
from envs.dataset import Dataset, DatasetError

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TINY = os.path.join(REPO, "envs", "configs", "tiny.py")


def _cli(out, *extra, **kw):
    return subprocess.Popen([sys.executable, "-m", "envs.generate", "--config", TINY, "--out", str(out), "--quiet",
                             *extra], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.fixture(scope="module")
def tiny(tiny_model_data):
    """The tiny dataset generated once per session by the CLI (tests/conftest.py; stdout in stdout.txt)."""
    return tiny_model_data


def _arrays(root):
    out = {}
    for split in ("train", "test"):
        d = os.path.join(root, split)
        for shard in sorted(os.listdir(d)):
            for f in sorted(os.listdir(os.path.join(d, shard))):
                if f.endswith(".npy"):
                    out[(split, shard, f)] = np.load(os.path.join(d, shard, f))
    return out


def test_cli_manifest_complete(tiny):
    m = json.loads((tiny / "manifest.json").read_text())
    cfg, _ = load_config_file(TINY)
    assert m["complete"] and m["format"] == generate.FORMAT
    assert m["config"] == generate.config_json(cfg) and m["seed"] == cfg.seed
    assert m["code_version"] and m["code_version"] != "unknown"
    assert m["cameras"] == ["cam02", "cam06", "cam13", "cam22"] and m["image_size"] == [64, 64]
    assert m["grid"]["shape"] == [16, 16, 4] and m["grid"]["lo"] == [-0.32, -0.32, -0.02]
    np.testing.assert_allclose(m["grid"]["hi"], [0.32, 0.32, 0.14])
    assert m["splits"]["train"]["n_trajectories"] == 3 and m["splits"]["test"]["n_trajectories"] == 1
    assert [s["indices"] for s in m["splits"]["train"]["shards"]] == [[0, 1], [2]]
    assert m["splits"]["test"]["shards"][0]["indices"] == [3]
    c = m["counts"]
    assert c["kept"] == 4 and c["steps"] == 8 and c["attempts"] == 4 + c["rejected_total"]
    # per-shard checksums in the manifest equal the files
    for split in ("train", "test"):
        for s in m["splits"][split]["shards"]:
            for f, h in s["files"].items():
                assert generate.sha256_file(str(tiny / split / s["name"] / f)) == h
    so = (tiny / "stdout.txt").read_text()
    assert "kept 4 trajectories" in so and "contact fraction" in so and "views/s" in so


def test_stored_arrays_layout_and_motion(tiny):
    d = os.path.join(tiny, "train", "shard_00000")
    ld = lambda k: np.load(os.path.join(d, k + ".npy"))  # noqa: E731
    N, T, C, O = 2, 2, 4, 2
    assert ld("rgb").shape == (N, T + 1, C, 64, 64, 3) and ld("rgb").dtype == np.uint8
    assert ld("depth").dtype == np.uint16 and ld("depth").shape == (N, T + 1, C, 64, 64)
    assert ld("seg").dtype == np.int8
    assert ld("obj_occ").dtype == np.uint8 and ld("obj_occ").shape == (N, T + 1, O, 16, 16, 4)
    assert ld("obj_occ").max() == 255
    assert ld("tip_path").shape == (N, T, 16, 3) and ld("action").shape == (N, T, 4)
    assert ld("obj_id").dtype == np.int16 and ld("effector").dtype == np.int16
    # depth is in millimetres: the table/objects are 0.5-1.5 m from the cameras
    dep = ld("depth")
    assert 400 < np.median(dep[dep > 0]) < 1600
    pos, quat, dp, dq = ld("obj_pos"), ld("obj_quat"), ld("dp"), ld("dq")
    np.testing.assert_allclose(dp, pos[:, 1:] - pos[:, :-1], atol=1e-5)
    assert np.all(dq[..., 0] >= 0)
    q = lambda a: Rotation.from_quat(a.reshape(-1, 4)[:, [1, 2, 3, 0]].astype(float))  # noqa: E731
    err = (q(dq) * q(quat[:, :-1]) * q(quat[:, 1:]).inv()).magnitude()
    assert err.max() < 1e-4


def test_kill_and_resume_is_byte_identical(tiny, tmp_path):
    out = tmp_path / "killed"
    p = _cli(out)
    first = out / "train" / "shard_00000" / "meta.json"
    t0 = time.time()
    while not first.exists():
        assert p.poll() is None, "generator finished before it could be killed"
        assert time.time() - t0 < 120
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    m = json.loads((out / "manifest.json").read_text())
    assert not m["complete"]
    with pytest.raises(DatasetError, match="incomplete"):
        Dataset(out)
    p = _cli(out, "--workers", "2")   # another worker count: the set must not depend on scheduling
    so, se = p.communicate(timeout=300)
    assert p.returncode == 0, se
    assert "resume" in so or "resume" in se
    assert not [n for s in ("train", "test") for n in os.listdir(out / s) if ".tmp-" in n]
    a, b = _arrays(tiny), _arrays(out)
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].tobytes() == b[k].tobytes(), k
    ma = json.loads((tiny / "manifest.json").read_text())
    mb = json.loads((out / "manifest.json").read_text())
    assert ma["splits"] == mb["splits"] and ma["counts"] == mb["counts"]


def test_rejections_are_counted_and_generation_goes_on(tmp_path):
    cfg, validate = load_config_file(TINY)
    cfg.n_trajectories = 2
    cfg.test_fraction = 0.0
    cfg.n_objects = 1
    cfg.n_steps = 1
    cfg.camera_ids = (2, 13)
    cfg.push.workspace_margin = -0.13   # objects must stay within |x|, |y| < 0.17 m
    validate(cfg)
    man = generate.generate(cfg, str(tmp_path / "rej"), workers=1, progress=False, log=lambda *a: None)
    c = man["counts"]
    assert c["kept"] == 2
    assert c["rejected"].get("left_workspace", 0) >= 1, c
    assert c["attempts"] == 2 + c["rejected_total"]
    att = np.load(tmp_path / "rej" / "train" / "shard_00000" / "attempt.npy")
    assert att.sum() == c["rejected_total"]
    text = generate.summary_text(man)
    assert "left_workspace" in text


def test_cli_bad_config_is_one_line(tmp_path):
    p = _cli(tmp_path / "x", "--config.n_trajectoriez=3")
    so, se = p.communicate(timeout=120)
    assert p.returncode == 2 and "unknown config key" in se and "Traceback" not in se
    p = _cli(tmp_path / "x", "--config.shard_size=0")
    so, se = p.communicate(timeout=120)
    assert p.returncode == 2 and "shard_size" in se and "Traceback" not in se


def test_other_config_in_out_dir_is_refused(tiny):
    p = _cli(tiny, "--config.seed=7")
    so, se = p.communicate(timeout=120)
    assert p.returncode == 2 and "another config" in se


def test_a_manifest_with_fewer_push_fields_is_the_same_config():
    """The push group holds every PushConfig field at its default (written once, in the dataclass); a
    manifest from when it held some of them, the rest at their defaults, is the same config, and a
    changed value is not."""
    from envs import cli
    from envs.push import PushConfig
    import dataclasses
    cfg, _ = cli.parse_args(["--config", "envs/configs/paper_1obj.py"])
    assert set(cfg.push) == {f.name for f in dataclasses.fields(PushConfig)}
    new = generate.config_json(cfg)
    old = dict(new, push={k: new["push"][k] for k in ("push_height", "speed", "travel_range", "max_speed")})
    assert generate._same_config(old, new) and generate._same_config(new, old)
    assert not generate._same_config(dict(old, push=dict(old["push"], speed=0.2)), new)


def test_configs_validate():
    for name in ("tiny", "quickstart", "paper_1obj", "paper_2obj", "varfinger", "novel"):
        cfg, validate = load_config_file(os.path.join(REPO, "envs", "configs", name + ".py"))
        validate(cfg)
    cfg, _ = load_config_file(os.path.join(REPO, "envs", "configs", "paper_1obj.py"))
    assert cfg.image_size == (128, 128) and len(cfg.camera_ids) == 27 and cfg.grid_shape == (64, 64, 16)
