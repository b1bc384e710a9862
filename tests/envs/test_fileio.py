"""envs.fileio: the one atomic writer. The file holds exactly json.dumps' text (np.savez's arrays), its
folder is made, and a write that dies before the rename leaves the previous file as it was and no
temporary file beside it."""
import json
import os

import numpy as np
import pytest

from envs.fileio import atomic_open, write_json_atomic, write_npz_atomic, write_text_atomic


def test_write_json_atomic_writes_json_dumps_text(tmp_path):
    obj = {"b": [1, 2.5], "a": {"z": None, "y": "x"}}
    p = tmp_path / "new" / "f.json"
    write_json_atomic(str(p), obj)
    assert p.read_text() == json.dumps(obj, indent=1, sort_keys=True)
    write_json_atomic(str(p), obj, indent=2, sort_keys=False)
    assert p.read_text() == json.dumps(obj, indent=2)
    assert os.listdir(p.parent) == ["f.json"]


def test_a_write_killed_before_the_rename_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "f.txt"
    write_text_atomic(str(p), "old")

    def die(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", die)
    with pytest.raises(KeyboardInterrupt):
        write_text_atomic(str(p), "new")
    assert p.read_text() == "old"
    assert os.listdir(tmp_path) == ["f.txt"]


def test_a_writer_that_raises_midway_keeps_the_old_file(tmp_path):
    p = tmp_path / "f.bin"
    with atomic_open(str(p), "wb") as f:
        f.write(b"old")
    with pytest.raises(RuntimeError):
        with atomic_open(str(p), "wb") as f:
            f.write(b"half of the new")
            raise RuntimeError("crashed mid-write")
    assert p.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["f.bin"]


@pytest.mark.parametrize("compressed", [True, False])
def test_write_npz_atomic_keeps_the_name_and_the_arrays(tmp_path, compressed):
    p = tmp_path / "errors.npz.part"                # any name: np.savez would append '.npz' to a path
    a = {"x|1": np.arange(5.0), "s": np.asarray("text")}
    write_npz_atomic(str(p), a, compressed=compressed)
    with np.load(p) as z:
        assert sorted(z.files) == ["s", "x|1"]
        np.testing.assert_array_equal(z["x|1"], a["x|1"])
        assert str(z["s"]) == "text"
    assert os.listdir(tmp_path) == ["errors.npz.part"]
