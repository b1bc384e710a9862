"""Paired comparison of two evaluations on the same test examples (`errors.npz` of `experiments.evaluate`).

    python -m experiments.compare RUN_A/eval_gt/errors.npz RUN_B/eval_gt/errors.npz [--out cmp.md]
    python -m experiments.compare RUN/eval_gt/errors.npz            # one run: no skip (+ background) vs skip
    python -m experiments.compare A_s0/errors.npz,A_s1/errors.npz B_s0/errors.npz,B_s1/errors.npz   # seed means

Two models judged on one test set share its examples, so their difference is measured far more
tightly than the two means' intervals suggest. For every metric both files hold (single-step
translation and rotation; multi-step translation after each push, with skip connections and
without), this prints mean A, mean B, the paired mean difference B - A and its 95% interval from a
bootstrap over test trajectories (examples of one trajectory are resampled together: they share a
scene), the ratio B / A with its 95% interval from the same resamples, and the fraction of
trajectories where B is better; where the test scenes hold several
objects, also for the pushed object and the other objects apart. With one file it compares the run's
no-skip rollout, and its skip rollout with the rollout background where evaluated (B), against its
skip rollout (A). A comma-separated list of files is one model trained with several seeds: each
example's error is averaged over them (`seed_mean`) before the comparison.

The examples must match: same test set, number of views, and example order (the evaluation seed
picks the views; `experiments.evaluate` uses the config's seed), else an error says which key
differs. A test set is known by what it holds, not by its path (every GPU session regenerates its
sets at the same path): where both evaluations record the set's trajectories fingerprint
(`manifest.json`'s `trajectories_sha256`, which excludes the images), equal fingerprints are the same
set and different ones are refused. Otherwise two evaluations are of one set when their pushes are:
the same trajectory of every example and, to the bit, the same true motion dp* (e.g. one set rendered
at 64x64 and again at 128x128: rendering does not touch the physics). Only evaluations that hold
neither (older files) fall back to the path. Where the paths differ, the table says why the sets
count as one.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from envs.cli import ConfigError
from envs.fileio import write_text_atomic

__all__ = ["load", "seed_mean", "paired", "compare", "compare_groups", "main"]


def load(path: str) -> dict:
    """errors.npz -> {key: array}; ConfigError naming the file if it is missing or not one."""
    if not os.path.isfile(path):
        raise ConfigError(f"{path}: no such file (experiments.evaluate writes errors.npz beside eval.json)")
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:                                      # noqa: BLE001  (zip/pickle errors vary)
        raise ConfigError(f"{path}: not an errors.npz ({e})") from None


def paired(a, b, traj, n_boot: int = 2000, seed: int = 0) -> dict:
    """Paired difference of per-example errors a, b f[N] grouped by trajectory ids traj int[N].

    Returns dict(mean_a, mean_b, diff (mean of b - a), lo, hi (95% bootstrap interval of diff,
    trajectories resampled with replacement), ratio (mean b / mean a), ratio_lo, ratio_hi (its 95%
    interval from the same resamples; NaN where a resample's mean a is 0), b_better (fraction of
    trajectories whose mean b < a), n (examples), n_traj)."""
    a, b, traj = np.asarray(a, np.float64), np.asarray(b, np.float64), np.asarray(traj)
    ids, inv = np.unique(traj, return_inverse=True)
    T = len(ids)
    d_sum = np.bincount(inv, b - a, T)
    a_sum, b_sum = np.bincount(inv, a, T), np.bincount(inv, b, T)
    cnt = np.bincount(inv, None, T)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, T, (n_boot, T))
    boot = d_sum[pick].sum(1) / cnt[pick].sum(1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    sa = a_sum[pick].sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = b_sum[pick].sum(1) / sa
        ratio = float(b.sum() / a.sum()) if a.sum() else float("nan")
    r_lo, r_hi = np.percentile(ratios, [2.5, 97.5]) if np.all(sa != 0) else (np.nan, np.nan)
    return dict(mean_a=float(a.mean()), mean_b=float(b.mean()), diff=float((b - a).mean()), lo=float(lo),
                hi=float(hi), ratio=ratio, ratio_lo=float(r_lo), ratio_hi=float(r_hi),
                b_better=float(np.mean(d_sum / cnt < 0)), n=int(len(a)), n_traj=int(T))


# The multi-step rollout variants `experiments.evaluate` writes ("<set>|<views>|multi|<variant>_<metric>"),
# with the labels the tables and figures give them; 'skip' is the model's own configuration.
VARIANT_LABELS = {"skip": "skip", "noskip": "no skip", "skip_bg": "skip + background",
                  "skip_nobg": "skip, eq. 4 crops (no background)", "skip_gtmask": "skip, gt masks"}


def _rows(A: dict, B: dict | None):
    """(label, a, b, traj) for every comparable metric."""
    keys = sorted(k for k in A if k.count("|") == 3 and not k.endswith(("|traj", "|pushed")))
    for k in keys:
        label, views, kind, metric = k.split("|")
        traj = A[f"{label}|{views}|{kind}|traj"]
        if B is None:                      # one run: its other rollout variants (B) vs skip (A)
            if kind == "multi" and metric in ("skip_trans_mm", "skip_rot_deg"):
                for var, name in ((v, n) for v, n in VARIANT_LABELS.items() if v != "skip"):
                    other = k.replace("|skip_", f"|{var}_")
                    if other in A:
                        for t in range(A[k].shape[1]):
                            yield (f"{label} {views}v push {t + 1} {metric[5:]}: skip -> {name}", A[k][:, t],
                                   A[other][:, t], traj)
            continue
        if k not in B or metric.startswith(("zero_", "dp_")):      # baselines and raw vectors
            continue
        tb = B[f"{label}|{views}|{kind}|traj"]
        if A[k].shape != B[k].shape or not np.array_equal(traj, tb):
            raise ConfigError(f"{k}: the two evaluations hold different examples ({A[k].shape} vs {B[k].shape}); "
                              f"evaluate both on the same --data with the same seed and views")
        for part, sel in _parts(A, B, f"{label}|{views}|{kind}|pushed"):
            a, b, tr = A[k][sel], B[k][sel], traj[sel]
            if kind == "single":
                yield f"{label} {views}v single step {metric}{part}", a, b, tr
            else:
                for t in range(a.shape[1]):
                    yield f"{label} {views}v push {t + 1} {metric}{part}", a[:, t], b[:, t], tr


def _parts(A: dict, B: dict, key: str):
    """(row suffix, example selection): all examples, then, where both evaluations flag the pushed
    object (`key`, bool[N]) and the set has other objects, the pushed and the other objects apart."""
    yield "", slice(None)
    p = A.get(key)
    if p is None or key not in B or not np.array_equal(p, B[key]) or p.all() or not p.any():
        return
    p = np.asarray(p, bool)
    yield " (pushed object)", p
    yield " (other objects)", ~p


def _same_pushes(A: dict, B: dict, label: str) -> bool:
    """Whether split `label` of A and B holds the same pushes: for every single-step evaluation both
    hold (at least one), the same trajectory ids and bit-identical true motions dp*."""
    keys = [k for k in A if k.startswith(f"{label}|") and k.endswith("|single|dp_true") and k in B]
    return bool(keys) and all(
        A[k].shape == B[k].shape and np.array_equal(A[k], B[k])
        and np.array_equal(A[k.replace("|dp_true", "|traj")], B[k.replace("|dp_true", "|traj")]) for k in keys)


def _same_set(A: dict, B: dict, label: str, name_a: str, name_b: str) -> str | None:
    """Check that split `label` of evaluations A and B (errors dicts) is one test set (module docstring's
    rule); ConfigError if not. Returns a note when their paths differ (why they count as one), else None."""
    pa, pb = str(A[f"path|{label}"]), str(B[f"path|{label}"])
    fa, fb = str(A.get(f"sha|{label}", "")), str(B.get(f"sha|{label}", ""))
    if fa and fb:
        if fa != fb:
            raise ConfigError(f"{label}: {name_a} was evaluated on {pa} (trajectories fingerprint {fa[:16]}), "
                              f"{name_b} on {pb} ({fb[:16]}): different test sets, so nothing pairs")
        how = f"the same trajectories fingerprint {fa[:16]}"
    elif any(k.startswith(f"{label}|") and k.endswith("|single|dp_true") for k in A):
        if not _same_pushes(A, B, label):
            raise ConfigError(f"{label}: {name_a} was evaluated on {pa}, {name_b} on {pb}, "
                              f"and their pushes differ (trajectories or true motions)")
        how = "the same pushes (trajectories and true motions identical)"
    elif pa != pb:
        raise ConfigError(f"{label}: {name_a} was evaluated on {pa}, {name_b} on {pb}, and neither records "
                          f"what the set holds (re-evaluate with the current experiments.evaluate)")
    else:
        return None
    return None if pa == pb else f"{label}: A on {pa}, B on {pb}: other paths, {how}"


def _load_any(path) -> dict:
    """One errors.npz (a path), or the seed mean of several (a list, or a comma-separated string)."""
    paths = path.split(",") if isinstance(path, str) else list(path)
    return load(paths[0]) if len(paths) == 1 else seed_mean(paths)


def compare(path_a, path_b=None, notes: list | None = None) -> list[dict]:
    """Rows of paired comparisons (see the module docstring) -> list of dict(metric, **`paired`).
    path_a, path_b: an errors.npz path, or several (a list or a comma-separated string: one model's
    seeds, averaged per example by `seed_mean`). `notes` (a list), if given, gets one line per test
    split judged the same by its pushes, not its path."""
    A = _load_any(path_a)
    B = _load_any(path_b) if path_b else None
    if B is not None:
        for k in A:
            if k.startswith("path|") and k in B:
                note = _same_set(A, B, k[5:], str(path_a), str(path_b))
                if note and notes is not None:
                    notes.append(note)
        if "meta|seed" in A and "meta|seed" in B and str(A["meta|seed"]) != str(B["meta|seed"]):
            raise ConfigError(f"{path_a} was evaluated with seed {A['meta|seed']}, {path_b} with seed {B['meta|seed']}: "
                              f"the seed picks each example's views, so the examples differ (evaluate both with "
                              f"the same --config.seed)")
    return [dict(metric=m, **paired(a, b, t)) for m, a, b, t in _rows(A, B)]


def seed_mean(paths: list[str]) -> dict:
    """Several evaluations of one model trained with different seeds, on the same examples -> one
    errors dict whose every per-example error is the mean over the seeds (so a paired comparison of
    two such means judges the models, not one lucky seed). Non-error keys come from the first file;
    a ConfigError if the files hold different examples."""
    runs = [load(p) for p in paths]
    if not runs:
        raise ConfigError("seed_mean: no evaluations given")
    out = dict(runs[0])
    for p, r in zip(paths[1:], runs[1:]):                       # every seed on the first one's test sets
        for k in (k for k in runs[0] if k.startswith("path|") and k in r):
            _same_set(runs[0], r, k[5:], paths[0], p)
    for k, v in runs[0].items():
        if k.count("|") != 3 or k.endswith(("|traj", "|pushed")) or k.split("|")[3].startswith(("zero_", "dp_")):
            continue
        if any(k not in r or r[k].shape != v.shape for r in runs[1:]):
            raise ConfigError(f"{k}: the evaluations of {paths} hold different examples")
        out[k] = np.mean([r[k] for r in runs], axis=0)
    return out


def compare_groups(paths_a: list[str], paths_b: list[str]) -> list[dict]:
    """`compare` for two models with several training seeds each: each model's per-example errors are
    averaged over its seeds (`seed_mean`), then compared paired, trajectories resampled."""
    return compare(list(paths_a), list(paths_b))


def ratio_text(r: dict) -> str:
    """A `paired` row's B / A with its 95% interval, as the tables print it: '0.52 [0.47, 0.56]'."""
    return f"{r['ratio']:.2f} [{r['ratio_lo']:.2f}, {r['ratio_hi']:.2f}]"


