"""Bring your own objects: an object set from a folder of mesh files (docs/OBJECTS.md).

``load_folder(DIR)`` imports every mesh file in DIR (``MESH_EXTENSIONS``; OBJ, STL, PLY, GLB/glTF, OFF
via trimesh), checks each one like the built-in objects, and returns an ``envs.objects.ObjectSet``
of those that passed; the others are left out with a one-line reason each (``ObjectSet.excluded``).
``python -m envs.generate --config ... --config.objects=DIR`` uses it, and
``python -m envs.mesh_import DIR`` prints what import did to each file.

Per object (``import_mesh``), in this order, each step written into the object's report:

1. **Read** with trimesh (a GLB/glTF scene is flattened with its node transforms).
2. **Units**: the sidecar's ``units`` or ``scale`` if given; else the file's own unit metadata
   (glTF is metres by its spec); else guessed from the bounding box: of m, cm and mm the unit that
   makes the largest side closest to 10 cm (a 95-unit mug is 95 mm, not 95 m).
3. **Up axis**: the sidecar's ``up`` (default ``+z``; ``+y`` for glTF, whose spec is y-up) turned
   onto world +z.
4. **Repair**: vertices merged, degenerate and duplicate faces dropped, holes filled, winding made
   consistent and outward. A mesh still open after that is refused (its occupancy would be undefined).
5. **Resting face down** (``rest``): 'auto' keeps the up axis when the object stands stably on the
   convex-hull face under it (its centre of mass over that face), levelling that face exactly;
   otherwise, and always with 'stable', it is turned onto the hull face with the largest tipping
   angle atan(margin / COM height). 'file' keeps the up axis as is.
6. **Fit** (optional ``fit``, metres): uniform scale so the largest side is ``fit``.
7. **Re-centre** to the object frame of docs/ARCHITECTURE.md (origin at the AABB centre, z up) and
   check the size: footprint sides <= ``MAX_EXTENT_XY``, height <= ``MAX_HEIGHT``, every side >=
   ``MIN_EXTENT``.
8. **Convex decomposition** (``decomposition``): 'auto' uses the convex hull when the mesh is convex
   (volume >= ``CONVEX_VOLUME_RATIO`` of its hull) and CoACD otherwise; 'coacd', 'hull' and 'vhacd'
   (trimesh's VHACD binding, if installed) force one. At most ``MAX_PIECES`` pieces: MuJoCo's narrow
   phase runs once per pair of geoms whose bounding boxes overlap, so two touching objects of n and m
   pieces cost up to n * m convex-convex tests per step (MJX, with no broad phase, pays for every
   pair every step); the hand-made built-in decompositions need at most 21. The pieces are cached on
   disk, keyed by the sha256 of the file and of every option that shapes the mesh
   (``cache_dir``, default ``$GPHYS_OBJECT_CACHE`` or ``~/.cache/gphys-jax/objects``).

Then ``check_asset`` (cached the same way): the object loads into MuJoCo, settles from 1 mm above
its rest pose without drift, tilt or penetration, renders (visible, finite depth), and its voxel
occupancy volume matches the mesh volume within the grid's resolution.

Sidecar: ``NAME.json`` beside ``NAME.EXT`` (optional), keys ``SIDECAR_KEYS``: ``name`` (default the
file stem), ``units`` ('m' | 'cm' | 'mm' | 'in'), ``scale`` (file units -> metres, instead of units),
``up`` ('+z', '-z', '+y', '-y', '+x', '-x'), ``rest`` ('auto' | 'stable' | 'file'), ``fit`` (metres),
``density`` (kg/m^3, default ``envs.objects.DENSITY``), ``mass`` (kg, instead of density),
``friction`` (sliding, default ``envs.objects.FRICTION``), ``split`` ('train' | 'novel', default
'train'), ``category`` (default 'imported'), ``decomposition``, ``coacd_threshold`` (CoACD's concavity
threshold, default 0.05), ``max_pieces`` (<= ``MAX_PIECES``).
"""

from __future__ import annotations

from envs import gl as _gl

_gl.configure_gl()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import functools  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from envs import objects as _objects  # noqa: E402
from envs.dataset import file_sha256  # noqa: E402
from envs.fileio import write_json_atomic, write_npz_atomic  # noqa: E402

__all__ = [
    "MESH_EXTENSIONS", "SIDECAR_KEYS", "UNITS", "MAX_EXTENT_XY", "MAX_HEIGHT", "MIN_EXTENT", "MAX_PIECES",
    "CONVEX_VOLUME_RATIO", "IMPORT_VERSION", "ImportFailure", "ImportOptions", "read_options", "guess_units",
    "import_mesh", "decompose", "check_asset", "load_folder", "default_cache_dir", "collision_iou",
    "compare_decompositions", "write_example_folder", "scene_figure",
]

MESH_EXTENSIONS = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254}
SIDECAR_KEYS = ("name", "units", "scale", "up", "rest", "fit", "density", "mass", "friction", "split",
                "category", "decomposition", "coacd_threshold", "max_pieces")
MAX_EXTENT_XY = 0.3   # m: a footprint side; pushes need room around it in the 0.6 m workspace
MAX_HEIGHT = 0.12     # m: the tallest built-in object; the default grid ends at z = 0.14
MIN_EXTENT = 0.005    # m: thinner than this is most likely a wrong unit
MAX_PIECES = 24       # convex pieces per object (module docstring says why)
CONVEX_VOLUME_RATIO = 0.99   # decomposition 'auto': volume / hull volume at or above this is convex
COACD_TIMEOUT_S = 600.0
IMPORT_VERSION = 1    # bump when import or checks change what they compute: old cache entries are ignored
_UNIT_NAMES = {"m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m", "cm": "cm",
               "centimeter": "cm", "centimeters": "cm", "mm": "mm", "millimeter": "mm", "millimeters": "mm",
               "in": "in", "inch": "in", "inches": "in"}  # trimesh's unit names -> ours
