"""Where a training step's work goes (or one MPC planning step's, `--plan`): FLOPs and convolution
memory traffic per module, and the roofline bound they put on examples/s on a given card. Runs on
any machine (nothing is executed: the step is traced and lowered, not run), so it answers "can this
model reach 1,000 ex/s on an H100 at all, and which layers stand in the way" before a GPU is at
hand. `--fused` also compiles the step on this machine's backend and counts every kernel's traffic
as that backend fused it (`fused_bytes`; on a GPU machine with `--backend default`, the GPU's).

    python benchmarks/flops.py --out flops.json                      # paper_1obj, batch 8, all four kinds
    python benchmarks/flops.py --kinds ours --batch 32 --card h200
    python benchmarks/flops.py --kinds ours --set model.det_features=16 --fused   # a leaner variant
    python benchmarks/flops.py --kinds ours --plan 1024x5 --config experiments/configs/paper_2obj.py  # one MPC step
    python benchmarks/flops.py --small                               # tiny config (seconds)
    python benchmarks/flops.py --kinds ours --fused --backend default # on a GPU: traffic as the GPU fuses it

Method. The step is exactly `gphys_jax.train.make_train_step` on `bench_train.synthetic_batch`
(the model and loss `experiments.train` builds from the config), traced with XLA's own convolutions
(`nets.conv3d` impl 'xla', XLA's 3D convs; the folded 2D convs 'auto' picks are switched off). Every
`conv_general_dilated` and `dot_general` in its jaxpr (forward, and the transposes that form the
backward pass) is counted:
  flops   2 x the multiply-adds that touch real input: for each spatial axis, the (output, tap)
          pairs whose input index lands on the input (not on padding, nor on a hole of an lhs
          dilation, which is how a transposed conv's input gradient is written). That is the work a
          perfect kernel must do; a strided conv's input gradient counted naively would be 8x this.
  bytes   the op's input, kernel and output at their dtype (a dilated input at its stored size):
          the traffic of the op run on its own, before any fusion with neighbours.
and attributed to the Flax module named in its name stack (unet2d, view3d, agg3d, detector,
view_decoder, dynamics, ...), forward or backward. Elementwise work (norms, ReLUs, the optimizer),
gathers (unprojection, crops) and the reductions are not in these counts; XLA's own cost analysis of
the whole lowered step (`Lowered.cost_analysis`, unoptimised HLO: before fusion, so its bytes are an
upper bound) is printed beside them as an independent total.

Roofline. Per op, time >= max(flops / peak, bytes / bandwidth) with the card's dense tensor-core
peak for the compute dtype (f32 counts at TF32, which XLA uses for f32 convs and matmuls on
Hopper by default) and its HBM bandwidth. The sum over ops is a lower bound on the step time for
a kernel-per-op execution (fusion can beat it only on the bytes side); batch / bound is an upper
bound on examples/s. Real small-channel 3D convs run far below both peaks; the point of the table is
which modules dominate and whether the aim is within reach, not a prediction of the measured figure.
Card figures are the vendors' data-sheet numbers (SXM parts). Every byte count charges a kernel its
whole operands, so it is an upper estimate of HBM traffic: caches serve repeated reads (the four
bilinear corners an unprojection gathers from one feature map, for instance).
"""
from __future__ import annotations

import argparse
import os
import re
import sys
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# dense peaks (FLOP/s) and HBM bandwidth (B/s), SXM data sheets
CARDS = {
    "h100": dict(name="H100 SXM", tf32=495e12, bf16=989e12, hbm=3.35e12),
    "h200": dict(name="H200 SXM", tf32=495e12, bf16=989e12, hbm=4.8e12),
}


def _valid_pairs(n_in: int, n_out: int, k: int, stride: int, pad_lo: int, lhs_dil: int, rhs_dil: int) -> int:
    """Number of (output index, kernel tap) pairs along one axis whose input index falls on a real
    input element: i = o * stride + t * rhs_dil - pad_lo, in [0, (n_in - 1) * lhs_dil] and a
    multiple of lhs_dil."""
    o = np.arange(n_out)[:, None]
    t = np.arange(k)[None, :]
    i = o * stride + t * rhs_dil - pad_lo
    ok = (i >= 0) & (i <= (n_in - 1) * lhs_dil) & (i % lhs_dil == 0)
    return int(ok.sum())


