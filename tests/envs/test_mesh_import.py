"""Tests for envs/mesh_import.py on files the tests make: built-in objects exported to OBJ / STL / PLY /
GLB and imported back (occupancy IoU against the built-in asset, the same push in MuJoCo), the mug's
cavity from its visual mesh alone (CoACD) against its hand-written decomposition, unit detection,
resting-face choice against closed forms, and bad input."""

from __future__ import annotations

import json
import math
import os

import mujoco
import numpy as np
import pytest
import trimesh

from envs import mesh_import as MI  # noqa: I001 -- first: configures OpenGL before mujoco renders
from envs import objects as O
from envs import push as P
from envs import scene as S
from envs.cli import ConfigError

GRID_LO = np.array([-0.16, -0.16, -0.01])
VS = 0.005
SHAPE = (64, 64, 28)


@pytest.fixture(scope="session")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("object_cache"))


def export(mesh: trimesh.Trimesh, path, scale: float = 1.0, sidecar: dict | None = None) -> str:
    m = mesh.copy()
    m.apply_scale(scale)
    m.export(str(path))
    if sidecar is not None:
        with open(os.path.splitext(str(path))[0] + ".json", "w") as f:
            json.dump(sidecar, f)
    return str(path)


def yaw_quat(yaw):
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def occ(asset, yaw):
    pos = np.array([0.004, -0.003, asset.half_extents[2]])
    return O.occupancy(asset, pos, yaw_quat(yaw), GRID_LO, VS, SHAPE) > 0.5


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


# ---------------------------------------------------------------------------------------------
# round trips of the built-in objects
# ---------------------------------------------------------------------------------------------

def test_all_builtins_round_trip_occupancy(tmp_path, cache):
    """Every built-in visual mesh exported (OBJ / STL alternately) and imported back: same size, same
    volume (trimesh), same occupancy (IoU >= 0.98) at a yawed pose, orientation and frame kept."""
    for k, name in enumerate(O.OBJECT_NAMES):
        a = O.get_object(name)
        path = export(a.visual, tmp_path / f"{name}.{('obj', 'stl')[k % 2]}")
        b, rep = MI.import_mesh(path, MI.ImportOptions(name=name, decomposition="hull"), cache_dir=cache)
        np.testing.assert_allclose(b.half_extents, a.half_extents, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(b.visual.volume, a.visual.volume, rtol=1e-5, err_msg=name)
        np.testing.assert_allclose(b.mass, a.mass, rtol=1e-5, err_msg=name)
        assert b.visual.is_watertight
        yaw = 0.37 * k
        assert iou(occ(a, yaw), occ(b, yaw)) >= 0.98, name
        assert rep["notes"][0].startswith("units m (guessed"), rep["notes"]


def test_formats_and_gltf_up_axis(tmp_path, cache):
    """PLY, and a GLB written y-up as the glTF spec says (default up '+y' turns it back to z-up)."""
    a = O.get_object("tri3")
    ply = export(a.visual, tmp_path / "t.ply")
    yup = a.visual.copy()
    yup.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))  # z-up -> y-up
    glb = export(yup, tmp_path / "g.glb")
    for path in (ply, glb):
        b, rep = MI.import_mesh(path, cache_dir=cache)
        assert iou(occ(a, 0.5), occ(b, 0.5)) >= 0.98, rep["notes"]
    assert "up axis +y turned to +z" in rep["notes"] and rep["notes"][0] == "units m (file)"


@pytest.fixture(scope="module")
def convex_set(tmp_path_factory, cache):
    d = tmp_path_factory.mktemp("convex_set")
    export(O.get_object("rect1").visual, d / "rect1.obj")
    export(O.get_object("tri2").visual, d / "tri2.stl", scale=1000.0)  # millimetres
    return MI.load_folder(str(d), cache_dir=cache)


def _push_once(name, oset, seed):
    cfg = S.SceneConfig(n_objects=1, object_names=(name,), object_set=oset, image_size=(32, 32), camera_ids=(0,))
    scene = S.build_scene(cfg, np.random.default_rng(3))
    scene.settle(0.3)
    pcfg = P.PushConfig()
    action = P.sample_action(scene, np.random.default_rng(seed), 0, pcfg)
    r = P.execute_push(scene, action, pcfg, target=0)
    return action, r


