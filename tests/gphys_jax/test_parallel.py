"""Data parallelism on 4 fake CPU devices (a subprocess with XLA_FLAGS, so this process's jax keeps
its own device count): 1-device-mesh and 4-device-mesh training of the tiny `ours` model give the
same losses for the same global batches, and a batch that does not split over the devices is a
one-line ConfigError before any data is read. In this process: a 1-device mesh trains bit for bit
like no mesh (the library default), on the tiny `xyz` model (the mesh code is model-agnostic, and
xyz compiles in seconds where ours takes a minute)."""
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
    assert r["state_devices"] == {"mesh1": 1, "mesh4": 4}
    # the same state and global batch: every loss part and the gradient norm agree to float rounding
    # (the 4 devices only sum in another order), at each of 5 points along the training run
    assert r["rel_mesh4_same_start"] < 1e-5, r
    # free-running: Adam's first steps divide near-zero gradients by their own size, so rounding
    # differences grow (measured ~1e-4 after 5 steps); the runs still track each other
    assert r["rel_mesh4_loss"] < 2e-3, r
    assert r["losses_mesh4"][-1] < r["losses_mesh4"][0]


def test_one_device_mesh_is_no_mesh_bit_for_bit(tiny_model_data):
    """No mesh (gphys_jax's default) and a 1-device mesh (what experiments.train uses on one device):
    the same losses, gradient norms and final parameters, exactly."""
    import numpy as np
    from _parallel_worker import tiny_setup
    from gphys_jax import train as TL
    mcfg, tcfg, batches = tiny_setup(tiny_model_data, "xyz", 3)
    out = {}
    for name, mesh in (("none", None), ("mesh1", parallel.make_mesh(jax.devices()[:1]))):
        state, step, rec = TL.create_train_state(mcfg, tcfg, 0, mesh=mesh), TL.make_train_step(tcfg, mesh), []
        for b in TL.device_prefetch(batches, 2, mesh=mesh):
            state, m = step(state, b)
            rec.append({k: float(v) for k, v in jax.device_get(m).items() if k == "grad_norm" or "loss" in k})
        out[name] = (rec, [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params.variables))])
    assert out["none"][0] == out["mesh1"][0] and out["none"][0][-1]["loss"] > 0
    assert all(np.array_equal(a, b) for a, b in zip(out["none"][1], out["mesh1"][1]))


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
