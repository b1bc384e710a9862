"""studies.ceiling: the splits, the oracle fit, and the whole study on a small physics-only set."""
import json
import os

import numpy as np
import pytest

from envs import generate as G
from envs.cli import ConfigError, load_config_file
from studies import ceiling as C


def test_splits_hold_the_generators_test_split_and_are_disjoint():
    cfg, _ = load_config_file("envs/configs/paper_1obj.py")
    cfg.n_trajectories = 256
    sp = C.splits(800, 256, float(cfg.test_fraction))
    # the 'gpu' test set is exactly envs.generate's test split of a 256-trajectory paper_1obj set
    np.testing.assert_array_equal(sp["test_gpu"], G.split_indices(cfg)["test"])
    gpu_train = np.concatenate([sp["gpu"]["train"], sp["gpu"]["val"]])
    np.testing.assert_array_equal(np.sort(gpu_train), G.split_indices(cfg)["train"])
    large = np.concatenate([sp["large"]["train"], sp["large"]["val"]])
    tests = np.concatenate([sp["test_gpu"], sp["test_large"]])
    assert len(np.intersect1d(large, tests)) == 0 and len(np.intersect1d(gpu_train, tests)) == 0
    assert len(sp["test_large"]) == 80 and len(large) == 800 - 80 - 26
    with pytest.raises(ConfigError, match="no trajectory beyond"):
        C.splits(280, 256, 0.1)


def _synthetic(n, rng, n_ids=6):
    """Pushes whose outcome depends on the object's id: dp = gain(id) * push direction, gain in {3, 6 cm}."""
    pos = np.concatenate([rng.uniform(-0.2, 0.2, (n, 2)), np.full((n, 1), 0.03)], -1).astype(np.float32)
    ang = rng.uniform(-np.pi, np.pi, n)
    u = np.stack([np.cos(ang), np.sin(ang)], -1)
    start = pos[:, :2] - 0.08 * u
    action = np.concatenate([start, start + 0.12 * u], -1).astype(np.float32)
    obj_id = rng.integers(0, n_ids, n).astype(np.int32)
    gain = np.where(obj_id % 2 == 0, 0.03, 0.06)
    dp = np.concatenate([gain[:, None] * u, np.zeros((n, 1))], -1).astype(np.float32)
    dq = np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1))
    return dict(pos=pos, quat=dq.copy(), action=action, obj_id=obj_id, dp=dp, dq=dq)


def test_footprint_profile_of_a_square_and_the_geometry_features():
    prof = C.footprint_profiles(["rect1"], samples=8)[0]       # rect1: a 9 cm square prism
    h = 0.045
    np.testing.assert_allclose(prof, [h, h * np.sqrt(2)] * 4, rtol=1e-6)
    # geometry features: in the push frame, so turning object and push together changes nothing
    ex = dict(pos=np.array([[0.1, 0.0, 0.025]] * 2, np.float32), obj_id=np.array([0, 0]),
              quat=np.array([[1, 0, 0, 0], [np.cos(np.pi / 8), 0, 0, np.sin(np.pi / 8)]], np.float32),
              action=np.array([[0.0, 0.0, 0.2, 0.0], [0.0, 0.0, 0.2 * np.cos(np.pi / 4), 0.2 * np.sin(np.pi / 4)]],
                              np.float32))
    f = C.features(ex, "geometry", 31)[2][:, 4:]
    np.testing.assert_allclose(f[0], f[1], atol=5e-3)   # decimetres: the 1-degree sampling of the profile
    assert f.shape == (2, C.PROFILE_ANGLES + 2)