@pytest.mark.parametrize("name", ["rect1", "tri2"])
def test_round_trip_same_push(name, convex_set):
    """The same scene and push with the built-in and the imported (OBJ / millimetre STL) object: the
    object ends at the same pose within simulation tolerance, and the push moved it."""
    assert convex_set.reports[name]["pieces"] == 1 and not convex_set.excluded
    for seed in range(10):  # the first push that hits (a lateral offset can miss a triangle)
        a0, r0 = _push_once(name, None, seed)
        if r0.contact:
            break
    a1, r1 = _push_once(name, convex_set, seed)
    np.testing.assert_allclose(a0, a1, atol=1e-6)
    assert r0.contact and np.linalg.norm(r0.dp[0, :2]) > 0.02
    np.testing.assert_allclose(r1.pos1, r0.pos1, atol=1e-3)
    dang = 2 * math.degrees(math.acos(min(1.0, abs(float(np.dot(r0.quat1[0], r1.quat1[0]))))))
    assert dang < 0.5, dang


def test_millimetre_file_detected(tmp_path, cache):
    a = O.get_object("rect3")
    for scale, unit in ((1000.0, "mm"), (100.0, "cm"), (1.0, "m")):
        path = export(a.visual, tmp_path / f"r_{unit}.stl", scale=scale)
        b, rep = MI.import_mesh(path, MI.ImportOptions(name="r"), cache_dir=cache)
        assert rep["notes"][0].startswith(f"units {unit} (guessed"), rep["notes"]
        np.testing.assert_allclose(b.half_extents, a.half_extents, atol=1e-7)
    assert MI.guess_units(95.0) == "mm" and MI.guess_units(9.5) == "cm" and MI.guess_units(0.095) == "m"
    # a sidecar's units win over the guess: 0.095 "inches" is 2.4 mm thin -> refused as too thin
    path = export(a.visual, tmp_path / "inch.stl", sidecar={"units": "in"})
    with pytest.raises(MI.ImportFailure, match="thinner than"):
        MI.import_mesh(path, cache_dir=cache)


# ---------------------------------------------------------------------------------------------
# a non-convex object from its visual mesh alone
# ---------------------------------------------------------------------------------------------

def _ball_drop(asset, x):
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.timestep = 0.002
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    O.add_object(spec, asset, "obj", [0, 0, asset.half_extents[2]], [1, 0, 0, 0], [1, 1, 1, 1])
    ball = spec.worldbody.add_body(name="probe", pos=[x, 0, 2 * asset.half_extents[2] + 0.02])
    ball.add_freejoint()
    ball.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], mass=0.01)
    m = spec.compile()
    d = mujoco.MjData(m)
    for _ in range(500):
        mujoco.mj_step(m, d)
    return float(d.body("probe").xpos[2])


def test_mug_from_visual_mesh_keeps_its_cavity(tmp_path, cache):
    """mug1's visual mesh alone, decomposed by CoACD: a probe dropped into the opening reaches the inner
    floor as with the hand-written decomposition; the convex hull (what MuJoCo would use for the plain
    mesh) holds it at the rim."""
    a = O.get_object("mug1")
    path = export(a.visual, tmp_path / "mug.obj")
    b, rep = MI.import_mesh(path, cache_dir=cache)
    assert rep["decomposition"] == "coacd" and 2 <= rep["pieces"] <= MI.MAX_PIECES
    hull, _ = MI.import_mesh(path, MI.ImportOptions(name="mug", decomposition="hull"), cache_dir=cache)
    x = -a.half_extents[0] + O._MUG_PARAMS[1]["R"]  # the cup's axis (the handle is on +x)
    floor = O._MUG_PARAMS[1]["b"]
    z_ref, z_imp, z_hull = (_ball_drop(c, x) for c in (a, b, hull))
    assert z_ref < floor + 0.01 + 0.003  # the reference itself is hollow
    assert abs(z_imp - z_ref) < 0.004, (z_imp, z_ref)
    assert z_hull > 2 * a.half_extents[2], z_hull
    assert MI.collision_iou(b) > 0.7 and MI.collision_iou(hull) < MI.collision_iou(b)


# ---------------------------------------------------------------------------------------------
# resting face, fit, cache
# ---------------------------------------------------------------------------------------------

