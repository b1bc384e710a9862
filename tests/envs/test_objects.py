"""Tests for envs/objects.py against independent references (closed forms, half-space tests, a
generalised winding number in numpy, MuJoCo itself)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from envs import objects as O

ALL = O.OBJECT_NAMES
GRID_LO = np.array([-0.32, -0.32, -0.02])
GRID_SHAPE = (64, 64, 16)


# ---------------------------------------------------------------------------------------------
# independent references
# ---------------------------------------------------------------------------------------------

def winding_number(vertices, faces, points, chunk=200_000):
    """Generalised winding number (Jacobson et al. 2013; Van Oosterom-Strackee solid angles)."""
    tri = vertices[faces]
    out = np.zeros(len(points))
    step = max(1, chunk // len(faces))
    for s in range(0, len(points), step):
        p = points[s:s + step]
        a = tri[None, :, 0] - p[:, None]
        b = tri[None, :, 1] - p[:, None]
        c = tri[None, :, 2] - p[:, None]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        num = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc + np.einsum("pfi,pfi->pf", b, c) * la
               + np.einsum("pfi,pfi->pf", c, a) * lb)
        out[s:s + step] = np.arctan2(num, den).sum(1) / (2 * np.pi)
    return out


def inside_convex(piece, points, tol=1e-9):
    """Point-in-convex-mesh by the face half-spaces."""
    n = piece.face_normals
    d = np.einsum("fi,fi->f", n, piece.triangles[:, 0])
    return np.all(points @ n.T - d <= tol, axis=1)


def inside_union(asset, points):
    return np.any([inside_convex(p, points) for p in asset.collision], axis=0)


def yaw_quat(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def sample_centres(lo, vs, shape, s):
    """All sub-voxel sample centres of the grid, shape (X*s, Y*s, Z*s, 3) (the occupancy definition)."""
    axes = [lo[a] + (np.arange(shape[a] * s) + 0.5) / s * vs for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


# ---------------------------------------------------------------------------------------------
# names and split
# ---------------------------------------------------------------------------------------------

def test_names_and_split():
    assert len(ALL) == 31 and len(set(ALL)) == 31
    assert len(O.MIT_PUSH_OBJECTS) == 11 and len(O.SHAPENET_LIKE_OBJECTS) == 20
    assert set(O.MIT_PUSH_OBJECTS) | set(O.SHAPENET_LIKE_OBJECTS) == set(ALL)
    assert not set(O.TRAIN_OBJECTS) & set(O.NOVEL_OBJECTS)
    assert set(O.TRAIN_OBJECTS) | set(O.NOVEL_OBJECTS) == set(ALL)
    assert len(O.NOVEL_OBJECTS) == 5 and len(O.TRAIN_OBJECTS) == 26
    cats = [O.get_object(n).category for n in O.NOVEL_OBJECTS]
    assert sorted(cats) == sorted(["mit_push", "camera", "mug", "bowl", "bed"])
    for c in ("camera", "mug", "bowl", "bed"):
        assert [n for n in ALL if n.startswith(c)] == [f"{c}{i}" for i in range(5)]
        assert all(O.get_object(f"{c}{i}").category == c for i in range(5))


def test_unknown_name_and_bad_height():
    with pytest.raises(ValueError, match="mugg0") as e:
        O.get_object("mugg0")
    assert "mug0" in str(e.value)
    with pytest.raises(ValueError):
        O.get_object("rect1", height=-0.01)
    with pytest.raises(ValueError):
        O.get_object("rect1", height=0.5)


def test_cached():
    assert O.get_object("mug0") is O.get_object("mug0")
    assert O.get_object("rect1") is O.get_object("rect1", height=0.05)
    assert O.get_object("rect1", height=0.03) is not O.get_object("rect1")


# ---------------------------------------------------------------------------------------------
# geometry of every object
# ---------------------------------------------------------------------------------------------

MIT_DIMS_MM = {  # published outline extents (x, y)
    "rect1": (90, 90), "rect2": (89.91, 112.58), "rect3": (135.01, 89.94), "tri1": (125.87, 125.90),
    "tri2": (125.87, 151.00), "tri3": (125.61, 176.50), "ellip1": (105, 105), "ellip2": (105, 130.9),
    "ellip3": (105, 157), "hex": (121, 60.5 * math.sqrt(3)), "butter": (140, 90),
}
MIT_AREA_MM2 = {
    "rect1": 90 * 90, "rect2": 89.91 * 112.58, "rect3": 135.01 * 89.94, "tri1": 125.87 * 125.90 / 2,
    "tri2": 125.87 * 151.0 / 2, "tri3": 125.61 * 176.5 / 2, "ellip1": math.pi * 52.5 ** 2,
    "ellip2": math.pi * 52.5 * 65.45, "ellip3": math.pi * 52.5 * 78.5, "hex": 1.5 * math.sqrt(3) * 60.5 ** 2,
    # two discs r=45 at +-25: 2 * disc - lens overlap
    "butter": 2 * math.pi * 45 ** 2 - (2 * 45 ** 2 * math.acos(25 / 45) - 25 * math.sqrt(4 * 45 ** 2 - 50 ** 2)),
}


@pytest.mark.parametrize("name", ALL)
def test_geometry(name):
    a = O.get_object(name)
    v = a.visual
    assert v.is_watertight and v.is_winding_consistent and v.volume > 0
    lo, hi = v.bounds
    np.testing.assert_allclose(0.5 * (lo + hi), 0.0, atol=1e-9)
    np.testing.assert_allclose(0.5 * (hi - lo), a.half_extents, atol=1e-12)
    if a.category == "mit_push":
        dx, dy = MIT_DIMS_MM[name]
        np.testing.assert_allclose(2000 * a.half_extents, [dx, dy, 50.0], atol=0.1 if name != "ellip2" else 0.2)
        # 64-gons for ellipses/discs: area within 0.5 % of the closed form
        np.testing.assert_allclose(v.volume, MIT_AREA_MM2[name] * 1e-6 * 0.05, rtol=5e-3)
    else:
        foot = 2 * a.half_extents[:2]
        assert 0.06 <= foot.max() <= 0.16 and foot.min() >= 0.04, foot
        assert 2 * a.half_extents[2] <= 0.12
    # collision pieces: convex, positive volume, a modest count, inside the visual AABB
    assert 1 <= len(a.collision) <= 24
    for p in a.collision:
        assert p.is_watertight and p.volume > 1e-8
        np.testing.assert_allclose(p.convex_hull.volume, p.volume, rtol=1e-6)
        assert np.all(p.bounds[0] >= lo - 1e-3) and np.all(p.bounds[1] <= hi + 1e-3)
    # union of pieces ~ visual volume (Monte Carlo in the AABB, half-space tests: independent of manifold3d)
    rng = np.random.default_rng(0)
    pts = rng.uniform(lo, hi, size=(20000, 3))
    union_vol = inside_union(a, pts).mean() * np.prod(hi - lo)
    assert abs(union_vol - v.volume) <= 0.25 * v.volume, (union_vol, v.volume)


@pytest.mark.parametrize("name", ["mug0", "mug1", "mug2", "mug3", "mug4", "bowl0", "bowl3", "butter"])
def test_nonconvex_collision_is_not_the_hull(name):
    a = O.get_object(name)
    lo, hi = a.visual.bounds
    pts = np.random.default_rng(1).uniform(lo, hi, size=(20000, 3))
    union_vol = inside_union(a, pts).mean() * np.prod(hi - lo)
    hull_vol = a.visual.convex_hull.volume
    if a.category in ("mug", "bowl"):
        assert hull_vol > 2.0 * union_vol
        cavity = np.array([[0.0, 0.0, hi[2] - 0.01], [0.0, 0.0, 0.5 * (lo[2] + hi[2]) + 0.005]])
        if a.category == "mug":  # the cylinder's axis is not at the AABB centre (handle on +x)
            p = O._MUG_PARAMS[int(name[-1])]
            cavity[:, 0] = -a.half_extents[0] + p["R"]
        assert not inside_union(a, cavity).any()
        # the same points are inside the hull, i.e. a hull-collider would be wrong there
        assert (winding_number(a.visual.convex_hull.vertices, a.visual.convex_hull.faces, cavity) > 0.5).all()
        assert (winding_number(a.visual.vertices, a.visual.faces, cavity) < 0.5).all()
    else:  # butter: the waist notch is outside the collision pieces and the visual mesh
        notch = np.array([[0.0, 0.0445, 0.0], [0.0, -0.0445, 0.0]])
        assert not inside_union(a, notch).any()
        assert (winding_number(a.visual.vertices, a.visual.faces, notch) < 0.5).all()
        assert len(a.collision) == 2


def test_collision_piece_counts():
    for n in ("rect1", "rect2", "rect3", "tri1", "tri2", "tri3", "ellip1", "ellip2", "ellip3"):
        a = O.get_object(n)
        assert len(a.collision) == 1  # convex outline: the piece is the visual prism itself
        np.testing.assert_allclose(a.collision[0].volume, a.visual.volume, rtol=1e-9)
    assert len(O.get_object("hex").collision) == 2
    for i in range(5):
        assert len(O.get_object(f"mug{i}").collision) == O.MUG_WALL_SEGMENTS + 1 + O.MUG_HANDLE_SEGMENTS
        assert len(O.get_object(f"bowl{i}").collision) == O.BOWL_SECTORS * O.BOWL_BANDS + 1


def test_procedural_instances_differ():
    for c in ("camera", "mug", "bowl", "bed"):
        ext = np.array([2 * O.get_object(f"{c}{i}").half_extents for i in range(5)])
        # pairwise, the bounding boxes differ by at least 5 mm on some axis
        for i in range(5):
            for j in range(i + 1, 5):
                assert np.abs(ext[i] - ext[j]).max() >= 0.005, (c, i, j)


def test_collision_matches_visual_pointwise():
    """Pieces and visual agree point by point (not only in volume), for the non-convex objects."""
    for name in ("mug0", "bowl1", "camera2", "bed2", "butter"):
        a = O.get_object(name)
        lo, hi = a.visual.bounds
        pts = np.random.default_rng(2).uniform(lo, hi, size=(3000, 3))
        vis = winding_number(a.visual.vertices, a.visual.faces, pts) > 0.5
        col = inside_union(a, pts)
        disagree = (vis != col).mean()
        assert disagree < 0.06, (name, disagree)


# ---------------------------------------------------------------------------------------------
# mass
# ---------------------------------------------------------------------------------------------

def test_masses_scale_with_volume():
    for n in ALL:
        a = O.get_object(n)
        assert a.mass > 0 and a.friction > 0
        np.testing.assert_allclose(a.mass, O.DENSITY * a.visual.volume, rtol=1e-9)
    np.testing.assert_allclose(O.get_object("rect1").mass, 0.09 * 0.09 * 0.05 * O.DENSITY, rtol=1e-6)
    np.testing.assert_allclose(O.get_object("rect1", height=0.1).mass, 2 * O.get_object("rect1").mass, rtol=1e-6)
    mit = sorted(O.MIT_PUSH_OBJECTS, key=lambda n: O.get_object(n).visual.volume)
    masses = [O.get_object(n).mass for n in mit]
    assert masses == sorted(masses)
    # tri3 has the larger leg product than tri1, so it must be heavier by that ratio
    np.testing.assert_allclose(O.get_object("tri3").mass / O.get_object("tri1").mass,
                               (125.61 * 176.5) / (125.87 * 125.9), rtol=1e-6)


def test_height_applies_to_mit_only():
    a = O.get_object("hex", height=0.03)
    np.testing.assert_allclose(a.height, 0.03, atol=1e-9)
    assert O.get_object("mug0", height=0.03) is O.get_object("mug0")


# ---------------------------------------------------------------------------------------------
# occupancy
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["rect3", "tri2", "butter", "mug2", "bowl0", "camera2", "bed0"])
def test_occupancy_volume(name):
    a = O.get_object(name)
    rng = np.random.default_rng(abs(hash(name)) % 1000)
    vs = 0.01
    for _ in range(2):
        yaw = rng.uniform(-np.pi, np.pi)
        pos = np.r_[rng.uniform(-0.15, 0.15, 2), a.half_extents[2]]
        occ = O.occupancy(a, pos, yaw_quat(yaw), GRID_LO, vs, GRID_SHAPE)
        assert occ.shape == GRID_SHAPE and occ.dtype == np.float32
        assert occ.min() >= 0 and occ.max() <= 1
        vol = occ.sum() * vs ** 3
        # midpoint-rule error of the sub-samples is bounded by ~ area * (sample spacing) / 2
        assert abs(vol - a.visual.volume) <= a.visual.area * (vs / 2) / 2, (vol, a.visual.volume)
        # nothing outside the object's world AABB
        idx = np.argwhere(occ > 0)
        centres = GRID_LO + (idx + 0.5) * vs
        r = np.linalg.norm(a.half_extents[:2])
        assert np.all(np.abs(centres[:, :2] - pos[:2]) <= r + vs)


def test_occupancy_rotated_box_exact():
    """A yawed rect2 against a closed-form point-in-box test on the very same sub-samples."""
    a = O.get_object("rect2")
    vs, s, shape, lo = 0.01, 3, (24, 24, 8), np.array([-0.12, -0.10, -0.01])
    pos, yaw = np.array([0.003, 0.011, 0.025]), 0.61
    occ = O.occupancy(a, pos, yaw_quat(yaw), lo, vs, shape, supersample=s)
    pts = sample_centres(lo, vs, shape, s) - pos
    c, sn = math.cos(yaw), math.sin(yaw)
    local = np.stack([c * pts[..., 0] + sn * pts[..., 1], -sn * pts[..., 0] + c * pts[..., 1], pts[..., 2]], -1)
    inside = np.all(np.abs(local) <= a.half_extents, axis=-1)
    ref = inside.reshape(shape[0], s, shape[1], s, shape[2], s).mean(axis=(1, 3, 5))
    np.testing.assert_allclose(occ, ref, atol=1e-6)
    # and the volume is close to the box volume
    np.testing.assert_allclose(occ.sum() * vs ** 3, np.prod(2 * a.half_extents), rtol=0.03)


def test_occupancy_mug_against_winding_number():
    """Non-convex, tilted: occupancy at supersample 1 vs the generalised winding number at voxel centres."""
    a = O.get_object("mug1")
    vs, shape, lo = 0.006, (26, 26, 26), np.array([-0.08, -0.08, -0.03])
    q = np.array([0.9, 0.3, -0.2, 0.25])
    q /= np.linalg.norm(q)
    pos = np.array([0.001, -0.002, 0.05])
    occ = O.occupancy(a, pos, q, lo, vs, shape, supersample=1)
    pts = sample_centres(lo, vs, shape, 1).reshape(-1, 3)
    R = O.quat_to_mat(q)
    local = (pts - pos) @ R  # world -> object frame
    near = np.all(np.abs(local) <= a.half_extents + vs, axis=1)
    w = np.zeros(len(pts))
    w[near] = winding_number(a.visual.vertices, a.visual.faces, local[near])
    ref = (w > 0.5).reshape(shape)
    assert ref.sum() > 200  # the test sees the object
    assert (occ.astype(bool) != ref).sum() == 0


def test_occupancy_clipped_by_grid():
    a = O.get_object("ellip3")
    pos, q = np.array([0.30, 0.0, 0.025]), yaw_quat(0.3)
    big = O.occupancy(a, pos, q, GRID_LO, 0.01, (80, 64, 16))
    small = O.occupancy(a, pos, q, GRID_LO, 0.01, GRID_SHAPE)
    np.testing.assert_array_equal(small, big[:64])
    assert big[64:].sum() > 0
    far = O.occupancy(a, np.array([5.0, 0, 0]), q, GRID_LO, 0.01, GRID_SHAPE)
    assert far.sum() == 0


def test_occupancy_bad_input():
    a = O.get_object("rect1")
    with pytest.raises(ValueError):
        O.occupancy(a, [0, 0, 0], [1, 0, 0, 0], GRID_LO, 0.01, (64, 64))
    with pytest.raises(ValueError):
        O.occupancy(a, [0, 0, 0], [1, 0, 0, 0], GRID_LO, -0.01, GRID_SHAPE)


# ---------------------------------------------------------------------------------------------
# MuJoCo
# ---------------------------------------------------------------------------------------------

def _world():
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.timestep = 0.002
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    return spec


def test_add_object_structure():
    spec = _world()
    a = O.get_object("mug0")
    O.add_object(spec, a, "objA", [0, 0, 0.1], [1, 0, 0, 0], [1, 0, 0, 1])
    O.add_object(spec, a, "objB", [0.3, 0, 0.1], [1, 0, 0, 0], [0, 1, 0, 1])  # same asset twice
    m = spec.compile()
    for b in ("objA", "objB"):
        body = m.body(b)
        assert m.jnt_type[m.joint(f"{b}_free").id] == mujoco.mjtJoint.mjJNT_FREE
        np.testing.assert_allclose(m.body_mass[body.id], a.mass, rtol=1e-9)
        I = m.body_inertia[body.id]
        assert np.all(I > 0) and I[0] + I[1] >= I[2] and I[1] + I[2] >= I[0] and I[0] + I[2] >= I[1]
        vis = m.geom(f"{b}_vis")
        assert vis.contype == 0 and vis.conaffinity == 0 and vis.group == 0
        for k in range(len(a.collision)):
            g = m.geom(f"{b}_col{k}")
            assert g.group == 3 and g.rgba[3] == 0 and g.contype != 0
            np.testing.assert_allclose(g.friction[0], a.friction)
    np.testing.assert_allclose(m.geom("objB_vis").rgba, [0, 1, 0, 1])
    # inertia about the COM equals that of the visual mesh (trimesh) at the asset mass
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    R = d.ximat[m.body("objA").id].reshape(3, 3)
    I_world = R @ np.diag(m.body_inertia[m.body("objA").id]) @ R.T
    np.testing.assert_allclose(I_world, a.visual.moment_inertia * a.mass / a.visual.volume, atol=1e-9)
    np.testing.assert_allclose(d.xipos[m.body("objA").id], np.array([0, 0, 0.1]) + a.visual.center_mass, atol=1e-9)


def test_all_objects_rest_stably():
    spec = _world()
    assets = [O.get_object(n) for n in ALL]
    start = []
    for i, a in enumerate(assets):
        p = np.array([(i % 6 - 2.5) * 0.25, (i // 6 - 2.5) * 0.25, a.half_extents[2] + 0.001])
        start.append(p)
        O.add_object(spec, a, f"obj{i}", p, [1, 0, 0, 0], [0.7, 0.4, 0.3, 1])
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for _ in range(int(round(1.0 / m.opt.timestep))):
        mujoco.mj_step(m, d)
    assert np.all(np.isfinite(d.qpos))
    for i, a in enumerate(assets):
        b = d.body(f"obj{i}")
        R = b.xmat.reshape(3, 3)
        drift = np.linalg.norm(b.xpos[:2] - start[i][:2])
        tilt = math.degrees(math.acos(min(1.0, R[2, 2])))
        lowest = (a.visual.vertices @ R.T + b.xpos)[:, 2].min()
        assert drift < 2e-3, (a.name, drift)
        assert tilt < 2.0, (a.name, tilt)
        assert lowest > -2e-3, (a.name, lowest)
        assert abs(b.xpos[2] - a.half_extents[2]) < 2e-3, (a.name, b.xpos[2])  # it rests, not hovers
        assert np.linalg.norm(d.qvel[m.jnt_dofadr[m.joint(f"obj{i}_free").id]:][:6]) < 5e-3  # at rest (round bases keep a ~1e-3 wobble)


@pytest.mark.parametrize("name", ["mug1", "bowl2"])
def test_ball_falls_into_the_cavity(name):
    """MuJoCo-level check that the collision model is hollow: a ball dropped onto the opening ends up on
    the inner floor (a convex-hull collider would hold it at the rim)."""
    a = O.get_object(name)
    spec = _world()
    O.add_object(spec, a, "obj", [0, 0, a.half_extents[2]], [1, 0, 0, 0], [1, 1, 1, 1])
    axis_x = -a.half_extents[0] + O._MUG_PARAMS[1]["R"] if a.category == "mug" else 0.0
    floor = O._MUG_PARAMS[1]["b"] if a.category == "mug" else O._BOWL_PARAMS[2]["b"]
    r = 0.01
    ball = spec.worldbody.add_body(name="ball", pos=[axis_x, 0, 2 * a.half_extents[2] + 0.02])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[r, 0, 0], mass=0.01)
    m = spec.compile()
    d = mujoco.MjData(m)
    for _ in range(500):
        mujoco.mj_step(m, d)
    z = d.body("ball").xpos[2]
    assert z < floor + r + 0.003, (z, floor + r)
    assert z > floor + r - 0.002  # and does not sink through the floor
