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


@pytest.mark.parametrize("t", ["turn90", "turn180", "turn270", "mirror"])
def test_the_study_applies_the_maps_that_augmentation_trains_with(t):
    from gphys_jax import augment as AUG
    from gphys_jax import geometry as geo
    rng = np.random.default_rng(3)
    q = [_wxyz(Rotation.random(random_state=i)) for i in (4, 5)]
    b = dict(obj_pos=rng.uniform(-0.3, 0.3, (1, 1, 3)), obj_quat=q[0][None, None], dq=q[1][None, None],
             dp=rng.normal(0, 0.05, (1, 1, 3)), action=rng.uniform(-0.3, 0.3, (1, 4)))
    g = geo.DEFAULT_GRID
    aug = AUG.mirror(b, g) if t == "mirror" else AUG.quarter_turn(b, int(t[4:]) // 90, g)
    np.testing.assert_allclose(aug["obj_pos"], SP.transform_point(b["obj_pos"], t), atol=1e-6)
    np.testing.assert_allclose(aug["dp"], SP.transform_point(b["dp"], t), atol=1e-6)
    np.testing.assert_allclose(aug["action"], SP.transform_point(b["action"].reshape(2, 2), t).reshape(1, 4), atol=1e-6)
    for key, conj in (("obj_quat", False), ("dq", True)):
        want = SP.transform_quat(b[key][0, 0], t, conjugate=conj)
        got = np.asarray(aug[key][0, 0], float)
        np.testing.assert_allclose(got * np.sign(got @ want), want, atol=1e-6)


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
