"""Multi-view RGB-D + segmentation rendering, camera matrices and ground truth.

Conventions (``docs/ARCHITECTURE.md``):

* ``K`` (3x3): ``fx = fy = (H/2)/tan(fovy/2)``, ``cx = W/2``, ``cy = H/2``; pixel (row i, col j) has
  centre (u, v) = (j + 0.5, i + 0.5); row 0 is the top of the image.
* ``T_wc`` (4x4) maps camera to world; camera axes are MuJoCo's: +x right, +y up, looks along -z.
  A pixel (u, v) at planar depth D is ``X_cam = [(u-cx)/fx*D, -(v-cy)/fy*D, -D]``.
* depth: float32 metric planar depth (along the camera's -z), 0 = no return (background, or
  >= 0.99 * zfar).
* seg: int16, -1 background, 0 table (and the rest of the static world: the floor), 1 arm (all
  links and the effector), 2 + i object i (body ``obj{i}``).

How a view is rendered (one OpenGL context, reused): ``mjv_updateScene`` once per call (the geometry
is the same for all views), then per camera ``mjv_updateCamera``, one normal pass read as RGB, and
one segmentation pass (``mjRND_SEGMENT | mjRND_IDCOLOR``) read as ids + depth in one go. Without
segmentation, depth is read with the RGB pass (one pass per view). Reading
depth with the colour read is right only with ``vis.quality.offsamples == 0`` (DESIGN.md), so the
renderer sets it to 0 on the model it is given when it is not (with a warning) before it creates
its GL resources. Lights should have ``castshadow=False`` (``envs.scene`` does that); shadows are
also switched off in the renderer's scene flags.
"""

from __future__ import annotations

from envs import gl as _gl

_gl.configure_gl()

import atexit  # noqa: E402
import warnings  # noqa: E402
import weakref  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "MultiViewRenderer", "camera_intrinsics", "camera_pose", "segmentation_codes", "ground_truth",
    "depth_from_raw", "FAR_FRACTION",
]

FAR_FRACTION = 0.99   # depth >= FAR_FRACTION * zfar is reported as 0 (no return)

_LIVE: "weakref.WeakSet[MultiViewRenderer]" = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_all() -> None:
    # Renderers never closed would otherwise free their EGL context during interpreter teardown,
    # after mujoco.egl's atexit eglTerminate (MuJoCo's GLContext.__del__ then prints an EGLError).
    # Registered after the first GLContext exists, so that it runs before that eglTerminate.
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:
            pass


def camera_intrinsics(model: mujoco.MjModel, cam_id: int, height: int, width: int) -> np.ndarray:
    """K f32[3, 3] of camera ``cam_id`` rendered at ``height`` x ``width``."""
    _check_cam(model, cam_id)
    _check_size(height, width)
    f = (height / 2.0) / np.tan(np.deg2rad(model.cam_fovy[cam_id]) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]], np.float32)


def camera_pose(data: mujoco.MjData, cam_id: int) -> np.ndarray:
    """T_wc f32[4, 4] (camera -> world) from ``cam_xpos`` / ``cam_xmat`` (columns: right, up, backward).

    Call after ``mj_forward``/``mj_kinematics`` so ``cam_xpos``/``cam_xmat`` are current.
    """
    if not 0 <= int(cam_id) < data.cam_xpos.shape[0]:
        raise ValueError(f"camera id {cam_id} out of range [0, {data.cam_xpos.shape[0]})")
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[cam_id].reshape(3, 3)
    T[:3, 3] = data.cam_xpos[cam_id]
    return T.astype(np.float32)


def _check_cam(model, cam_id):
    if not isinstance(cam_id, (int, np.integer)) or not 0 <= int(cam_id) < model.ncam:
        raise ValueError(f"camera id {cam_id!r} out of range [0, {model.ncam})")


def _check_size(height, width):
    if not (isinstance(height, (int, np.integer)) and isinstance(width, (int, np.integer))
            and height > 0 and width > 0):
        raise ValueError(f"image size must be positive ints, got height={height!r}, width={width!r}")


def segmentation_codes(model: mujoco.MjModel, arm_prefix: str = "iiwa/",
                       object_prefix: str = "obj") -> np.ndarray:
    """i16[ngeom] segmentation code of every geom, from the name of its root body.

    World-attached geoms (table, floor) -> 0; geoms under a root body named ``arm_prefix...`` -> 1;
    under root body ``{object_prefix}{i}`` -> 2 + i; anything else -> -1.
    """
    codes = np.full(model.ngeom, -1, np.int16)
    for g in range(model.ngeom):
        root = int(model.body_rootid[model.geom_bodyid[g]])
        if root == 0:
            codes[g] = 0
            continue
        name = model.body(root).name
        if name.startswith(arm_prefix):
            codes[g] = 1
        elif name.startswith(object_prefix) and name[len(object_prefix):].isdigit():
            codes[g] = 2 + int(name[len(object_prefix):])
    return codes