_UP = {"+z": (0, 0, 1), "-z": (0, 0, -1), "+y": (0, 1, 0), "-y": (0, -1, 0), "+x": (1, 0, 0), "-x": (-1, 0, 0)}
_SPLITS = ("train", "novel")
_DECOMPOSITIONS = ("auto", "coacd", "hull", "vhacd")
_RESTS = ("auto", "stable", "file")

# check thresholds (as tests/envs/test_objects.py holds the built-in objects to)
SETTLE_S = 1.0
MAX_DRIFT = 2e-3          # m, xy
MAX_TILT_DEG = 2.0
MAX_PENETRATION = 2e-3    # m, lowest visual vertex below the table
MAX_HOVER = 2e-3          # m, rest height minus half the height
MAX_REST_SPEED = 2e-2     # |qvel| at the end; flat bases of > 4 hull vertices keep a small
                          # contact-switching wobble (MuJoCo keeps <= 4 plane contacts per pair)
CHECK_VOXEL = 0.005       # m, occupancy check grid
MIN_VISIBLE_PIXELS = 20


class ImportFailure(ValueError):
    """An object that cannot be imported or failed a check; ``reason`` is one line."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@dataclasses.dataclass(frozen=True)
class ImportOptions:
    """What the sidecar may set (module docstring); None = decided by import."""

    name: str
    units: str | None = None
    scale: float | None = None
    up: str | None = None
    rest: str = "auto"
    fit: float | None = None
    density: float = _objects.DENSITY
    mass: float | None = None
    friction: float = _objects.FRICTION
    split: str = "train"
    category: str = "imported"
    decomposition: str = "auto"
    coacd_threshold: float = 0.05
    max_pieces: int = MAX_PIECES


def _positive(path, key, v):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ValueError(f"{path}: '{key}' must be a positive number, got {v!r}")
    return float(v)


def read_options(mesh_path: str) -> ImportOptions:
    """ImportOptions of one mesh file from its optional sidecar ``<stem>.json``; a bad sidecar raises
    ValueError (one line naming the file and the key)."""
    stem = os.path.splitext(os.path.basename(mesh_path))[0]
    side = os.path.splitext(mesh_path)[0] + ".json"
    if not os.path.exists(side):
        return ImportOptions(name=stem)
    try:
        with open(side) as f:
            d = json.load(f)
    except (OSError, ValueError) as e:
        raise ValueError(f"{side}: not readable as JSON ({str(e).splitlines()[0]})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{side}: must hold a JSON object, got {type(d).__name__}")
    for k in d:
        if k not in SIDECAR_KEYS:
            import difflib
            close = difflib.get_close_matches(k, SIDECAR_KEYS, n=1)
            raise ValueError(f"{side}: unknown key {k!r}" + (f"; did you mean {close[0]!r}?" if close else
                                                             f"; known: {', '.join(SIDECAR_KEYS)}"))
    kw = {"name": stem}
    if "name" in d:
        if not isinstance(d["name"], str) or not d["name"].strip() or "," in d["name"]:
            raise ValueError(f"{side}: 'name' must be a non-empty string without commas, got {d['name']!r}")
        kw["name"] = d["name"].strip()
    if "units" in d:
        if d["units"] not in UNITS:
            raise ValueError(f"{side}: 'units' must be one of {', '.join(UNITS)}, got {d['units']!r}")
        kw["units"] = d["units"]
    if "units" in d and "scale" in d:
        raise ValueError(f"{side}: give 'units' or 'scale', not both")
    if "density" in d and "mass" in d:
        raise ValueError(f"{side}: give 'density' or 'mass', not both")
    for k in ("scale", "fit", "density", "mass", "friction", "coacd_threshold"):
        if k in d:
            kw[k] = _positive(side, k, d[k])
    for k, allowed in (("up", tuple(_UP)), ("rest", _RESTS), ("split", _SPLITS), ("decomposition", _DECOMPOSITIONS)):
        if k in d:
            if d[k] not in allowed:
                raise ValueError(f"{side}: '{k}' must be one of {', '.join(allowed)}, got {d[k]!r}")
            kw[k] = d[k]
    if "category" in d:
        if not isinstance(d["category"], str) or not d["category"]:
            raise ValueError(f"{side}: 'category' must be a non-empty string, got {d['category']!r}")
        kw["category"] = d["category"]
    if "max_pieces" in d:
        v = d["max_pieces"]
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_PIECES:
            raise ValueError(f"{side}: 'max_pieces' must be an integer in [1, {MAX_PIECES}], got {v!r}")
        kw["max_pieces"] = v
    return ImportOptions(**kw)


def guess_units(largest_side: float) -> str:
    """Of 'm', 'cm', 'mm', the unit that makes a largest bounding-box side (in file units) closest to
    10 cm on a log scale."""
    if not largest_side > 0:
        raise ValueError(f"largest side must be positive, got {largest_side!r}")
    return min(("m", "cm", "mm"), key=lambda u: abs(math.log(largest_side * UNITS[u] / 0.1)))


def default_cache_dir() -> str:
    """``$GPHYS_OBJECT_CACHE``, else ``~/.cache/gphys-jax/objects``."""
    return os.environ.get("GPHYS_OBJECT_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "gphys-jax",
                                                               "objects")


# ----------------------------------------------------------------------------------------------
# geometry steps
# ----------------------------------------------------------------------------------------------

def _read(path: str, name: str) -> tuple[trimesh.Trimesh, str | None]:
    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 -- any reader error is the file's fault
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ImportFailure(name, f"unreadable mesh file ({msg[:160]})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ImportFailure(name, "the file holds no triangles")
    units = _UNIT_NAMES.get(str(getattr(loaded, "units", None) or "").lower())
    if path.lower().endswith((".glb", ".gltf")):
        units = units or "m"  # the glTF spec: metres
    return loaded, units


def _rotation_between(a, b) -> np.ndarray:
    """Smallest rotation (3, 3) taking unit vector a onto unit vector b."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-12:  # opposite: half a turn about any axis normal to a
        axis = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _repair(mesh: trimesh.Trimesh, name: str, notes: list) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise ImportFailure(name, "zero volume: every triangle is degenerate")
    ext = mesh.extents
    if ext.min() <= 1e-9 * max(ext.max(), 1e-300):
        raise ImportFailure(name, f"zero volume: the mesh is flat (extents {np.round(ext, 6).tolist()})")
    if not mesh.is_watertight:
        open_before = _open_edges(mesh)
        mesh = _fill_holes(mesh)
        if not mesh.is_watertight:
            raise ImportFailure(name, f"not watertight: {_open_edges(mesh)} open edges after filling holes "
                                      f"({open_before} before); export a closed mesh")
        notes.append(f"repaired: filled holes ({open_before} open edges)")
    if not mesh.is_winding_consistent or mesh.volume < 0:
        trimesh.repair.fix_normals(mesh)
        notes.append("repaired: face winding made consistent and outward")
    if not mesh.is_winding_consistent:
        raise ImportFailure(name, "inconsistent face winding that cannot be fixed (self-intersecting mesh?)")
    if not mesh.volume > 1e-6 * float(np.prod(mesh.extents)):
        raise ImportFailure(name, f"zero volume ({mesh.volume:.3g} in a {np.round(mesh.extents, 6).tolist()} box)")
    return mesh


