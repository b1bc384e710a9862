"""Physics faults injected into real pushes: detected, rejected, counted by reason; generation goes on.

tests/envs/test_generate.py checks rejection counting with a tightened workspace threshold (natural
rejections). Here the simulation itself is broken on purpose, inside `envs.push.execute_push`, on
the first attempt of every trajectory: an object teleported half into the table, an object given a
30 m/s velocity, the object moved onto the effector's start (the tip teleports inside it), and a
push speed of 50 m/s (config override for that attempt only). Each broken attempt must be rejected
by the sanity checks (never stored), the generator must retry and finish with all trajectories kept.
"""
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from envs import generate, push
from envs.cli import load_config_file
from relutil import REPO, TINY, sub_env

# fault -> reasons that are a correct detection of it
ALLOWED = {
    "into_table": {"penetration", "too_fast", "tipped", "arm_tracking"},
    "huge_velocity": {"too_fast", "left_workspace"},
    "effector_inside": {"penetration", "too_fast", "tipped", "arm_tracking", "left_workspace"},
    "speed50": {"arm_tracking", "too_fast"},
}


def _small_cfg(n):
    cfg, validate = load_config_file(TINY)
    cfg.n_trajectories = n
    cfg.test_fraction = 0.0
    cfg.shard_size = n
    cfg.n_objects = 1
    cfg.n_steps = 1
    cfg.camera_ids = (2, 13)
    cfg.image_size = (32, 32)
    validate(cfg)
    return cfg


def _obj_adr(scene, i=0):
    m = scene.model
    j = m.body_jntadr[scene.object_body_ids[i]]
    return int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])


def _apply(fault, scene, action):
    m, d = scene.model, scene.data
    qa, va = _obj_adr(scene)
    if fault == "into_table":
        d.qpos[qa + 2] = 0.0          # object centre on the table plane: its lower half inside the table
    elif fault == "huge_velocity":
        d.qvel[va:va + 3] = (30.0, 0.0, 0.0)
    elif fault == "effector_inside":
        d.qpos[qa:qa + 2] = action[:2]  # the push starts inside the object
    mujoco.mj_forward(m, d)


def test_injected_physics_faults_are_rejected_counted_and_generation_goes_on(tmp_path, monkeypatch):
    faults = ["into_table", "huge_velocity", "effector_inside", "speed50"]
    cfg = _small_cfg(len(faults))
    plan = {(i, 0): f for i, f in enumerate(faults)}   # attempt 0 of trajectory i gets fault i
    current = {}
    seen = {}   # (i, attempt) -> reason the injected attempt was rejected with
    real_sim, real_push = push.simulate_trajectory, push.execute_push

    def sim(c, seed, render=True):
        _, i, attempt = seed
        fault = plan.get((i, attempt))
        current["fault"], current["pushes"] = fault, 0
        if fault == "speed50":
            c = c.copy_and_resolve_references() if hasattr(c, "copy_and_resolve_references") else c
            c.push.speed = 50.0
        try:
            return real_sim(c, seed, render=render)
        except push.Rejected as e:
            if fault:
                seen[(i, attempt)] = e.reason
            raise
        finally:
            current["fault"] = None

    def exe(scene, action, pcfg=push.PushConfig(), target=0):
        if current.get("fault") and current["fault"] != "speed50" and current["pushes"] == 0:
            _apply(current["fault"], scene, np.asarray(action))
        current["pushes"] += 1
        return real_push(scene, action, pcfg, target)

    monkeypatch.setattr(push, "simulate_trajectory", sim)
    monkeypatch.setattr(push, "execute_push", exe)
    man = generate.generate(cfg, str(tmp_path / "faulty"), workers=1, progress=False, log=lambda *a: None)

    assert set(seen) == set(plan), f"injected faults not rejected: {set(plan) - set(seen)}"
    for key, reason in seen.items():
        assert reason in ALLOWED[plan[key]], (plan[key], reason)
    c = man["counts"]
    assert man["complete"] and c["kept"] == len(faults)
    assert c["attempts"] == c["kept"] + c["rejected_total"]
    for reason in set(seen.values()):
        assert c["rejected"].get(reason, 0) >= list(seen.values()).count(reason), c
    att = np.load(tmp_path / "faulty" / "train" / "shard_00000" / "attempt.npy")
    assert np.all(att >= 1) and att.sum() == c["rejected_total"]
    # the kept trajectories are sane: finite, resting on the table
    pos = np.load(tmp_path / "faulty" / "train" / "shard_00000" / "obj_pos.npy")
    assert np.all(np.isfinite(pos)) and np.all(pos[..., 2] > 0.0)
    text = generate.summary_text(man)
    for reason in set(seen.values()):
        assert reason in text
    print("rejections:", {plan[k]: v for k, v in seen.items()}, c["rejected"])


def test_execute_push_detects_object_inside_table():
    """The check itself, without the generator: a push on an object sunk into the table raises."""
    from envs import scene as _scene
    cfg = _small_cfg(1)
    rng = np.random.default_rng(3)
    sc = _scene.build_scene(push.scene_config_from(cfg, "rod"), rng)
    sc.settle(0.2)
    pcfg = push.push_config_from(cfg)
    a = push.sample_action(sc, rng, 0, pcfg)
    qa, _ = _obj_adr(sc)
    sc.data.qpos[qa + 2] = -0.01
    mujoco.mj_forward(sc.model, sc.data)
    with pytest.raises(push.Rejected) as e:
        push.execute_push(sc, a, pcfg, target=0)
    assert e.value.reason in ALLOWED["into_table"]


def test_cli_all_attempts_rejected_is_one_line(tmp_path):
    p = subprocess.run([sys.executable, "-m", "envs.generate", "--config", TINY, "--out", str(tmp_path / "x"),
                        "--quiet", "--config.push.speed=50", "--config.max_attempts=2",
                        "--config.n_trajectories=1", "--config.test_fraction=0"],
                       cwd=REPO, capture_output=True, text=True, env=sub_env(), timeout=300)
    assert p.returncode != 0
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "arm_tracking" in lines[0], p.stderr