def conv_cost(lhs_shape, rhs_shape, out_shape, params, itemsize: int) -> tuple[float, float]:
    """(flops, bytes) of one `lax.conv_general_dilated` from its shapes and params (see module doc)."""
    dn = params["dimension_numbers"]
    lhs_spec, rhs_spec, out_spec = dn.lhs_spec, dn.rhs_spec, dn.out_spec
    spatial = len(lhs_spec) - 2
    strides = params["window_strides"]
    lhs_dil = params.get("lhs_dilation") or (1,) * spatial
    rhs_dil = params.get("rhs_dilation") or (1,) * spatial
    pads = params["padding"]
    bgc = int(params.get("batch_group_count", 1))
    pairs = 1
    for d in range(spatial):
        pairs *= _valid_pairs(lhs_shape[lhs_spec[2 + d]], out_shape[out_spec[2 + d]], rhs_shape[rhs_spec[2 + d]],
                              strides[d], pads[d][0], lhs_dil[d], rhs_dil[d])
    n_out = out_shape[out_spec[0]]
    f_out = out_shape[out_spec[1]]
    c_in = rhs_shape[rhs_spec[1]]                 # input features per group (kernel's in-dim)
    macs = n_out * f_out * c_in * pairs * bgc     # batch groups: each output sums over its group's batch
    nbytes = itemsize * (np.prod(lhs_shape) + np.prod(rhs_shape) + np.prod(out_shape))
    return 2.0 * macs, float(nbytes)


def dot_cost(lhs_shape, rhs_shape, out_shape, params, itemsize: int) -> tuple[float, float]:
    """(flops, bytes) of one `lax.dot_general`: 2 x prod(output) x prod(contracting dims)."""
    (lc, _), _ = params["dimension_numbers"]
    k = int(np.prod([lhs_shape[i] for i in lc])) if lc else 1
    nbytes = itemsize * (np.prod(lhs_shape) + np.prod(rhs_shape) + np.prod(out_shape))
    return 2.0 * float(np.prod(out_shape)) * k, float(nbytes)


def _sub_jaxprs(eqn):
    """(jaxpr, multiplicity) for every sub-program of an equation (pjit, custom_vjp, remat, cond
    branches, scan / while bodies; a scan body counts `length` times, a while body once)."""
    mult = int(eqn.params.get("length", 1)) if eqn.primitive.name == "scan" else 1
    for v in eqn.params.values():
        for x in (v if isinstance(v, (tuple, list)) else (v,)):
            if hasattr(x, "jaxpr") and hasattr(x, "consts"):
                yield x.jaxpr, mult
            elif hasattr(x, "eqns"):
                yield x, mult


# path elements of a compiled op_name that are control flow, not modules ('.../while/body/closed_call/...')
_CONTROL = {"while", "body", "cond", "closed_call", "core_call", "eval_jaxpr", "remat", "checkpoint", "scan", "pjit", "custom_jvp_call",
            "custom_vjp_call", "custom_vjp_call_jaxpr"}


def module_of(name_stack: str) -> tuple[str, str]:
    """('fwd' | 'bwd', module) from a name stack such as
    'transpose(jvp(GeometryAwareNet.scene))/view3d/down0/conv': the first path element after the
    transforms (a Flax submodule). Ops outside any submodule go to the innermost method named in the
    transforms ('scene (glue)': e.g. unprojection), else to the innermost named jitted function
    ('crop'), else to '(outside modules)': in a train step the loss and the optimizer, in a plan the
    rollout's warps and scene composition."""
    phase = "bwd" if "transpose(" in name_stack else "fwd"
    parts = [p for p in name_stack.split("/") if p and p not in _CONTROL and not re.fullmatch(r"branch_\d+", p)]
    mods = [p for p in parts if "(" not in p and "." not in p]
    if mods:
        return phase, mods[0]
    meth = re.findall(r"\w+\.(\w+)", name_stack)
    if meth:
        return phase, f"{meth[-1]} (glue)"
    fns = [f for f in re.findall(r"jit\((\w+)\)", name_stack) if not f.startswith("_")]
    return phase, (fns[-1] if fns else "(outside modules)")


