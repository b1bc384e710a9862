"""Collect `experiments.evaluate` results into the paper's tables and figures.

    python -m experiments.report --results runs/eval/xyz runs/eval/ours ... --out docs/results

Each `--results` entry is a directory holding an `eval.json` (or the file itself). Writes
`results.md` and `results.json` in `--out`: Table 1 (1 object, gt boxes, per number of views),
Table 2 (2 objects; the training effector, and the varfinger set), Table 3 (1 object, detected
boxes), the novel-object / novel-viewpoint set where evaluated, multi-step error per unroll step
(with and without temporal skip connections) and detection AP / mask IoU; each cell is
mean ± std over the test examples (n given per column) beside the paper's number. Figures
(matplotlib, Agg): `fig2_<set>.png` (Figure 2 style overhead footprints, a row per model: ground
truth red, prediction green, overlap black) and `multistep_<set>.png` (error vs unroll step).

The drawing functions here are also what `experiments.evaluate` uses for one checkpoint's figures.
"""
from __future__ import annotations

import json
import os
import textwrap
from typing import Sequence

import numpy as np

from envs import cli
from envs.cli import ConfigError
from envs.fileio import write_json_atomic, write_text_atomic
from experiments.compare import VARIANT_LABELS

__all__ = ["PAPER", "KIND_LABEL", "MODEL_ORDER", "footprint_image", "figure2", "plot_multistep", "pyplot", "save_png",
           "load_results", "build_report", "main"]

MODEL_ORDER = ("xyz", "2d-multiview", "ours-depth", "ours")
KIND_LABEL = {"xyz": "XYZ", "2d-multiview": "2D-multiview", "ours-depth": "ours-depth", "ours": "ours"}

# The paper's single-step errors (paper.txt Tables 1-3): PAPER[table][row] = {kind: (mm, deg)}.
PAPER = {
    "table1": {"3views + gt-bbox": {"xyz": (17.68, 6.13), "2d-multiview": (17.72, 7.68), "ours-depth": (12.38, 5.79),
                                    "ours": (9.02, 5.62)},
               "1view + gt-bbox": {"xyz": (17.68, 6.13), "2d-multiview": (17.60, 7.85), "ours-depth": (12.26, 5.96),
                                   "ours": (9.80, 5.84)}},
    "table2": {"3views + gt-bbox": {"xyz": (13.9, 10.3), "2d-multiview": (13.9, 11.7), "ours-depth": (8.30, 3.90),
                                    "ours": (7.12, 3.94)},
               "3views + gt-bbox + varfinger": {"xyz": (19.4, 11.4), "2d-multiview": (23.2, 12.8),
                                                "ours-depth": (13.6, 4.06), "ours": (12.5, 4.07)}},
    "table3": {"3views + est-bbox": {"xyz": (18.24, 10.03), "2d-multiview": (17.88, 7.62), "ours-depth": (17.60, 6.94),
                                     "ours": (14.56, 6.76)}},
}
TABLE_TITLE = {
    "table1": "Table 1: single-step prediction error, 1 object, ground-truth boxes",
    "table2": "Table 2: single-step prediction error, multiple objects",
    "table3": "Table 3: single-step prediction error, 1 object, detected boxes",
    "novel": "Novel objects / novel viewpoints (not in the paper)",
    "objects": "Tested on another number of objects than trained on (not in the paper)",
    "other": "Other settings",
}


