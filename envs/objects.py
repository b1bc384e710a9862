"""The object library: 31 push objects built procedurally with manifold3d + trimesh (no downloaded assets).

Objects (``OBJECT_NAMES``, stable order):

* 11 MIT Push objects (Yu et al. 2016), extruded from their published outlines (millimetres) to a
  configurable height (default 0.05 m):
  ``rect1`` 90 x 90, ``rect2`` 89.91 x 112.58, ``rect3`` 135.01 x 89.94 (x by y);
  ``tri1``/``tri2``/``tri3`` right triangles with legs 125.87/125.90, 125.87/151.00, 125.61/176.50
  (first leg along x, second along y, right angle at the -x/-y corner);
  ``ellip1``/``ellip2``/``ellip3`` ellipses with semi-axes 52.5 x 52.5, 52.5 x 65.45, 52.5 x 78.5
  (x by y, 64-gon); ``hex`` a regular hexagon of circumradius 60.5 (a vertex on +x);
  ``butter``: the real butter outline was not at hand, so it is a non-convex rounded outline of our
  own design: the union of two discs of radius 45 mm centred at x = +-25 mm (140 x 90 mm, with a
  7.6 mm waist on each long side).
* 20 procedural ShapeNet-like objects, 5 per category, each category one parametric generator with a
  hand-written parameter table (no randomness, so every run builds the same meshes):
  ``camera0..4`` (body box + lens cylinder along -y + top hump, some with a grip),
  ``mug0..4`` (hollow cylinder with a bottom and a torus handle on +x),
  ``bowl0..4`` (a revolved hollow profile on a flat foot),
  ``bed0..4`` (frame + mattress + headboard at +x, some with legs, a footboard and a pillow).
  Every procedural object fits a 6-16 cm footprint and is at most 12 cm tall.

Mass: the real MIT objects are 13 mm stainless steel plates; scaling their masses by volume to our
taller extrusions would give kilograms. All objects instead use one plastic-like density,
``DENSITY = 800 kg/m^3``, times the volume of the visual mesh; so masses are proportional to volume
(a 9 x 9 x 5 cm rect1 weighs 0.324 kg, a mug about 0.1-0.2 kg). Sliding friction ``FRICTION = 0.5``
for every object (MuJoCo's torsional/rolling defaults 0.005 / 0.0001).

Frames: every mesh is in the object frame of docs/ARCHITECTURE.md: origin at the centre of the
axis-aligned bounding box of the visual mesh in its canonical pose, z up, so a resting object has
position z = height / 2 = ``half_extents[2]``.

Visual mesh: one watertight, outward-oriented triangle mesh built by exact booleans (manifold3d).

Collision model: MuJoCo collides a mesh geom through its convex hull, so a non-convex object would
collide as its hull (a mug would be a solid cylinder). Each object therefore carries a convex
decomposition *by construction*, a tuple of convex meshes (each the convex hull of a few points,
positive volume) that together approximate the visual volume (pieces may overlap):

* MIT rect/tri/ellip are convex: one piece equal to the visual mesh. hex: its two 4-vertex halves
  (MuJoCo keeps at most 4 plane contacts per geom pair; a 6-vertex base wobbles as the chosen set
  switches). butter: the two discs.
* camera / bed: their boxes and the lens cylinder (3-9 pieces).
* mug: ``MUG_WALL_SEGMENTS`` = 12 convex wall segments (annulus sectors) + the bottom disc +
  ``MUG_HANDLE_SEGMENTS`` = 5 handle pieces (hulls of consecutive tube cross-sections) = 18 pieces;
  the cavity stays open, so objects and the pusher can enter it.
* bowl: ``BOWL_SECTORS`` = 10 sectors x ``BOWL_BANDS`` = 2 bands of convex wall slabs + the foot
  (a square base whose sides touch the foot circle, rising to the round floor) = 21 pieces.

The piece counts stay <= 21 so MuJoCo's narrow phase stays cheap.

Measured (mujoco 3.17, implicitfast, dt 0.002, all 31 dropped from 1 mm above rest onto a plane, 1 s):
xy drift <= 0.05 mm, tilt <= 0.07 deg, lowest vertex >= -0.15 mm (contact softness), speeds <= 1.4e-3
at the end (the 64-gon ellipse bases keep a ~1e-3 rad/s contact-switching wobble). Occupancy of one
object on the default 64x64x16 grid: 1-4 ms (supersample 2), 4-20 ms (supersample 4).

Usage::

    a = get_object("mug0")                     # cached ObjectAsset
    add_object(spec, a, "obj0", pos=(0, 0, a.half_extents[2]), quat=(1, 0, 0, 0), rgba=(1, 0, 0, 1))
    occ = occupancy(a, pos, quat, lo=(-0.32, -0.32, -0.02), voxel_size=0.01, shape=(64, 64, 16))

Split (fixed by name): ``NOVEL_OBJECTS`` = ``hex`` + instance 4 of each procedural category
(``camera4``, ``mug4``, ``bowl4``, ``bed4``) are held out for generalisation; the other 26 are
``TRAIN_OBJECTS``.

Object sets: scenes draw their objects from an :class:`ObjectSet` (names, a train/novel split, one
asset per name). ``BUILTIN`` is the 31 objects above; ``object_set(DIR)`` imports a folder of mesh
files (``envs.mesh_import``, docs/OBJECTS.md). Scenes, pushes, generation and the per-object checks
see only the set, whichever it is.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
from typing import Callable

import manifold3d as m3
import mujoco
import numpy as np
import trimesh

__all__ = [
    "OBJECT_NAMES", "MIT_PUSH_OBJECTS", "SHAPENET_LIKE_OBJECTS", "TRAIN_OBJECTS", "NOVEL_OBJECTS",
    "CATEGORIES", "DENSITY", "FRICTION", "DEFAULT_MIT_HEIGHT", "ObjectAsset", "get_object",
    "add_object", "body_inertia", "occupancy", "quat_to_mat", "ObjectSet", "BUILTIN", "object_set",
]

DENSITY = 800.0  # kg/m^3, plastic-like (see module docstring)
FRICTION = 0.5
DEFAULT_MIT_HEIGHT = 0.05  # m
MAX_MIT_HEIGHT = 0.12  # m
CIRCLE_SEGMENTS = 48  # visual meshes of round procedural parts
MUG_WALL_SEGMENTS = 12
MUG_HANDLE_SEGMENTS = 5
BOWL_SECTORS = 10
BOWL_BANDS = 2

MIT_PUSH_OBJECTS: tuple[str, ...] = (
    "rect1", "rect2", "rect3", "tri1", "tri2", "tri3", "ellip1", "ellip2", "ellip3", "hex", "butter",
)
_PROC_CATEGORIES = ("camera", "mug", "bowl", "bed")
SHAPENET_LIKE_OBJECTS: tuple[str, ...] = tuple(f"{c}{i}" for c in _PROC_CATEGORIES for i in range(5))
OBJECT_NAMES: tuple[str, ...] = MIT_PUSH_OBJECTS + SHAPENET_LIKE_OBJECTS
CATEGORIES = ("mit_push",) + _PROC_CATEGORIES
NOVEL_OBJECTS: tuple[str, ...] = ("hex", "camera4", "mug4", "bowl4", "bed4")
TRAIN_OBJECTS: tuple[str, ...] = tuple(n for n in OBJECT_NAMES if n not in NOVEL_OBJECTS)


@dataclasses.dataclass(frozen=True, eq=False)
class ObjectAsset:
    """One object, in its object frame (metres, z up, origin at the visual AABB centre).

    Assets are cached and shared: treat the meshes and arrays as read-only.
    """

    name: str
    category: str  # 'mit_push' | 'camera' | 'mug' | 'bowl' | 'bed'
    visual: trimesh.Trimesh  # watertight
    collision: tuple[trimesh.Trimesh, ...]  # convex pieces
    mass: float  # kg
    friction: float  # sliding
    half_extents: np.ndarray  # (3,), of the visual AABB; height = 2 * half_extents[2]

    @property
    def height(self) -> float:
        return float(2.0 * self.half_extents[2])


# ----------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------

def _to_trimesh(man: m3.Manifold) -> trimesh.Trimesh:
    mesh = man.to_mesh()
    verts = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(verts, faces, process=True)


def _hull(points) -> m3.Manifold:
    return m3.Manifold.hull_points(np.asarray(points, dtype=np.float64))


def _prism(poly_xy, z0: float, z1: float) -> m3.Manifold:
    """Extrusion of a CCW polygon (n, 2) between heights z0 < z1."""
    return m3.Manifold.extrude(m3.CrossSection([np.asarray(poly_xy, dtype=np.float64)]), z1 - z0).translate(
        (0.0, 0.0, z0))


def _convex_prism(poly_xy, z0: float, z1: float) -> m3.Manifold:
    p = np.asarray(poly_xy, dtype=np.float64)
    return _hull(np.concatenate([np.c_[p, np.full(len(p), z0)], np.c_[p, np.full(len(p), z1)]]))


def _box(lo, hi) -> m3.Manifold:
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    return m3.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def _ellipse(a: float, b: float, n: int = 64, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    t = 2.0 * np.pi * np.arange(n) / n
    return np.c_[cx + a * np.cos(t), cy + b * np.sin(t)]


def _union(parts) -> m3.Manifold:
    return m3.Manifold.batch_boolean(list(parts), m3.OpType.Add)


# ----------------------------------------------------------------------------------------------
# MIT Push objects
# ----------------------------------------------------------------------------------------------

_MIT_OUTLINES_MM = {
    "rect1": ("rect", 90.0, 90.0),
    "rect2": ("rect", 89.91, 112.58),
    "rect3": ("rect", 135.01, 89.94),
    "tri1": ("tri", 125.87, 125.90),
    "tri2": ("tri", 125.87, 151.00),
    "tri3": ("tri", 125.61, 176.50),
    "ellip1": ("ellip", 52.5, 52.5),
    "ellip2": ("ellip", 52.5, 65.45),
    "ellip3": ("ellip", 52.5, 78.5),
    "hex": ("hex", 60.5, None),
    "butter": ("butter", 45.0, 25.0),  # disc radius, disc centre offset
}


def _mit(name: str, height: float):
    kind, a, b = _MIT_OUTLINES_MM[name]
    a_m = a / 1000.0
    b_m = None if b is None else b / 1000.0
    if kind == "rect":
        polys = [np.array([[0, 0], [a_m, 0], [a_m, b_m], [0, b_m]], dtype=np.float64)]
    elif kind == "tri":
        polys = [np.array([[0, 0], [a_m, 0], [0, b_m]], dtype=np.float64)]
    elif kind == "ellip":
        polys = [_ellipse(a_m, b_m, 64)]
    elif kind == "hex":
        t = np.arange(6) * np.pi / 3.0
        polys = [np.c_[a_m * np.cos(t), a_m * np.sin(t)]]
    else:  # butter: two overlapping discs, a non-convex union
        polys = [_ellipse(a_m, a_m, 64, cx=-b_m), _ellipse(a_m, a_m, 64, cx=b_m)]
    pieces = [_convex_prism(p, 0.0, height) for p in polys]
    visual = pieces[0] if len(pieces) == 1 else _union([_prism(p, 0.0, height) for p in polys])
    if kind == "hex":
        # MuJoCo keeps at most 4 plane contacts per geom pair; on a 6-vertex base the chosen set keeps
        # switching and the hexagon wobbles (~1e-4 rad, 0.015 rad/s). Two 4-vertex halves rest still.
        p = polys[0]
        pieces = [_convex_prism(p[[0, 1, 2, 3]], 0.0, height), _convex_prism(p[[3, 4, 5, 0]], 0.0, height)]
    return visual, pieces


# ----------------------------------------------------------------------------------------------
# Procedural ShapeNet-like objects (parameter tables in metres)
# ----------------------------------------------------------------------------------------------

# w (x), d (y), h: body; lens radius, length, x offset; hump w, d, h, x offset; grip width (0: none)
_CAMERA_PARAMS = (
    dict(w=0.120, d=0.050, h=0.070, rl=0.028, ll=0.035, lx=0.000, hw=0.045, hd=0.040, hh=0.020, hx=0.000, gw=0.000),
    dict(w=0.100, d=0.035, h=0.060, rl=0.020, ll=0.015, lx=0.020, hw=0.030, hd=0.025, hh=0.012, hx=-0.025, gw=0.000),
    dict(w=0.140, d=0.060, h=0.080, rl=0.034, ll=0.060, lx=0.015, hw=0.050, hd=0.050, hh=0.025, hx=0.015, gw=0.030),
    dict(w=0.090, d=0.060, h=0.090, rl=0.025, ll=0.040, lx=0.000, hw=0.070, hd=0.050, hh=0.015, hx=0.000, gw=0.000),
    dict(w=0.125, d=0.045, h=0.065, rl=0.030, ll=0.045, lx=-0.015, hw=0.040, hd=0.035, hh=0.018, hx=-0.015, gw=0.025),
)

# R outer radius, H height, t wall, b bottom; handle: rh major radius, rm tube radius, zc centre height
_MUG_PARAMS = (
    dict(R=0.040, H=0.095, t=0.005, b=0.008, rh=0.026, rm=0.0060, zc=0.050),
    dict(R=0.033, H=0.110, t=0.004, b=0.008, rh=0.030, rm=0.0055, zc=0.058),
    dict(R=0.046, H=0.072, t=0.006, b=0.009, rh=0.022, rm=0.0070, zc=0.036),
    dict(R=0.037, H=0.085, t=0.005, b=0.007, rh=0.020, rm=0.0050, zc=0.048),
    dict(R=0.042, H=0.102, t=0.005, b=0.008, rh=0.033, rm=0.0065, zc=0.052),
)

# Rr rim radius, rf foot radius, H height, t wall, b floor height, p profile exponent
_BOWL_PARAMS = (
    dict(Rr=0.070, rf=0.035, H=0.060, t=0.006, b=0.008, p=0.55),
    dict(Rr=0.060, rf=0.025, H=0.050, t=0.005, b=0.007, p=0.70),
    dict(Rr=0.078, rf=0.040, H=0.045, t=0.006, b=0.008, p=0.50),
    dict(Rr=0.050, rf=0.030, H=0.070, t=0.005, b=0.009, p=0.80),
    dict(Rr=0.066, rf=0.030, H=0.055, t=0.006, b=0.008, p=0.60),
)

# L (x), W (y); leg height (0: none); frame, mattress thickness; mattress inset; headboard height and
# thickness; footboard height (0: none); pillow (0/1)
_BED_PARAMS = (
    dict(L=0.150, W=0.100, hl=0.012, hf=0.014, hm=0.020, inset=0.005, hh=0.075, th=0.010, hfb=0.000, pillow=1),
    dict(L=0.160, W=0.080, hl=0.000, hf=0.020, hm=0.025, inset=0.004, hh=0.060, th=0.012, hfb=0.040, pillow=0),
    dict(L=0.130, W=0.110, hl=0.020, hf=0.012, hm=0.018, inset=0.006, hh=0.090, th=0.008, hfb=0.045, pillow=1),
    dict(L=0.140, W=0.070, hl=0.008, hf=0.015, hm=0.030, inset=0.003, hh=0.100, th=0.015, hfb=0.000, pillow=0),
    dict(L=0.155, W=0.095, hl=0.015, hf=0.012, hm=0.022, inset=0.005, hh=0.080, th=0.010, hfb=0.050, pillow=1),
)


def _camera(p):
    w, d, h = p["w"], p["d"], p["h"]
    body = _box((-w / 2, -d / 2, 0.0), (w / 2, d / 2, h))
    ov = 0.002  # lens overlaps the body so the union is connected
    lens = (m3.Manifold.cylinder(p["ll"] + ov, p["rl"], -1.0, CIRCLE_SEGMENTS)
            .rotate((90.0, 0.0, 0.0)).translate((p["lx"], -d / 2 + ov, h / 2)))
    hump = _box((p["hx"] - p["hw"] / 2, -p["hd"] / 2, h - ov), (p["hx"] + p["hw"] / 2, p["hd"] / 2, h + p["hh"]))
    parts = [body, lens, hump]
    if p["gw"] > 0:  # a hand grip at the +x end, protruding forward (-y)
        parts.append(_box((w / 2 - p["gw"], -d / 2 - 0.015, 0.0), (w / 2, d / 2 - ov, h * 0.9)))
    return _union(parts), parts


def _mug(p):
    R, H, t, b = p["R"], p["H"], p["t"], p["b"]
    rh, rm, zc = p["rh"], p["rm"], p["zc"]
    outer = m3.Manifold.cylinder(H, R, -1.0, CIRCLE_SEGMENTS)
    cavity = m3.Manifold.cylinder(H, R - t, -1.0, CIRCLE_SEGMENTS).translate((0.0, 0.0, b))
    # torus in the xz plane, centred at (R, 0, zc)
    torus = (m3.Manifold.revolve(m3.CrossSection.circle(rm, 24).translate((rh, 0.0)), CIRCLE_SEGMENTS)
             .rotate((90.0, 0.0, 0.0)).translate((R, 0.0, zc)))
    visual = (outer + torus) - cavity
    pieces = []
    n = MUG_WALL_SEGMENTS
    for k in range(n):
        th = 2 * np.pi * np.array([k, k + 0.5, k + 1]) / n
        outer_pts = np.c_[R * np.cos(th), R * np.sin(th)]
        inner_pts = np.c_[(R - t) * np.cos(th[[0, 2]]), (R - t) * np.sin(th[[0, 2]])]
        pieces.append(_convex_prism(np.concatenate([outer_pts, inner_pts]), 0.0, H))
    pieces.append(_convex_prism(_ellipse(R - t / 2, R - t / 2, 24), 0.0, b))
    # handle: hulls of consecutive tube cross-sections along the part of the torus outside the wall
    phi_max = np.deg2rad(100.0)
    phis = np.linspace(-phi_max, phi_max, MUG_HANDLE_SEGMENTS + 1)
    s = 2 * np.pi * np.arange(12) / 12

    def section(phi):
        c = np.array([R + rh * np.cos(phi), 0.0, zc + rh * np.sin(phi)])
        radial = np.array([np.cos(phi), 0.0, np.sin(phi)])
        return c + rm * (np.cos(s)[:, None] * radial + np.sin(s)[:, None] * np.array([0.0, 1.0, 0.0]))

    for p0, p1 in zip(phis[:-1], phis[1:]):
        pieces.append(_hull(np.concatenate([section(p0), section(p1)])))
    return visual, pieces


def _bowl_profile(p):
    Rr, rf, H, t, b, e = p["Rr"], p["rf"], p["H"], p["t"], p["b"], p["p"]

    def r_out(z):
        return rf + (Rr - rf) * (np.asarray(z) / H) ** e

    def r_in(z):
        return r_out(z) - t

    return r_out, r_in


def _bowl(p):
    Rr, rf, H, t, b = p["Rr"], p["rf"], p["H"], p["t"], p["b"]
    r_out, r_in = _bowl_profile(p)
    zo = H * np.linspace(0.0, 1.0, 17) ** 2  # denser near the bottom where the profile turns
    zi = np.linspace(b, H, 13)[::-1]
    prof = [(0.0, 0.0)] + [(float(r_out(z)), float(z)) for z in zo] + [(float(r_in(z)), float(z)) for z in zi]
    prof.append((0.0, b))
    visual = m3.Manifold.revolve(m3.CrossSection([np.array(prof)]), CIRCLE_SEGMENTS)
    pieces = []
    # foot: the solid below the floor, a frustum from radius rf at z=0 to r_out(b) at z=b
    # (a 4-vertex base: MuJoCo keeps <= 4 plane contacts per pair, so a round base would wobble as the
    # chosen contact set switches). The square's sides touch the foot circle: with its corners on the
    # circle the support across a side is rf / sqrt(2), and the narrow-footed bowls tip under most pushes
    # at the push height (`studies.tipping`), which the generator then rejects
    ring = _ellipse(1.0, 1.0, 24)
    square = _ellipse(1.0, 1.0, 4) * np.sqrt(2.0)
    pieces.append(_hull(np.concatenate([np.c_[rf * square, np.zeros(4)],
                                        np.c_[float(r_out(b)) * ring, np.full(24, b)]])))
    zb = np.linspace(b, H, BOWL_BANDS + 1)
    for k in range(BOWL_SECTORS):
        th = 2 * np.pi * np.array([k, k + 0.5, k + 1]) / BOWL_SECTORS
        cs, sn = np.cos(th), np.sin(th)
        for j in range(BOWL_BANDS):
            z_lo, z_hi = zb[j], zb[j + 1]
            z_out = np.linspace(z_lo if j else 0.5 * b, z_hi, 4)
            pts = [np.c_[float(r_out(z)) * cs, float(r_out(z)) * sn, np.full(3, z)] for z in z_out]
            for z in (z_lo, z_hi):
                ri = float(r_in(z))
                pts.append(np.c_[ri * cs[[0, 2]], ri * sn[[0, 2]], np.full(2, z)])
            pieces.append(_hull(np.concatenate(pts)))
    return visual, pieces


def _bed(p):
    L, W, hl, hf, hm, inset = p["L"], p["W"], p["hl"], p["hf"], p["hm"], p["inset"]
    hh, th, hfb = p["hh"], p["th"], p["hfb"]
    parts = []
    z_frame = hl
    parts.append(_box((-L / 2, -W / 2, z_frame), (L / 2 - th, W / 2, z_frame + hf)))  # frame
    z_m = z_frame + hf
    parts.append(_box((-L / 2 + inset, -W / 2 + inset, z_m - 0.001), (L / 2 - th, W / 2 - inset, z_m + hm)))
    parts.append(_box((L / 2 - th, -W / 2, 0.0), (L / 2, W / 2, hh)))  # headboard, standing on the floor
    if hl > 0:  # two legs at the foot end (the headboard carries the head end)
        leg = 0.012
        for sy in (-1, 1):
            y0 = -W / 2 if sy < 0 else W / 2 - leg
            parts.append(_box((-L / 2, y0, 0.0), (-L / 2 + leg, y0 + leg, z_frame + 0.001)))
    if hfb > 0:
        parts.append(_box((-L / 2, -W / 2, 0.0), (-L / 2 + th * 0.8, W / 2, hfb)))
    if p["pillow"]:
        z_p = z_m + hm
        parts.append(_box((L / 2 - th - 0.035, -W / 2 + 2 * inset, z_p - 0.001),
                          (L / 2 - th - 0.002, W / 2 - 2 * inset, z_p + 0.012)))
    return _union(parts), parts


_GENERATORS = {"camera": (_camera, _CAMERA_PARAMS), "mug": (_mug, _MUG_PARAMS), "bowl": (_bowl, _BOWL_PARAMS),
               "bed": (_bed, _BED_PARAMS)}


# ----------------------------------------------------------------------------------------------
# Public API
# ----------------------------------------------------------------------------------------------

def _category(name: str) -> str:
    if name in MIT_PUSH_OBJECTS:
        return "mit_push"
    return name.rstrip("0123456789")


def get_object(name: str, height: float | None = None) -> ObjectAsset:
    """The asset `name` (one of OBJECT_NAMES), cached.

    `height` (metres, in (0, 0.12]) applies to the MIT Push objects only (default 0.05 m); it is ignored
    for the procedural objects, whose proportions are fixed. Unknown names raise ValueError.
    """
    if name not in OBJECT_NAMES:
        close = difflib.get_close_matches(str(name), OBJECT_NAMES, n=5, cutoff=0.4)
        raise ValueError(f"unknown object {name!r}; close matches: {close or 'none'} "
                         f"(all names: envs.objects.OBJECT_NAMES)")
    if name in MIT_PUSH_OBJECTS:
        h = DEFAULT_MIT_HEIGHT if height is None else float(height)
        if not (0.0 < h <= MAX_MIT_HEIGHT) or not math.isfinite(h):
            raise ValueError(f"height must be in (0, {MAX_MIT_HEIGHT}] m, got {height!r}")
        return _build(name, round(h, 9))
    return _build(name, None)


@functools.lru_cache(maxsize=None)
def _build(name: str, height: float | None) -> ObjectAsset:
    category = _category(name)
    if category == "mit_push":
        visual_m, pieces_m = _mit(name, height)
    else:
        gen, table = _GENERATORS[category]
        visual_m, pieces_m = gen(table[int(name[len(category):])])
    visual = _to_trimesh(visual_m)
    lo, hi = visual.bounds
    centre = 0.5 * (lo + hi)
    visual.apply_translation(-centre)
    pieces = []
    for pm in pieces_m:
        piece = _to_trimesh(pm)
        piece.apply_translation(-centre)
        pieces.append(piece)
    if not visual.is_watertight or visual.volume <= 0:
        raise RuntimeError(f"{name}: visual mesh not watertight / non-positive volume")
    return ObjectAsset(name=name, category=category, visual=visual, collision=tuple(pieces),
                       mass=float(DENSITY * visual.volume), friction=FRICTION,
                       half_extents=0.5 * (hi - lo))


def quat_to_mat(quat) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z) (normalised here)."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def body_inertia(asset: ObjectAsset):
    """(com (3,), principal inertia (3,), quaternion wxyz of the principal frame), in the object frame:
    the exact inertia of the (solid) visual mesh at asset.mass, as add_object sets it on the body."""
    mesh = asset.visual
    com = np.asarray(mesh.center_mass, dtype=np.float64)
    tensor = np.asarray(mesh.moment_inertia, dtype=np.float64) * (asset.mass / mesh.volume)
    evals, evecs = np.linalg.eigh(0.5 * (tensor + tensor.T))
    if np.linalg.det(evecs) < 0:
        evecs[:, 0] = -evecs[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(evecs).reshape(-1))
    return com, np.maximum(evals, 1e-12), quat


_inertia = body_inertia  # old private name, kept for callers that used it


def add_object(spec: mujoco.MjSpec, asset: ObjectAsset, body_name: str, pos, quat, rgba) -> mujoco.MjsBody:
    """Add `asset` to `spec.worldbody` as a free body `body_name` at (pos, quat wxyz).

    Adds mesh assets ``{body_name}_vis_mesh`` and ``{body_name}_col{k}_mesh``, a free joint
    ``{body_name}_free``, one visual geom ``{body_name}_vis`` (group 0, no contacts, `rgba`) and the
    convex collision geoms ``{body_name}_col{k}`` (group 3, alpha 0, sliding friction asset.friction).
    The body's mass is asset.mass with the exact inertia of the visual mesh (explicit inertial).
    """
    body = spec.worldbody.add_body(name=body_name, pos=np.asarray(pos, dtype=np.float64).tolist(),
                                   quat=np.asarray(quat, dtype=np.float64).tolist())
    body.add_freejoint(name=f"{body_name}_free")
    com, inertia, iquat = body_inertia(asset)
    body.explicitinertial = True
    body.mass = asset.mass
    body.ipos = com
    body.iquat = iquat
    body.inertia = inertia
    vis_mesh = f"{body_name}_vis_mesh"
    spec.add_mesh(name=vis_mesh, uservert=np.asarray(asset.visual.vertices, dtype=np.float64).reshape(-1).tolist(),
                  userface=np.asarray(asset.visual.faces, dtype=np.int32).reshape(-1).tolist())
    body.add_geom(name=f"{body_name}_vis", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=vis_mesh, contype=0,
                  conaffinity=0, group=0, rgba=np.asarray(rgba, dtype=np.float64).tolist(), density=0.0)
    for k, piece in enumerate(asset.collision):
        mname = f"{body_name}_col{k}_mesh"
        spec.add_mesh(name=mname, uservert=np.asarray(piece.vertices, dtype=np.float64).reshape(-1).tolist(),
                      userface=np.asarray(piece.faces, dtype=np.int32).reshape(-1).tolist())
        body.add_geom(name=f"{body_name}_col{k}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mname, group=3,
                      rgba=[0.5, 0.5, 0.5, 0.0], friction=[asset.friction, 0.005, 0.0001], density=0.0)
    return body


def occupancy(asset: ObjectAsset, pos, quat, lo, voxel_size, shape, supersample: int = 2) -> np.ndarray:
    """float32[X, Y, Z] in [0, 1]: fraction of each voxel inside asset.visual placed at (pos, quat wxyz).

    The grid is world-aligned: voxel (i, j, k) spans ``lo + [ijk, ijk + 1) * voxel_size`` (voxel_size a
    scalar or (3,)). Each voxel is sampled at ``supersample**3`` regular sub-voxel centres; a sample is
    inside when a vertical ray from it crosses the (watertight) mesh an odd number of times. Rays are
    cast per sample column against only the triangles whose xy bounding box covers it, so the cost
    scales with the object, not the grid; only voxels inside the object's world AABB are tested.
    """
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) <= 0:
        raise ValueError(f"shape must be 3 positive ints, got {shape}")
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    lo = np.asarray(lo, dtype=np.float64).reshape(3)
    vs = np.broadcast_to(np.asarray(voxel_size, dtype=np.float64), (3,)).copy()
    if np.any(vs <= 0):
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    out = np.zeros(shape, dtype=np.float32)
    rot = quat_to_mat(quat)
    verts = asset.visual.vertices @ rot.T + np.asarray(pos, dtype=np.float64).reshape(3)
    tris = verts[asset.visual.faces]  # (F, 3, 3)
    vmin, vmax = verts.min(0), verts.max(0)
    i0 = np.clip(np.floor((vmin - lo) / vs).astype(int), 0, shape)
    i1 = np.clip(np.floor((vmax - lo) / vs).astype(int) + 1, 0, shape)
    if np.any(i1 <= i0):
        return out
    n = i1 - i0  # voxels per axis in the sub-block
    # sample coordinates per axis; a tiny irrational jitter keeps rays off mesh edges and vertices
    sub = (np.arange(s) + 0.5) / s
    axes = []
    for a in range(3):
        c = lo[a] + (i0[a] + (np.arange(n[a])[:, None] + sub[None, :]).reshape(-1)) * vs[a]
        axes.append(c + vs[a] * 1e-6 * (math.sqrt(2.0), math.sqrt(3.0), 0.0)[a])
    xs, ys, zs = axes
    nx, ny = len(xs), len(ys)
    # pair each non-vertical triangle with the sample columns inside its xy bounding box
    txy = tris[:, :, :2]
    e1 = txy[:, 1] - txy[:, 0]
    e2 = txy[:, 2] - txy[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep = np.abs(det) > 1e-18
    tris, txy, e1, e2, det = tris[keep], txy[keep], e1[keep], e2[keep], det[keep]
    bmin, bmax = txy.min(1), txy.max(1)
    ix0 = np.searchsorted(xs, bmin[:, 0], "left")
    ix1 = np.searchsorted(xs, bmax[:, 0], "right")
    iy0 = np.searchsorted(ys, bmin[:, 1], "left")
    iy1 = np.searchsorted(ys, bmax[:, 1], "right")
    cx = np.maximum(ix1 - ix0, 0)
    cy = np.maximum(iy1 - iy0, 0)
    count = cx * cy
    total = int(count.sum())
    inside = np.zeros((nx * ny, len(zs)), dtype=bool)
    if total:
        f = np.repeat(np.arange(len(count)), count)
        local = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        ix = ix0[f] + local // cy[f]
        iy = iy0[f] + local % cy[f]
        px = xs[ix] - txy[f, 0, 0]
        py = ys[iy] - txy[f, 0, 1]
        d = det[f]
        u = (px * e2[f, 1] - py * e2[f, 0]) / d
        v = (e1[f, 0] * py - e1[f, 1] * px) / d
        hit = (u >= 0) & (v >= 0) & (u + v <= 1)
        f, u, v = f[hit], u[hit], v[hit]
        col = ix[hit] * ny + iy[hit]
        z = tris[f, 0, 2] * (1 - u - v) + tris[f, 1, 2] * u + tris[f, 2, 2] * v
        # number of crossings above each sample = crossings in its column with z_cross > z_sample
        order = np.lexsort((z, col))
        col, z = col[order], z[order]
        ncol = nx * ny
        end = np.cumsum(np.bincount(col, minlength=ncol))
        start = end - np.bincount(col, minlength=ncol)
        base = float(min(zs.min(), z.min())) if len(z) else float(zs.min())
        span = float(max(zs.max(), z.max()) if len(z) else zs.max()) - base + 1.0
        keys = col * span + (z - base)
        qcol = np.repeat(np.arange(ncol), len(zs))
        qkey = qcol * span + (np.tile(zs, ncol) - base)
        above = end[qcol] - np.clip(np.searchsorted(keys, qkey, "right"), start[qcol], end[qcol])
        inside = (above % 2 == 1).reshape(ncol, len(zs))
    frac = inside.reshape(n[0], s, n[1], s, n[2], s).mean(axis=(1, 3, 5))
    out[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] = frac
    return out


# ----------------------------------------------------------------------------------------------
# Object sets
# ----------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class ObjectSet:
    """The objects a scene may hold: names (stable order; a dataset's ``obj_id`` indexes it), a
    train/novel split, and one cached ObjectAsset per name.

    source: ``'builtin'`` or the absolute path of an imported folder. excluded: ((name, reason), ...)
    of the folder's objects that failed import or a check and were left out. fingerprint: sha256 (hex)
    of everything the assets depend on (for the built-in set, its name), recorded in manifests so a
    resumed dataset cannot mix two versions of a folder.
    """

    source: str
    names: tuple[str, ...]
    train: tuple[str, ...]
    novel: tuple[str, ...]
    loader: Callable[[str, float | None], ObjectAsset] = dataclasses.field(repr=False)
    excluded: tuple[tuple[str, str], ...] = ()
    fingerprint: str = ""
    reports: dict = dataclasses.field(default_factory=dict, repr=False)  # name -> import report (dict)

    def get(self, name: str, height: float | None = None) -> ObjectAsset:
        """The asset `name` (cached). `height` is the MIT Push extrusion height of the built-in set;
        imported objects ignore it. Unknown names raise ValueError naming close matches."""
        if name not in self.names:
            close = difflib.get_close_matches(str(name), self.names, n=5, cutoff=0.4)
            left_out = dict(self.excluded)
            why = f" (left out: {left_out[name]})" if name in left_out else ""
            raise ValueError(f"unknown object {name!r} in object set {self.source}{why}; "
                             f"close matches: {close or 'none'}")
        return self.loader(name, height)

    def pool(self, spec) -> tuple[str, ...]:
        """Names of a pool spec: 'train' | 'novel' | 'all' | comma-separated names (or a sequence of
        names). Raises ValueError for an empty pool or an unknown name."""
        if isinstance(spec, str) and spec in ("train", "novel", "all"):
            out = {"train": self.train, "novel": self.novel, "all": self.names}[spec]
            if not out:
                raise ValueError(f"object pool {spec!r} of object set {self.source} is empty "
                                 f"(give objects a 'split' in their sidecar, or use 'all')")
            return tuple(out)
        names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else [str(s) for s in spec]
        names = tuple(n for n in names if n)
        if not names:
            raise ValueError("object pool is empty")
        for n in names:
            if n not in self.names:
                self.get(n)  # raises with close matches
        return names


BUILTIN = ObjectSet(source="builtin", names=OBJECT_NAMES, train=TRAIN_OBJECTS, novel=NOVEL_OBJECTS,
                    loader=get_object, fingerprint="builtin")


def object_set(objects: str | None = "", cache_dir: str | None = None, log=None) -> ObjectSet:
    """The object set of a config's ``objects`` key: '' or None -> BUILTIN; else a folder of mesh files
    imported (and checked) by ``envs.mesh_import.load_folder`` (cached per process and on disk)."""
    if not objects:
        return BUILTIN
    from envs import mesh_import
    return mesh_import.load_folder(objects, cache_dir=cache_dir, log=log)