def equations(closed_jaxpr):
    """(equation, multiplicity) for every equation of a closed jaxpr and, recursively, of its
    sub-programs (`_sub_jaxprs`: an equation inside a scan body of length n has multiplicity n)."""
    def walk(jaxpr, mult):
        for e in jaxpr.eqns:
            yield e, mult
            for sub, m in _sub_jaxprs(e):
                yield from walk(sub, mult * m)

    yield from walk(closed_jaxpr.jaxpr, 1)


def count_ops(closed_jaxpr) -> list[tuple[str, str, str, float, float, int]]:
    """One (phase, module, primitive, flops, bytes, multiplicity) per conv / dot op of a closed
    jaxpr, recursively (an op inside a scan body of length n has multiplicity n)."""
    out = []
    for e, mult in equations(closed_jaxpr):
        name = e.primitive.name
        if name in ("conv_general_dilated", "dot_general"):
            shapes = [v.aval.shape for v in e.invars] + [e.outvars[0].aval.shape]
            item = np.dtype(e.outvars[0].aval.dtype).itemsize
            fl, by = (conv_cost if name.startswith("conv") else dot_cost)(*shapes, e.params, item)
            out.append(module_of(str(e.source_info.name_stack)) + (name, fl, by, mult))
    return out


def roofline_s(flops: float, nbytes: float, card: dict, dtype: str) -> float:
    """Seconds for one op on the card at its peaks: max(compute, memory)."""
    peak = card["bf16"] if dtype == "bf16" else card["tf32"]
    return max(flops / peak, nbytes / card["hbm"])


def _module_rows(ops, card: dict, dtype: str) -> tuple[list[dict], float]:
    """`count_ops` output summed per (module, phase), the op-by-op roofline time included; rows
    sorted by that time, and the total time."""
    per = defaultdict(lambda: dict(flops=0.0, bytes=0.0, n_ops=0, roof_s=0.0))
    for phase, mod, _prim, fl, by, mult in ops:
        r = per[(mod, phase)]
        r["flops"] += mult * fl
        r["bytes"] += mult * by
        r["n_ops"] += mult
        r["roof_s"] += mult * roofline_s(fl, by, card, dtype)
    rows = [dict(module=m, phase=p, **v) for (m, p), v in sorted(per.items(), key=lambda kv: -kv[1]["roof_s"])]
    return rows, sum(r["roof_s"] for r in rows)


def _kind_config(config, kind: str, dtype: str):
    """A copy of `config` for one model kind at one compute dtype ('f32' | 'bf16')."""
    config = config.copy_and_resolve_references()
    config.model.kind = kind
    config.model.compute_dtype = "bfloat16" if dtype == "bf16" else "float32"
    return config


def _xla_convs(config):
    """`config` with the model's 3D convs traced as XLA's 3D convolutions (one conv op per 3D conv, named as
    such) on every backend (model.conv_impl_cpu = conv_impl_gpu = 'xla'), not as the folded 2D convs that
    'auto' picks on the CPU and, for F >= 16, on a GPU (their explicit x padding would count taps on padding
    as work)."""
    config.model.conv_impl_cpu = config.model.conv_impl_gpu = "xla"
    return config


def _cost(analysis) -> dict:
    """XLA's cost analysis as one dict (some JAX versions return a one-element list)."""
    return analysis[0] if isinstance(analysis, (list, tuple)) else (analysis or {})


def trace_step(config, kind: str, dtype: str, B: int, seed: int = 0):
    """(closed jaxpr, jax Lowered) of the train step `experiments.train` builds for `kind` at batch
    B, with XLA's convolutions; only shapes are made (jax.eval_shape), nothing runs."""
    import jax
    from benchmarks.bench_train import synthetic_batch
    from experiments.train import build_model_config, build_train_config
    from gphys_jax import train as train_lib

    config = _xla_convs(_kind_config(config, kind, dtype))
    config.train.batch_size = B
    mcfg, tcfg = build_model_config(config), build_train_config(config)
    with_view = train_lib.needs_view(mcfg, tcfg)
    state = jax.eval_shape(lambda: train_lib.create_train_state(mcfg, tcfg, seed))
    step = train_lib.make_train_step(tcfg)
    batch = train_lib.model_batch(synthetic_batch(config, B, with_view, seed))
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), batch)
    return jax.make_jaxpr(step)(state, batch), step.lower(state, batch)


