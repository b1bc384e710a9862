"""Which loss term drives which network? The gradient of each training-loss term, module by module.

    python -m studies.grad_balance --checkpoint RUN [--data DIR] [--init] [--batches 4] [--batch-size 4]
        [--views N] [--out balance.json]

The training loss is w_motion * eq. 1 + w_detection * detection + w_view * view prediction
(`gphys_jax.train`), and eq. 1 is itself two terms: the translation's L1 and the rotation's
1 - <dq, dq*>^2. For each of the four terms, weighted as in training, on `--batches` batches of the
run's training split (its own views, batch size and loader), this takes the gradient with respect to
the parameters and reports, per top-level module (unet2d, view3d, agg3d, detector, dynamics, ...):
the L2 norm of each term's gradient, each term's share of the module's gradient (the norm of that term's
gradient over the sum of all terms' norms there), and, on the shared scene encoder (every module the
motion and an auxiliary term both reach), the cosine between the motion gradient and each auxiliary
term's gradient (near 0: they pull in unrelated directions; below 0: against each other).

It also reports the rotation term's slope at the run's own rotation errors (for eq. 1's own form; a
run trained with `train.rotation_loss=sin` is reported in that form): 1 - <dq, dq*>^2 =
sin^2(theta / 2) for an error of angle theta, whose derivative sin(theta) / 2 per radian vanishes as
theta -> 0 (about 0.05 per radian at 6 degrees), while the L1 translation term's slope is 1 per metre
and coordinate whatever the error. Read the two shares together: a small rotation share at small
errors is that slope, not a converged rotation.

`--init`: the run's model at its initialisation (seed of the run) instead of its checkpoint.
Prints a table; writes JSON to --out.
"""
from __future__ import annotations

import argparse
import functools
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from envs.cli import ConfigError

__all__ = ["term_losses", "grad_balance", "main"]

TERMS = ("translation", "rotation", "detection", "view")


def term_losses(params, batch, tcfg):
    """The training loss split into its terms, each weighted as in training -> {term: f32[]}.

    params: gphys_jax Params; batch: a loader batch (gphys_jax.train.model_batch); tcfg: its
    TrainConfig. translation + rotation = w_motion * eq. 1 in the run's own forms of its two terms
    (`losses.motion_terms`), over the valid objects; detection, view: where the kind and weights have them.
    -> (terms, aux): aux = dict(dq (the predicted rotation f32[B, O, 4]), parts (model_losses' own, unweighted))."""
    from gphys_jax import losses as L
    from gphys_jax import model as M
    parts, out = M.model_losses(params, batch, train=True, translation=tcfg.translation_loss,
                                rotation=tcfg.rotation_loss)
    valid = jnp.asarray(batch["obj_valid"], bool)
    trans, rot = L.motion_terms(out["dp"], out["dq"], batch["dp"], batch["dq"], tcfg.translation_loss,
                                tcfg.rotation_loss)
    terms = {"translation": tcfg.w_motion * L._reduce(trans, valid, True),
             "rotation": tcfg.w_motion * L._reduce(rot, valid, True)}
    for k, w in (("detection", tcfg.w_detection), ("view", tcfg.w_view)):
        if k in parts and w:
            terms[k] = w * parts[k]
    return terms, {"dq": out["dq"], "parts": parts}


@functools.partial(jax.jit, static_argnums=2)
def term_grads(params, batch, tcfg):
    """Every term's value and gradient w.r.t. params.variables['params'] from one forward pass (one vjp
    per term) -> (terms {term: f32[]}, grads {term: pytree like the parameters}, aux of term_losses)."""
    from gphys_jax.model import Params
    variables, cfg = params.variables, params.config
    f = lambda p: term_losses(Params({**variables, "params": p}, cfg), batch, tcfg)  # noqa: E731
    vals, vjp, aux = jax.vjp(f, variables["params"], has_aux=True)
    grads = {t: vjp({u: jnp.asarray(u == t, v.dtype) for u, v in vals.items()})[0] for t in vals}
    return vals, grads, aux


def _flat(tree) -> jnp.ndarray:
    leaves = jax.tree.leaves(tree)
    return jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in leaves]) if leaves else jnp.zeros((0,))


