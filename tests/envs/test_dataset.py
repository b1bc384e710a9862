"""envs.dataset: validation errors name the file, batch layout, held-out view, determinism, resume."""
import json
import os
import shutil

import numpy as np
import pytest

from envs.dataset import BATCH_KEYS, VIEW_KEYS, Dataset, DatasetError

@pytest.fixture(scope="module")
def tiny(tiny_model_data):
    return tiny_model_data


@pytest.fixture
def copy(tiny, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(tiny, dst)
    return dst


def test_batch_layout(tiny):
    ds = Dataset(tiny, expect={"image_size": (64, 64), "n_objects": 2, "grid.shape": (16, 16, 4)})
    assert len(ds) == 3 * 2 and ds.examples.shape == (6, 2)
    B, V, H, W, O = 4, 2, 64, 64, 2
    b = next(ds.batches(B, V, rng_seed=0))
    want = {
        "rgb": (np.uint8, (B, V, H, W, 3)), "depth": (np.float32, (B, V, H, W)),
        "K": (np.float32, (B, V, 3, 3)), "T_wc": (np.float32, (B, V, 4, 4)),
        "obj_pos": (np.float32, (B, O, 3)), "obj_quat": (np.float32, (B, O, 4)),
        "obj_valid": (np.bool_, (B, O)), "obj_box": (np.float32, (B, O, 2, 3)),
        "obj_occ": (np.uint8, (B, O, 16, 16, 4)), "action": (np.float32, (B, 4)),
        "dp": (np.float32, (B, O, 3)), "dq": (np.float32, (B, O, 4)),
        "view_rgb": (np.uint8, (B, H, W, 3)), "view_depth": (np.float32, (B, H, W)),
        "view_K": (np.float32, (B, 3, 3)), "view_T_wc": (np.float32, (B, 4, 4)),
        "obj_id": (np.int16, (B, O)), "step": (np.int32, (B,)), "traj": (np.int32, (B,)),
        "tip_path": (np.float32, (B, 16, 3)),
    }
    assert set(b) == set(BATCH_KEYS + VIEW_KEYS)
    for k, (dt, shp) in want.items():
        assert b[k].dtype == dt and b[k].shape == shp, (k, b[k].dtype, b[k].shape)
    # depth in metres, 0 = no return
    d = b["depth"][b["depth"] > 0]
    assert 0.3 < np.median(d) < 2.0
    # the batch equals the stored arrays of its examples; the held-out view is not an input view
    for i in range(B):
        tr = ds.trajectory(int(b["traj"][i]))
        t = int(b["step"][i])
        assert int(b["view_index"][i]) not in b["views"][i]
        np.testing.assert_array_equal(b["rgb"][i], tr["rgb"][t, b["views"][i]])
        np.testing.assert_array_equal(b["view_rgb"][i], tr["rgb"][t, b["view_index"][i]])
        np.testing.assert_array_equal(b["T_wc"][i], tr["T_wc"][b["views"][i]])
        np.testing.assert_array_equal(b["dp"][i], tr["dp"][t])
        np.testing.assert_array_equal(b["obj_pos"][i], tr["obj_pos"][t])
        np.testing.assert_allclose(b["obj_pos"][i] + b["dp"][i], tr["obj_pos"][t + 1], atol=1e-5)
    test = Dataset(tiny, split="test")
    assert len(test) == 2 and next(test.batches(2, 3, with_view=True))["rgb"].shape[1] == 3


def _run(ds, **kw):
    return [(b["traj"].tolist(), b["step"].tolist(), b["views"].tolist(), b["view_index"].tolist())
            for b in ds.batches(**kw)]


def test_order_is_deterministic_and_resumable(tiny):
    ds = Dataset(tiny)
    kw = dict(batch_size=2, num_views=2, rng_seed=3, epochs=3)
    a = _run(ds, **kw)
    assert len(a) == 9 and a == _run(ds, **kw)
    assert a == _run(ds, workers=2, **kw)
    assert a[4:] == _run(ds, start_step=4, **kw)
    assert a != _run(ds, **dict(kw, rng_seed=4))
    # each epoch visits every example once
    ep = sorted(zip(sum((x[0] for x in a[:3]), []), sum((x[1] for x in a[:3]), [])))
    assert ep == sorted(map(tuple, ds.examples.tolist()))
    with pytest.raises(ValueError, match="cameras"):
        next(ds.batches(2, 4))


def test_truncated_file_names_the_file(copy):
    p = copy / "train" / "shard_00001" / "rgb.npy"
    with open(p, "r+b") as f:
        f.truncate(os.path.getsize(p) - 100)
    with pytest.raises(DatasetError, match=r"shard_00001/rgb\.npy.*truncated"):
        Dataset(copy)


def test_corrupted_bytes_detected_lazily_and_eagerly(copy):
    p = copy / "train" / "shard_00000" / "depth.npy"
    raw = bytearray(p.read_bytes())
    raw[-10] ^= 0xFF
    p.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match=r"shard_00000/depth\.npy.*sha256"):
        Dataset(copy, verify="eager")
    ds = Dataset(copy)   # lazy: open succeeds, first read of that shard fails
    with pytest.raises(DatasetError, match=r"shard_00000/depth\.npy"):
        for _ in ds.batches(1, 2, shuffle=False, epochs=1):
            pass


