"""Push datasets on disk (written by ``envs.generate``) and the batch loader.

Layout
------
::

    DIR/manifest.json                  config (JSON), seed, code version, counts, grid, cameras,
                                       image size, splits -> shards -> per-file sha256
    DIR/<split>/shard_XXXXX/           split in ('train', 'test'); shard of <= shard_size trajectories
        meta.json                      format, trajectory indices, per-file sha256/shape/dtype/bytes, stats
        <key>.npy                      one array per key, stacked over the shard's N trajectories

Per trajectory (leading axis N within a shard; T = n_steps, C = cameras, O = objects,
P = tip path points, (X, Y, Z) = grid shape):

=================  =========================  ===============================================
key                dtype[shape]               meaning
=================  =========================  ===============================================
rgb                u8[N, T+1, C, H, W, 3]     views at t = 0..T (arm at home)
depth              u16[N, T+1, C, H, W]       planar depth, millimetres, 0 = no return
seg                i8[N, T+1, C, H, W]        optional (config store_seg): -1 bg, 0 table, 1 arm, 2+i obj i
K                  f32[N, C, 3, 3]            intrinsics (docs/ARCHITECTURE.md)
T_wc               f32[N, C, 4, 4]            camera-to-world
obj_pos            f32[N, T+1, O, 3]          object positions (object frame origin, world)
obj_quat           f32[N, T+1, O, 4]          (w, x, y, z)
obj_box            f32[N, T+1, O, 2, 3]       world AABB (lo, hi) of the posed visual mesh
obj_occ            u8[N, T+1, O, X, Y, Z]     occupancy fraction x 255 on the config's grid
obj_valid          bool[N, O]                 object slot is used
obj_id             i16[N, O]                  index into manifest['objects']['names']
action             f32[N, T, 4]               (x0, y0, x1, y1), envs/push.py
tip_path           f32[N, T, P, 3]            effector tip positions along the push (uniform in time)
dp                 f32[N, T, O, 3]            p_{t+1} - p_t
dq                 f32[N, T, O, 4]            q_{t+1} * conj(q_t), w >= 0
contact            bool[N, T]                 effector touched the target during push t
touched_other      bool[N, T]                 the target touched another object during push t
target             i16[N, T]                  index of the object push t was aimed at
interact           bool[N]                    trajectory aimed its pushes at an interaction
effector           i16[N]                     index into envs.arm.EFFECTORS
traj_index         i64[N]                     global trajectory index i
attempt            i32[N]                     attempt that was kept (seed = (seed, i, attempt))
=================  =========================  ===============================================

Loader
------
``Dataset(path, split='train', expect=None, verify='lazy')``: checks the manifest against the shards
on open (every listed shard present, ``meta.json`` checksums equal to the manifest's, every ``.npy``
header and file size consistent: a truncated file is caught here), memory-maps the arrays, and
verifies each file's sha256 the first time a shard is read (``verify='lazy'``: the first pass over a large
set runs at the pace of the check), all up front in parallel threads (``'eager'``) or never
(``'none'``). ``expect={'image_size': (128, 128), 'n_objects': 2, ...}``
names config keys (dotted for groups, or 'grid_shape' etc.) that must match the manifest's config.
All problems raise :class:`DatasetError` naming the file.

``examples`` are (trajectory, step) pairs: the input is time t, the target the motion of push t.
``batches(...)`` yields dicts in docs/ARCHITECTURE.md's batch layout (see :meth:`Dataset.batches`).
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import os
import threading
from typing import Iterator

import numpy as np

__all__ = ["Dataset", "DatasetError", "FORMAT", "BATCH_KEYS", "VIEW_KEYS", "UNROLL_KEYS"]

FORMAT = "gphys-push-v1"        # the manifest's and every shard's meta.json 'format' (written by envs.generate)

# The keys of a batch (`Dataset.make_batch`): always; with `with_view`; with `unroll` > 1
BATCH_KEYS = ("rgb", "depth", "K", "T_wc", "obj_pos", "obj_quat", "obj_valid", "obj_box", "obj_occ", "action", "dp",
              "dq", "obj_id", "step", "traj", "tip_path", "views", "contact", "effector", "next_obj_pos",
              "next_obj_quat", "target")
VIEW_KEYS = ("view_rgb", "view_depth", "view_K", "view_T_wc", "view_index")
UNROLL_KEYS = ("unroll_action", "unroll_dp", "unroll_dq", "unroll_pos", "unroll_quat", "unroll_valid")


class DatasetError(ValueError):
    """A dataset on disk is missing, corrupt, inconsistent or not the one expected."""


def file_sha256(path: str) -> str:
    """The sha256 hex digest of a file's bytes, read in chunks (shards, imported meshes)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for b in iter(lambda: f.read(1 << 22), b""):
            h.update(b)
    return h.hexdigest()