# ----------------------------------------------------------------------------------------------
# figures


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only, no display): the figures of `report` and `control`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_png(plt, fig, path: str, **layout) -> str:
    """Lay out, write `path` (PNG, the report's resolution), close the figure; returns path. layout: tight_layout's."""
    fig.tight_layout(**layout)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _rot(q):
    """wxyz -> rotation matrices (numpy): f[..., 4] -> f[..., 3, 3]."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _splat(points_local, pos, quat, lo, px, shape, sub):
    """Occupancy image of object points (object frame, metres, voxel centres) at a pose, seen from above."""
    img = np.zeros(shape, bool)
    for pts, p, q in zip(points_local, pos, quat):
        if len(pts) == 0:
            continue
        w = np.asarray(pts, np.float64)
        world = w @ _rot(q).T + np.asarray(p)
        if sub is not None and len(sub):
            world = (world[:, None, :] + (sub @ _rot(q).T)[None]).reshape(-1, 3)
        ij = np.floor((world[:, :2] - lo) / px).astype(int)
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
        img[ij[ok, 0], ij[ok, 1]] = True
    return img


def footprint_image(points_local, voxel, gt_pos, gt_quat, pred_pos, pred_quat, extent, px=None):
    """RGB overhead image: gt footprint red, predicted green, overlap black, background white.

    points_local: per object f[n, 3] voxel centres in the object frame; voxel: voxel size (m);
    gt_/pred_ pos f[O, 3], quat f[O, 4]; extent (xlo, xhi, ylo, yhi) metres. Returns u8[H, W, 3]
    with +x to the right and +y up (an overhead camera)."""
    px = px or voxel / 3.0
    lo = np.array([extent[0], extent[2]])
    shape = (max(1, int(np.ceil((extent[1] - extent[0]) / px))), max(1, int(np.ceil((extent[3] - extent[2]) / px))))
    n = max(2, int(np.ceil(voxel / px)) + 1)
    k = (np.arange(n) + 0.5) / n - 0.5
    sub = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3) * voxel
    g = _splat(points_local, gt_pos, gt_quat, lo, px, shape, sub)
    p = _splat(points_local, pred_pos, pred_quat, lo, px, shape, sub)
    img = np.full(shape + (3,), 255, np.uint8)
    img[g & ~p] = (220, 30, 30)
    img[p & ~g] = (30, 170, 30)
    img[g & p] = (0, 0, 0)
    return np.transpose(img, (1, 0, 2))[::-1]          # rows = -y, columns = +x


def _extent(ex, preds, margin=0.04):
    pts = [np.asarray(ex["gt_pos"])[..., :2].reshape(-1, 2)]
    for pr in preds:
        pts.append(np.asarray(pr["pos"])[..., :2].reshape(-1, 2))
    r = max((np.max(np.abs(np.asarray(p))) for p in ex["points_local"] if len(p)), default=0.05)
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - r - margin, allp.max(0) + r + margin
    c, h = (lo + hi) / 2, max(hi - lo) / 2
    return (c[0] - h, c[0] + h, c[1] - h, c[1] + h)


def figure2(rows: Sequence[tuple], path: str, title: str = "") -> str:
    """Figure 2 style grid: one row per (label, example, prediction), one column per unroll step.

    example: dict(points_local, voxel, gt_pos f[T+1, O, 3], gt_quat f[T+1, O, 4], valid bool[O], and
    optionally action f[T, 4]: each step's push, drawn as an arrow); prediction: dict(pos f[T, O, 3],
    quat f[T, O, 4]). Top view, x to the right, y up; every panel has a 5 cm scale bar; a legend names
    the colours. Writes a PNG at `path` and returns it."""
    plt = pyplot()
    from matplotlib.patches import Patch
    from matplotlib.lines import Line2D
    T = max(len(np.asarray(pr["pos"])) for _, _, pr in rows)
    fig, axes = plt.subplots(len(rows), T, figsize=(1.8 * T + 1.2, 1.8 * len(rows) + 0.9), squeeze=False)
    for r, (label, ex, pr) in enumerate(rows):
        v = np.asarray(ex["valid"], bool)
        pts = [np.asarray(p) for p, ok in zip(ex["points_local"], v) if ok]
        ext = _extent(ex, [pr])
        gp, gq = np.asarray(ex["gt_pos"]), np.asarray(ex["gt_quat"])
        pp, pq = np.asarray(pr["pos"]), np.asarray(pr["quat"])
        for t in range(T):
            ax = axes[r, t]
            ax.set_xticks([])
            ax.set_yticks([])
            if t < len(pp):
                img = footprint_image(pts, ex["voxel"], gp[t + 1][v], gq[t + 1][v], pp[t][v], pq[t][v], ext)
                ax.imshow(img, extent=ext, interpolation="nearest")
                if "action" in ex and t < len(ex["action"]):         # the push of this step
                    a = np.asarray(ex["action"][t], float)
                    ax.annotate("", xy=(a[2], a[3]), xytext=(a[0], a[1]),
                                arrowprops=dict(arrowstyle="->", color="tab:blue", lw=1.2))
                x0, y0 = ext[0] + 0.06 * (ext[1] - ext[0]), ext[2] + 0.07 * (ext[3] - ext[2])
                ax.plot([x0, x0 + 0.05], [y0, y0], color="k", lw=2)                # 5 cm scale bar
                ax.text(x0 + 0.025, y0 + 0.02 * (ext[3] - ext[2]), "5 cm", ha="center", va="bottom", fontsize=6)
                ax.set_xlim(ext[0], ext[1])
                ax.set_ylim(ext[2], ext[3])
            if r == 0:
                ax.set_title(f"step {t + 1}", fontsize=9)
            if t == 0:
                ax.set_ylabel(label, fontsize=8)
    handles = [Patch(color=(220 / 255, 30 / 255, 30 / 255), label="ground truth"),
               Patch(color=(30 / 255, 170 / 255, 30 / 255), label="predicted"), Patch(color="k", label="overlap")]
    if any("action" in ex for _, ex, _ in rows):
        handles.append(Line2D([], [], color="tab:blue", marker=">", label="push (this step)"))
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_png(plt, fig, path, rect=(0, 0.04, 1, 1))


def plot_multistep(curves: Sequence[dict], path: str, title: str = "") -> str:
    """Error vs unroll step: curves = [dict(label, trans (list of summaries), rot (list), dashed bool,
    variant str (optional: the rollout variant, which picks the line style and marker; one colour per
    model label before its parenthesis), zero bool (optional: the zero-motion baseline, grey dotted))]."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    styles = {"skip": ("-", "o"), "noskip": ("--", "s"), "skip_bg": ("-.", "^"), "skip_nobg": ("-.", "^"),
              "skip_gtmask": (":", "v")}
    colours: dict = {}
    for c in curves:
        model = c["label"].split(" (")[0]
        if c.get("zero"):
            colour, (ls, mk) = "0.45", (":", "")
        else:
            colour = colours.setdefault(model, f"C{len(colours) % 10}")
            ls, mk = styles.get(c.get("variant", ""), ("--" if c.get("dashed") else "-", "o"))
        for ax, key in zip(axes, ("trans", "rot")):
            s = c[key]
            x = np.arange(1, len(s) + 1)
            m = np.array([d["mean"] for d in s])
            ci = np.array([d["ci95"] for d in s])
            ax.plot(x, m, ls, marker=mk or None, ms=3, color=colour, label=c["label"])
            ax.set_xticks(x)
            if not c.get("zero"):
                ax.fill_between(x, m - ci, m + ci, alpha=0.12, color=colour)
    axes[0].set_ylabel("position error (mm)")
    axes[1].set_ylabel("orientation error (deg)")
    for ax in axes:
        ax.set_xlabel("unroll step")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_png(plt, fig, path)


