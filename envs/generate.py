"""Generate a push dataset: ``python -m envs.generate --config envs/configs/NAME.py --out DIR``.

Flags: ``--workers N`` (processes, spawn; default 1 = in this process), ``--config.key=value``
overrides (``envs.cli``), ``--quiet`` (no progress bar).

What it does: trajectory ``i`` (0 <= i < n_trajectories) is simulated by
``envs.push.simulate_trajectory(cfg, (seed, i, attempt))`` for attempt = 0, 1, ... until one passes
the physics sanity checks (at most ``max_attempts``, else an error); so trajectory i is a pure
function of (config, seed, i), whatever the number of workers or the order they finish in.
Trajectories ``[0, n_train)`` form the ``train`` split and ``[n_train, n_trajectories)`` the
``test`` split, ``n_test = round(test_fraction * n_trajectories)``. Each split is cut into shards
of ``shard_size`` consecutive trajectories, written as ``DIR/<split>/shard_XXXXX/`` (one ``.npy``
per array + ``meta.json`` with sha256 checksums; layout in ``envs/dataset.py``), first into
``shard_XXXXX.tmp-<pid>/`` and renamed into place when complete. ``DIR/manifest.json`` is rewritten
atomically after every shard and marked ``"complete": true`` at the end.

Objects: ``config.objects`` = '' draws from the 31 built-in objects; a folder path imports its mesh
files first (``envs.mesh_import``: units, rest face, CoACD decomposition cached on disk, per-object
checks), before anything is written, and leaves out, with a logged reason, each object that fails.
``manifest.json`` records the set under ``objects`` (names that ``obj_id`` indexes, what was left out,
a fingerprint of the files); docs/OBJECTS.md.

Machines: a push is chaotic, so one bit of another CPU's BLAS kernel or SIMD loop would change every
trajectory. ``envs.numerics.pin`` (first thing in the CLI, before numpy loads) fixes both for x86-64
CPUs with AVX2; where this process loaded numpy unpinned, trajectories run in a spawned process that
is pinned;
``manifest.json`` records what they ran with (``last_run.numerics``) and a fingerprint of the
trajectories (``trajectories_sha256``: every array but the images; `trajectories_fingerprint`), so two
machines' datasets can be checked for the same physics.

Resume: rerun the same command. Complete shards (present, meta valid, checksums match) are kept,
``*.tmp-*`` leftovers removed, the rest generated; the result is identical to an uninterrupted
run. An out dir made with another config or seed is refused.
"""

from __future__ import annotations

from envs import gl as _gl
from envs import numerics as _numerics

_gl.configure_gl()
if __name__ == "__main__":   # the CLI: before numpy loads, the same trajectories on every x86-64 CPU
    _numerics.pin()

import collections  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import multiprocessing as mp  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import ml_collections  # noqa: E402
import numpy as np  # noqa: E402

from envs import cli  # noqa: E402
from envs.cli import ConfigError, check_range  # noqa: E402
from envs.dataset import FORMAT  # noqa: E402,F401  (the on-disk format this writes)
from envs.fileio import write_json_atomic  # noqa: E402
SPLITS = ("train", "test")


# --------------------------------------------------------------------------------------------
# configs
# --------------------------------------------------------------------------------------------