def analyse(config, kind: str, dtype: str, B: int, card: dict, seed: int = 0, fused: bool = False,
            top_n: int = 30) -> dict:
    """Count the train step of one model kind (module doc): per-(module, phase) rows, totals, the
    op-by-op roofline step time and examples/s bound, and XLA's own whole-step counts. With `fused`,
    also `fused_traffic` of the same lowered step under the key 'fused'."""
    cj, lowered = trace_step(config, kind, dtype, B, seed)
    xla = _cost(lowered.cost_analysis())
    rows, tot_t = _module_rows(count_ops(cj), card, dtype)
    res = dict(kind=kind, precision=dtype, batch=B, card=card["name"], rows=rows,
               conv_dot_flops=sum(r["flops"] for r in rows), conv_dot_bytes=sum(r["bytes"] for r in rows),
               roofline_step_s=tot_t, roofline_examples_per_s=B / tot_t if tot_t > 0 else float("inf"),
               xla_flops=float(xla.get("flops", float("nan"))),
               xla_bytes_unfused=float(xla.get("bytes accessed", float("nan"))))
    if fused:
        res["fused"] = dict(kind=kind, precision=dtype, **fused_traffic(lowered, B, card, top_n))
    return res


def analyse_plan(config, kind: str, N: int, H: int, card: dict, seed: int = 0, dtype: str = "f32") -> dict:
    """Count one MPC planning step (`gphys_jax.mpc.plan`, random shooting, all N candidates at once,
    `gphys_jax.rollout` over H pushes) for the model `config` builds (`experiments.train`), from the
    state `perceive` gives on one synthetic observation (shapes only: nothing runs). Perception is not
    in the count. Returns the same fields as `analyse` (rows by module; roofline bound per step)."""
    import jax
    import jax.numpy as jnp
    from benchmarks.bench_train import synthetic_batch
    from experiments.train import build_model_config
    from gphys_jax import mpc
    from gphys_jax import model as M
    from gphys_jax.unroll import rollout

    config = _xla_convs(_kind_config(config, kind, dtype))
    mcfg = build_model_config(config)
    params = jax.eval_shape(lambda: M.init_params(mcfg, jax.random.key(seed)))
    b = synthetic_batch(config, 1, False, seed)
    obs = {k: jax.ShapeDtypeStruct(np.shape(v)[1:], np.asarray(v).dtype) for k, v in b.items()
           if k in ("rgb", "depth", "K", "T_wc", "obj_pos", "obj_quat", "obj_valid", "obj_box")}
    state = jax.eval_shape(lambda p, o: jax.tree.map(lambda x: x[0], M.perceive_batch(
        p, {k: v[None] for k, v in o.items()})[0]), params, obs)
    O = int(config.data.n_objects)
    goal = jnp.zeros((O, 2), jnp.float32)
    pcfg = mpc.PlannerConfig(num_candidates=N, horizon=H, method="random", rollout_chunk=0)
    cj = jax.make_jaxpr(lambda p, st, k: mpc.plan(rollout, p, st, goal, k, pcfg))(
        params, state, jax.random.key(0))
    rows, tot_t = _module_rows(count_ops(cj), card, dtype)
    return dict(kind=kind, precision=dtype, N=N, H=H, objects=O, card=card["name"], rows=rows,
                conv_dot_flops=sum(r["flops"] for r in rows), conv_dot_bytes=sum(r["bytes"] for r in rows),
                roofline_step_s=tot_t)


_DTYPE_BYTES = dict(pred=1, s8=1, u8=1, s16=2, u16=2, f16=2, bf16=2, s32=4, u32=4, f32=4, s64=8, u64=8, f64=8, c64=8)
_SHAPE = re.compile(r"\b(pred|s8|u8|s16|u16|f16|bf16|s32|u32|f32|s64|u64|f64|c64)\[([\d,]*)\]")
_FREE_OPS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
             "replica-id", "iota"}