def depth_from_raw(raw: np.ndarray, znear: float, zfar: float) -> np.ndarray:
    """Planar metric depth from MuJoCo's reversed-Z depth buffer (mjDEPTH_ZEROFAR), float64."""
    raw = raw.astype(np.float64)
    return zfar * znear / (raw * (zfar - znear) + znear)


class MultiViewRenderer:
    """Render many fixed cameras of one model: RGB u8, depth f32, seg i16, K, T_wc.

    ``MultiViewRenderer(model, height, width)``; ``render(data, cam_ids)``; ``close()`` (or use as a
    context manager). One instance owns one OpenGL context; use it from one thread. Geom groups 0-2
    are drawn (MuJoCo's default), sites, frames and labels are not.
    """

    def __init__(self, model: mujoco.MjModel, height: int, width: int, *,
                 seg_codes: np.ndarray | None = None, max_geom: int = 2000):
        _check_size(height, width)
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image {height}x{width} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth} (vis.global offheight/offwidth)")
        if model.vis.quality.offsamples != 0:
            warnings.warn(f"MultiViewRenderer: setting model.vis.quality.offsamples from "
                          f"{model.vis.quality.offsamples} to 0 (one-pass depth reads need it)",
                          RuntimeWarning, stacklevel=2)
            model.vis.quality.offsamples = 0
        self.model = model
        self.height, self.width = int(height), int(width)
        self._gl = None
        self._con = None
        self._gl = mujoco.GLContext(self.width, self.height)
        global _ATEXIT_REGISTERED
        if not _ATEXIT_REGISTERED:
            atexit.register(_close_all)
            _ATEXIT_REGISTERED = True
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scn = mujoco.MjvScene(model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._opt.sitegroup[:] = 0
        self._opt.frame = mujoco.mjtFrame.mjFRAME_NONE
        self._opt.label = mujoco.mjtLabel.mjLABEL_NONE
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False
        self._flags_rgb = self._scn.flags.copy()
        self._flags_seg = self._flags_rgb.copy()
        self._flags_seg[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        self._flags_seg[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        self.seg_codes = (segmentation_codes(model) if seg_codes is None
                          else np.asarray(seg_codes, np.int16))
        if self.seg_codes.shape != (model.ngeom,):
            raise ValueError(f"seg_codes must have shape ({model.ngeom},), got {self.seg_codes.shape}")
        ext = model.stat.extent
        self.znear = float(model.vis.map.znear * ext)
        self.zfar = float(model.vis.map.zfar * ext)
        self._rgb_buf = np.empty((self.height, self.width, 3), np.uint8)
        self._id_buf = np.empty((self.height, self.width, 3), np.uint8)
        self._z_buf = np.empty((self.height, self.width), np.float32)
        _LIVE.add(self)

    # -- lifecycle ------------------------------------------------------------------------------
    def close(self) -> None:
        if self._con is not None:
            if self._gl is not None:
                self._gl.make_current()
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # -- rendering ------------------------------------------------------------------------------
    def _segid_lookup(self) -> np.ndarray:
        """i16[ngeom_scene + 1]: (segmentation id + 1) of the current scene geoms -> code."""
        n = self._scn.ngeom
        lut = np.full(n + 1, -1, np.int16)
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for k in range(n):
            g = self._scn.geoms[k]
            if g.segid >= 0 and g.objtype == geom_type and 0 <= g.objid < self.model.ngeom:
                lut[g.segid + 1] = self.seg_codes[g.objid]
        return lut

    def _depth(self, raw: np.ndarray) -> np.ndarray:
        d = depth_from_raw(raw[::-1], self.znear, self.zfar)
        d[d >= FAR_FRACTION * self.zfar] = 0.0
        return d.astype(np.float32)

    def render(self, data: mujoco.MjData, cam_ids, *, rgb: bool = True, depth: bool = True,
               seg: bool = True, geom_ids: bool = False) -> dict:
        """Render cameras ``cam_ids`` (model ids) of ``data``'s current state.

        Returns dict(rgb u8[V,H,W,3], depth f32[V,H,W], seg i16[V,H,W], K f32[V,3,3],
        T_wc f32[V,4,4]); with ``geom_ids=True`` also ``geom`` i32[V,H,W] (model geom id, -1 none).
        ``data`` must be forward-computed (``mj_forward``) for ``cam_xpos``/``xpos`` to be current.
        Passes per view: rgb+depth only -> one (depth read with the colour, exact as offsamples == 0);
        with seg or geom_ids -> two (colour; ids + depth); keys turned off are absent.
        """
        if self._con is None:
            raise RuntimeError("MultiViewRenderer.render called after close()")
        cam_ids = np.atleast_1d(np.asarray(cam_ids))
        if cam_ids.ndim != 1 or cam_ids.size == 0 or not np.issubdtype(cam_ids.dtype, np.integer):
            raise ValueError(f"cam_ids must be a non-empty 1-D sequence of ints, got {cam_ids!r}")
        for c in cam_ids:
            _check_cam(self.model, int(c))
        V, H, W = len(cam_ids), self.height, self.width
        want_id = seg or geom_ids or (depth and not rgb)
        depth_in_rgb = depth and rgb and not want_id   # one pass: offsamples == 0 makes this exact
        out = {}
        if rgb:
            out["rgb"] = np.empty((V, H, W, 3), np.uint8)
        if depth:
            out["depth"] = np.empty((V, H, W), np.float32)
        if seg:
            out["seg"] = np.empty((V, H, W), np.int16)
        if geom_ids:
            out["geom"] = np.empty((V, H, W), np.int32)
        out["K"] = np.stack([camera_intrinsics(self.model, int(c), H, W) for c in cam_ids])
        out["T_wc"] = np.stack([camera_pose(data, int(c)) for c in cam_ids])

        self._gl.make_current()
        m, scn, cam = self.model, self._scn, self._cam
        cam.fixedcamid = int(cam_ids[0])
        mujoco.mjv_updateScene(m, data, self._opt, None, cam, mujoco.mjtCatBit.mjCAT_ALL.value, scn)
        if want_id:
            lut = self._segid_lookup()
            if geom_ids:
                glut = np.full(scn.ngeom + 1, -1, np.int32)
                for k in range(scn.ngeom):
                    g = scn.geoms[k]
                    if g.segid >= 0 and g.objtype == int(mujoco.mjtObj.mjOBJ_GEOM):
                        glut[g.segid + 1] = g.objid
        for v, c in enumerate(cam_ids):
            if v > 0:
                cam.fixedcamid = int(c)
                mujoco.mjv_updateCamera(m, data, cam, scn)
            if rgb:
                np.copyto(scn.flags, self._flags_rgb)
                mujoco.mjr_render(self._rect, scn, self._con)
                mujoco.mjr_readPixels(self._rgb_buf, self._z_buf if depth_in_rgb else None, self._rect, self._con)
                out["rgb"][v] = self._rgb_buf[::-1]
                if depth_in_rgb:
                    out["depth"][v] = self._depth(self._z_buf)
            if want_id:
                np.copyto(scn.flags, self._flags_seg)
                mujoco.mjr_render(self._rect, scn, self._con)
                mujoco.mjr_readPixels(self._id_buf, self._z_buf if depth else None, self._rect, self._con)
                ids = self._id_buf[::-1].astype(np.int32)
                segid = ids[..., 0] | (ids[..., 1] << 8) | (ids[..., 2] << 16)
                segid = np.where(segid < lut.shape[0], segid, 0)
                if seg:
                    out["seg"][v] = lut[segid]
                if geom_ids:
                    out["geom"][v] = glut[segid]
                if depth:
                    out["depth"][v] = self._depth(self._z_buf)
        np.copyto(scn.flags, self._flags_rgb)
        return out


def ground_truth(scene, grid_lo, voxel_size, grid_shape, *, supersample: int = 2) -> dict:
    """Object ground truth of ``scene``'s current state.

    Returns dict(obj_pos f32[O,3], obj_quat f32[O,4] (wxyz), obj_box f32[O,2,3] (lo, hi) world
    axis-aligned box of the posed visual mesh, obj_occ f32[O,X,Y,Z] occupancy from
    ``envs.objects.occupancy`` on the grid (lo, voxel_size, shape)).
    """
    from envs import objects as _objects

    grid_lo = np.asarray(grid_lo, float)
    shape = tuple(int(s) for s in grid_shape)
    if grid_lo.shape != (3,) or len(shape) != 3 or min(shape) <= 0:
        raise ValueError(f"grid_lo must be (3,) and grid_shape 3 positive ints, got {grid_lo!r}, {grid_shape!r}")
    if not np.all(np.asarray(voxel_size, float) > 0):
        raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
    pos, quat = scene.object_poses()
    boxes, occ = [], []
    for i, a in enumerate(scene.object_assets):
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, quat[i])
        v = np.asarray(a.visual.vertices, float) @ R.reshape(3, 3).T + pos[i]
        boxes.append(np.stack([v.min(0), v.max(0)]))
        occ.append(_objects.occupancy(a, pos[i], quat[i], grid_lo, voxel_size, shape, supersample=supersample))
    return dict(obj_pos=pos.astype(np.float32), obj_quat=quat.astype(np.float32),
                obj_box=np.asarray(boxes, np.float32).reshape(-1, 2, 3),
                obj_occ=np.asarray(occ, np.float32).reshape((-1,) + shape))