def base_config() -> ml_collections.ConfigDict:
    """Defaults shared by envs/configs/*.py (paper-scale scene, rod effector)."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    c.n_trajectories = 800
    c.test_fraction = 0.1
    c.shard_size = 16
    c.max_attempts = 50
    c.n_objects = 1
    c.objects = ""                 # '' = the 31 built-in objects; else a folder of mesh files (docs/OBJECTS.md)
    c.object_pool = "train"        # 'train' | 'novel' | 'all' | comma-separated names
    c.effector = "rod"
    c.effectors = ()               # non-empty: each trajectory draws its effector from these
    c.image_size = (128, 128)
    c.camera_ids = tuple(range(27))
    c.extra_cameras = ()           # ((azimuth_deg, elevation_deg, distance_m), ...) -> xcam0..
    c.n_steps = 5
    c.settle_s = 0.5
    c.interact_fraction = 0.5      # 2+ objects: fraction of trajectories aimed at an interaction
    c.store_seg = False
    c.grid_lo = (-0.32, -0.32, -0.02)
    c.voxel_size = 0.01
    c.grid_shape = (64, 64, 16)
    from envs.push import PushConfig
    c.push = cli.dataclass_group(PushConfig)   # every field at its default, written once in the dataclass
    return c


def validate_config(c) -> None:
    from envs import arm as _arm

    check_range("seed", c.seed, 0)
    check_range("n_trajectories", c.n_trajectories, 1)
    check_range("test_fraction", c.test_fraction, 0.0, 1.0)
    check_range("shard_size", c.shard_size, 1, 4096)
    check_range("max_attempts", c.max_attempts, 1)
    check_range("n_objects", c.n_objects, 1, 4)
    check_range("n_steps", c.n_steps, 1, 100)
    check_range("settle_s", c.settle_s, 0.0, 10.0)
    check_range("interact_fraction", c.interact_fraction, 0.0, 1.0)
    check_range("voxel_size", c.voxel_size, 1e-4, 1.0)
    if c.effector not in _arm.EFFECTORS:
        raise ConfigError(f"config.effector = {c.effector!r}: choose one of {_arm.EFFECTORS}")
    for e in c.effectors:
        if e not in _arm.EFFECTORS:
            raise ConfigError(f"config.effectors: unknown effector {e!r}; choose from {_arm.EFFECTORS}")
    if len(c.image_size) != 2:
        raise ConfigError(f"config.image_size must be (H, W), got {c.image_size!r}")
    for s in c.image_size:
        check_range("image_size", s, 8, 1024)
    for cam in c.camera_ids:
        check_range("camera_ids", cam, 0, 26)
    if len(set(c.camera_ids)) != len(c.camera_ids):
        raise ConfigError(f"config.camera_ids has duplicates: {c.camera_ids!r}")
    for cam in c.extra_cameras:
        if len(cam) != 3:
            raise ConfigError(f"config.extra_cameras entries are (azimuth, elevation, distance), got {cam!r}")
    if len(c.camera_ids) + len(c.extra_cameras) < 2:
        raise ConfigError("need at least 2 cameras (camera_ids + extra_cameras): one input, one held out")
    if len(c.grid_lo) != 3 or len(c.grid_shape) != 3:
        raise ConfigError("config.grid_lo and config.grid_shape must have 3 entries")
    for s in c.grid_shape:
        check_range("grid_shape", s, 1, 512)
    oset = load_object_set(c)
    try:
        oset.pool(str(c.object_pool))
    except ValueError as e:
        raise ConfigError(f"config.object_pool: {e}") from None
    p = c.push
    check_range("push.push_height", p.push_height, 0.002, 0.1)
    check_range("push.speed", p.speed, 1e-3, 100.0)
    check_range("push.path_points", p.path_points, 2, 1000)
    if len(p.travel_range) != 2 or not 0 <= p.travel_range[0] <= p.travel_range[1]:
        raise ConfigError(f"config.push.travel_range must be (lo, hi) with 0 <= lo <= hi, got {p.travel_range!r}")
    check_range("push.lateral_fraction", p.lateral_fraction, 0.0, 1.0)


def load_object_set(c, log=None):
    """The config's ``envs.objects.ObjectSet``; a folder that cannot be used raises ConfigError (one line)."""
    from envs import objects as _objects

    try:
        return _objects.object_set(c.get("objects", ""), log=log)
    except ValueError as e:
        raise ConfigError(f"config.objects: {e}") from None


def objects_manifest(oset) -> dict:
    """The manifest's ``objects`` entry: where the set came from, its names (``obj_id`` indexes them),
    what was left out and why, and the set's fingerprint."""
    return {"source": oset.source, "names": list(oset.names), "train": list(oset.train),
            "novel": list(oset.novel), "excluded": {n: r for n, r in oset.excluded},
            "fingerprint": oset.fingerprint}