def _shape_bytes(text: str) -> int:
    return sum(_DTYPE_BYTES[t] * int(np.prod([int(d) for d in dims.split(",") if d] or [1]))
               for t, dims in _SHAPE.findall(text))


def _matching(text: str, i: int) -> int:
    """Index one past the parenthesis closing the one at text[i]."""
    depth = 0
    for j in range(i, len(text)):
        depth += {"(": 1, ")": -1}.get(text[j], 0)
        if depth == 0:
            return j + 1
    return len(text)


def _computations(hlo_text: str) -> tuple[dict, str]:
    """{computation name: [instruction lines]} of an HLO module's text, and the ENTRY's name."""
    comps, entry, cur = {}, None, None
    for ln in hlo_text.splitlines():
        if ln and not ln[0].isspace() and ln.rstrip().endswith("{") and (ln.startswith("%") or ln.startswith("ENTRY")):
            head = ln[6:] if ln.startswith("ENTRY ") else ln
            cur = head.split(" ", 1)[0].lstrip("%")
            comps[cur] = []
            if ln.startswith("ENTRY "):
                entry = cur
        elif ln.startswith("}"):
            cur = None
        elif cur is not None:
            comps[cur].append(ln.strip())
    if entry is None:
        raise ValueError("no ENTRY computation in this HLO text")
    return comps, entry


# ops that run the computations they name rather than being one kernel: counted through their bodies
_CALLERS = {"call": ("to_apply",), "while": ("condition", "body"), "conditional": ("branch_computations",
            "true_computation", "false_computation")}


def fused_bytes(hlo_text: str, with_names: bool = False) -> list[tuple]:
    """(phase, module, opcode, bytes, op_name) for every kernel of a compiled module (with `with_names`,
    the kernel's HLO instruction name first: what a profiler trace calls it, `profile_step.py`)
    (`Compiled.as_text()`): its result plus its operands, at their stored shapes, i.e. the traffic of
    the program as that backend fused it (an upper estimate: caches serve repeated reads). Kernels are
    the ENTRY computation's instructions, and those of the computations it runs through `call`
    (e.g. a GPU's command buffers), `while` and `conditional` (each body counted once, every branch
    counted). Ops that move nothing (parameters, constants, tuples, bitcasts) are skipped; a
    custom call's trailing u8 result (a cuDNN / cuBLAS workspace) is not counted as traffic."""
    comps, entry = _computations(hlo_text)
    out = []

    def walk(comp: str, depth: int = 0):
        if depth > 16:
            raise ValueError(f"HLO computations nested too deep at {comp!r}")
        shapes = {}
        for ln in comps.get(comp, ()):
            if ln.startswith("ROOT "):
                ln = ln[5:]
            if not ln.startswith("%") or " = " not in ln:
                continue
            name, rest = ln[1:].split(" = ", 1)
            if rest.startswith("("):
                k = _matching(rest, 0)
                shape, rest = rest[:k], rest[k:].lstrip()
            else:
                shape, _, rest = rest.partition(" ")
            op = rest[:rest.index("(")] if "(" in rest else rest
            nb = _shape_bytes(shape)
            if op == "custom-call" and shape.startswith("("):
                last = _SHAPE.findall(shape)[-1:]
                if last and last[0][0] == "u8":     # the workspace: scratch, not data
                    nb -= _shape_bytes(f"u8[{last[0][1]}]")
            shapes[name] = nb
            if op in _FREE_OPS or "(" not in rest:
                continue
            if op in _CALLERS:
                for attr in _CALLERS[op]:
                    m = re.search(attr + r"=\{?([^},]+(?:, *%[^},]+)*)\}?", rest)
                    for sub in re.findall(r"%?([\w.\-]+)", m.group(1)) if m else ():
                        walk(sub, depth + 1)
                continue
            i = rest.index("(")
            operands = re.findall(r"%([\w.\-]+)", rest[i:_matching(rest, i)])
            nbytes = shapes[name] + sum(shapes.get(o, 0) for o in operands)
            m = re.search(r'op_name="([^"]*)"', rest)
            stack = op_name = m.group(1) if m else ""
            parts = stack.split("/")[1:] if stack.startswith("jit(") else stack.split("/")
            if parts and "(" not in parts[-1]:
                parts = parts[:-1]                  # the primitive's own name ends an op_name
            stack = "/".join(parts)
            where = module_of(stack) if op_name else ("-", "(no op_name: compiler-made)")
            out.append(((name,) if with_names else ()) + where + (op, nbytes, op_name))

    walk(entry)
    return out


