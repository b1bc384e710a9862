"""Training killed mid-step and mid-checkpoint-write, corrupted checkpoints, NaN/Inf in a batch,
and the determinism of the first losses on the CPU.

The killed runs are child processes running `experiments.train.train` (the function the CLI calls)
through `_CHILD` below, with `max_steps` so that no final evaluation is compiled. One chain on one
workdir: (1) a fresh run SIGKILLed at a seeded random moment after its first checkpoint, (2) a
restart that SIGKILLs itself the moment Orbax creates its next temporary checkpoint directory
(mid-write), (3) a restart run to the end. Every loss logged by any of them must equal, exactly, the
loss of the same step of an uninterrupted run (same data order: the loader's start_step; same RNG:
fold_in(rng, step)). The first segment, a fresh run, is also the CPU determinism check.
All processes share the session's persistent compilation cache (tests/conftest.py), so the CPU
compile of the tiny train step is paid about once; a cold and a warm cache gave bit-identical
losses when checked by hand (2026-12-14).
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from relutil import REPO, TINY_TRAIN, sub_env

STEPS = 10          # total steps of every run in the chain
EVERY = 2           # checkpoint every 2 steps, keep 2
LOSS_KEYS = ("loss", "loss_motion", "loss_detection", "loss_view", "grad_norm", "param_norm")

_CHILD = r"""
import os, signal, sys, threading, time
max_steps = int(sys.argv[1])
from envs import cli
from experiments import train as T
cfg, extra = cli.parse_args(sys.argv[2:], extra={"workdir": None})
wd = extra["workdir"]
if os.environ.get("REL_KILL_ON_CKPT_TMP"):
    ck = os.path.join(wd, "checkpoints")
    t0 = time.time()
    def names():   # tmp dirs created by this process (orbax reuses the name a killed save left)
        out = set()
        try:
            for n in os.listdir(ck):
                if "tmp" in n and os.stat(os.path.join(ck, n)).st_ctime >= t0:
                    out.add(n)
        except OSError:
            pass
        return out
    def watch():
        while True:
            new = names()
            if new:   # one write syscall, then the kill: no time for the save to finish in between
                os.write(1, f"KILLING mid-save of {sorted(new)}\n".encode())
                os.kill(os.getpid(), signal.SIGKILL)
            time.sleep(0.0002)
    threading.Thread(target=watch, daemon=True).start()
T.train(cfg, wd, progress=False, max_steps=max_steps)
print("CHILD DONE", flush=True)
"""


def _overrides(data):
    return [f"--config.data.path={data}", "--config.data.auto_generate=false", f"--config.train.steps={STEPS + 10}",
            "--config.train.log_every=1", f"--config.checkpoint.every={EVERY}", "--config.checkpoint.keep=2",
            "--config.eval.every=0"]


def _child(workdir, data, max_steps=STEPS, extra=(), **env):
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(max_steps), "--config", TINY_TRAIN,
                             "--workdir", str(workdir), *_overrides(data), *extra],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=sub_env(PYTHONUNBUFFERED=1, **env))


def _records(workdir):
    """Loss records of metrics.jsonl, in file order (a line cut by a kill is skipped)."""
    out = []
    p = os.path.join(workdir, "metrics.jsonl")
    if not os.path.exists(p):
        return out
    with open(p) as f:
        for line in f:
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if "loss" in r:
                out.append(r)
    return out


def _wait_for_step(proc, workdir, step, timeout=400):
    """Block until the child `proc` has logged `step` (or a later one) in workdir's metrics.jsonl."""
    t0 = time.time()
    while not any(r["step"] >= step for r in _records(workdir)):
        assert proc.poll() is None, proc.stdout.read()
        assert time.time() - t0 < timeout
        time.sleep(0.02)


def _steps_dirs(workdir):
    ck = os.path.join(workdir, "checkpoints")
    return sorted(int(n) for n in os.listdir(ck) if n.isdigit()) if os.path.isdir(ck) else []


@pytest.fixture(scope="module")
def chain(tiny_ref, tmp_path_factory):
    """Runs the reference and the killed chain once; returns what the tests check."""
    base = tmp_path_factory.mktemp("train_chain")
    ref_wd, wd = base / "ref", base / "killed"
    res = {"ref_wd": ref_wd, "wd": wd, "log": []}
    ref = _child(ref_wd, tiny_ref)   # uninterrupted reference, started first, runs alongside
    # its first logged step: the train step is compiled and in the session cache, so the chain's
    # runs load it instead of compiling it a second time
    _wait_for_step(ref, ref_wd, 1)
    # (1) fresh run, SIGKILL at a seeded random moment after the step-2 checkpoint exists
    rng = np.random.default_rng(7)
    delay = float(rng.uniform(0.0, 0.6))
    p = _child(wd, tiny_ref)
    _wait_for_step(p, wd, EVERY + 1)
    time.sleep(delay)
    p.send_signal(signal.SIGKILL)
    out1 = p.communicate()[0]
    res["log"].append(("random", delay, p.returncode, _steps_dirs(wd), out1[-300:]))
    res["first_segment"] = _records(wd)
    res["after_kill1"] = _steps_dirs(wd)
    # (2) restart; it kills itself when its first new Orbax temporary directory appears
    p = _child(wd, tiny_ref, REL_KILL_ON_CKPT_TMP=1)
    out2 = p.communicate(timeout=600)[0]
    res["kill2_rc"], res["out2"] = p.returncode, out2
    res["tmp_after_kill2"] = [n for n in os.listdir(wd / "checkpoints") if "tmp" in n]
    res["after_kill2"] = _steps_dirs(wd)
    res["log"].append(("mid-save", None, p.returncode, res["after_kill2"], res["tmp_after_kill2"]))
    # (3) restart to the end
    p = _child(wd, tiny_ref)
    res["out3"] = p.communicate(timeout=600)[0]
    res["rc3"] = p.returncode
    res["ref_out"] = ref.communicate(timeout=600)[0]
    assert ref.returncode == 0, res["ref_out"]
    res["ref"] = {r["step"]: r for r in _records(ref_wd)}
    res["got"] = _records(wd)
    print("train kill chain:", res["log"])
    return res