def grid_hi(c):
    return tuple(float(l + s * c.voxel_size) for l, s in zip(c.grid_lo, c.grid_shape))


def camera_names(c):
    return [f"cam{i:02d}" for i in c.camera_ids] + [f"xcam{k}" for k in range(len(c.extra_cameras))]


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    return x


def config_json(c) -> dict:
    return _jsonable(c.to_dict())


def split_indices(c) -> dict[str, list[int]]:
    n = int(c.n_trajectories)
    n_test = int(round(float(c.test_fraction) * n))
    n_train = n - n_test
    return {"train": list(range(n_train)), "test": list(range(n_train, n))}


def plan_shards(c) -> list[tuple[str, int, list[int]]]:
    """[(split, shard number, trajectory indices)] in generation order."""
    out = []
    for split, idx in split_indices(c).items():
        for k in range(0, len(idx), int(c.shard_size)):
            out.append((split, k // int(c.shard_size), idx[k:k + int(c.shard_size)]))
    return out


def code_version() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        if r.returncode == 0 and r.stdout.strip():
            dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                   capture_output=True, text=True, timeout=10).stdout.strip()
            return r.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        from importlib.metadata import version
        return "gphys-jax " + version("gphys-jax")
    except Exception:  # noqa: BLE001
        return "unknown"


# --------------------------------------------------------------------------------------------
# one trajectory (runs in workers)
# --------------------------------------------------------------------------------------------

def run_trajectory(cfg, index: int, render: bool = True):
    """(index, attempt, arrays, rejects Counter) of trajectory ``index``; raises after max_attempts.

    ``render=False``: physics only (``envs.push.simulate_trajectory``), the same trajectory without images.
    """
    from envs import push as _push

    if isinstance(cfg, dict):
        cfg = ml_collections.ConfigDict(cfg)
    rejects: collections.Counter = collections.Counter()
    for attempt in range(int(cfg.max_attempts)):
        try:
            arr = _push.simulate_trajectory(cfg, (int(cfg.seed), int(index), attempt), render=render)
            return index, attempt, arr, rejects
        except _push.Rejected as e:
            rejects[e.reason] += 1
    raise ConfigError(f"trajectory {index}: all {cfg.max_attempts} attempts rejected ({dict(rejects)}); "
                       f"loosen the push.* sanity thresholds or raise max_attempts")


def _worker(args):
    cfg_dict, index = args
    return run_trajectory(cfg_dict, index)


# --------------------------------------------------------------------------------------------
# shards
# --------------------------------------------------------------------------------------------

def sha256_file(path: str, bufsize: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(bufsize)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def shard_stats(arrs: dict, attempts, rejects: collections.Counter) -> dict:
    return {
        "n": int(arrs["action"].shape[0]),
        "steps": int(arrs["contact"].size),
        "contact_steps": int(arrs["contact"].sum()),
        "touched_other_steps": int(arrs["touched_other"].sum()),
        "interact_trajectories": int(arrs["interact"].sum()),
        "interact_achieved": int((arrs["interact"] & arrs["touched_other"].any(1)).sum()),
        "attempts": int(sum(int(a) + 1 for a in attempts)),
        "rejected": {k: int(v) for k, v in sorted(rejects.items())},
        "views": int(arrs["rgb"].shape[0] * arrs["rgb"].shape[1] * arrs["rgb"].shape[2]),
    }


def write_shard(split_dir: str, number: int, indices, results: list, final_name: str | None = None) -> dict:
    """Write one shard atomically. results: [(index, attempt, arrays, rejects)] in index order."""
    name = final_name or f"shard_{number:05d}"
    final = os.path.join(split_dir, name)
    tmp = f"{final}.tmp-{os.getpid()}"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    keys = list(results[0][2].keys())
    arrs = {k: np.stack([r[2][k] for r in results]) for k in keys}
    arrs["traj_index"] = np.array([r[0] for r in results], np.int64)
    arrs["attempt"] = np.array([r[1] for r in results], np.int32)
    rej = collections.Counter()
    for r in results:
        rej.update(r[3])
    files = {}
    for k, a in sorted(arrs.items()):
        p = os.path.join(tmp, k + ".npy")
        np.save(p, np.ascontiguousarray(a), allow_pickle=False)
        files[k + ".npy"] = {"sha256": sha256_file(p), "shape": list(a.shape), "dtype": a.dtype.str,
                             "bytes": os.path.getsize(p)}
    meta = {"format": FORMAT, "name": name, "indices": [int(i) for i in indices], "files": files,
            "stats": shard_stats(arrs, arrs["attempt"], rej)}
    write_json_atomic(os.path.join(tmp, "meta.json"), meta)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    if os.path.exists(final):
        shutil.rmtree(final)
    os.rename(tmp, final)
    return meta


def read_valid_meta(shard_dir: str, indices, check_files: bool = True) -> dict | None:
    """meta.json of a complete shard holding exactly ``indices``, or None."""
    p = os.path.join(shard_dir, "meta.json")
    try:
        with open(p) as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None
    if meta.get("format") != FORMAT or meta.get("indices") != [int(i) for i in indices]:
        return None
    if check_files:
        for fname, info in meta.get("files", {}).items():
            fp = os.path.join(shard_dir, fname)
            if not os.path.isfile(fp) or os.path.getsize(fp) != info["bytes"] or sha256_file(fp) != info["sha256"]:
                return None
    return meta


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------

def _manifest(cfg, shard_metas: dict, complete: bool, extra: dict | None = None) -> dict:
    splits = {}
    for split, idx in split_indices(cfg).items():
        shards = []
        for (s, num, ind) in plan_shards(cfg):
            if s != split or (s, num) not in shard_metas:
                continue
            meta = shard_metas[(s, num)]
            shards.append({"name": meta["name"], "indices": meta["indices"], "n": len(meta["indices"]),
                           "files": {k: v["sha256"] for k, v in meta["files"].items()}})
        splits[split] = {"n_trajectories": len(idx), "n_shards": sum(1 for p in plan_shards(cfg) if p[0] == split),
                         "shards": shards}
    tot = collections.Counter()
    rej = collections.Counter()
    for meta in shard_metas.values():
        st = meta["stats"]
        for k in ("n", "steps", "contact_steps", "touched_other_steps", "interact_trajectories",
                  "interact_achieved", "attempts", "views"):
            tot[k] += st[k]
        rej.update(st["rejected"])
    H, W = (int(x) for x in cfg.image_size)
    m = {
        "format": FORMAT, "complete": bool(complete), "config": config_json(cfg), "seed": int(cfg.seed),
        "code_version": code_version(),
        "grid": {"lo": [float(x) for x in cfg.grid_lo], "hi": list(grid_hi(cfg)),
                 "shape": [int(x) for x in cfg.grid_shape], "voxel_size": float(cfg.voxel_size)},
        "cameras": camera_names(cfg), "image_size": [H, W], "n_steps": int(cfg.n_steps),
        "n_objects": int(cfg.n_objects), "splits": splits,
        "counts": {"kept": int(tot["n"]), "attempts": int(tot["attempts"]),
                   "rejected": {k: int(v) for k, v in sorted(rej.items())},
                   "rejected_total": int(sum(rej.values())),
                   "steps": int(tot["steps"]), "contact_steps": int(tot["contact_steps"]),
                   "touched_other_steps": int(tot["touched_other_steps"]),
                   "interact_trajectories": int(tot["interact_trajectories"]),
                   "interact_achieved": int(tot["interact_achieved"]), "views": int(tot["views"])},
    }
    if extra:
        m.update(extra)
    return m


def _same_config(a: dict, b: dict) -> bool:
    # a manifest written before config.objects existed holds the built-in set, and one written when the
    # config held only some push fields had the others at their (PushConfig) defaults
    from envs.push import PushConfig
    push = config_json(cli.dataclass_group(PushConfig))
    a, b = ({"objects": "", **x, "push": {**push, **x.get("push", {})}} for x in (a, b))
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def generate(cfg, out: str, workers: int = 1, progress: bool = True, log=print) -> dict:
    """Generate (or resume) the dataset of ``cfg`` into ``out``; returns the final manifest."""
    t0 = time.time()
    # the object set is imported and checked before anything is written: a folder that cannot be
    # used leaves no half-made dataset behind
    oset = load_object_set(cfg, log=log)
    for name, reason in oset.excluded:
        log(f"objects: left out {name}: {reason}")
    objects_entry = objects_manifest(oset)
    mpath = os.path.join(out, "manifest.json")
    if os.path.exists(mpath):
        try:
            with open(mpath) as f:
                old = json.load(f)
        except ValueError:
            old = None
        if old is not None and not _same_config(old.get("config", {}), config_json(cfg)):
            raise ConfigError(f"{out} holds a dataset made with another config (manifest.json); "
                              f"use a new --out or delete it")
        old_fp = (old or {}).get("objects", {}).get("fingerprint", "builtin")
        if old is not None and old_fp != oset.fingerprint:
            raise ConfigError(f"{out} was made from other object files than {oset.source} now holds "
                              f"(fingerprint {old_fp[:12]} != {oset.fingerprint[:12]}); use a new --out")
    os.makedirs(out, exist_ok=True)
    plan = plan_shards(cfg)
    metas: dict = {}
    todo = []
    for split, num, ind in plan:
        sdir = os.path.join(out, split)
        os.makedirs(sdir, exist_ok=True)
        for name in os.listdir(sdir):
            if ".tmp-" in name:
                shutil.rmtree(os.path.join(sdir, name), ignore_errors=True)
        d = os.path.join(sdir, f"shard_{num:05d}")
        meta = read_valid_meta(d, ind) if os.path.isdir(d) else None
        if meta is not None:
            metas[(split, num)] = meta
        else:
            if os.path.exists(d):
                shutil.rmtree(d)
            todo.append((split, num, ind))
    n_skip = len(plan) - len(todo)
    if n_skip:
        log(f"resume: {n_skip} of {len(plan)} shards already complete")
    write_json_atomic(mpath, _manifest(cfg, metas, complete=False, extra={"objects": objects_entry}))

    owner = {}
    for split, num, ind in todo:
        for i in ind:
            owner[i] = (split, num, ind)
    indices = [i for _, _, ind in todo for i in ind]
    buf: dict = collections.defaultdict(dict)
    bar = None
    if progress and indices:
        try:
            from tqdm import tqdm
            bar = tqdm(total=len(indices), desc="trajectories", unit="traj", file=sys.stderr)
        except ImportError:
            bar = None
    cfg_dict = cfg.to_dict()
    pool = None
    numerics = _numerics.active()
    try:
        # trajectories run in spawned processes (which inherit `envs.numerics.pin`'s variables) where
        # there are several workers, or where this process loaded numpy before the pin could apply
        if indices and (workers > 1 or not _numerics.pinned(numerics)):
            ctx = mp.get_context("spawn")
            with _numerics.pinned_env():                     # the workers start here, with the variables
                pool = ctx.Pool(max(int(workers), 1))
            numerics = pool.apply(_numerics.active)
            it = pool.imap_unordered(_worker, [(cfg_dict, i) for i in indices], chunksize=1)
        else:
            it = (run_trajectory(cfg, i) for i in indices)
        for res in it:
            i = res[0]
            split, num, ind = owner[i]
            buf[(split, num)][i] = res
            if bar is not None:
                bar.update(1)
            if len(buf[(split, num)]) == len(ind):
                results = [buf[(split, num)][j] for j in ind]
                del buf[(split, num)]
                metas[(split, num)] = write_shard(os.path.join(out, split), num, ind, results)
                write_json_atomic(mpath, _manifest(cfg, metas, complete=False, extra={"objects": objects_entry}))
    finally:
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.terminate()
            pool.join()
    wall = time.time() - t0
    man = _manifest(cfg, metas, complete=True, extra={"objects": objects_entry,
                                                      "last_run": {"wall_s": wall, "workers": int(workers),
                                                                   "generated_shards": len(todo),
                                                                   "skipped_shards": n_skip,
                                                                   "numerics": numerics}})
    man["trajectories_sha256"] = trajectories_fingerprint(man)
    write_json_atomic(mpath, man)
    return man


IMAGE_FILES = ("rgb.npy", "depth.npy", "seg.npy", "K.npy", "T_wc.npy")   # what the renderer and the cameras make


def trajectories_fingerprint(man: dict) -> str:
    """sha256 (hex) over the checksums, in split, shard and file order, of every array of a manifest's
    shards but the images and the cameras (`IMAGE_FILES`): objects, pushes, poses and motions. Two
    datasets with the same fingerprint hold the same trajectories, whatever they were rendered with
    (image size, OpenGL driver); one from another machine with another fingerprint simulated them
    differently (envs/numerics.py). man: a manifest dict ('splits' with per-shard 'files' checksums)."""
    h = hashlib.sha256()
    for split in sorted(man["splits"]):
        for shard in man["splits"][split]["shards"]:
            for name in sorted(shard["files"]):
                if name not in IMAGE_FILES:
                    h.update(f"{split}/{shard['name']}/{name}:{shard['files'][name]}\n".encode())
    return h.hexdigest()


def summary_text(man: dict) -> str:
    c = man["counts"]
    wall = man.get("last_run", {}).get("wall_s", float("nan"))
    contact = c["contact_steps"] / max(c["steps"], 1)
    splits = ", ".join(f"{s}: {v['n_trajectories']}" for s, v in man["splits"].items())
    lines = [
        f"kept {c['kept']} trajectories ({splits}),"
        f" {c['attempts']} attempts",
        f"rejected {c['rejected_total']}: " + (", ".join(f"{k} {v}" for k, v in c["rejected"].items()) or "none"),
        f"contact fraction (effector touched target) {contact:.3f} of {c['steps']} pushes",
    ]
    if man["n_objects"] >= 2:
        ia = c["interact_achieved"] / max(c["interact_trajectories"], 1)
        lines.append(f"interaction: {c['interact_trajectories']} aimed trajectories, {ia:.3f} achieved "
                     f"(target touched other); {c['touched_other_steps'] / max(c['steps'], 1):.3f} of all pushes")
    gen = man.get("last_run", {}).get("generated_shards", 0)
    lines.append(f"wall {wall:.1f} s; views rendered {c['views']} ({c['views'] / max(wall, 1e-9):.0f} views/s"
                 f"{'' if not man.get('last_run', {}).get('skipped_shards') else ', incl. resumed shards'})"
                 f"; generated {gen} shards this run")
    if man.get("trajectories_sha256"):
        lines.append(f"trajectories fingerprint {man['trajectories_sha256'][:16]} (all but images and cameras; "
                     f"BLAS {man.get('last_run', {}).get('numerics', {}).get('blas_core', '?')})")
    return "\n".join(lines)


def main(argv) -> None:
    cfg, extra = cli.parse_args(argv, extra={"out": None, "workers": 1, "quiet": False})
    if cfg.get("push") is None:
        raise ConfigError("config has no push group; build configs from envs.generate.base_config()")
    validate_config(cfg)
    if not extra["out"]:
        raise ConfigError("missing --out DIR")
    if extra["workers"] < 1:
        raise ConfigError(f"--workers must be >= 1, got {extra['workers']}")
    man = generate(cfg, extra["out"], workers=int(extra["workers"]), progress=not extra["quiet"])
    print(summary_text(man))


if __name__ == "__main__":
    cli.run_main(main)
