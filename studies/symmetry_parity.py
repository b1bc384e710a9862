"""Is MuJoCo's push physics invariant under the grid symmetries that `gphys_jax.augment` applies?

    python -m studies.symmetry_parity --pushes 24 --out runs/parity.json [--plot runs/parity.png]
        [--objects rect1,ellip2] [--jitter-mm 0.1] [--workers 2]

`TrainConfig.augment` turns (and, with 'dihedral', mirrors) whole examples about the grid's centre on the
premise that the turned push moves the turned object as the original push moved the original. The arm
breaks that premise in principle: its base sits at one edge of the table, so the turned push is made by
another arm configuration, tracked with other errors. The mirror in y = 0 maps the arm's base onto itself.

For every trial: a one-object scene of `envs/configs/paper_1obj.py` (rod effector), settled, and a push drawn
by `envs.push.sample_action`; then the same push run again from the scene's settled state (the control,
to show the engine is deterministic), from a state whose object is moved by `--jitter-mm` along x (the
floor: how much a push's outcome changes under a perturbation far below what any model resolves), and from
the state turned by 90, 180 and 270 degrees about the vertical through the grid's centre (0, 0) and
mirrored in y = 0, with the push's start and end moved alike. A transformed run is skipped when its push is
out of the arm's reach or its object meets the pedestal's keep-out (counted in the output). Each run's
motion (dp, dq), mapped back by the inverse symmetry, is compared with the original's: position difference
in mm and rotation difference in degrees. Mirrors use objects that are symmetric about their own y axis
(the rectangles and ellipses), so the mirrored object is the same object.

Prints per transform the median and 90th percentile of the differences next to the jitter floor and the
median motion itself, writes every trial as JSON, and with `--plot` draws each transform's distribution
of position differences (cumulative, log scale) beside the jitter's. CPU only (MuJoCo).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing as mp

import mujoco
import numpy as np

from envs import arm as A
from envs import push as P
from envs import scene as S
from envs.fileio import write_json_atomic
from experiments.compare import paired
from gphys_jax.metrics import rotation_error_deg
from studies.tipping import CONFIG, rod_setup   # the same generator config and rod scenes

MIRROR_SAFE = ("rect1", "rect2", "rect3", "ellip1", "ellip2", "ellip3")   # symmetric about their own y axis
TRANSFORMS = ("same", "jitter", "turn90", "turn180", "turn270", "mirror")
INVERSE = {"turn90": "turn270", "turn180": "turn180", "turn270": "turn90", "mirror": "mirror"}   # of each symmetry


def _qz(k: int) -> np.ndarray:
    """The quaternion (w, x, y, z) of a turn by k * 90 degrees about z."""
    a = 0.5 * k * math.pi / 2
    return np.array([math.cos(a), 0.0, 0.0, math.sin(a)])


def transform_point(p: np.ndarray, t: str) -> np.ndarray:
    """A point f[..., 2 or 3] under transform `t` of TRANSFORMS (grid centre at the origin).

    The maps of `gphys_jax.augment.quarter_turn` / `mirror` (tests/studies check that they agree), here in
    float64 on NumPy: augment computes in float32, and rounding a pose to float32 is itself a perturbation
    that a push's chaotic outcome would show."""
    p = np.array(p, float)
    if t.startswith("turn"):
        k = int(t[4:]) // 90
        c, s = round(math.cos(k * math.pi / 2)), round(math.sin(k * math.pi / 2))
        x, y = p[..., 0].copy(), p[..., 1].copy()
        p[..., 0], p[..., 1] = c * x - s * y, s * x + c * y
    elif t == "mirror":
        p[..., 1] = -p[..., 1]
    return p


def transform_quat(q: np.ndarray, t: str, conjugate: bool = False) -> np.ndarray:
    """An orientation (w, x, y, z) under transform `t`: q_z * q for a turn, S R S for the mirror in y = 0.

    `conjugate` maps a relative rotation dq instead (q_z dq q_z^-1 for a turn; the mirror is the same map)."""
    q = np.asarray(q, float)
    if t.startswith("turn"):
        z = _qz(int(t[4:]) // 90)
        out = P.quat_mul(z, q)
        return P.quat_mul(out, P.quat_conj(z)) if conjugate else out
    if t == "mirror":
        return q * np.array([1.0, -1.0, 1.0, -1.0])
    return q.copy()


_STATE = mujoco.mjtState.mjSTATE_INTEGRATION   # everything mj_step reads: qpos, qvel, act, warm start, ctrl, ...


def _run(scene, state: np.ndarray, qpos0: np.ndarray, action: np.ndarray, pcfg) -> tuple[np.ndarray, np.ndarray] | str:
    """(dp, dq) of object 0 for `action` from the saved simulation `state` with object 0 moved to qpos0
    (at rest), or a Rejected reason."""
    m, d = scene.model, scene.data
    mujoco.mj_setState(m, d, state, _STATE)
    a = int(scene.object_qpos_adr[0])
    d.qpos[a:a + 7] = qpos0
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)
    try:
        r = P.execute_push(scene, action, pcfg, target=0)
    except P.Rejected as e:
        return e.reason
    return r.dp[0].astype(float), r.dq[0].astype(float)