def test_training_resumes_after_kill_mid_step_and_mid_checkpoint_write(chain):
    c = chain
    assert c["log"][0][2] == -signal.SIGKILL
    assert c["after_kill1"], "no checkpoint before the first kill"
    assert c["kill2_rc"] == -signal.SIGKILL and "KILLING mid-save" in c["out2"], c["out2"][-2000:]
    # the restart resumed from the newest checkpoint the first kill left
    assert f"at step {c['after_kill1'][-1]}" in c["out2"], c["out2"][-2000:]
    # killed mid-write: a temporary directory is left, the half-written step is not a checkpoint
    assert c["tmp_after_kill2"], "the kill did not land inside a checkpoint write"
    assert c["after_kill2"] == c["after_kill1"]
    assert c["rc3"] == 0 and "CHILD DONE" in c["out3"], c["out3"][-2000:]
    assert f"at step {c['after_kill2'][-1]}" in c["out3"]
    assert _steps_dirs(c["wd"])[-1] == STEPS
    ref, got = c["ref"], c["got"]
    assert sorted(ref) == list(range(1, STEPS + 1))
    assert {r["step"] for r in got} == set(ref)
    replayed = len(got) - len(ref)
    assert replayed >= 1   # steps after the last checkpoint were logged twice: once killed, once resumed
    for r in got:
        for k in LOSS_KEYS:
            assert r[k] == ref[r["step"]][k], (r["step"], k, r[k], ref[r["step"]][k])


def test_first_losses_are_deterministic_on_cpu(chain):
    """Two fresh runs of the same config and seed (the reference and the first killed segment)."""
    seg = chain["first_segment"]
    assert len(seg) >= EVERY + 1
    for r in seg:
        for k in LOSS_KEYS:
            assert r[k] == chain["ref"][r["step"]][k], (r["step"], k)


# ------------------------------------------------------------------------------------ in-process

def _tiny_config(data, **over):
    from envs.cli import load_config_file
    cfg, validate = load_config_file(TINY_TRAIN)
    cfg.data.path = str(data)
    cfg.data.auto_generate = False
    cfg.train.steps = STEPS + 10
    cfg.train.log_every = 1
    cfg.checkpoint.every = EVERY
    cfg.checkpoint.keep = 2
    cfg.eval.every = 0
    for k, v in over.items():
        node = cfg
        *path, last = k.split(".")
        for pth in path:
            node = node[pth]
        node[last] = v
    validate(cfg)
    return cfg


def _template(cfg):
    from experiments import train as T
    from gphys_jax import train as TL
    return TL.create_train_state(T.build_model_config(cfg), T.build_train_config(cfg), int(cfg.seed))


def _finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(tree)
               if np.issubdtype(np.asarray(x).dtype, np.floating))


