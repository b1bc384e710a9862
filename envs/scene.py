"""Push scenes built with ``mujoco.MjSpec``: table, floor, Kuka arm, 1..N objects, 27 cameras.

Conventions are those of ``docs/ARCHITECTURE.md``:

* world: metres, z up, table top at z = 0, arm base at ``envs.arm.ARM_BASE_POS`` (negative x);
* objects: bodies ``obj0 .. obj{N-1}`` (free joints), resting with position z = height / 2, placed
  at random yaw inside the workspace x, y in [-0.3, 0.3], footprints (the object's half extents
  rotated by the yaw) at least ``min_separation`` apart and clear of the arm's base and of the
  effector's home position;
* cameras ``cam00 .. cam26``: camera ``c = 9 * e + a`` sits 1 m from the look-at point (0, 0, 0.1)
  at elevation ``(20, 40, 60)[e]`` degrees and azimuth ``linspace(90, -90, 9)[a]`` degrees (from +x
  in the xy-plane), looking at the look-at point with the image's up direction towards world +z.
  Extra cameras ``xcam{k}`` come from ``SceneConfig.extra_cameras`` (azimuth, elevation, distance)
  with the same rule.

Rendering-related model settings made here (see ``/work/shared/DESIGN.md``): every light has
``castshadow=False`` (also those inside the attached arm), ``vis.quality.offsamples = 0``, no
headlight (lighting is fixed in the world so that all views see the same shading), offscreen buffer
large enough for ``image_size``. Physics: ``implicitfast`` integrator, timestep 0.002 s.

Usage::

    import numpy as np
    from envs.scene import SceneConfig, build_scene
    scene = build_scene(SceneConfig(n_objects=2), np.random.default_rng(0))
    scene.settle(0.5)
    scene.save_xml("/tmp/scene.xml")      # python -m mujoco.viewer --mjcf /tmp/scene.xml
"""

from __future__ import annotations

from envs import gl as _gl

_gl.configure_gl()

import colorsys  # noqa: E402
import dataclasses  # noqa: E402
import os  # noqa: E402
from typing import Sequence  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from envs import arm as _arm  # noqa: E402
from envs import objects as _objects  # noqa: E402
from envs.fileio import write_text_atomic  # noqa: E402

__all__ = [
    "LOOK_AT", "N_CAMERAS", "CAMERA_AZIMUTHS", "CAMERA_ELEVATIONS", "CAMERA_DISTANCE",
    "WORKSPACE", "ARM_PREFIX", "OBJECT_PREFIX", "TABLE_RGBA",
    "SceneConfig", "Scene", "build_scene", "camera_placement", "camera_layout", "look_at_quat",
]

LOOK_AT = np.array([0.0, 0.0, 0.1])
CAMERA_DISTANCE = 1.0
CAMERA_ELEVATIONS = (20.0, 40.0, 60.0)
CAMERA_AZIMUTHS = tuple(float(a) for a in np.linspace(90.0, -90.0, 9))
N_CAMERAS = len(CAMERA_ELEVATIONS) * len(CAMERA_AZIMUTHS)
WORKSPACE = 0.3            # objects live in x, y in [-WORKSPACE, WORKSPACE]
ARM_PREFIX = "iiwa/"
OBJECT_PREFIX = "obj"      # object i is body f"obj{i}"
TABLE_RGBA = (0.62, 0.62, 0.60, 1.0)
TABLE_HALF = (0.75, 0.75, 0.02)    # table-top box half sizes; its top face is z = 0
TABLE_HEIGHT = 0.75                # floor at z = -TABLE_HEIGHT
FLOOR_RGBA = (0.35, 0.35, 0.38, 1.0)


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """What a scene is made of. Every random choice comes from the ``rng`` given to build_scene.

    n_objects:       number of objects (1..max_objects).
    object_set:      the ``envs.objects.ObjectSet`` names resolve in; None = ``envs.objects.BUILTIN``.
    object_pool:     names to draw objects from (without replacement when the pool is large
                     enough, else with); default the set's train split (``envs.objects.TRAIN_OBJECTS``).
    object_names:    fixed object names (overrides the pool draw); length must be n_objects.
    mit_height:      extrusion height of the MIT Push objects, passed to
                     ``envs.objects.get_object(name, height=...)``; None = library default (0.05 m).
    effector:        one of ``envs.arm.EFFECTORS``.
    image_size:      (H, W) of rendered views (also sizes the offscreen buffer).
    camera_ids:      which of the 27 fixed cameras are this scene's views (indices 0..26).
    extra_cameras:   extra viewpoints (azimuth_deg, elevation_deg, distance_m) looking at LOOK_AT,
                     named xcam0, xcam1, ...; appended after camera_ids in ``Scene.camera_ids``.
    fovy:            vertical field of view of every camera, degrees.
    hue_range, saturation_range, value_range: object colours are drawn uniformly in HSV inside
                     these ranges, and redrawn while closer than ``min_color_distance`` (RGB,
                     Euclidean) to the table, the arm or another object.
    min_separation:  minimum distance between object footprints (oriented rectangles), metres.
    arm_clearance:   minimum distance between a footprint and the arm's pedestal (xy), metres.
                     Also every object centre must be reachable by the tool tip
                     (``envs.arm.tip_reachable`` at tip height ``reach_height``): outside the arm's
                     dead zone.
    reach_height:    tip height (m) at which reachability of object centres is checked.
    max_tries:       placement attempts before build_scene gives up with ValueError.
    max_objects:     upper bound on n_objects.
    """

    n_objects: int = 2
    object_pool: tuple[str, ...] | None = None
    object_names: tuple[str, ...] | None = None
    mit_height: float | None = None
    effector: str = "rod"
    image_size: tuple[int, int] = (128, 128)
    camera_ids: tuple[int, ...] = tuple(range(N_CAMERAS))
    extra_cameras: tuple[tuple[float, float, float], ...] = ()
    fovy: float = 45.0
    hue_range: tuple[float, float] = (0.0, 1.0)
    saturation_range: tuple[float, float] = (0.5, 0.95)
    value_range: tuple[float, float] = (0.45, 0.95)
    min_color_distance: float = 0.25
    min_separation: float = 0.03
    arm_clearance: float = 0.05
    reach_height: float = 0.02
    max_tries: int = 1000
    max_objects: int = 4
    object_set: object = None  # envs.objects.ObjectSet | None