def _fill_holes(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Each closed loop of boundary edges capped by a fan around its centroid (a repaired copy; the
    mesh unchanged where a boundary vertex has more than one open edge leaving it)."""
    f = np.asarray(mesh.faces, np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = directed[count[inv.reshape(-1)] == 1]
    nxt: dict[int, int] = {}
    for a, b in boundary:
        if int(a) in nxt:
            return mesh
        nxt[int(a)] = int(b)
    verts = [np.asarray(mesh.vertices, float)]
    faces = [f]
    n = len(mesh.vertices)
    while nxt:
        start, loop = next(iter(nxt)), []
        a = start
        while a in nxt:
            b = nxt.pop(a)
            loop.append((a, b))
            a = b
        if a != start:  # an open chain: cannot cap
            return mesh
        ids = np.array([e[0] for e in loop])
        verts.append(mesh.vertices[ids].mean(0, keepdims=True))
        faces.append(np.array([[b, a, n] for a, b in loop], np.int64))
        n += 1
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=True)


def _open_edges(mesh: trimesh.Trimesh) -> int:
    return int(len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)))


def _hull_rests(mesh: trimesh.Trimesh):
    """Rest candidates [(tipping angle deg, normal (3,), area)], one per convex-hull facet: the angle is
    atan(margin / height) of the centre of mass over the facet (margin < 0: it falls over)."""
    import shapely.geometry as sg

    hull = mesh.convex_hull
    com = np.asarray(mesh.center_mass, float)
    in_facet = np.zeros(len(hull.faces), bool)
    groups = [np.asarray(f) for f in hull.facets]
    for f in groups:
        in_facet[f] = True
    groups += [np.array([i]) for i in np.flatnonzero(~in_facet)]
    out = []
    for g in groups:
        n = hull.face_normals[g].mean(0)
        n /= np.linalg.norm(n)
        pts = hull.vertices[np.unique(hull.faces[g])]
        u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        u /= np.linalg.norm(u)
        w = np.cross(n, u)
        poly = sg.MultiPoint(np.c_[pts @ u, pts @ w]).convex_hull
        height = float(np.dot(com - pts[0], -n))
        p = sg.Point(float(com @ u), float(com @ w))
        if poly.area <= 0 or height <= 0:
            continue
        margin = poly.exterior.distance(p) * (1.0 if poly.contains(p) else -1.0)
        out.append((math.degrees(math.atan2(margin, height)), n, float(poly.area)))
    return out


def _rest(mesh: trimesh.Trimesh, rest: str, notes: list) -> np.ndarray:
    """Rotation (3, 3) that puts the object face down (module docstring, step 5)."""
    if rest == "file":
        notes.append("rest: as in the file")
        return np.eye(3)
    cands = _hull_rests(mesh)
    if not cands:
        raise ImportFailure(mesh.metadata.get("name", "?"), "no stable resting face on its convex hull")
    if rest == "auto":
        down = [c for c in cands if c[1][2] < -math.cos(math.radians(10.0))]
        if down:
            ang, n, _ = max(down, key=lambda c: c[2])
            if ang > 0:
                tilt = math.degrees(math.acos(min(1.0, -n[2])))
                notes.append(f"rest: on its bottom face as in the file (levelled by {tilt:.2f} deg, "
                             f"tipping angle {ang:.1f} deg)")
                return _rotation_between(n, (0, 0, -1))
        notes.append("rest: the file's pose does not stand on its own; turned onto its most stable face")
    ang, n, _ = max(cands, key=lambda c: c[0])
    if ang <= 0:
        raise ImportFailure(mesh.metadata.get("name", "?"), "no stable resting face on its convex hull")
    if rest == "stable":
        notes.append(f"rest: its most stable face (tipping angle {ang:.1f} deg)")
    return _rotation_between(n, (0, 0, -1))


# ----------------------------------------------------------------------------------------------
# convex decomposition
# ----------------------------------------------------------------------------------------------

_COACD_CHILD = """
import sys
import numpy as np
import coacd
coacd.set_log_level("error")
z = np.load(sys.argv[1])
parts = coacd.run_coacd(coacd.Mesh(z["vertices"], z["faces"]), threshold=float(sys.argv[3]),
                        max_convex_hull=int(sys.argv[4]), seed=0)
out = {}
for k, (v, f) in enumerate(parts):
    out[f"v{k}"] = np.asarray(v, float)
    out[f"f{k}"] = np.asarray(f, np.int64)
np.savez(sys.argv[2], n=len(parts), **out)
"""


def _run_coacd(mesh, threshold, max_pieces, timeout_s):
    # in a child interpreter: CoACD can run for minutes on a detailed mesh, and a stuck run must not
    # hang generation (a plain subprocess, so no caller's main module is re-imported as with spawn)
    import subprocess
    import tempfile
    try:
        import coacd  # noqa: F401
    except ImportError:
        raise RuntimeError("CoACD is not installed (pip install coacd, pinned in pyproject.toml)") from None
    with tempfile.TemporaryDirectory(prefix="gphys-coacd-") as tmp:
        src, dst = os.path.join(tmp, "in.npz"), os.path.join(tmp, "out.npz")
        np.savez(src, vertices=np.asarray(mesh.vertices, float), faces=np.asarray(mesh.faces, np.int64))
        try:
            r = subprocess.run([sys.executable, "-c", _COACD_CHILD, src, dst, str(float(threshold)),
                                str(int(max_pieces))], capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"CoACD did not finish in {timeout_s:.0f} s; simplify the mesh or set "
                               f"'decomposition': 'hull'") from None
        if r.returncode != 0 or not os.path.exists(dst):
            last = (r.stderr.strip().splitlines() or ["no output"])[-1]
            raise RuntimeError(f"CoACD exited with status {r.returncode} ({last[:160]})")
        with np.load(dst) as z:
            return [(z[f"v{k}"], z[f"f{k}"]) for k in range(int(z["n"]))]


def _vhacd(mesh, max_pieces):
    try:
        parts = trimesh.decomposition.convex_decomposition(mesh, maxConvexHulls=int(max_pieces))
    except ImportError:
        raise RuntimeError("decomposition 'vhacd' needs vhacdx (pip install vhacdx)") from None
    if isinstance(parts, dict):
        parts = [parts]
    return [(np.asarray(p["vertices"], float), np.asarray(p["faces"], np.int64)) for p in parts]


def decompose(mesh: trimesh.Trimesh, method: str = "coacd", max_pieces: int = MAX_PIECES,
              coacd_threshold: float = 0.05, timeout_s: float = COACD_TIMEOUT_S) -> list[trimesh.Trimesh]:
    """Convex pieces (each the convex hull of its points, positive volume) approximating a watertight
    mesh: 'hull' (its convex hull), 'coacd' or 'vhacd'. At most max_pieces (the smallest merged away
    by CoACD / VHACD themselves; a method that returns more raises RuntimeError)."""
    if method == "hull":
        raw = [(mesh.vertices, mesh.faces)]
    elif method == "coacd":
        raw = _run_coacd(mesh, coacd_threshold, max_pieces, timeout_s)
    elif method == "vhacd":
        raw = _vhacd(mesh, max_pieces)
    else:
        raise ValueError(f"decomposition must be one of hull, coacd, vhacd; got {method!r}")
    pieces = []
    for v, _ in raw:
        v = np.asarray(v, float)
        if len(v) < 4:
            continue
        try:
            h = trimesh.convex.convex_hull(v)
        except Exception:  # noqa: BLE001 -- qhull refuses flat point sets
            continue
        if h.volume > 1e-12:
            pieces.append(h)
    if not pieces:
        raise RuntimeError(f"{method} gave no convex piece of positive volume")
    if len(pieces) > max_pieces:
        raise RuntimeError(f"{method} gave {len(pieces)} convex pieces, more than the cap of {max_pieces}")
    return pieces


def _save_pieces(path: str, pieces) -> None:
    v = np.concatenate([p.vertices for p in pieces])
    f = np.concatenate([p.faces for p in pieces])
    write_npz_atomic(path, dict(vertices=v, faces=f, nv=[len(p.vertices) for p in pieces],
                                nf=[len(p.faces) for p in pieces]), compressed=False)


def _load_pieces(path: str):
    with np.load(path) as z:
        v, f, nv, nf = z["vertices"], z["faces"], z["nv"], z["nf"]
    out, a, b = [], 0, 0
    for i, j in zip(nv, nf):
        out.append(trimesh.Trimesh(v[a:a + i], f[b:b + j], process=False))
        a, b = a + i, b + j
    return out


# ----------------------------------------------------------------------------------------------
# one object
# ----------------------------------------------------------------------------------------------

def _coacd_version() -> str:
    try:
        from importlib.metadata import version
        return version("coacd")
    except Exception:  # noqa: BLE001
        return "none"


def import_mesh(path: str, options: ImportOptions | None = None, cache_dir: str | None = None,
                file_hash: str | None = None):
    """(ObjectAsset, report dict) of one mesh file, steps 1-8 of the module docstring.

    The report holds what import decided (units and why, rest, repairs, scale, size in metres, volume,
    decomposition method, pieces, collision IoU, cache key). Raises ImportFailure (one-line reason)
    for a file that cannot be used. The pieces are computed once per cache key and read back after.
    """
    opts = options or read_options(path)
    name = opts.name
    notes: list[str] = []
    file_hash = file_hash or file_sha256(path)
    raw, file_units = _read(path, name)
    verts = np.asarray(raw.vertices, float)
    if not np.all(np.isfinite(verts)):
        raise ImportFailure(name, "vertices hold NaN or infinity")
    largest = float((verts.max(0) - verts.min(0)).max())
    if not largest > 0:
        raise ImportFailure(name, "zero volume: all vertices coincide")
    if opts.scale is not None:
        scale, why = opts.scale, f"scale {opts.scale:g} (sidecar)"
    elif opts.units is not None:
        scale, why = UNITS[opts.units], f"units {opts.units} (sidecar)"
    elif file_units in UNITS:
        scale, why = UNITS[file_units], f"units {file_units} (file)"
    else:
        u = guess_units(largest)
        scale, why = UNITS[u], f"units {u} (guessed from a largest side of {largest:.4g} file units)"
    notes.append(why)
    up = opts.up or ("+y" if path.lower().endswith((".glb", ".gltf")) else "+z")
    R = _rotation_between(_UP[up], (0, 0, 1))
    if up != "+z":
        notes.append(f"up axis {up} turned to +z")
    mesh = trimesh.Trimesh(verts * scale @ R.T, np.asarray(raw.faces, np.int64), process=False)
    mesh = _repair(mesh, name, notes)
    mesh.metadata["name"] = name
    R2 = _rest(mesh, opts.rest, notes)
    mesh.apply_transform(np.block([[R2, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    if opts.fit is not None:
        s = opts.fit / float(mesh.extents.max())
        mesh.apply_scale(s)
        notes.append(f"fit: scaled by {s:.4g} to a largest side of {opts.fit:g} m")
    lo, hi = mesh.bounds
    mesh.apply_translation(-0.5 * (lo + hi))
    ext = mesh.extents
    size = " x ".join(f"{e:.3f}" for e in ext)
    if ext[0] > MAX_EXTENT_XY + 1e-9 or ext[1] > MAX_EXTENT_XY + 1e-9 or ext[2] > MAX_HEIGHT + 1e-9:
        raise ImportFailure(name, f"larger than the workspace allows: {size} m (limit {MAX_EXTENT_XY} x "
                                  f"{MAX_EXTENT_XY} x {MAX_HEIGHT} m, {why}); set 'units', 'scale' or 'fit'")
    if ext.min() < MIN_EXTENT:
        raise ImportFailure(name, f"thinner than {MIN_EXTENT * 1000:g} mm: {size} m ({why}); "
                                  f"set 'units', 'scale' or 'fit'")
    volume = float(mesh.volume)
    convex_ratio = volume / float(mesh.convex_hull.volume)
    method = opts.decomposition
    if method == "auto":
        method = "hull" if convex_ratio >= CONVEX_VOLUME_RATIO else "coacd"
    key_src = json.dumps({"file": file_hash, "options": dataclasses.asdict(opts), "version": IMPORT_VERSION,
                          "method": method, "coacd": _coacd_version() if method == "coacd" else None},
                         sort_keys=True)
    key = hashlib.sha256(key_src.encode()).hexdigest()[:32]
    cache = cache_dir or default_cache_dir()
    piece_path = os.path.join(cache, f"{key}.pieces.npz")
    t0 = time.perf_counter()
    cached = os.path.exists(piece_path)
    if cached:
        pieces = _load_pieces(piece_path)
    else:
        try:
            pieces = decompose(mesh, method, max_pieces=opts.max_pieces, coacd_threshold=opts.coacd_threshold)
        except RuntimeError as e:
            raise ImportFailure(name, f"convex decomposition failed: {e}") from None
        os.makedirs(cache, exist_ok=True)
        _save_pieces(piece_path, pieces)
    mass = opts.mass if opts.mass is not None else opts.density * volume
    asset = _objects.ObjectAsset(name=name, category=opts.category, visual=mesh, collision=tuple(pieces),
                                 mass=float(mass), friction=float(opts.friction), half_extents=0.5 * ext)
    report = {"name": name, "file": os.path.abspath(path), "sha256": file_hash, "notes": notes,
              "size_m": [float(e) for e in ext], "volume_m3": volume, "mass_kg": float(mass),
              "convex_ratio": convex_ratio, "decomposition": method, "pieces": len(pieces),
              "decomposition_cached": cached, "decomposition_s": None if cached else time.perf_counter() - t0,
              "cache_key": key, "split": opts.split, "category": opts.category}
    return asset, report


# ----------------------------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------------------------

def _inside_pieces(pieces, points) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for p in pieces:
        n = p.face_normals
        d = np.einsum("fi,fi->f", n, p.triangles[:, 0])
        inside |= np.all(points @ n.T - d <= 1e-9, axis=1)
    return inside


def collision_iou(asset, voxel: float = 0.003) -> float:
    """Volume IoU of the union of asset.collision and asset.visual, sampled at the centres of a
    `voxel` grid over their common bounding box (visual: ``envs.objects.occupancy``, pieces: half-spaces)."""
    allv = np.concatenate([asset.visual.vertices] + [p.vertices for p in asset.collision])
    lo = allv.min(0) - voxel
    shape = tuple(int(s) for s in np.ceil((allv.max(0) + voxel - lo) / voxel))
    vis = _objects.occupancy(asset, np.zeros(3), (1, 0, 0, 0), lo, voxel, shape, supersample=1) > 0.5
    axes = [lo[a] + (np.arange(shape[a]) + 0.5) * voxel for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    col = _inside_pieces(asset.collision, pts).reshape(shape)
    union = np.logical_or(vis, col).sum()
    return float(np.logical_and(vis, col).sum() / max(union, 1))


def _check_world(asset):
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.timestep = 0.002
    spec.add_material(name="floor_mat", rgba=[0.6, 0.6, 0.6, 1])
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1], material="floor_mat")
    spec.worldbody.add_light(name="top", pos=[0, 0, 2], dir=[0, 0, -1], castshadow=False)
    h = float(asset.half_extents[2])
    cam_pos = np.array([0.35, -0.35, 0.3 + h])
    from envs.scene import look_at_quat
    spec.worldbody.add_camera(name="check", pos=cam_pos, quat=look_at_quat(cam_pos, np.array([0, 0, h])), fovy=45)
    _objects.add_object(spec, asset, "obj", [0.0, 0.0, h + 1e-3], [1, 0, 0, 0], [0.8, 0.3, 0.2, 1])
    return spec


def check_asset(asset) -> tuple[list[str], dict]:
    """(failures, metrics) of one ObjectAsset: it loads into MuJoCo; dropped from 1 mm above rest onto
    a plane it settles within SETTLE_S without xy drift > MAX_DRIFT, tilt > MAX_TILT_DEG, its visual
    mesh below the plane by > MAX_PENETRATION, hovering > MAX_HOVER or moving faster than
    MAX_REST_SPEED; it renders (>= MIN_VISIBLE_PIXELS pixels of its visual geom, finite depth there);
    its occupancy volume (CHECK_VOXEL grid, 2^3 samples per voxel) is within area * voxel / 4 of the
    mesh volume (the sub-sample midpoint rule's bound). failures: one line each, [] when it passes."""
    fails: list[str] = []
    metrics: dict = {}
    try:
        spec = _check_world(asset)
        m = spec.compile()
    except Exception as e:  # noqa: BLE001 -- any compiler error means it does not load
        return [f"does not load in MuJoCo ({str(e).splitlines()[0][:160]})"], metrics
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for _ in range(int(round(SETTLE_S / m.opt.timestep))):
        mujoco.mj_step(m, d)
    b = d.body("obj")
    if not np.all(np.isfinite(d.qpos)):
        return ["settle: the simulation went NaN"], metrics
    R = b.xmat.reshape(3, 3)
    drift = float(np.linalg.norm(b.xpos[:2]))
    tilt = math.degrees(math.acos(min(1.0, R[2, 2])))
    lowest = float((asset.visual.vertices @ R.T + b.xpos)[:, 2].min())
    hover = float(b.xpos[2] - asset.half_extents[2])
    speed = float(np.linalg.norm(d.qvel[:6]))
    metrics.update(drift_m=drift, tilt_deg=tilt, lowest_m=lowest, hover_m=hover, speed=speed)
    if drift > MAX_DRIFT:
        fails.append(f"settle: drifted {drift * 1000:.1f} mm (limit {MAX_DRIFT * 1000:g})")
    if tilt > MAX_TILT_DEG:
        fails.append(f"settle: tilted {tilt:.1f} deg (limit {MAX_TILT_DEG:g}); set 'rest' or 'up'")
    if lowest < -MAX_PENETRATION:
        fails.append(f"settle: sinks {-lowest * 1000:.1f} mm into the table (limit {MAX_PENETRATION * 1000:g})")
    if hover > MAX_HOVER:
        fails.append(f"settle: rests {hover * 1000:.1f} mm above its visual bottom (collision pieces stick out)")
    if speed > MAX_REST_SPEED:
        fails.append(f"settle: still moving at {speed:.3g} after {SETTLE_S:g} s")
    try:
        r = mujoco.Renderer(m, 64, 64)
    except Exception as e:  # noqa: BLE001 -- no OpenGL here: not the object's fault
        raise RuntimeError(f"cannot render the object checks (OpenGL: {str(e).splitlines()[0][:120]}); "
                           f"import envs.gl before mujoco, or set MUJOCO_GL=egl / osmesa") from None
    try:
        r.update_scene(d, camera="check")
        r.enable_segmentation_rendering()
        seg = r.render()[..., 0].copy()
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        depth = r.render().copy()
    finally:
        r.close()
    mask = seg == m.geom("obj_vis").id
    metrics["visible_pixels"] = int(mask.sum())
    if mask.sum() < MIN_VISIBLE_PIXELS or not np.all(np.isfinite(depth[mask])):
        fails.append(f"render: {int(mask.sum())} visible pixels with finite depth (need {MIN_VISIBLE_PIXELS})")
    vs = CHECK_VOXEL
    lo = -asset.half_extents - vs * np.array([1.3, 1.7, 1.1])
    shape = tuple(int(s) for s in np.ceil((2 * asset.half_extents + 3 * vs) / vs))
    occ = _objects.occupancy(asset, np.zeros(3), (1, 0, 0, 0), lo, vs, shape, supersample=2)
    vol_occ = float(occ.sum() * vs ** 3)
    vol = float(asset.visual.volume)
    bound = float(asset.visual.area) * vs / 4
    metrics.update(occupancy_m3=vol_occ, volume_m3=vol)
    if abs(vol_occ - vol) > bound:
        fails.append(f"occupancy: {vol_occ * 1e6:.1f} cm^3 against a mesh volume of {vol * 1e6:.1f} cm^3 "
                     f"(tolerance {bound * 1e6:.1f})")
    return fails, metrics


# ----------------------------------------------------------------------------------------------
# a folder
# ----------------------------------------------------------------------------------------------

def _mesh_files(folder: str) -> list[str]:
    return sorted(os.path.join(folder, f) for f in os.listdir(folder)
                  if f.lower().endswith(MESH_EXTENSIONS) and os.path.isfile(os.path.join(folder, f)))


def _import_and_check(path, opts, cache, file_hash, check):
    """(asset, report) or raises ImportFailure; the check's outcome is cached beside the pieces."""
    asset, report = import_mesh(path, opts, cache_dir=cache, file_hash=file_hash)
    report["collision_iou"] = collision_iou(asset)
    if check:
        cpath = os.path.join(cache, f"{report['cache_key']}.check.json")
        res = None
        if os.path.exists(cpath):
            try:
                with open(cpath) as f:
                    res = json.load(f)
            except (OSError, ValueError):
                res = None
        if res is None:
            fails, metrics = check_asset(asset)
            res = {"failures": fails, "metrics": metrics}
            write_json_atomic(cpath, res)
        report["check"] = res
        if res["failures"]:
            raise ImportFailure(asset.name, "; ".join(res["failures"]))
    return asset, report


def load_folder(folder: str, cache_dir: str | None = None, check: bool = True, log=None) -> "_objects.ObjectSet":
    """An ObjectSet of every mesh file in `folder` that imports and passes check_asset (cached per
    process by (folder, cache_dir, check) and the files' sha256).

    Raises ValueError (one line) for a folder that is missing, holds no mesh file, has a bad sidecar,
    two objects of one name, or no object that passed; each object left out is in ``excluded`` with
    its reason (and reported through `log`, a print-like callable, if given).
    """
    folder = os.path.abspath(os.path.expanduser(str(folder)))
    if not os.path.isdir(folder):
        raise ValueError(f"objects folder {folder} does not exist")
    files = _mesh_files(folder)
    if not files:
        raise ValueError(f"objects folder {folder} holds no mesh file ({', '.join(MESH_EXTENSIONS)})")
    opts = [read_options(p) for p in files]
    seen: dict[str, str] = {}
    for p, o in zip(files, opts):
        if o.name in seen:
            raise ValueError(f"objects folder {folder}: two objects named {o.name!r} "
                             f"({os.path.basename(seen[o.name])}, {os.path.basename(p)}); rename one or "
                             f"give one a 'name' in its sidecar")
        seen[o.name] = p
    hashes = tuple(file_sha256(p) for p in files)
    cache = os.path.abspath(cache_dir or default_cache_dir())
    oset = _load_folder(folder, tuple(files), tuple(opts), hashes, cache, bool(check))
    if log is not None:
        for n in oset.names:
            r = oset.reports[n]
            log(f"objects: {n}: {'; '.join(r['notes'])}; {r['pieces']} {r['decomposition']} piece(s)"
                f"{' (cached)' if r['decomposition_cached'] else ''}")
    return oset


@functools.lru_cache(maxsize=16)
def _load_folder(folder, files, opts, hashes, cache, check):
    assets, reports, excluded = {}, {}, []
    for p, o, h in zip(files, opts, hashes):
        try:
            a, r = _import_and_check(p, o, cache, h, check)
        except ImportFailure as e:
            excluded.append((o.name, e.reason))
            continue
        assets[o.name] = a
        reports[o.name] = r
    if not assets:
        raise ValueError(f"objects folder {folder}: no object passed import and checks ("
                         + "; ".join(f"{n}: {r}" for n, r in excluded) + ")")
    names = tuple(assets)
    fp = hashlib.sha256(json.dumps({"files": [os.path.basename(f) for f in files], "sha256": hashes,
                                    "options": [dataclasses.asdict(o) for o in opts],
                                    "version": IMPORT_VERSION}, sort_keys=True).encode()).hexdigest()

    def loader(name, height=None):
        return assets[name]

    return _objects.ObjectSet(source=folder, names=names,
                              train=tuple(n for n in names if reports[n]["split"] == "train"),
                              novel=tuple(n for n in names if reports[n]["split"] == "novel"),
                              loader=loader, excluded=tuple(excluded), fingerprint=fp, reports=reports)


# ----------------------------------------------------------------------------------------------
# comparison of decompositions, and the command line
# ----------------------------------------------------------------------------------------------

def compare_decompositions(asset, methods=("hull", "vhacd", "coacd"), max_pieces: int = MAX_PIECES) -> list[dict]:
    """[{method, pieces, seconds, iou, excess}] of decomposing asset.visual with each method: IoU of
    the pieces' union with the visual volume (collision_iou) and the union's volume outside the
    visual, as a fraction of the visual volume (a filled cavity shows here). A method that is not
    installed or fails gives {method, error}."""
    rows = []
    for mth in methods:
        t0 = time.perf_counter()
        try:
            pieces = decompose(asset.visual, mth, max_pieces=max_pieces)
        except (RuntimeError, ImportError) as e:
            rows.append({"method": mth, "error": str(e)})
            continue
        dt = time.perf_counter() - t0
        a = dataclasses.replace(asset, collision=tuple(pieces))
        iou = collision_iou(a)
        vol_union = float(sum(p.volume for p in pieces))  # an upper bound when pieces overlap
        rows.append({"method": mth, "pieces": len(pieces), "seconds": dt, "iou": iou,
                     "sum_volume_ratio": vol_union / float(asset.visual.volume)})
    return rows


def write_example_folder(folder: str) -> list[str]:
    """Write a small example object folder (the files a user might bring): built-in objects exported
    as OBJ, STL (in millimetres), PLY and GLB (y-up, as glTF says), a torus and an L-shaped bracket
    made with trimesh, and one sidecar. Returns the paths written."""
    os.makedirs(folder, exist_ok=True)
    out = []

    def put(mesh, name, scale=1.0, y_up=False, sidecar=None):
        m = mesh.copy()
        m.apply_scale(scale)
        if y_up:
            m.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))
        path = os.path.join(folder, name)
        m.export(path)
        out.append(path)
        if sidecar:
            side = os.path.splitext(path)[0] + ".json"
            write_json_atomic(side, sidecar)
            out.append(side)

    put(_objects.get_object("mug2").visual, "mug.obj")
    put(_objects.get_object("bowl1").visual, "bowl.stl", scale=1000.0)
    put(_objects.get_object("camera0").visual, "camera.ply")
    put(_objects.get_object("butter").visual, "butter.glb", y_up=True)
    put(trimesh.creation.torus(0.045, 0.012, major_sections=32, minor_sections=12), "ring.obj",
        sidecar={"split": "novel", "density": 1200.0})
    bracket = trimesh.boolean.union([trimesh.creation.box((0.10, 0.03, 0.02)),
                                     trimesh.creation.box((0.03, 0.08, 0.02),
                                                          trimesh.transformations.translation_matrix((0.035, 0.04, 0)))],
                                    engine="manifold")
    put(bracket, "bracket.stl", scale=100.0)  # centimetres
    return out