def test_corrupted_latest_checkpoint_falls_back_to_previous(chain, tmp_path):
    from experiments.checkpoint import Checkpointer
    wd = tmp_path / "w"
    shutil.copytree(chain["ref_wd"], wd)
    steps = _steps_dirs(wd)
    assert len(steps) == 2
    newest = wd / "checkpoints" / str(steps[-1])
    files = [os.path.join(d, f) for d, _, fs in os.walk(newest) for f in fs]
    data = [f for f in files if f"{os.sep}d{os.sep}" in f or "ocdbt" in f] or files
    assert data
    for f in data:               # truncate every array data file of the newest step to half
        with open(f, "r+b") as fh:
            fh.truncate(max(0, os.path.getsize(f) // 2))
    cfg = _tiny_config(chain["ref_wd"].parent)
    ck = Checkpointer(str(wd / "checkpoints"), EVERY, 2)
    try:
        with pytest.warns(UserWarning, match=str(steps[0])):
            st = ck.restore(_template(cfg))
    finally:
        ck.close()
    assert st is not None and int(st.step) == steps[0]


def test_checkpoint_from_another_config_names_the_shapes(chain, tiny_ref, tmp_path):
    """The train CLI on a workdir whose checkpoint has another model width: one line, no traceback."""
    wd = tmp_path / "w"
    shutil.copytree(chain["ref_wd"], wd)
    p = subprocess.run([sys.executable, "-m", "experiments.train", "--config", TINY_TRAIN, "--workdir", str(wd),
                        *_overrides(tiny_ref), "--config.model.feat=12"], cwd=REPO, capture_output=True, text=True,
                       env=sub_env(), timeout=600)
    err = [ln for ln in p.stderr.splitlines() if ln.startswith("error:")]
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr[-3000:]
    assert len(err) == 1 and "another model config" in err[0] and "parameter shapes differ" in err[0], p.stderr
    assert "checkpoint (" in err[0] and "vs config (" in err[0] and "12" in err[0]


class _Inject:
    """Wraps Dataset.batches so that the batch of global step `step` (1-based) carries NaN/Inf."""

    def __init__(self, monkeypatch, step, key="depth", value=np.nan):
        from envs.dataset import Dataset
        real = Dataset.batches
        me = self

        def batches(ds, *a, **kw):
            g = int(kw.get("start_step", 0))
            for b in real(ds, *a, **kw):
                g += 1
                if g == me.step and ds.split == "train":
                    b = dict(b)
                    b[key] = np.array(b[key], copy=True)
                    b[key].reshape(-1)[: max(1, b[key].size // 3)] = value
                yield b

        self.step = step
        monkeypatch.setattr(Dataset, "batches", batches)


def test_nan_in_batch_stops_naming_the_step_and_keeps_the_last_good_checkpoint(tiny_ref, tmp_path, monkeypatch):
    from experiments import train as T
    from experiments.checkpoint import Checkpointer
    cfg = _tiny_config(tiny_ref, nan_policy="stop")
    _Inject(monkeypatch, 5, "depth", np.nan)
    with pytest.raises(T.TrainingDiverged) as e:
        T.train(cfg, str(tmp_path / "w"), log=lambda *a: None, progress=False, max_steps=8)
    msg = str(e.value)
    assert "\n" not in msg and "non-finite loss at step 5" in msg and "last good checkpoint is step 4" in msg, msg
    recs = [json.loads(ln) for ln in open(tmp_path / "w" / "metrics.jsonl")]
    assert any(r.get("event") == "nonfinite" and r["step"] == 5 for r in recs)
    assert _steps_dirs(tmp_path / "w") == [2, 4]
    ck = Checkpointer(str(tmp_path / "w" / "checkpoints"), EVERY, 2)
    try:
        st = ck.restore(_template(cfg))
    finally:
        ck.close()
    assert int(st.step) == 4 and _finite(st.params.variables) and _finite(st.opt_state)
    # step 4 was trained: the restored parameters are not the initial ones
    init = _template(cfg).params.variables["params"]
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(init), jax.tree.leaves(st.params.variables["params"])))


def test_inf_in_batch_with_skip_policy_skips_that_update_only(tiny_ref, tmp_path, monkeypatch):
    from experiments import train as T
    cfg = _tiny_config(tiny_ref, nan_policy="skip")
    _Inject(monkeypatch, 3, "dp", np.inf)   # the target of the motion loss
    msgs = []
    out = T.train(cfg, str(tmp_path / "w"), log=msgs.append, progress=False, max_steps=5)
    assert out["step"] == 5
    assert any("non-finite loss at step 3" in m and "motion" in m for m in msgs), msgs
    recs = {r["step"]: r for r in map(json.loads, open(tmp_path / "w" / "metrics.jsonl")) if "loss" in r}
    assert recs[3]["isfinite"] == 0.0 and all(recs[s]["isfinite"] == 1.0 for s in (1, 2, 4, 5))
    # skipped: the parameters entering step 4 are those entering step 3
    assert recs[4]["param_norm"] == recs[3]["param_norm"] and recs[3]["param_norm"] != recs[2]["param_norm"]
    assert _steps_dirs(tmp_path / "w") == [4, 5]   # every 2 steps, plus the forced save at the end


def test_max_seconds_stops_early_says_so_and_still_evaluates(tiny_ref, tmp_path):
    """train.max_seconds (the budget experiments.reproduce gives every model): the run stops after the
    first step past the budget, the log names the step and the planned total, the final evaluation
    still runs, and final_metrics.json records both step counts."""
    from experiments import train as T
    cfg = _tiny_config(tiny_ref, **{"train.max_seconds": 1e-3, "eval.num_views": (2,)})
    msgs = []
    out = T.train(cfg, str(tmp_path / "w"), log=msgs.append, progress=False)
    planned = STEPS + 10
    assert 1 <= out["step"] < planned and out["planned_steps"] == planned, out
    assert any(f"reached at step {out['step']} of {planned} planned" in m for m in msgs), msgs
    assert np.isfinite(out["trans_mm"]) and np.isfinite(out["zero_motion_trans_mm"])
    saved = json.load(open(tmp_path / "w" / "final_metrics.json"))
    assert saved["step"] == out["step"] and saved["planned_steps"] == planned
    assert _steps_dirs(tmp_path / "w")[-1] == out["step"]   # the last step is checkpointed