def test_the_shape_oracle_learns_what_xyz_cannot_see():
    rng = np.random.default_rng(0)
    tr, va, te = _synthetic(2000, rng), _synthetic(200, rng), _synthetic(400, rng)
    zero = C._zero(te)["trans_mm"]
    xyz = C.fit(tr, va, {"t": te}, None, (32, 32), 6, steps=1500, seed=0)["t"]["trans_mm"]
    ora = C.fit(tr, va, {"t": te}, "id", (32, 32), 6, steps=1500, seed=0)["t"]["trans_mm"]
    # blind to the id, the best xyz can do under eq. 1's L1 loss is a gain between 3 and 6 cm: 1.5 cm off,
    # a third of zero motion's 4.5 cm; the oracle can be exact
    assert 0.2 * zero < xyz < 0.5 * zero, (zero, xyz)
    assert ora < 0.35 * xyz, (xyz, ora)
    # in the push frame every push runs along +x: the same ceiling for the blind one, the oracle still exact
    xyz_f = C.fit(tr, va, {"t": te}, "@frame", (32, 32), 6, steps=1500, seed=0)["t"]["trans_mm"]
    ora_f = C.fit(tr, va, {"t": te}, "id@frame", (32, 32), 6, steps=1500, seed=0)["t"]["trans_mm"]
    assert 0.2 * zero < xyz_f < 0.5 * zero, (zero, xyz_f)
    assert ora_f < 0.35 * xyz_f, (xyz_f, ora_f)


def test_the_study_runs_caches_and_refuses_another_config(tmp_path):
    cfg, _ = load_config_file("envs/configs/tiny.py")
    cfg.n_objects = 1
    cfg.test_fraction = 0.25
    out = str(tmp_path / "ceil")
    # one model without and one with an oracle (the others differ only in width or oracle, tested above;
    # the head models' 3D convs are too slow on a CPU for this test)
    mlps = ["xyz", "xyz + geometry oracle"]
    res = C.run(cfg, out, n=8, gpu_n=4, workers=1, steps=40, seeds=1, progress=False, sizes=(2, 0), models=mlps)
    for f in ("ceiling.json", "ceiling.md", "ceiling.png"):
        assert os.path.getsize(os.path.join(out, f)) > 0
    # 8 trajectories: test_gpu = {3}, test_large = {6, 7}; gpu = {0, 1, 2} (1 for validation), large = {0, 1, 2, 4, 5}
    assert set(res["cells"]) == {f"{m} | {t}" for m in mlps for t in ("gpu", "large:2", "large:4")}
    # a second run of the same study keeps its cells instead of refitting them
    again = C.run(cfg, out, n=8, gpu_n=4, workers=1, steps=40, seeds=1, progress=False, sizes=(2, 0), models=["xyz"])
    assert again["cells"] == res["cells"]
    with pytest.raises(ConfigError, match="unknown model"):
        C.run(cfg, out, n=8, gpu_n=4, workers=1, steps=40, seeds=1, progress=False, models=["xyz, deep"])
    assert [res["cells"][f"xyz | {t}"]["train_trajectories"] for t in ("gpu", "large:2", "large:4")] == [2, 2, 4]
    assert res["zero"]["test_gpu"]["n"] == 1 * cfg.n_steps and res["zero"]["test_large"]["n"] == 2 * cfg.n_steps
    saved = json.load(open(os.path.join(out, "ceiling.json")))
    assert saved["cells"].keys() == res["cells"].keys()
    # the zero-motion error is the mean length of the true motions (independent of the code under test)
    sim = C.simulate(cfg, 8, os.path.join(out, "sim"), progress=False)  # all cached: nothing simulated
    dp = sim["dp"][6:8, :, 0].reshape(-1, 3)
    assert res["zero"]["test_large"]["trans_mm"] == pytest.approx(1000 * np.linalg.norm(dp, axis=-1).mean(), rel=1e-5)
    mtimes = {f: os.path.getmtime(os.path.join(out, "sim", f)) for f in os.listdir(os.path.join(out, "sim"))}
    C.simulate(cfg, 8, os.path.join(out, "sim"), progress=False)
    assert mtimes == {f: os.path.getmtime(os.path.join(out, "sim", f)) for f in os.listdir(os.path.join(out, "sim"))}
    cfg.push.speed = 0.2
    with pytest.raises(ValueError, match="another config"):
        C.simulate(cfg, 8, os.path.join(out, "sim"), progress=False)
    cfg.n_objects = 2
    with pytest.raises(ConfigError, match="1-object"):
        C.run(cfg, str(tmp_path / "c2"), n=8, gpu_n=4, workers=1, steps=1, seeds=1, progress=False)