def scene_figure(oset, path: str, n_scenes: int = 4, n_objects: int = 3, size: int = 192, seed: int = 0) -> str:
    """PNG of `n_scenes` random scenes of `n_objects` objects of `oset` (one camera 0.7 m from the
    look-at point at azimuth 0 and elevation 55 deg, size x size each, in two rows). Returns the path."""
    import imageio.v2 as imageio

    from envs import render as _render
    from envs import scene as _scene

    tiles = []
    for k in range(n_scenes):
        cfg = _scene.SceneConfig(n_objects=min(n_objects, len(oset.names)), object_pool=oset.names,
                                 object_set=oset, image_size=(size, size), camera_ids=(),
                                 extra_cameras=((0.0, 55.0, 0.7),))
        sc = _scene.build_scene(cfg, np.random.default_rng((seed, k)))
        sc.settle(0.3)
        rend = _render.MultiViewRenderer(sc.model, size, size)
        try:
            tiles.append(rend.render(sc.data, sc.camera_ids)["rgb"][0])
        finally:
            rend.close()
    cols = (n_scenes + 1) // 2
    while len(tiles) < 2 * cols:
        tiles.append(np.zeros_like(tiles[0]))
    grid = np.concatenate([np.concatenate(tiles[r * cols:(r + 1) * cols], 1) for r in range(2)], 0)
    imageio.imwrite(path, grid)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m envs.mesh_import",
                                 description="Import a folder of meshes as an object set and report each object.")
    ap.add_argument("folder")
    ap.add_argument("--cache", default=None, help="decomposition cache folder (default $GPHYS_OBJECT_CACHE "
                                                  "or ~/.cache/gphys-jax/objects)")
    ap.add_argument("--no-check", action="store_true", help="skip the MuJoCo/render/occupancy checks")
    ap.add_argument("--compare", action="store_true", help="also time hull / vhacd / coacd on every object")
    ap.add_argument("--write-example", action="store_true",
                    help="first write a small example folder into FOLDER (exported built-ins, primitives)")
    ap.add_argument("--figure", default=None, help="also write a PNG of 4 random scenes of the set")
    a = ap.parse_args(argv)
    if a.write_example:
        write_example_folder(a.folder)
    try:
        oset = load_folder(a.folder, cache_dir=a.cache, check=not a.no_check)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for n in oset.names:
        r = oset.reports[n]
        print(f"{n}: {'; '.join(r['notes'])}; {' x '.join(f'{e:.3f}' for e in r['size_m'])} m, "
              f"{r['mass_kg']:.3f} kg; {r['pieces']} {r['decomposition']} piece(s), collision IoU "
              f"{r['collision_iou']:.3f}; split {r['split']}")
    for n, why in oset.excluded:
        print(f"{n}: LEFT OUT: {why}")
    if a.figure:
        print(f"figure: {scene_figure(oset, a.figure)}")
    if a.compare:
        print("\nobject | method | pieces | seconds | IoU | sum of piece volumes / volume")
        for n in oset.names:
            for row in compare_decompositions(oset.get(n)):
                if "error" in row:
                    print(f"{n} | {row['method']} | {row['error']}")
                else:
                    print(f"{n} | {row['method']} | {row['pieces']} | {row['seconds']:.2f} | {row['iou']:.3f} | "
                          f"{row['sum_volume_ratio']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