def _oblique_cone():
    """A cone (base radius 4 cm, height 8 cm, apex 1 cm off the axis) standing on its apex."""
    cone = trimesh.creation.cone(radius=0.04, height=0.08, sections=24)
    v = cone.vertices.copy()
    v[np.argmax(v[:, 2]), 0] += 0.01
    cone = trimesh.Trimesh(v, cone.faces)
    cone.apply_transform(trimesh.transformations.rotation_matrix(math.pi, [1, 0, 0]))  # apex down
    return cone


def test_rest_turns_an_unstable_pose_onto_its_base(tmp_path, cache):
    """A cone standing on its apex: 'auto' turns it onto its base disc (height = cone height, the base
    ring at the bottom); 'file' keeps it, and the settle check then reports it falling over."""
    cone = _oblique_cone()
    path = export(cone, tmp_path / "cone.obj")
    b, rep = MI.import_mesh(path, cache_dir=cache)
    assert any("does not stand on its own" in n for n in rep["notes"]), rep["notes"]
    np.testing.assert_allclose(2 * b.half_extents, [0.08, 0.08, 0.08], atol=2e-3)  # 24-gon base
    v = b.visual.vertices
    assert (np.abs(v[:, 2] + b.half_extents[2]) < 1e-9).sum() >= 24  # the base ring lies on the bottom
    assert v[:, 2].max() - b.half_extents[2] > -1e-9 and (np.abs(v[:, 2] - b.half_extents[2]) < 1e-9).sum() == 1
    fails, _ = MI.check_asset(b)
    assert fails == []
    tip, _ = MI.import_mesh(path, MI.ImportOptions(name="cone", rest="file"), cache_dir=cache)
    fails, metrics = MI.check_asset(tip)
    assert any(f.startswith("settle: tilted") for f in fails), (fails, metrics)


def test_fit_and_cache(tmp_path):
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    path = export(box, tmp_path / "crate.stl", sidecar={"units": "m", "fit": 0.1})
    cdir = str(tmp_path / "c")
    b, rep = MI.import_mesh(path, cache_dir=cdir)
    np.testing.assert_allclose(2 * b.half_extents, [0.1, 0.05, 0.025], atol=1e-9)
    assert not rep["decomposition_cached"] and os.path.exists(os.path.join(cdir, rep["cache_key"] + ".pieces.npz"))
    _, rep2 = MI.import_mesh(path, cache_dir=cdir)
    assert rep2["decomposition_cached"] and rep2["cache_key"] == rep["cache_key"]
    export(box, tmp_path / "crate.stl", scale=1.01)  # another file: another key
    _, rep3 = MI.import_mesh(path, cache_dir=cdir)
    assert rep3["cache_key"] != rep["cache_key"] and not rep3["decomposition_cached"]


def test_open_mesh_repaired(tmp_path, cache):
    box = trimesh.creation.box((0.06, 0.05, 0.04))
    box.update_faces(np.arange(len(box.faces)) != 0)  # one triangle missing
    assert not box.is_watertight
    b, rep = MI.import_mesh(export(box, tmp_path / "open.obj", sidecar={"units": "m"}), cache_dir=cache)
    assert b.visual.is_watertight and any(n.startswith("repaired: filled holes") for n in rep["notes"])
    np.testing.assert_allclose(b.visual.volume, 0.06 * 0.05 * 0.04, rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# folders: checks, bad input, generation
# ---------------------------------------------------------------------------------------------

def _one_line(e):
    assert "\n" not in str(e), str(e)
    return str(e)


def test_bad_input_one_line_each(tmp_path, cache):
    with pytest.raises(ValueError, match="does not exist") as e:
        MI.load_folder(str(tmp_path / "nope"), cache_dir=cache)
    _one_line(e.value)
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no meshes here")
    with pytest.raises(ValueError, match="holds no mesh file") as e:
        MI.load_folder(str(tmp_path / "empty"), cache_dir=cache)
    _one_line(e.value)
    dup = tmp_path / "dup"
    dup.mkdir()
    export(O.get_object("rect1").visual, dup / "a.obj")
    export(O.get_object("rect2").visual, dup / "a.stl")
    with pytest.raises(ValueError, match="two objects named 'a'") as e:
        MI.load_folder(str(dup), cache_dir=cache)
    _one_line(e.value)
    side = tmp_path / "side"
    side.mkdir()
    export(O.get_object("rect1").visual, side / "a.obj", sidecar={"densty": 900})
    with pytest.raises(ValueError, match="unknown key 'densty'; did you mean 'density'") as e:
        MI.load_folder(str(side), cache_dir=cache)
    _one_line(e.value)

    # per-object problems: reported by name and left out, the rest of the folder is used
    mix = tmp_path / "mix"
    mix.mkdir()
    export(O.get_object("rect1").visual, mix / "good.obj")
    (mix / "garbage.obj").write_text("hello world\nv 1 2\n")
    (mix / "garbage2.stl").write_bytes(b"\x00garbage" * 10)
    flat = trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0.1, 0.1, 0], [0, 0.1, 0]], [[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]])
    export(flat, mix / "flat.ply")
    export(O.get_object("rect1").visual, mix / "huge.stl", scale=5.0, sidecar={"units": "m"})
    cone = _oblique_cone()
    export(cone, mix / "tippy.obj", sidecar={"rest": "file"})
    oset = MI.load_folder(str(mix), cache_dir=cache)
    why = dict(oset.excluded)
    assert oset.names == ("good",) and oset.train == ("good",)
    assert why["garbage"].startswith("unreadable mesh file")
    assert why["garbage2"] == "the file holds no triangles"
    assert why["flat"].startswith("zero volume")
    assert why["huge"].startswith("larger than the workspace allows: 0.450 x 0.450 x 0.250 m")
    assert "settle: tilted" in why["tippy"]
    for r in why.values():
        _one_line(r)
    with pytest.raises(ValueError, match="left out: settle: .*tilted"):
        oset.get("tippy")
    with pytest.raises(ValueError, match="object pool 'novel' .* is empty"):
        oset.pool("novel")