def camera_placement(azimuth_deg: float, elevation_deg: float, distance: float,
                     look_at: Sequence[float] = LOOK_AT) -> np.ndarray:
    """World position of a camera at (azimuth, elevation, distance) from ``look_at``."""
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return np.asarray(look_at, float) + distance * d


def camera_layout() -> list[tuple[float, float, float]]:
    """(azimuth, elevation, distance) of cam00..cam26, index c = 9 * e + a."""
    return [(a, e, CAMERA_DISTANCE) for e in CAMERA_ELEVATIONS for a in CAMERA_AZIMUTHS]


def look_at_quat(pos: np.ndarray, target: np.ndarray = LOOK_AT) -> np.ndarray:
    """Quaternion (wxyz) of a MuJoCo camera at ``pos`` looking at ``target``, up towards +z.

    MuJoCo cameras look along their -z axis with +y up, so the rotation's columns are
    right = forward x z_world (normalised), up = right x forward, backward = -forward.
    """
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise ValueError(f"camera at {pos} looks straight up or down; its up direction is undefined")
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    R = np.stack([right, up, -fwd], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, R.reshape(-1))
    return q


def _rect_corners(center_xy, half_xy, yaw) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s], [s, c]])
    hx, hy = half_xy
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ R.T + np.asarray(center_xy)