def plot_models(bars: Sequence[dict], path: str, title: str = "", ylabel: str = "position error (mm)") -> str:
    """One bar per model, lowest error first: bars = [dict(label, mean, lo, hi (its 95% interval), seeds (the
    per-seed means), world bool (the paper's world-frame head: hatched))]; the interval as an error bar, each
    seed's mean as a dot, the mean written over the bar; the title wrapped to the figure's width."""
    plt = pyplot()
    bars = sorted(bars, key=lambda b: b["mean"])
    width = 1.2 + 1.1 * len(bars)
    fig, ax = plt.subplots(figsize=(width, 3.6))
    x = np.arange(len(bars))
    means = np.array([b["mean"] for b in bars])
    err = np.array([[b["mean"] - b["lo"] for b in bars], [b["hi"] - b["mean"] for b in bars]])
    for i, b in enumerate(bars):
        ax.bar(i, b["mean"], 0.7, color=f"C{i % 10}", alpha=0.55 if b.get("world") else 0.85,
               hatch="//" if b.get("world") else None, edgecolor="0.2", linewidth=0.6)
        ax.plot(np.full(len(b["seeds"]), i), b["seeds"], "o", color="0.15", ms=3.5, zorder=3)
        ax.text(i, b["hi"] + 0.01 * means.max(), f"{b['mean']:.2f}", ha="center", va="bottom", fontsize=8)
    ax.errorbar(x, means, yerr=err, fmt="none", ecolor="0.1", capsize=4, linewidth=1)
    ax.set_xticks(x)
    ax.set_xticklabels([b["label"] for b in bars], rotation=20, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.15 * max(b["hi"] for b in bars))
    ax.grid(axis="y", alpha=0.3)
    if title:   # about 12 characters of 9-point text to the inch
        ax.set_title(textwrap.fill(title, width=max(24, int(12 * width))), fontsize=9)
    return save_png(plt, fig, path)