def test_builtin_is_an_object_set():
    assert O.object_set("") is O.BUILTIN and O.object_set(None) is O.BUILTIN
    assert O.BUILTIN.pool("train") == O.TRAIN_OBJECTS and O.BUILTIN.pool("novel") == O.NOVEL_OBJECTS
    assert O.BUILTIN.pool("all") == O.OBJECT_NAMES and O.BUILTIN.pool("mug0, hex") == ("mug0", "hex")
    assert O.BUILTIN.get("rect1", height=0.03) is O.get_object("rect1", height=0.03)
    with pytest.raises(ValueError, match="mugg0.*mug0"):
        O.BUILTIN.pool("mugg0")


def test_generate_from_a_folder(tmp_path, cache, monkeypatch):
    """A tiny dataset from an imported folder: obj_id indexes the manifest's names, the sidecar's split
    and name are used, and a resumed run over changed files is refused; an empty folder writes nothing."""
    from envs import generate as G
    from envs.dataset import Dataset

    monkeypatch.setenv("GPHYS_OBJECT_CACHE", cache)
    d = tmp_path / "objs"
    d.mkdir()
    export(O.get_object("rect1").visual, d / "rect1.obj")
    export(O.get_object("tri2").visual, d / "wedge.stl", scale=1000.0, sidecar={"name": "tri_mm", "split": "novel"})
    cfg = G.base_config()
    cfg.objects = str(d)
    cfg.object_pool = "all"
    cfg.n_objects = 2
    cfg.n_trajectories = 1
    cfg.test_fraction = 0.0
    cfg.n_steps = 1
    cfg.settle_s = 0.1
    cfg.image_size = (32, 32)
    cfg.camera_ids = (4, 13)
    cfg.voxel_size = 0.04
    cfg.grid_shape = (16, 16, 4)
    G.validate_config(cfg)
    out = str(tmp_path / "data")
    man = G.generate(cfg, out, progress=False, log=lambda *a: None)
    assert man["objects"]["names"] == ["rect1", "tri_mm"] and man["objects"]["novel"] == ["tri_mm"]
    Dataset(out, split="train", verify="eager")  # a valid dataset
    ids = np.load(os.path.join(out, "train", "shard_00000", "obj_id.npy"))
    assert sorted(ids[0].tolist()) == [0, 1]
    export(O.get_object("tri2").visual, d / "wedge.stl", scale=999.0)
    with pytest.raises(ConfigError, match="other object files"):
        G.generate(cfg, out, progress=False, log=lambda *a: None)
    (tmp_path / "none").mkdir()
    cfg.objects = str(tmp_path / "none")
    with pytest.raises(ConfigError, match="holds no mesh file"):
        G.validate_config(cfg)
    with pytest.raises(ConfigError, match="holds no mesh file"):
        G.generate(cfg, str(tmp_path / "data2"), progress=False)
    assert not os.path.exists(tmp_path / "data2")