def _rect_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance between two convex polygons (corners, CCW); 0 if they overlap."""
    import shapely.geometry as sg
    return float(sg.Polygon(a).distance(sg.Polygon(b)))


def _point_rect_distance(p, corners) -> float:
    import shapely.geometry as sg
    return float(sg.Polygon(corners).distance(sg.Point(p[0], p[1])))


@dataclasses.dataclass
class Scene:
    """A built scene. ``model``/``data`` are live MuJoCo objects; the rest describe them."""

    config: SceneConfig
    spec: mujoco.MjSpec
    model: mujoco.MjModel
    data: mujoco.MjData
    object_names: tuple[str, ...]        # library names, e.g. ('mug', 'bowl')
    object_bodies: tuple[str, ...]       # body names 'obj0', 'obj1', ...
    object_assets: tuple                 # envs.objects.ObjectAsset per object
    object_body_ids: np.ndarray          # i32[O]
    object_qpos_adr: np.ndarray          # i32[O] start of each free joint in qpos (pos 3, quat 4)
    object_rgba: np.ndarray              # f32[O, 4]
    camera_ids: np.ndarray               # i32[V] model camera ids of this scene's views
    camera_names: tuple[str, ...]
    arm: object                          # envs.arm.ArmController

    @property
    def n_objects(self) -> int:
        return len(self.object_names)

    def object_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(pos f64[O, 3], quat f64[O, 4] wxyz) of the objects, from qpos."""
        pos = np.stack([self.data.qpos[a:a + 3] for a in self.object_qpos_adr])
        quat = np.stack([self.data.qpos[a + 3:a + 7] for a in self.object_qpos_adr])
        return pos.copy(), quat.copy()

    def settle(self, seconds: float = 0.5) -> None:
        """Step physics for ``seconds`` with the arm holding its current target."""
        if seconds < 0:
            raise ValueError(f"settle: seconds must be >= 0, got {seconds}")
        n = int(round(seconds / self.model.opt.timestep))
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)

    def save_xml(self, path: str | os.PathLike) -> str:
        """Write MJCF that ``python -m mujoco.viewer --mjcf PATH`` opens.

        Mesh data live in the spec as in-memory assets/vertices; ``spec.to_xml()`` writes inline
        vertex data (``vertex=`` / ``face=``) so the file is self-contained. The current object poses
        are written as the bodies' initial poses, and the whole current state (arm included) as the
        keyframe ``saved`` (load it in the viewer, or ``mj_resetDataKeyframe(m, d, 0)``). Returns the path.
        """
        path = os.fspath(path)
        spec = self.spec.copy()
        pos, quat = self.object_poses()
        for i, name in enumerate(self.object_bodies):
            b = spec.body(name)
            b.pos = pos[i]
            b.quat = quat[i]
        spec.add_key(name="saved", time=float(self.data.time), qpos=self.data.qpos.tolist(),
                     qvel=self.data.qvel.tolist(), ctrl=self.data.ctrl.tolist())
        write_text_atomic(path, spec.to_xml())
        return path


def _validate(cfg: SceneConfig) -> tuple[str, ...]:
    if not isinstance(cfg.max_objects, int) or cfg.max_objects < 1:
        raise ValueError(f"max_objects must be a positive int, got {cfg.max_objects!r}")
    if not isinstance(cfg.n_objects, (int, np.integer)) or not 1 <= cfg.n_objects <= cfg.max_objects:
        raise ValueError(f"n_objects must be an int in [1, {cfg.max_objects}], got {cfg.n_objects!r}")
    if cfg.effector not in _arm.EFFECTORS:
        raise ValueError(f"unknown effector {cfg.effector!r}; choose one of {_arm.EFFECTORS}")
    try:
        h, w = cfg.image_size
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be (H, W), got {cfg.image_size!r}") from None
    if not (isinstance(h, (int, np.integer)) and isinstance(w, (int, np.integer)) and h > 0 and w > 0):
        raise ValueError(f"image_size must be two positive ints (H, W), got {cfg.image_size!r}")
    for c in cfg.camera_ids:
        if not isinstance(c, (int, np.integer)) or not 0 <= c < N_CAMERAS:
            raise ValueError(f"camera index {c!r} out of range [0, {N_CAMERAS})")
    for k, cam in enumerate(cfg.extra_cameras):
        if len(cam) != 3:
            raise ValueError(f"extra_cameras[{k}] must be (azimuth_deg, elevation_deg, distance_m), got {cam!r}")
        az, el, dist = cam
        if not dist > 0:
            raise ValueError(f"extra_cameras[{k}] distance must be > 0, got {dist!r}")
        if not -90.0 < el < 90.0:
            raise ValueError(f"extra_cameras[{k}] elevation must be in (-90, 90) degrees, got {el!r}")
    if not 0 < cfg.fovy < 180:
        raise ValueError(f"fovy must be in (0, 180) degrees, got {cfg.fovy!r}")
    if cfg.min_separation < 0:
        raise ValueError(f"min_separation must be >= 0, got {cfg.min_separation!r}")
    for nm, (lo, hi), bound in (("hue_range", cfg.hue_range, 1.0), ("saturation_range", cfg.saturation_range, 1.0),
                                ("value_range", cfg.value_range, 1.0)):
        if not 0.0 <= lo <= hi <= bound:
            raise ValueError(f"{nm} must satisfy 0 <= lo <= hi <= 1, got {(lo, hi)!r}")
    oset = _object_set(cfg)
    known = set(oset.names)
    if cfg.object_names is not None:
        names = tuple(cfg.object_names)
        if len(names) != cfg.n_objects:
            raise ValueError(f"object_names has {len(names)} names but n_objects = {cfg.n_objects}: {names!r}")
        for n in names:
            if n not in known:
                raise ValueError(f"unknown object name {n!r}; known: {sorted(known)}")
    pool = tuple(cfg.object_pool) if cfg.object_pool is not None else tuple(oset.train)
    if not pool:
        raise ValueError("object_pool is empty")
    for n in pool:
        if n not in known:
            raise ValueError(f"unknown object name {n!r} in object_pool; known: {sorted(known)}")
    return pool


