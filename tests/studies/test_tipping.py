"""studies.tipping: real MuJoCo pushes on one-object scenes, each outcome a check's verdict."""
import json

import pytest

from envs import push as P
from studies import tipping


def test_every_push_is_ok_or_a_rejection_reason_and_the_rates_add_up(tmp_path):
    out = tipping.main(["--objects", "bowl0,rect1", "--pushes", "3", "--workers", "1", "--out", str(tmp_path / "t.json")])
    assert json.load(open(tmp_path / "t.json")) == json.loads(json.dumps(out))
    for name in ("bowl0", "rect1"):
        row = out["objects"][name]
        assert row["pushes"] == 3 and set(row["outcomes"]) <= {"ok", *P.REJECT_REASONS}
        assert sum(o["n"] for o in row["outcomes"].values()) == 3
    assert out["categories"]["bowl"]["pushes"] == 3   # rect1 is an MIT Push shape: its own category
    assert tipping.one_push(("bowl0", 0, 0)) == tipping.one_push(("bowl0", 0, 0))   # a pure function of its seed
    with pytest.raises(SystemExit):
        tipping.main(["--objects", "nosuch"])
