"""Data parallelism on 4 fake CPU devices (a subprocess with XLA_FLAGS, so this process's jax keeps
its own device count): 1-device and 4-device training of the tiny `ours` model give the same
losses for the same global batches, and a batch that does not split over the devices is a one-line
ConfigError before any data is read."""
import json
import os
import subprocess
import sys

import jax

from gphys_jax import parallel

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ENV4 = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}



def test_one_vs_four_devices_same_losses(tiny_model_data):
    data = tiny_model_data
    p = subprocess.run([sys.executable, os.path.join(REPO, "tests/gphys_jax/_parallel_worker.py"), str(data),
                        "ours", "group", "5"], capture_output=True, text=True, timeout=600, cwd=REPO, env=ENV4)
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(next(l for l in p.stdout.splitlines() if l.startswith("RESULT "))[len("RESULT "):])
    print(json.dumps({k: v for k, v in r.items() if k != "keys"}))
    assert r["steps"] == 5 and {"loss_motion", "loss_detection", "loss_view", "grad_norm"} <= set(r["keys"])
    assert r["state_devices"] == {"none": 1, "mesh1": 1, "mesh4": 4}
    # a 1-device mesh is today's single-device training, bit for bit
    assert r["rel_mesh1"] == 0.0 and r["param_mesh1"] == 0.0
    # the same state and global batch: every loss part and the gradient norm agree to float rounding
    # (the 4 devices only sum in another order), at each of 5 points along the training run
    assert r["rel_mesh4_same_start"] < 1e-5, r
    # free-running: Adam's first steps divide near-zero gradients by their own size, so rounding
    # differences grow (measured ~1e-4 after 5 steps); the runs still track each other
    assert r["rel_mesh4_loss"] < 2e-3, r
    assert r["losses_mesh4"][-1] < r["losses_mesh4"][0]


def test_batch_not_divisible_is_one_line_config_error(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.train", "--config", "experiments/configs/tiny.py",
                        "--config.train.batch_size=6", f"--config.data.path={tmp_path / 'none'}",
                        "--workdir", str(tmp_path / "run")], capture_output=True, text=True, timeout=300,
                       cwd=REPO, env=ENV4)
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert p.stderr.strip() == ("error: train.batch_size=6 is not divisible by 4 devices "
                                "(choose a multiple of 4)"), p.stderr
    assert not (tmp_path / "run").exists()


def test_helpers_on_this_process_devices():
    mesh = parallel.make_mesh()
    n = jax.device_count()
    assert mesh.axis_names == ("data",) and mesh.size == n
    assert parallel.process_rows(mesh, 4 * n) == slice(0, 4 * n)   # one host holds every row
    parallel.check_batch_size(2 * n, mesh)
    one = parallel.make_mesh(jax.devices()[:1])
    parallel.check_batch_size(7, one)                              # any batch splits over 1 device
    b = parallel.shard_batch({"x": jax.numpy.zeros((3, 2))}, one)
    assert b["x"].sharding == parallel.data_sharding(one)