def _table(rows, name_a: str, name_b: str) -> str:
    out = [f"A = {name_a}", f"B = {name_b}", "",
           "| metric | A | B | B - A | 95% interval | B / A [95%] | B better (trajectories) | n (trajectories) |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['metric']} | {r['mean_a']:.2f} | {r['mean_b']:.2f} | {r['diff']:+.2f} | "
                   f"[{r['lo']:+.2f}, {r['hi']:+.2f}] | {ratio_text(r)} | "
                   f"{r['b_better']:.2f} | {r['n']} ({r['n_traj']}) |")
    return "\n".join(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", help="errors.npz of run A (the reference); comma-separated: A's seeds, averaged")
    ap.add_argument("b", nargs="?", default=None,
                    help="errors.npz of run B (omit: no skip vs skip of A); comma-separated: B's seeds")
    ap.add_argument("--out", default="", help="also write the Markdown table here")
    args = ap.parse_args(argv)
    notes = []
    try:
        rows = compare(args.a, args.b, notes)
    except ConfigError as e:
        sys.exit(f"error: {e}")
    if not rows:
        sys.exit(f"error: no metric to compare in {args.a}" + (f" and {args.b}" if args.b else ""))
    md = _table(rows, args.a + (" (skip)" if args.b is None else ""), args.b or args.a + " (no skip)")
    if notes:
        md = "\n".join(notes) + "\n\n" + md
    print(md)
    if args.out:
        write_text_atomic(args.out, md + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