def one_trial(args) -> dict:
    """Every transform of one random push of `name`: its motion mapped back and compared with the original's."""
    name, i_obj, k, jitter_mm = args
    cfg, base, pcfg = rod_setup()
    rng = np.random.default_rng((11, i_obj, k))
    sc = dataclasses.replace(base, n_objects=1, object_names=(name,))
    scene = S.build_scene(sc, rng)
    scene.settle(float(cfg.settle_s))
    adr = int(scene.object_qpos_adr[0])
    qpos0 = scene.data.qpos[adr:adr + 7].copy()
    state = np.empty(mujoco.mj_stateSize(scene.model, _STATE))
    mujoco.mj_getState(scene.model, scene.data, state, _STATE)
    try:
        action = P.sample_action(scene, rng, 0, pcfg)
    except P.Rejected as e:
        return dict(object=name, trial=k, skipped=e.reason)
    ref = _run(scene, state, qpos0, action, pcfg)
    out = dict(object=name, trial=k, action=action.tolist(), pose=qpos0.tolist())
    if isinstance(ref, str):
        out["skipped"] = ref
        return out
    dp0, dq0 = ref
    out["motion_mm"] = 1e3 * float(np.linalg.norm(dp0[:2]))
    out["motion_deg"] = float(rotation_error_deg(dq0, np.array([1.0, 0, 0, 0])))
    keep = A.PEDESTAL_RADIUS + sc.arm_clearance
    base_xy = np.asarray(A.ARM_BASE_POS, float)[:2]
    for t in TRANSFORMS:
        if t == "mirror" and name not in MIRROR_SAFE:
            continue
        q = qpos0.copy()
        act = action.astype(float).copy()
        if t == "jitter":
            q[0] += 1e-3 * jitter_mm
        elif t != "same":
            q[:3] = transform_point(qpos0[:3], t)
            q[3:] = transform_quat(qpos0[3:], t)
            act = transform_point(action.reshape(2, 2), t).reshape(4)
            h = pcfg.push_height
            pts = np.array([[act[0], act[1], h], [act[2], act[3], h], [act[2], act[3], pcfg.lift_height]])
            if not np.all(A.tip_reachable(pts)):
                out[t] = dict(skipped="unreachable")
                continue
            if np.linalg.norm(q[:2] - base_xy) < keep + float(np.max(scene.object_assets[0].half_extents[:2])):
                out[t] = dict(skipped="pedestal")
                continue
        r = _run(scene, state, q, act.astype(np.float32), pcfg)
        if isinstance(r, str):
            out[t] = dict(skipped=r)
            continue
        dp, dq = r
        if t in INVERSE:   # map back by the inverse symmetry
            dp = transform_point(dp, INVERSE[t])
            dq = transform_quat(dq, INVERSE[t], conjugate=True)
        out[t] = dict(dp_mm=1e3 * float(np.linalg.norm(dp[:2] - dp0[:2])), dq_deg=float(rotation_error_deg(dq, dq0)))
    return out


def summarize(trials: list[dict]) -> dict:
    """Per transform: n, skipped counts, median, 90th percentile and maximum of the position / rotation
    differences, the fraction above 5 mm, and the mean position difference minus the jitter run's on the
    same trials with its bootstrap 95% interval (`vs_jitter_mm`: mean, lo, hi)."""
    rows = {}
    for t in TRANSFORMS:
        got = [tr[t] for tr in trials if t in tr]
        ok = [g for g in got if "dp_mm" in g]
        skipped: dict[str, int] = {}
        for g in got:
            if "skipped" in g:
                skipped[g["skipped"]] = skipped.get(g["skipped"], 0) + 1
        row = dict(n=len(ok), skipped=skipped)
        if ok:
            dp = np.array([g["dp_mm"] for g in ok])
            dq = np.array([g["dq_deg"] for g in ok])
            row.update(dp_mm_median=float(np.median(dp)), dp_mm_p90=float(np.percentile(dp, 90)),
                       dp_mm_max=float(dp.max()), dq_deg_median=float(np.median(dq)),
                       dq_deg_p90=float(np.percentile(dq, 90)), frac_over_5mm=float(np.mean(dp > 5.0)))
            if t not in ("same", "jitter"):
                both = [tr for tr in trials if "dp_mm" in tr.get(t, {}) and "dp_mm" in tr.get("jitter", {})]
                r = paired([tr["jitter"]["dp_mm"] for tr in both], [tr[t]["dp_mm"] for tr in both],
                           traj=np.arange(len(both)))                 # each push its own resampling unit
                row["vs_jitter_mm"] = [r["diff"], r["lo"], r["hi"]]
        rows[t] = row
    mot = [tr["motion_mm"] for tr in trials if "motion_mm" in tr]
    rot = [tr["motion_deg"] for tr in trials if "motion_deg" in tr]
    return dict(transforms=rows, pushes=len(mot), motion_mm_median=float(np.median(mot)) if mot else None,
                motion_deg_median=float(np.median(rot)) if rot else None)