def test_tampered_manifest_names_the_file(copy):
    m = json.loads((copy / "manifest.json").read_text())
    m["splits"]["train"]["shards"][1]["files"]["dp.npy"] = "0" * 64
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"shard_00001/dp\.npy.*differs from manifest"):
        Dataset(copy)
    m["splits"]["train"]["shards"].pop()
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match=r"manifest\.json.*shards"):
        Dataset(copy)


def test_missing_shard_and_meta_mismatch(copy):
    shutil.rmtree(copy / "test" / "shard_00000")
    with pytest.raises(DatasetError, match=r"test/shard_00000/meta\.json.*missing"):
        Dataset(copy, split="test")
    Dataset(copy, split="train")   # the other split is fine


def test_expect_mismatch(tiny):
    with pytest.raises(DatasetError, match=r"image_size.*expected"):
        Dataset(tiny, expect={"image_size": (128, 128)})
    with pytest.raises(DatasetError, match="n_objects"):
        Dataset(tiny, expect={"n_objects": 1})
    with pytest.raises(DatasetError, match="not in the dataset"):
        Dataset(tiny, expect={"no_such_key": 1})
    with pytest.raises(DatasetError, match="no manifest"):
        Dataset(tiny / "train")


def test_unroll_adds_the_next_pushes(tiny):
    """unroll=U: each example carries its trajectory's next U-1 pushes, their motion and the poses
    before them; pushes past the trajectory's end are padding with unroll_valid False."""
    ds = Dataset(tiny)
    T = ds.n_steps
    b = ds.make_batch(np.arange(len(ds)), 2, np.random.default_rng(0), with_view=False, unroll=T)
    K, O = T - 1, b["obj_pos"].shape[1]
    for k, shp in (("unroll_action", (K, 4)), ("unroll_dp", (K, O, 3)), ("unroll_dq", (K, O, 4)),
                   ("unroll_pos", (K, O, 3)), ("unroll_quat", (K, O, 4)), ("unroll_valid", (K,))):
        assert b[k].shape == (len(ds),) + shp, k
    for i in range(len(ds)):
        tr, t = ds.trajectory(int(b["traj"][i])), int(b["step"][i])
        for j in range(K):
            s = t + 1 + j
            if s < T:
                assert b["unroll_valid"][i, j]
                np.testing.assert_array_equal(b["unroll_action"][i, j], tr["action"][s])
                np.testing.assert_array_equal(b["unroll_dp"][i, j], tr["dp"][s])
                np.testing.assert_array_equal(b["unroll_dq"][i, j], tr["dq"][s])
                np.testing.assert_array_equal(b["unroll_pos"][i, j], tr["obj_pos"][s])
                np.testing.assert_array_equal(b["unroll_quat"][i, j], tr["obj_quat"][s])
            else:
                assert not b["unroll_valid"][i, j]
                np.testing.assert_array_equal(b["unroll_action"][i, j], 0.0)
                np.testing.assert_array_equal(b["unroll_dq"][i, j], np.broadcast_to([1.0, 0, 0, 0], (O, 4)))
    assert b["unroll_valid"].any() and not b["unroll_valid"].all()
    assert "unroll_action" not in ds.make_batch([0], 2, np.random.default_rng(0), with_view=False)
    with pytest.raises(ValueError, match="unroll"):
        ds.make_batch([0], 2, np.random.default_rng(0), unroll=T + 1)
