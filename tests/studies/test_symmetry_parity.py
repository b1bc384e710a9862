"""studies.symmetry_parity: the symmetries it applies, checked against scipy, and real MuJoCo pushes."""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from studies import symmetry_parity as SP

S = np.diag([1.0, -1.0, 1.0])   # the mirror in y = 0


def _wxyz(r):
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


def _mat(q):
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


@pytest.mark.parametrize("t", ["turn90", "turn180", "turn270", "mirror"])
def test_points_and_orientations_move_as_the_rigid_symmetry_says(t):
    rng = np.random.default_rng(0)
    p = rng.normal(size=3)
    q = _wxyz(Rotation.random(random_state=1))
    dq = _wxyz(Rotation.random(random_state=2))
    if t == "mirror":
        G = S
    else:
        G = Rotation.from_euler("z", int(t[4:]), degrees=True).as_matrix()
    np.testing.assert_allclose(SP.transform_point(p, t), G @ p, atol=1e-12)
    # a body's orientation R maps to G R G^-1 for the mirror (the mirrored shape is the same shape for a
    # body symmetric about its own y axis) and to G R for a turn; a relative rotation always to G dR G^-1
    want = G @ _mat(q) @ G.T if t == "mirror" else G @ _mat(q)
    np.testing.assert_allclose(_mat(SP.transform_quat(q, t)), want, atol=1e-9)
    np.testing.assert_allclose(_mat(SP.transform_quat(dq, t, conjugate=True)), G @ _mat(dq) @ G.T, atol=1e-9)


def test_one_trial_replays_exactly_and_reports_every_transform(tmp_path):
    out = SP.main(["--objects", "rect1", "--pushes", "2", "--workers", "1", "--out", str(tmp_path / "p.json"),
                   "--plot", str(tmp_path / "p.png")])
    assert (tmp_path / "p.png").stat().st_size > 10_000
    assert json.load(open(tmp_path / "p.json"))["summary"] == json.loads(json.dumps(out["summary"]))
    ran = [tr for tr in out["trials"] if "motion_mm" in tr]
    assert ran, out["trials"]
    for tr in ran:
        assert tr["motion_mm"] > 1.0                         # the push moved the object
        assert tr["same"]["dp_mm"] == 0.0 and tr["same"]["dq_deg"] < 1e-3   # the saved state replays the push
        assert tr["jitter"]["dp_mm"] > 0.0                   # a 0.1-mm nudge changes the outcome
        assert set(tr) >= set(SP.TRANSFORMS)                 # rect1 is mirror-safe: every transform reported
    with pytest.raises(SystemExit):
        SP.main(["--objects", "nosuch"])