def _npy_header(path: str):
    """(shape, dtype, data offset) from a .npy header."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        return tuple(shape), np.dtype(dtype), f.tell(), fortran


def _get(cfg: dict, key: str):
    node = cfg
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            raise KeyError(key)
        node = node[p]
    return node


def _norm(v):
    if isinstance(v, (list, tuple)):
        return [_norm(x) for x in v]
    if isinstance(v, np.ndarray):
        return _norm(v.tolist())
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating, float)):
        return float(v)
    return v


class _Shard:
    def __init__(self, root: str, info: dict):
        self.dir = os.path.join(root, info["name"])
        self.name = info["name"]
        self.info = info
        self.indices = list(info["indices"])
        self.n = len(self.indices)
        self.arrays: dict[str, np.ndarray] = {}
        self.verified = False
        self.lock = threading.Lock()


class Dataset:
    """A generated push dataset split, memory-mapped. See the module docstring."""

    def __init__(self, path: str, split: str = "train", expect: dict | None = None, verify: str = "lazy"):
        if verify not in ("lazy", "eager", "none"):
            raise ValueError(f"verify must be 'lazy', 'eager' or 'none', got {verify!r}")
        self.path = os.fspath(path)
        self.split = split
        self.verify = verify
        mpath = os.path.join(self.path, "manifest.json")
        if not os.path.isfile(mpath):
            raise DatasetError(f"{mpath}: no manifest (not a dataset directory, or generation never started)")
        try:
            with open(mpath) as f:
                self.manifest = m = json.load(f)
        except ValueError as e:
            raise DatasetError(f"{mpath}: not valid JSON ({e})") from None
        if m.get("format") != FORMAT:
            raise DatasetError(f"{mpath}: format {m.get('format')!r}, expected {FORMAT!r}")
        if not m.get("complete"):
            raise DatasetError(f"{mpath}: dataset is incomplete (generation interrupted?); rerun envs.generate "
                               f"with the same --config and --out to finish it")
        self.config = m["config"]
        if expect:
            for k, want in expect.items():
                try:
                    have = _get(self.config, k)
                except KeyError:
                    try:
                        have = _get(m, k)
                    except KeyError:
                        raise DatasetError(f"{mpath}: expect key {k!r} is not in the dataset's config") from None
                if _norm(have) != _norm(want):
                    raise DatasetError(f"{mpath}: dataset has {k} = {have!r}, expected {want!r}")
        if split not in m["splits"]:
            raise DatasetError(f"{mpath}: no split {split!r}; has {sorted(m['splits'])}")
        sp = m["splits"][split]
        if len(sp["shards"]) != sp["n_shards"]:
            raise DatasetError(f"{mpath}: split {split!r} lists {len(sp['shards'])} of {sp['n_shards']} shards")
        root = os.path.join(self.path, split)
        self.shards = [_Shard(root, info) for info in sp["shards"]]
        if sum(s.n for s in self.shards) != sp["n_trajectories"]:
            raise DatasetError(f"{mpath}: split {split!r} shards hold {sum(s.n for s in self.shards)} "
                               f"trajectories, manifest says {sp['n_trajectories']}")
        for s in self.shards:
            self._check_shard(s)
        if verify == "eager":   # hashlib releases the GIL on large reads: the shards are checked in parallel
            with cf.ThreadPoolExecutor(min(8, len(self.shards) or 1)) as pool:
                list(pool.map(self._verify, self.shards))
        self.n_trajectories = sum(s.n for s in self.shards)
        self.n_steps = int(m["n_steps"])
        self.cameras = list(m["cameras"])
        self.image_size = tuple(m["image_size"])
        self._traj = [(si, j) for si, s in enumerate(self.shards) for j in range(s.n)]
        self.examples = np.array([(i, t) for i in range(self.n_trajectories) for t in range(self.n_steps)],
                                 np.int64).reshape(-1, 2)
        if self.n_trajectories:
            a = self.shards[0].arrays
            self.n_cameras = a["rgb"].shape[2]
            self.n_objects = a["obj_pos"].shape[2]

    # -- validation ------------------------------------------------------------------------------
    def _check_shard(self, s: _Shard) -> None:
        meta_p = os.path.join(s.dir, "meta.json")
        if not os.path.isfile(meta_p):
            raise DatasetError(f"{meta_p}: missing (shard listed in the manifest is not on disk)")
        try:
            with open(meta_p) as f:
                meta = json.load(f)
        except ValueError as e:
            raise DatasetError(f"{meta_p}: not valid JSON ({e})") from None
        if meta.get("indices") != s.indices:
            raise DatasetError(f"{meta_p}: trajectory indices {meta.get('indices')} differ from the manifest's "
                               f"{s.indices}")
        files = meta.get("files", {})
        if set(files) != set(s.info["files"]):
            raise DatasetError(f"{meta_p}: files {sorted(files)} differ from the manifest's {sorted(s.info['files'])}")
        for fname, fi in files.items():
            fp = os.path.join(s.dir, fname)
            if fi["sha256"] != s.info["files"][fname]:
                raise DatasetError(f"{fp}: checksum in meta.json differs from manifest.json")
            if not os.path.isfile(fp):
                raise DatasetError(f"{fp}: missing")
            try:
                shape, dtype, off, fortran = _npy_header(fp)
            except Exception as e:  # noqa: BLE001
                raise DatasetError(f"{fp}: unreadable .npy header ({e})") from None
            if list(shape) != list(fi["shape"]) or dtype.str != fi["dtype"] or fortran:
                raise DatasetError(f"{fp}: header says {dtype.str}{list(shape)}, meta.json {fi['dtype']}{fi['shape']}")
            size = os.path.getsize(fp)
            need = off + int(np.prod(shape)) * dtype.itemsize
            if size != need or size != fi["bytes"]:
                raise DatasetError(f"{fp}: {size} bytes, expected {need} (truncated or corrupted)")
            if shape[:1] != (s.n,):
                raise DatasetError(f"{fp}: leading axis {shape[:1]} != {s.n} trajectories")
            # a plain ndarray over the mapping: indexing an np.memmap runs Python code per index (its __getitem__
            # and __array_finalize__), which holds the GIL the loader threads and the training loop share
            s.arrays[fname[:-4]] = np.load(fp, mmap_mode="r").view(np.ndarray)

    def _verify(self, s: _Shard) -> None:
        if s.verified:
            return
        with s.lock:
            if s.verified:
                return
            for fname, want in s.info["files"].items():
                fp = os.path.join(s.dir, fname)
                if file_sha256(fp) != want:
                    raise DatasetError(f"{fp}: sha256 mismatch (corrupted file)")
            s.verified = True

    def _arrays(self, traj: int) -> tuple[dict, int]:
        si, j = self._traj[traj]
        s = self.shards[si]
        if self.verify == "lazy":
            self._verify(s)
        return s.arrays, j

    def trajectory(self, traj: int) -> dict:
        """All arrays of trajectory ``traj`` (0-based within this split), as memory-mapped views."""
        a, j = self._arrays(traj)
        return {k: v[j] for k, v in a.items()}

    def __len__(self) -> int:
        return len(self.examples)

    # -- batches ---------------------------------------------------------------------------------
    def batches_per_epoch(self, batch_size: int, drop_last: bool = True) -> int:
        n = len(self.examples)
        return n // batch_size if drop_last else -(-n // batch_size)

    def _plan(self, epoch: int, rng_seed: int, shuffle: bool) -> np.ndarray:
        n = len(self.examples)
        if not shuffle:
            return np.arange(n)
        return np.random.default_rng([int(rng_seed), 0, int(epoch)]).permutation(n)

    def make_batch(self, ex_ids, num_views: int, rng: np.random.Generator, with_view: bool = True,
                   unroll: int = 1) -> dict:
        """The batch of examples ``ex_ids`` (rows of ``examples``); views drawn from ``rng``.

        ``unroll`` U > 1 adds the next U - 1 pushes of each example's trajectory (for training on
        teacher-forced unrolls, `gphys_jax.unroll.teacher_forced`), K = U - 1::

            unroll_action f32[B,K,4]  unroll_dp f32[B,K,O,3]  unroll_dq f32[B,K,O,4]
            unroll_pos f32[B,K,O,3]  unroll_quat f32[B,K,O,4]   (poses before push t+k)
            unroll_valid bool[B,K]                              (t + k < T)

        Steps past the trajectory's end are padding: zero action and motion, identity rotation,
        the last poses, ``unroll_valid`` False.
        """
        if not 1 <= int(unroll) <= self.n_steps:
            raise ValueError(f"unroll must be in [1, {self.n_steps}] (the trajectories' push steps), got {unroll}")
        C = self.n_cameras
        need = num_views + (1 if with_view else 0)
        if need > C:
            raise ValueError(f"num_views={num_views}{' + 1 held-out view' if with_view else ''} > {C} cameras")
        U = int(unroll)
        cols = {k: [] for k in BATCH_KEYS + (VIEW_KEYS if with_view else ()) + (UNROLL_KEYS if U > 1 else ())}
        T = self.n_steps
        for e in ex_ids:
            traj, t = (int(x) for x in self.examples[int(e)])
            a, j = self._arrays(traj)
            cams = rng.choice(C, size=need, replace=False)
            v = np.sort(cams[:num_views])
            cols["rgb"].append(a["rgb"][j, t, v])
            cols["depth"].append(a["depth"][j, t, v])
            cols["K"].append(a["K"][j, v])
            cols["T_wc"].append(a["T_wc"][j, v])
            cols["views"].append(v)
            for k in ("obj_pos", "obj_quat", "obj_box", "obj_occ"):
                cols[k].append(a[k][j, t])
            cols["next_obj_pos"].append(a["obj_pos"][j, t + 1])
            cols["next_obj_quat"].append(a["obj_quat"][j, t + 1])
            cols["obj_valid"].append(a["obj_valid"][j])
            cols["obj_id"].append(a["obj_id"][j])
            for k in ("action", "dp", "dq", "tip_path", "contact"):
                cols[k].append(a[k][j, t])
            cols["target"].append(np.int16(a["target"][j, t] if "target" in a else -1))
            cols["effector"].append(a["effector"][j])
            cols["step"].append(t)
            cols["traj"].append(traj)
            if with_view:
                h = int(cams[num_views])
                cols["view_rgb"].append(a["rgb"][j, t, h])
                cols["view_depth"].append(a["depth"][j, t, h])
                cols["view_K"].append(a["K"][j, h])
                cols["view_T_wc"].append(a["T_wc"][j, h])
                cols["view_index"].append(h)
            if U > 1:
                ks = np.arange(t + 1, t + U)
                ok = ks < T
                kc = np.minimum(ks, T - 1)                 # padding rows read the last push, then are blanked
                dq = a["dq"][j, kc].copy()
                dq[~ok] = (1.0, 0.0, 0.0, 0.0)
                cols["unroll_action"].append(np.where(ok[:, None], a["action"][j, kc], 0.0).astype(np.float32))
                cols["unroll_dp"].append(np.where(ok[:, None, None], a["dp"][j, kc], 0.0).astype(np.float32))
                cols["unroll_dq"].append(dq)
                ps = np.minimum(ks, T)                      # poses before push t+k (time t+k <= T)
                cols["unroll_pos"].append(a["obj_pos"][j, ps])
                cols["unroll_quat"].append(a["obj_quat"][j, ps])
                cols["unroll_valid"].append(ok)
        out = {k: np.stack(v) if k not in ("step", "traj", "view_index") else np.asarray(v, np.int32)
               for k, v in cols.items()}
        out["depth"] = out["depth"].astype(np.float32) * np.float32(0.001)
        if with_view:
            out["view_depth"] = out["view_depth"].astype(np.float32) * np.float32(0.001)
        out["views"] = out["views"].astype(np.int32)
        return out

    def batches(self, batch_size: int, num_views: int, rng_seed: int = 0, shuffle: bool = True,
                epochs: int | None = None, with_view: bool = True, drop_last: bool = True,
                workers: int = 0, start_step: int = 0, prefetch: int | None = None,
                unroll: int = 1) -> Iterator[dict]:
        """Yield batches (numpy dicts) of docs/ARCHITECTURE.md's layout::

            rgb u8[B,V,H,W,3]  depth f32[B,V,H,W] (metres, 0 = no return)  K f32[B,V,3,3]  T_wc f32[B,V,4,4]
            obj_pos f32[B,O,3]  obj_quat f32[B,O,4]  obj_valid bool[B,O]  obj_box f32[B,O,2,3]
            obj_occ u8[B,O,X,Y,Z]  action f32[B,4]  dp f32[B,O,3]  dq f32[B,O,4]
            view_rgb u8[B,H,W,3]  view_depth f32[B,H,W]  view_K f32[B,3,3]  view_T_wc f32[B,4,4]
            obj_id i16[B,O]  step i32[B]  traj i32[B]  tip_path f32[B,P,3]  views i32[B,V]
            view_index i32[B]  contact bool[B]  effector i16[B]  next_obj_pos/next_obj_quat (time t+1)
            target i16[B] (the object the push aimed at; -1 where the dataset does not record it)

        The V input views of each example are a random subset (sorted camera indices) of the C
        stored cameras; the held-out view (``with_view``) is one more camera, never among them.
        Order and views are a pure function of (rng_seed, epoch, batch number): epoch e uses the
        permutation ``default_rng([rng_seed, 0, e])`` of ``examples``; batch b of it draws views from
        ``default_rng([rng_seed, 1, e, b])``. ``start_step`` skips that many batches (global count
        over epochs) in O(1), so a resumed training run sees the same data. ``epochs=None`` loops
        forever. ``workers > 0`` builds batches in that many background threads, ``prefetch``
        (default 2 * workers) batches ahead, yielded in the same order as with workers=0.
        ``unroll`` > 1 adds each example's next pushes (``make_batch``).
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        nb = self.batches_per_epoch(batch_size, drop_last)
        if nb == 0:
            raise ValueError(f"batch_size {batch_size} > {len(self.examples)} examples with drop_last=True")

        def keys():
            g = int(start_step)
            while epochs is None or g < epochs * nb:
                e, b = divmod(g, nb)
                yield e, b
                g += 1

        cache: dict = {}

        def build(e, b):
            if e not in cache:
                cache.clear()
                cache[e] = self._plan(e, rng_seed, shuffle)
            ids = cache[e][b * batch_size:(b + 1) * batch_size]
            return self.make_batch(ids, num_views, np.random.default_rng([int(rng_seed), 1, e, b]), with_view,
                                   unroll)

        if workers <= 0:
            for e, b in keys():
                yield build(e, b)
            return
        depth = prefetch or 2 * workers
        plan_lock = threading.Lock()

        def build_locked(e, b):
            with plan_lock:
                if e not in cache:
                    cache.clear()
                    cache[e] = self._plan(e, rng_seed, shuffle)
                perm = cache[e]
            ids = perm[b * batch_size:(b + 1) * batch_size]
            return self.make_batch(ids, num_views, np.random.default_rng([int(rng_seed), 1, e, b]), with_view,
                                   unroll)

        ex = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="gphys-loader")
        pending: list = []
        it = keys()
        try:
            for k in it:
                pending.append(ex.submit(build_locked, *k))
                if len(pending) >= depth:
                    break
            while pending:
                fut = pending.pop(0)
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(ex.submit(build_locked, *nxt))
                yield fut.result()
        finally:
            for f in pending:
                f.cancel()
            ex.shutdown(wait=False, cancel_futures=True)