def test_occupancy_crop_sits_where_ours_crops_the_scene_grid():
    """`occupancy_crops` against an independent route: the object's occupancy on the 1 cm scene grid,
    cropped by ours' own crop (`kinds.core.crop_scaled`, trilinear at 1.5 cm)."""
    import jax.numpy as jnp

    from envs import objects as O
    from gphys_jax import geometry as geo
    from gphys_jax.kinds.core import crop_scaled as _crop_scaled

    g = geo.DEFAULT_GRID
    names = O.OBJECT_NAMES
    i = names.index("rect1")
    q = np.array([np.cos(0.3), 0, 0, np.sin(0.3)])
    sim = {"action": np.zeros((1, 1, 4), np.float32), "obj_id": np.array([[i]]),
           "obj_pos": np.array([[[[0.053, -0.021, 0.025]]]], np.float32), "obj_quat": q[None, None, None].astype(np.float32)}
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        crop = C.occupancy_crops(sim, d, 16, 0.015, progress=False)[0, 0] / 255.0
    scene = O.occupancy(O.get_object("rect1"), sim["obj_pos"][0, 0, 0], q, lo=g.lo, voxel_size=g.voxel_size, shape=g.shape)
    ref = np.asarray(_crop_scaled(jnp.asarray(scene)[..., None], g, jnp.asarray(sim["obj_pos"][0, 0, 0]), 16, 1.5))[..., 0]
    a, b = crop > 0.5, ref > 0.5
    assert a.sum() > 20 and (a & b).sum() / (a | b).sum() > 0.7
    k = np.stack(np.meshgrid(*[np.arange(16)] * 3, indexing="ij"), -1)
    centroid = lambda o: (o[..., None] * k).sum((0, 1, 2)) / o.sum()  # noqa: E731
    np.testing.assert_allclose(centroid(crop), centroid(ref), atol=0.2)          # voxels of 1.5 cm
    np.testing.assert_allclose(centroid(crop), [7.5, 7.5, 7.5], atol=0.2)        # centred on the object


def test_the_occupancy_head_learns_what_the_action_alone_cannot_say():
    """The head fit (a small head: the 16^3 one is too slow under XLA on a CPU): two object sizes, a
    push moves the small one 3 cm and the large one 6 cm; only the occupancy channel tells them apart."""
    import dataclasses

    mc = dataclasses.replace(C.head_config(), crop_size=8, dyn_channels=(8, 8), dyn_strides=(2, 2), dyn_hidden=32)
    rng = np.random.default_rng(0)

    def data(n):
        ex = _synthetic(n, rng)
        occ = np.zeros((n, 8, 8, 8), np.uint8)
        big = ex["obj_id"] % 2 == 1
        occ[~big, 3:5, 3:5, 3:5] = 255
        occ[big, 1:7, 1:7, 2:6] = 255
        ex["occ"] = occ
        return ex

    tr, va, te = data(1500), data(100), data(300)
    zero = C._zero(te)["trans_mm"]
    blind = C.fit_head(tr, va, {"t": te}, False, mc, steps=150, seed=0, batch=16, every=50)["t"]["trans_mm"]
    seeing = C.fit_head(tr, va, {"t": te}, True, mc, steps=150, seed=0, batch=16, every=50)["t"]["trans_mm"]
    assert blind < 0.6 * zero, (zero, blind)           # it learns the push direction
    assert seeing < 0.6 * blind, (blind, seeing)       # and, seeing the size, the distance
    both = C.fit_head(tr, va, {"t": te}, True, mc, steps=150, seed=0, batch=16, every=50,
                      push_vector=True)["t"]["trans_mm"]   # the push as numbers too (dyn_push_vector)
    assert both < 0.6 * blind, (blind, both)
    framed = C.fit_head(tr, va, {"t": te}, True, mc, steps=150, seed=0, batch=16, every=50,
                        push_frame=True)["t"]["trans_mm"]   # crop and push turned into the push's frame
    assert framed < 0.6 * blind, (blind, framed)