def _object_set(cfg: SceneConfig):
    oset = _objects.BUILTIN if cfg.object_set is None else cfg.object_set
    if not isinstance(oset, _objects.ObjectSet):
        raise ValueError(f"object_set must be an envs.objects.ObjectSet or None, got {type(oset).__name__}")
    return oset


def _sample_colors(rng: np.random.Generator, cfg: SceneConfig, n: int,
                   avoid: list[np.ndarray]) -> np.ndarray:
    out: list[np.ndarray] = []
    for i in range(n):
        for _ in range(cfg.max_tries):
            h = rng.uniform(*cfg.hue_range)
            s = rng.uniform(*cfg.saturation_range)
            v = rng.uniform(*cfg.value_range)
            rgb = np.array(colorsys.hsv_to_rgb(h, s, v))
            if all(np.linalg.norm(rgb - a[:3]) >= cfg.min_color_distance for a in avoid + out):
                out.append(rgb)
                break
        else:
            raise ValueError(
                f"could not draw a colour for object {i} at least min_color_distance="
                f"{cfg.min_color_distance} from the table, arm and other objects in {cfg.max_tries} tries "
                f"(hue_range={cfg.hue_range}, saturation_range={cfg.saturation_range}, value_range={cfg.value_range})")
    return np.array([np.append(c, 1.0) for c in out], dtype=np.float32)


def _place_objects(rng: np.random.Generator, cfg: SceneConfig, assets, keepout: list[tuple[np.ndarray, float]]):
    """Random (x, y, yaw) per object; raise ValueError after cfg.max_tries failures."""
    placed: list[np.ndarray] = []
    poses = []
    for i, a in enumerate(assets):
        half = np.asarray(a.half_extents, float)
        ok = False
        for _ in range(cfg.max_tries):
            yaw = rng.uniform(-np.pi, np.pi)
            c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
            ex, ey = c * half[0] + s * half[1], s * half[0] + c * half[1]   # rotated AABB half sizes
            if ex >= WORKSPACE or ey >= WORKSPACE:
                break
            x = rng.uniform(-WORKSPACE + ex, WORKSPACE - ex)
            y = rng.uniform(-WORKSPACE + ey, WORKSPACE - ey)
            corners = _rect_corners((x, y), half[:2], yaw)
            if any(_point_rect_distance(p, corners) < r for p, r in keepout):
                continue
            if not bool(_arm.tip_reachable(np.array([x, y, cfg.reach_height]))):
                continue
            if any(_rect_gap(corners, o) < cfg.min_separation for o in placed):
                continue
            placed.append(corners)
            poses.append((x, y, yaw))
            ok = True
            break
        if not ok:
            raise ValueError(
                f"could not place object {i} ({a.name!r}, half extents {tuple(np.round(half, 3))}) in the "
                f"{2 * WORKSPACE:.1f} m workspace with min_separation={cfg.min_separation} and "
                f"arm_clearance={cfg.arm_clearance} after {cfg.max_tries} tries")
    return poses