# ----------------------------------------------------------------------------------------------
# tables


def _cell(s, paper=None, digits=2):
    from gphys_jax.metrics import format_cell
    txt = format_cell(s, digits)
    if paper is not None:
        txt += f" (paper {paper:g})"
    return txt


def _gain_cell(g) -> str:
    """'0.77 (40.3 / 11.3)' from `metrics.displacement_gain`; '—' when absent or no object moved."""
    if not g or not g.get("n"):
        return "—"
    return f"{g['gain']:.2f} ({g['along_mm']:.1f} / {g['across_mm']:.1f})"


def _run_tag(meta: dict, results: list[dict]) -> str:
    """' [<run folder>]' where several results of one kind and box source would share a row label
    (seeds, frames), else ''. The run folder is the checkpoint's last path component."""
    same = [r for r in results if r["meta"]["kind"] == meta["kind"] and r["meta"]["boxes"] == meta["boxes"]]
    ck = str(meta.get("checkpoint") or "").rstrip("/")
    return f" [{os.path.basename(ck)}]" if len(same) > 1 and ck else ""


def _setting(meta, label, views, test_objects=None):
    """(table key, row name) of one evaluated setting; `test_objects`: the test set's object count
    (None: the trained one, `meta['n_objects']`)."""
    boxes = "gt-bbox" if meta["boxes"] == "gt" else "est-bbox"
    vname = f"{views}view{'s' if int(views) != 1 else ''}"
    row = f"{vname} + {boxes}"
    if test_objects is not None and int(test_objects) != int(meta["n_objects"]):
        return "objects", f"{row} + {label}, trained on {meta['n_objects']}, tested on {int(test_objects)} objects"
    if label == "novel":
        return "novel", row
    if label == "varfinger":
        return ("table2" if meta["n_objects"] > 1 else "other"), row + " + varfinger"
    if meta["boxes"] == "detected":
        return ("table3" if meta["n_objects"] == 1 else "other"), row
    return ("table1" if meta["n_objects"] == 1 else "table2"), row


_PUSHED_KEYS = ("pushed_trans_mm", "pushed_zero_trans_mm", "others_trans_mm", "others_zero_trans_mm")


def load_results(paths: Sequence[str]) -> list[dict]:
    out = []
    for p in paths:
        f = os.path.join(p, "eval.json") if os.path.isdir(p) else p
        if not os.path.isfile(f):
            raise ConfigError(f"no eval.json at {p}")
        with open(f) as fh:
            r = json.load(fh)
        r["_dir"] = os.path.dirname(os.path.abspath(f))
        out.append(r)
    return out


def _kinds(results):
    ks = {r["meta"]["kind"] for r in results}
    return [k for k in MODEL_ORDER if k in ks] + sorted(ks - set(MODEL_ORDER))