def fused_traffic(lowered, B: int, card: dict, top_n: int = 30) -> dict:
    """Compile a lowered step (`trace_step`) on this machine's backend and count its kernels' traffic
    (`fused_bytes`) per (module, phase); with the total, the time the card's HBM needs just to move
    it, and the `top_n` largest kernels. The fusion is this backend's (CPU here): a GPU fuses
    differently, so read it as an estimate."""
    compiled = lowered.compile()
    per = defaultdict(lambda: dict(bytes=0, n_kernels=0))
    kernels = fused_bytes(compiled.as_text())
    for phase, mod, _op, nb, _name in kernels:
        per[(mod, phase)]["bytes"] += nb
        per[(mod, phase)]["n_kernels"] += 1
    rows = [dict(module=m, phase=p, **v) for (m, p), v in sorted(per.items(), key=lambda kv: -kv[1]["bytes"])]
    total = sum(r["bytes"] for r in rows)
    ca = _cost(compiled.cost_analysis())
    top = [dict(phase=k[0], module=k[1], op=k[2], bytes=k[3], op_name=k[4])
           for k in sorted(kernels, key=lambda k: -k[3])[:top_n]]
    return dict(batch=B, rows=rows, fused_bytes=total, top_kernels=top,
                xla_bytes_fused=float(ca.get("bytes accessed", float("nan"))),
                hbm_step_s=total / card["hbm"], hbm_examples_per_s=B * card["hbm"] / total if total else float("inf"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default=None, help="experiments config (default paper_1obj; --small: tiny)")
    p.add_argument("--kinds", default="ours,ours-depth,xyz,2d-multiview")
    p.add_argument("--batch", type=int, default=None, help="default 8 (--small: 2)")
    p.add_argument("--dtypes", default="f32,bf16")
    p.add_argument("--card", default="h100", choices=sorted(CARDS))
    p.add_argument("--small", action="store_true")
    p.add_argument("--fused", action="store_true",
                   help="also compile the step here and count each kernel's traffic after fusion (about 1 min per row)")
    p.add_argument("--backend", default="cpu", choices=("cpu", "default"),
                   help="cpu (default: tracing needs no device), or JAX's default backend, so that --fused "
                        "counts the traffic as a GPU compiles the step")
    p.add_argument("--plan", default="", metavar="NxH[,NxH...]",
                   help="count MPC planning steps instead of the train step, e.g. 1024x5,4096x5")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. --set model.det_features=16 (repeatable)")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    if args.backend == "cpu":
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from envs.cli import ConfigError, apply_override, load_config_file
    from envs.fileio import write_json_atomic
    from gphys_jax.model import MODEL_KINDS

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg_path = args.config or os.path.join(here, "experiments", "configs", "tiny.py" if args.small else "paper_1obj.py")
    config, _ = load_config_file(cfg_path)
    for kv in args.set:
        key, eq, val = kv.partition("=")
        if not eq:
            raise SystemExit(f"--set wants KEY=VALUE, got {kv!r}")
        try:
            apply_override(config, key, val)
        except ConfigError as e:
            raise SystemExit(str(e)) from None
    B = args.batch or (2 if args.small else 8)
    card = CARDS[args.card]
    print(f"config {os.path.basename(cfg_path)}: {config.train.num_views} views of {tuple(config.data.image_size)}, "
          f"grid {tuple(config.data.grid_shape)}, batch {B}; roofline on {card['name']} "
          f"(TF32 {card['tf32'] / 1e12:.0f}, BF16 {card['bf16'] / 1e12:.0f} TFLOP/s, HBM {card['hbm'] / 1e12:.2f} TB/s)")
    res = dict(config=cfg_path, overrides=list(args.set), batch=B, card=card, jax=jax.__version__, backend=jax.default_backend(),
               device=str(jax.devices()[0]), results=[])
    if args.plan:
        for kind in [k for k in args.kinds.split(",") if k]:
            for nh in [x for x in args.plan.split(",") if x]:
                try:
                    N, H = (int(v) for v in nh.lower().split("x"))
                except ValueError:
                    raise SystemExit(f"--plan wants NxH, e.g. 1024x5; got {nh!r}") from None
                for dt in [d for d in args.dtypes.split(",") if d]:
                    r = analyse_plan(config, kind, N, H, card, dtype=dt)
                    res["results"].append(r)
                    print(f"\n{kind} {dt} plan N={N} H={H} ({r['objects']} object(s)): "
                          f"{r['conv_dot_flops'] / 1e12:.3f} TFLOP, conv I/O {r['conv_dot_bytes'] / 1e9:.2f} GB; "
                          f"roofline >= {r['roofline_step_s'] * 1e3:.2f} ms; at 50 TFLOP/s "
                          f"{r['conv_dot_flops'] / 50e12 * 1e3:.1f} ms")
                    for row in r["rows"][:6]:
                        print(f"  {row['module']:<16} {row['phase']:<5} {row['n_ops']:>6} ops "
                              f"{row['flops'] / 1e9:>10.1f} GFLOP {row['bytes'] / 1e9:>8.2f} GB")
        if args.out:
            write_json_atomic(args.out, dict(res, complete=True))
            print(f"\nwrote {args.out}")
        return res
    for kind in [k for k in args.kinds.split(",") if k]:
        if kind not in MODEL_KINDS:
            raise SystemExit(f"unknown kind {kind!r}; kinds: {sorted(MODEL_KINDS)}")
        for dt in [d for d in args.dtypes.split(",") if d]:
            r = analyse(config, kind, dt, B, card, fused=args.fused)
            res["results"].append(r)
            print(f"\n{kind} {dt}: conv+dot {r['conv_dot_flops'] / B / 1e9:.2f} GFLOP/example "
                  f"(XLA's whole-step count {r['xla_flops'] / B / 1e9:.2f}), conv+dot I/O "
                  f"{r['conv_dot_bytes'] / B / 1e6:.1f} MB/example; roofline step >= "
                  f"{r['roofline_step_s'] * 1e3:.3f} ms -> <= {r['roofline_examples_per_s']:,.0f} ex/s")
            print(f"  {'module':<16} {'phase':<5} {'ops':>4} {'GFLOP/ex':>9} {'MB/ex':>8} {'AI F/B':>7} {'roof us':>9} {'share':>6}")
            for row in r["rows"]:
                ai = row["flops"] / row["bytes"] if row["bytes"] else float("inf")
                print(f"  {row['module']:<16} {row['phase']:<5} {row['n_ops']:>4} {row['flops'] / B / 1e9:>9.3f} "
                      f"{row['bytes'] / B / 1e6:>8.2f} {ai:>7.1f} {row['roof_s'] * 1e6:>9.1f} "
                      f"{row['roof_s'] / r['roofline_step_s']:>6.1%}")
            if args.fused:
                fu = r["fused"]
                print(f"  after this backend's fusion ({jax.default_backend()}): {fu['fused_bytes'] / B / 1e6:,.1f} MB/example "
                      f"moved (XLA's count {fu['xla_bytes_fused'] / B / 1e6:,.1f}); HBM alone needs "
                      f"{fu['hbm_step_s'] * 1e3:.2f} ms/step -> <= {fu['hbm_examples_per_s']:,.0f} ex/s")
                print(f"  {'module':<28} {'phase':<5} {'kernels':>7} {'MB/ex':>9} {'share':>6}")
                for row in fu["rows"][:14]:
                    print(f"  {row['module']:<28} {row['phase']:<5} {row['n_kernels']:>7} {row['bytes'] / B / 1e6:>9.1f} "
                          f"{row['bytes'] / fu['fused_bytes']:>6.1%}")
            if args.out:   # after every row, `complete` false until the end (reproduce reruns an unfinished one)
                write_json_atomic(args.out, dict(res, complete=False))
    if args.out:
        write_json_atomic(args.out, dict(res, complete=True))
        print(f"\nwrote {args.out}")
    return res


if __name__ == "__main__":
    main()