def plot(trials: list[dict], path: str, jitter_mm: float) -> str:
    """Cumulative distribution of the position difference per transform (log x), the jitter floor
    drawn as a dashed line; writes PNG `path` and returns it."""
    from experiments.report import pyplot
    plt = pyplot()
    labels = {"jitter": f"object moved {jitter_mm:g} mm (floor)", "turn90": "turned 90 deg",
              "turn180": "turned 180 deg", "turn270": "turned 270 deg", "mirror": "mirrored in y = 0"}
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for t, lab in labels.items():
        v = np.sort([tr[t]["dp_mm"] for tr in trials if "dp_mm" in tr.get(t, {})])
        if len(v):
            ax.step(np.maximum(v, 1e-3), np.arange(1, len(v) + 1) / len(v), where="post",
                    label=f"{lab} (n={len(v)})", ls="--" if t == "jitter" else "-", lw=2 if t == "jitter" else 1.4)
    ax.set_xscale("log")
    ax.set_xlabel("position difference from the original push's outcome, mm (log)")
    ax.set_ylabel("fraction of pushes at or below")
    ax.set_title("Same push, transformed scene: MuJoCo outcome mapped back")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", default=",".join(MIRROR_SAFE + ("mug0", "bowl0", "tri1", "camera0")),
                    help="comma list of built-in objects (mirrors only for %s)" % ",".join(MIRROR_SAFE))
    ap.add_argument("--pushes", type=int, default=8, help="pushes per object")
    ap.add_argument("--jitter-mm", type=float, default=0.1, help="the floor's perturbation of the object, mm")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    ap.add_argument("--plot", default=None, help="PNG of the distributions")
    a = ap.parse_args(argv)
    from envs import objects as O
    names = [n for n in a.objects.split(",") if n]
    unknown = sorted(set(names) - set(O.BUILTIN.names))
    if unknown:
        ap.error(f"--objects: unknown {unknown}")
    if a.pushes < 1 or a.jitter_mm <= 0:
        ap.error("--pushes must be >= 1 and --jitter-mm > 0")
    jobs = [(n, i, k, a.jitter_mm) for i, n in enumerate(names) for k in range(a.pushes)]
    from tqdm import tqdm
    with mp.get_context("spawn").Pool(a.workers) as pool:
        trials = list(tqdm(pool.imap(one_trial, jobs, chunksize=1), total=len(jobs), desc="pushes"))
    s = summarize(trials)
    print(f"{s['pushes']} pushes; median motion {s['motion_mm_median']:.1f} mm, {s['motion_deg_median']:.1f} deg"
          if s["pushes"] else "no push ran")
    print(f"{'transform':10s} {'n':>4s} {'dp mm median':>13s} {'p90':>7s} {'max':>7s} {'>5 mm':>6s} "
          f"{'dq deg median':>14s} {'p90':>6s} {'mean - jitter, mm [95%]':>26s}  skipped")
    for t, r in s["transforms"].items():
        if r["n"]:
            vs = r.get("vs_jitter_mm")
            vs = f"{vs[0]:+.2f} [{vs[1]:+.2f}, {vs[2]:+.2f}]" if vs else "-"
            print(f"{t:10s} {r['n']:4d} {r['dp_mm_median']:13.3f} {r['dp_mm_p90']:7.3f} {r['dp_mm_max']:7.3f} "
                  f"{r['frac_over_5mm']:6.2f} {r['dq_deg_median']:14.3f} {r['dq_deg_p90']:6.3f} {vs:>26s}  "
                  f"{r['skipped'] or ''}")
        else:
            print(f"{t:10s} {0:4d}  skipped {r['skipped']}")
    out = dict(config=CONFIG, effector="rod", jitter_mm=a.jitter_mm, summary=s, trials=trials)
    if a.out:
        write_json_atomic(a.out, out, sort_keys=False)
    if a.plot:
        print("wrote", plot(trials, a.plot, a.jitter_mm))
    return out


if __name__ == "__main__":
    main()