def build_report(results: Sequence[dict], out_dir: str, figures: bool = True, stem: str = "results") -> dict:
    """Tables (Markdown + JSON) and figures from several evaluations; returns the JSON written."""
    os.makedirs(out_dir, exist_ok=True)
    kinds = _kinds(results)
    cells: dict = {}         # table -> row -> kind -> dict(trans, rot, n)
    for r in results:
        meta = r["meta"]
        for label, d in r["datasets"].items():
            for views, s in d["single_step"].items():
                tab, row = _setting(meta, label, views, d.get("n_objects"))
                cells.setdefault(tab, {}).setdefault(row, {})[meta["kind"]] = {
                    "trans_mm": s["trans_mm"], "rot_deg": s["rot_deg"], "n": s["trans_mm"]["n"],
                    "zero_trans_mm": s.get("zero_trans_mm"), "zero_rot_deg": s.get("zero_rot_deg"),
                    "gain": s.get("gain"), **{k: s[k] for k in _PUSHED_KEYS if k in s and s[k]["n"]},
                    "checkpoint": meta.get("checkpoint"), "step": meta.get("step")}
    md = ["# Evaluation results", "",
          "Cells: mean ± std over the test examples (one example = one valid object in one push step), "
          "with the paper's number in brackets; n = number of test examples; gain = how far along the "
          "true motion the predicted translation goes, over the objects that moved more than 2 mm (1 = right "
          "on average, below 1 = under-predicted; `metrics.displacement_gain`). Produced by "
          "`python -m experiments.report`.", ""]
    for tab in ("table1", "table2", "table3", "novel", "objects", "other"):
        if tab not in cells:
            continue
        md += [f"## {TABLE_TITLE[tab]}", "", "| Setting | Metric | " + " | ".join(KIND_LABEL.get(k, k) for k in kinds) + " |",
               "|---|---|" + "---|" * len(kinds)]
        for row, per in sorted(cells[tab].items(), key=lambda kv: (-int(kv[0].split("view")[0]), kv[0])):
            paper = PAPER.get(tab, {}).get(row, {})
            for mi, (metric, key) in enumerate((("position (mm)", "trans_mm"), ("orientation (deg)", "rot_deg"))):
                vals = [(_cell(per[k][key], paper[k][mi] if k in paper else None) if k in per else
                         (f"— (paper {paper[k][mi]:g})" if k in paper else "—")) for k in kinds]
                md.append(f"| {row if mi == 0 else ''} | {metric} | " + " | ".join(vals) + " |")
            md.append("| | n examples | " + " | ".join(str(per[k]["n"]) if k in per else "—" for k in kinds) + " |")
            if any(k in per and (per[k].get("gain") or {}).get("n") for k in kinds):
                md.append("| | gain along true motion (along / across, mm) | " + " | ".join(
                    _gain_cell(per[k].get("gain")) if k in per else "—" for k in kinds) + " |")
            for part, name in (("pushed", "pushed object"), ("others", "other objects")):
                if any(k in per and f"{part}_trans_mm" in per[k] for k in kinds):
                    cell = lambda c: (f"{_cell(c[f'{part}_trans_mm'])} (zero motion {_cell(c[f'{part}_zero_trans_mm'])}), "
                                      f"n {c[f'{part}_trans_mm']['n']}") if f"{part}_trans_mm" in c else "—"
                    md.append(f"| | {name} (mm) | " + " | ".join(cell(per[k]) if k in per else "—" for k in kinds) + " |")
            zero = next((per[k] for k in kinds if k in per and per[k].get("zero_trans_mm")), None)
            if zero:
                md.append(f"| | zero motion (mm / deg) | {_cell(zero['zero_trans_mm'])} / {_cell(zero['zero_rot_deg'])} |"
                          + " |" * (len(kinds) - 1))
        md.append("")
    # multi-step and Figure 2 are per test set; 1- and 2-object evaluations both call theirs 'test', so
    # when the results mix object counts each set is keyed (and its files named) with its count: test_1obj
    # (a test set's own count where it records one: a model may be tested on more objects than it trained on)
    n_test = lambda meta, d: int(d.get("n_objects", meta["n_objects"]))
    mixed = len({n_test(r["meta"], d) for r in results for d in r["datasets"].values()}) > 1
    set_key = lambda meta, label, d: f"{label}_{n_test(meta, d)}obj" if mixed else label
    ms_json: dict = {}
    figs = []
    for r in results:
        meta = r["meta"]
        for label, d in r["datasets"].items():
            for views, m in d.get("multistep", {}).items():
                ms_json.setdefault(f"{set_key(meta, label, d)}/{views}/{meta['boxes']}", {})[meta["kind"]] = m
    if ms_json:
        md += ["## Multi-step prediction error per unroll step (section 4.2)", "",
               "From the initial observation of each test trajectory; poses after each push vs ground truth. "
               "'skip' = temporal skip connections (eqs. 2-4), 'no skip' = re-crop the last prediction, "
               "'skip + background' = skip with the static scene kept in the crops (`rollout_background`, "
               "not in the paper, on in the paper configs; 'skip, eq. 4 crops' is then the paper's form); "
               "eq. 4's object masks are the detector's, and 'skip, gt masks' is the "
               "ablation with the true occupancy instead; the pose models (XYZ, 2D-multiview) feed poses back "
               "and have one variant.", ""]
        for key, per in sorted(ms_json.items()):
            T = max(len(v["skip"]["trans_mm"]) for v in per.values())
            lab, nv, bx = key.split("/")
            md += [f"### {lab}: {nv} view{'s' if nv != '1' else ''}, {bx} boxes", "", "| Model | Metric | " + " | ".join(f"step {t + 1}" for t in range(T)) + " |",
                   "|---|---|" + "---|" * T]
            curves = []
            for k in [k for k in kinds if k in per]:
                for var in VARIANT_LABELS:
                    if var not in per[k] or (var != "skip" and per[k].get("pose_model")):
                        continue
                    name = KIND_LABEL.get(k, k) + ("" if per[k].get("pose_model") else f" ({VARIANT_LABELS[var]})")
                    for metric, mk in (("mm", "trans_mm"), ("deg", "rot_deg")):
                        md.append(f"| {name} | {metric} | " + " | ".join(_cell(s) for s in per[k][var][mk]) + " |")
                    if var == "skip" and (per[k][var].get("others_trans_mm") or [{}])[0].get("n"):
                        for part in ("pushed", "others"):          # several objects: pushed object(s) and the rest
                            md.append(f"| {name} | mm, {part} | " + " | ".join(_cell(s) for s in per[k][var][f"{part}_trans_mm"]) + " |")
                    curves.append({"label": name, "trans": per[k][var]["trans_mm"], "rot": per[k][var]["rot_deg"],
                                   "dashed": var != "skip", "variant": var})
            zero = next((per[k]["zero"] for k in kinds if k in per and per[k].get("zero")), None)
            if zero:                                    # predicting no motion at all, for scale
                curves.append({"label": "zero motion", "trans": zero["trans_mm"], "rot": zero["rot_deg"], "zero": True})
            md.append("")
            if figures and curves:
                fn = f"multistep_{lab}_{nv}v{'' if bx == 'gt' else '_' + bx}.png"
                plot_multistep(curves, os.path.join(out_dir, fn), f"multi-step error, {lab}, {nv} views, {bx} boxes")
                md += [f"![multi-step error]({fn})", ""]
                figs.append(fn)
    # Figure 2: one row per model on the first example every model has
    if figures:
        by_set: dict = {}
        for r in results:
            for label, d in r["datasets"].items():
                for ex in d.get("figure_examples", []):
                    by_set.setdefault(set_key(r["meta"], label, d), {}).setdefault(ex["traj"], []).append(
                        (r["meta"]["kind"], r["meta"]["boxes"], ex, _run_tag(r["meta"], results)))
        for label, per_traj in sorted(by_set.items()):
            # several models: the trajectory most of them have; one model: its first few trajectories
            order = sorted(per_traj, key=lambda t: (-len(per_traj[t]), t))
            trajs = order[:1] if len(results) > 1 else order[:3]
            rows = []
            for traj in trajs:
                order_key = lambda ke: (MODEL_ORDER.index(ke[0]) if ke[0] in MODEL_ORDER else 9, ke[1], ke[3])
                for kind, boxes, ex, tag in sorted(per_traj[traj], key=order_key):
                    for var in ("skip", "noskip"):
                        if var in ex["pred"] and not (var == "noskip" and ex.get("pose_model")):
                            name = KIND_LABEL.get(kind, kind) + tag + ("" if ex.get("pose_model") else f" ({var})")
                            name += "" if boxes == "gt" else " est-bbox"
                            rows.append((name if len(trajs) == 1 else f"#{traj} {name}", ex, ex["pred"][var]))
            if rows:
                fn = f"fig2_{label}.png"
                tl = ", ".join(str(t) for t in trajs)
                figure2(rows, os.path.join(out_dir, fn), f"{label}: trajectory {tl} (red gt, green predicted, black overlap)")
                md += [f"## Figure 2 style unrolling ({label}, trajectory {tl})", "", f"![unrolling]({fn})", ""]
                figs.append(fn)
    # detection
    det = [(r["meta"], label, v, s) for r in results for label, d in r["datasets"].items()
           for v, s in d.get("detection", {}).items()]
    if det:
        md += ["## 3D detection", "", "| Model | Objects | Set | Views | evaluation | AP@0.25 | AP@0.5 | mask IoU | n gt objects |",
               "|---|---|---|---|---|---|---|---|---|"]
        for meta, label, v, s in sorted(det, key=lambda x: (x[0]["n_objects"], kinds.index(x[0]["kind"]),
                                                              x[1], -int(x[2]), x[0]["boxes"])):
            md.append(f"| {KIND_LABEL.get(meta['kind'], meta['kind'])} | {meta['n_objects']} | {label} | {v} | "
                      f"{meta['boxes']} boxes | {s.get('ap@0.25', float('nan')):.3f} | "
                      f"{s.get('ap@0.5', float('nan')):.3f} | {s.get('mask_iou', float('nan')):.3f} | {s.get('num_gt', 0)} |")
        md.append("")
    md += ["## Evaluations", "", "| Model | boxes | objects | checkpoint | step |", "|---|---|---|---|---|"]
    for r in results:
        m = r["meta"]
        md.append(f"| {KIND_LABEL.get(m['kind'], m['kind'])} | {m['boxes']} | {m['n_objects']} | {m.get('checkpoint')} | "
                  f"{m.get('step')} |")
    out = {"tables": cells, "multistep": ms_json, "figures": figs, "paper": PAPER}
    if stem != "eval":   # evaluate writes its own eval.json (the raw results)
        write_json_atomic(os.path.join(out_dir, f"{stem}.json"), out, indent=2, sort_keys=False)
    write_text_atomic(os.path.join(out_dir, f"{stem}.md"), "\n".join(md) + "\n")
    return out


def main(argv) -> None:
    args = list(argv)
    if "--results" not in args or "--out" not in args:
        raise ConfigError("usage: python -m experiments.report --results DIR [DIR ...] --out DIR")
    res, out, cur = [], None, None
    for a in args:
        if a in ("--results", "--out", "--no-figures"):
            cur = a
            if a == "--no-figures":
                cur = None
            continue
        if cur == "--results":
            res.append(a)
        elif cur == "--out":
            out = a
            cur = None
        else:
            raise ConfigError(f"unexpected argument {a!r}")
    if not res or out is None:
        raise ConfigError("need --results DIR [DIR ...] and --out DIR")
    build_report(load_results(res), out, figures="--no-figures" not in args)
    print(f"wrote {os.path.join(out, 'results.md')}")


if __name__ == "__main__":
    cli.run_main(main)