def grad_balance(params, batches, tcfg) -> dict:
    """Per-term gradients on `batches` (an iterable of model batches), summed over the batches.

    -> dict(terms (the names present), modules: {module: {term: gradient L2 norm / batches}}, cosine:
    {aux term: cosine with the motion gradient on the shared encoder}, encoder (its module names),
    losses: {term: mean value}, model_parts: {gphys_jax.model.model_losses' parts, unweighted: mean},
    rot_deg (the training forward's mean rotation error over the valid objects), rotation_loss (the
    rotation term's form, tcfg's), batches). The motion gradient is translation + rotation."""
    from gphys_jax import losses as L
    total, sums, psums, rots, n = None, {}, {}, [], 0
    for b in batches:
        vals, g, aux = term_grads(params, b, tcfg)
        total = g if total is None else {t: jax.tree.map(jnp.add, total[t], g[t]) for t in g}
        for t, v in vals.items():
            sums[t] = sums.get(t, 0.0) + float(v)
        for k, v in aux["parts"].items():
            psums[k] = psums.get(k, 0.0) + float(v)
        valid = np.asarray(b["obj_valid"], bool)
        rots.append(np.asarray(L.rotation_error_deg(aux["dq"], b["dq"], reduce=False))[valid])
        n += 1
    if total is None:
        raise ConfigError("grad_balance: no batches")
    names = [t for t in TERMS if t in total]
    modules = sorted(total[names[0]].keys())
    norms = {m: {t: float(jnp.linalg.norm(_flat(total[t][m]))) / n for t in names} for m in modules}
    motion = {m: jax.tree.map(jnp.add, total["translation"][m], total["rotation"][m]) for m in modules}
    aux = [t for t in names if t not in ("translation", "rotation")]
    encoder = [m for m in modules if norms[m]["translation"] + norms[m]["rotation"] > 0
               and any(norms[m][t] > 0 for t in aux)]
    cosine = {}
    for t in aux:
        a = _flat({m: motion[m] for m in encoder})
        c = _flat({m: total[t][m] for m in encoder})
        den = float(jnp.linalg.norm(a) * jnp.linalg.norm(c))
        cosine[t] = float(a @ c) / den if den > 0 else float("nan")
    return dict(terms=names, modules=norms, cosine=cosine, encoder=encoder,
                losses={t: v / n for t, v in sums.items()}, model_parts={k: v / n for k, v in psums.items()},
                rot_deg=float(np.mean(np.concatenate(rots))), rotation_loss=tcfg.rotation_loss, batches=n)


def rotation_slope(theta_deg: float, rotation: str = "paper") -> float:
    """d/dtheta of the rotation term at an error of theta degrees, per radian: 'paper' (1 - <dq, dq*>^2 =
    sin^2(theta/2)) sin(theta) / 2; 'sin' (|sin(theta/2)|) cos(theta/2) / 2 (`losses.motion_terms`)."""
    t = math.radians(theta_deg)
    return math.sin(t) / 2.0 if rotation == "paper" else math.cos(t / 2.0) / 2.0


def format_table(res: dict) -> str:
    names = res["terms"]
    lines = ["| module | " + " | ".join(f"{t} norm (share)" for t in names) + " |", "|---|" + "---|" * len(names)]
    for m, row in res["modules"].items():
        tot = sum(row.values())
        cells = [f"{row[t]:.3g} ({row[t] / tot:.2f})" if tot > 0 else "0" for t in names]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "losses (weighted, mean over batches): " + ", ".join(f"{t} {v:.4g}" for t, v in res["losses"].items()),
              "shared encoder (" + ", ".join(res["encoder"]) + "): cosine with the motion gradient: "
              + (", ".join(f"{t} {c:+.3f}" for t, c in res["cosine"].items()) or "no auxiliary term")]
    if "rot_deg" in res:
        lines.append(f"rotation error {res['rot_deg']:.2f} deg: the rotation term's slope there is "
                     f"{rotation_slope(res['rot_deg'], res.get('rotation_loss', 'paper')):.3f} per radian "
                     f"({res.get('rotation_loss', 'paper')} form; the L1 translation term's: 1 per metre)")
    return "\n".join(lines)


def main(argv=None) -> None:
    from envs.dataset import Dataset
    from envs.fileio import write_json_atomic
    from experiments import train as T
    from experiments.runs import load_run
    from gphys_jax import train as train_lib
    from gphys_jax.train import model_batch
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True, help="an experiments.train workdir")
    p.add_argument("--data", default="", help="dataset folder (default: the run's config.data.path)")
    p.add_argument("--init", action="store_true", help="the model at its initialisation, not the checkpoint")
    p.add_argument("--batches", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=0, help="default: the run's train.batch_size")
    p.add_argument("--views", type=int, default=0, help="default: the run's train.num_views")
    p.add_argument("--out", default="")
    a = p.parse_args(argv)
    if a.batches < 1:
        raise ConfigError(f"--batches must be at least 1, got {a.batches}")
    run = load_run(a.checkpoint)
    config = run.config
    tcfg = T.build_train_config(config)
    params = run.params
    if a.init:
        params = train_lib.create_train_state(params.config, tcfg, int(config.seed)).params
    ds = Dataset(a.data or config.data.path, "train")
    B = a.batch_size or int(config.train.batch_size)
    V = a.views or int(config.train.num_views)
    it = ds.batches(B, V, rng_seed=int(config.seed), shuffle=True,
                    with_view=train_lib.needs_view(params.config, tcfg))
    batches = [model_batch(next(it)) for _ in range(a.batches)]
    res = grad_balance(params, batches, tcfg)
    res.update(checkpoint=a.checkpoint, step=None if a.init else run.step, init=a.init, batch_size=B, views=V)
    print(f"{a.checkpoint} ({'initialisation' if a.init else f'step {run.step}'}), {a.batches} batches of {B}, {V} views")
    print(format_table(res))
    if a.out:
        write_json_atomic(a.out, res)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    from envs import cli
    cli.run_main(main, sys.argv[1:])