def build_scene(cfg: SceneConfig, rng: np.random.Generator) -> Scene:
    """Build and compile a scene; a pure function of ``cfg`` and the state of ``rng``."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    pool = _validate(cfg)
    H, W = cfg.image_size

    # ---- object choice -------------------------------------------------------------------------
    if cfg.object_names is not None:
        names = tuple(cfg.object_names)
    else:
        replace = len(pool) < cfg.n_objects
        idx = rng.choice(len(pool), size=cfg.n_objects, replace=replace)
        names = tuple(pool[int(i)] for i in idx)
    oset = _object_set(cfg)
    assets = tuple(oset.get(n, height=cfg.mit_height) for n in names)

    # ---- spec ----------------------------------------------------------------------------------
    spec = mujoco.MjSpec()
    spec.modelname = "gphys_push_scene"
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.visual.quality.offsamples = 0
    spec.visual.quality.shadowsize = 0
    spec.visual.global_.offwidth = max(int(W), 640)
    spec.visual.global_.offheight = max(int(H), 480)
    spec.visual.headlight.active = 0
    spec.visual.headlight.ambient = [0.0, 0.0, 0.0]
    spec.visual.headlight.diffuse = [0.0, 0.0, 0.0]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    spec.stat.center = LOOK_AT
    spec.stat.extent = 1.5    # fixes znear = 0.01 * 1.5 m and zfar = 50 * 1.5 m, whatever the objects

    spec.add_material(name="table_mat", rgba=list(TABLE_RGBA), specular=0.1, shininess=0.1)
    spec.add_material(name="floor_mat", rgba=list(FLOOR_RGBA), specular=0.0)
    wb = spec.worldbody
    wb.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
                pos=[0.0, 0.0, -TABLE_HALF[2]], material="table_mat", rgba=list(TABLE_RGBA))
    wb.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5.0, 5.0, 0.1],
                pos=[0.0, 0.0, -TABLE_HEIGHT], material="floor_mat", rgba=list(FLOOR_RGBA))
    # World-fixed lights (no headlight): one key light from above the far side, one fill.
    wb.add_light(name="key", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[0.5, 0.3, 2.0],
                 dir=[-0.25, -0.15, -1.0], diffuse=[0.6, 0.6, 0.6], specular=[0.2, 0.2, 0.2],
                 ambient=[0.35, 0.35, 0.35], castshadow=False)
    wb.add_light(name="fill", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[-0.5, -0.5, 2.0],
                 dir=[0.3, 0.4, -1.0], diffuse=[0.3, 0.3, 0.3], specular=[0.0, 0.0, 0.0],
                 ambient=[0.0, 0.0, 0.0], castshadow=False)

    # ---- cameras -------------------------------------------------------------------------------
    for c, (az, el, dist) in enumerate(camera_layout()):
        p = camera_placement(az, el, dist)
        wb.add_camera(name=f"cam{c:02d}", pos=p, quat=look_at_quat(p), fovy=float(cfg.fovy))
    for k, (az, el, dist) in enumerate(cfg.extra_cameras):
        p = camera_placement(float(az), float(el), float(dist))
        wb.add_camera(name=f"xcam{k}", pos=p, quat=look_at_quat(p), fovy=float(cfg.fovy))

    # ---- arm -----------------------------------------------------------------------------------
    arm_spec = _arm.build_arm(cfg.effector)
    frame = wb.add_frame(pos=list(np.asarray(_arm.ARM_BASE_POS, float)))
    frame.attach_body(arm_spec.body("base"), ARM_PREFIX, "")
    for light in spec.lights:
        light.castshadow = False

    # ---- placement + colours -------------------------------------------------------------------
    base_xy = np.asarray(_arm.ARM_BASE_POS, float)[:2]
    keepout = [(base_xy, float(getattr(_arm, "PEDESTAL_RADIUS", 0.1)) + cfg.arm_clearance)]
    poses = _place_objects(rng, cfg, assets, keepout)
    avoid = [np.asarray(TABLE_RGBA, float), np.asarray(FLOOR_RGBA, float)] + _arm_colors(arm_spec)
    rgba = _sample_colors(rng, cfg, len(assets), avoid)

    bodies = []
    for i, (a, (x, y, yaw)) in enumerate(zip(assets, poses)):
        name = f"{OBJECT_PREFIX}{i}"
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        pos = np.array([x, y, float(a.half_extents[2]) + 1e-3])
        _objects.add_object(spec, a, name, pos, quat, rgba[i])
        bodies.append(name)

    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    arm = _arm.ArmController(model, prefix=ARM_PREFIX)
    arm.teleport(model, data, arm.home_tip)
    arm.set_target(model, data, arm.home_tip)
    mujoco.mj_forward(model, data)

    body_ids = np.array([model.body(b).id for b in bodies], np.int32)
    qadr = np.array([model.jnt_qposadr[model.body_jntadr[b]] for b in body_ids], np.int32)
    cam_names = tuple(f"cam{c:02d}" for c in cfg.camera_ids) + tuple(
        f"xcam{k}" for k in range(len(cfg.extra_cameras)))
    cam_ids = np.array([model.camera(n).id for n in cam_names], np.int32)
    return Scene(config=cfg, spec=spec, model=model, data=data, object_names=names,
                 object_bodies=tuple(bodies), object_assets=assets, object_body_ids=body_ids,
                 object_qpos_adr=qadr, object_rgba=rgba, camera_ids=cam_ids, camera_names=cam_names,
                 arm=arm)


def _arm_colors(arm_spec: mujoco.MjSpec) -> list[np.ndarray]:
    cols = []
    for g in arm_spec.geoms:
        cols.append(np.asarray(g.rgba, float))
    for m in arm_spec.materials:
        cols.append(np.asarray(m.rgba, float))
    uniq: list[np.ndarray] = []
    for c in cols:
        if not any(np.allclose(c, u) for u in uniq):
            uniq.append(c)
    return uniq
