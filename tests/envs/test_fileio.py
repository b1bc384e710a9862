"""envs.fileio: the one atomic writer. The file holds exactly json.dumps' text, its folder is made, and a
write that dies before the rename leaves the previous file as it was."""
import json
import os

import pytest

from envs.fileio import write_json_atomic, write_text_atomic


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
