"""Do odd input-channel counts cost the model's 3D convolutions their tensor-core kernels?

    python studies/bench_conv.py --out /tmp/bench_conv.json          # GPU: the model's shapes
    python studies/bench_conv.py --small --out /tmp/bench_conv.json  # quick CPU run (tiny shapes)

The model's convs with input channels that are not a multiple of 8: the dynamics head's first conv
(F + 4 = 36 channels with the paper config's F = 32; 20 with bench_mpc's F = 16; 16^3 crops, stride 1,
inference over N = 2,048 crops = 1,024 candidates x 2 objects, as in one MPC step) and the first
conv of both 3D towers (F2 + 1 = 33 channels: features + occupancy or + seen; 64x64x16, batch 24 =
8 examples x 3 views for view3d; forward + backward, as in training). Each is timed as is and with
its input zero-padded to the next multiple of 8 and of 16 (kernel zero-padded to match: the same
numbers: `nets.ConvImpl.pad_channels`, model.conv_pad_channels, which `bench_train.py --pad-channels` turns on end to end), in f32 and bf16,
`nets.conv3d` impl 'xla' (cuDNN on a GPU), jitted, median of --n runs after a warm-up. The pad is inside
the timed function. Prints a table; writes JSON.

    python studies/bench_conv.py --impls xla,xla8,fold --out /tmp/conv_impls.json

instead times every 3^3 conv shape of the paper models that matters (`MODEL_CASES`: ours' train step at batch 32
with 3 views, forward + backward; the dynamics head over 2,048 crops of one 1,024-candidate MPC step, forward) with
each `nets.conv3d` impl named: 'xla' (cuDNN's 3D convolution), 'xla8' (the same, input channels zero-padded to a
multiple of 8), 'fold' (the x axis folded into the batch: one 2D convolution over (y, z) with 3C input channels),
in f32 and bf16; the table gives each impl's time against 'xla' and the FLOP rate.
"""
from __future__ import annotations

import argparse
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.bench_geometry import _time  # noqa: E402  (median seconds after compile + warm-up)
from envs.fileio import write_json_atomic  # noqa: E402
from gphys_jax import nets  # noqa: E402


def _padded(c_in, to):
    return c_in if to == 0 else -(-c_in // to) * to


def case_fn(stride, grad, impl="xla", pad_channels=0):
    """The conv as the model runs it (`nets.conv3d` with `impl`, default 'xla'), jitted; impl 'xla' pads the
    input channels to a multiple of `pad_channels` (> 0); with `grad`, the gradient of a sum of squares with
    respect to input and kernel (forward + backward)."""
    rules = nets.ConvImpl(pad_channels=pad_channels)
    fwd = lambda x, k: nets.conv3d(x, k, (stride,) * 3, impl, rules)  # noqa: E731
    if not grad:
        return jax.jit(fwd)
    return jax.jit(jax.grad(lambda x, k: jnp.sum(fwd(x, k).astype(jnp.float32) ** 2), argnums=(0, 1)))


# (name, input shape [B, X, Y, Z, C], output channels, stride, forward + backward?) for --impls
MODEL_CASES = [
    ("view3d down0 (train, 3 views)", (96, 64, 64, 16, 33), 8, 2, True),
    ("view3d down1 (train)", (96, 32, 32, 8, 8), 16, 2, True),
    ("view3d up3 (train)", (96, 32, 32, 8, 16), 64, 1, True),
    ("agg3d up2 (train)", (32, 16, 16, 4, 32), 64, 1, True),
    ("detector trunk (train)", (32, 64, 64, 16, 32), 32, 1, True),
    ("head conv0 (train)", (32, 16, 16, 16, 36), 32, 1, True),
    ("head conv0 crop+action (MPC 1024)", (2048, 16, 16, 16, 36), 32, 1, False),
    ("head conv0 action part (MPC 1024)", (2048, 16, 16, 16, 4), 32, 1, False),
    ("head conv1 (MPC 1024)", (2048, 16, 16, 16, 32), 32, 2, False),
    ("head conv2 (MPC 1024)", (2048, 8, 8, 8, 32), 64, 2, False),
]
SMALL_CASES = [("tower down0", (2, 16, 16, 4, 33), 8, 2, True), ("head conv0", (64, 8, 8, 8, 36), 32, 1, False)]


def run_impls(impls, cases, n, out, dev):
    rows = []
    key = jax.random.PRNGKey(0)
    for name, shape, c_out, stride, grad in cases:
        c_in = shape[-1]
        outs = [-(-d // stride) for d in shape[1:4]]
        flop = 2 * shape[0] * outs[0] * outs[1] * outs[2] * 27 * c_in * c_out * (3 if grad else 1)
        for dt in (jnp.float32, jnp.bfloat16):
            x = jax.random.normal(key, shape, dt)
            k = (jax.random.normal(key, (3, 3, 3, c_in, c_out)) * 0.05).astype(dt)
            base = None
            for impl in impls:
                if impl == "xla8" and c_in % 8 == 0:
                    continue
                try:
                    fn = case_fn(stride, grad, "xla" if impl == "xla8" else impl, 8 if impl == "xla8" else 0)
                    ms = _time(fn, (x, k), n) * 1e3
                except Exception as e:  # noqa: BLE001  (an impl that fails to compile is a row, not the end)
                    print(f"{name:36s} {jnp.dtype(dt).name:8s} {impl:5s}: failed: {str(e).splitlines()[0][:120]}")
                    continue
                base = ms if base is None else base
                rows.append(dict(case=name, shape=list(shape), c_in=c_in, c_out=c_out, stride=stride, impl=impl,
                                 phase="fwd+bwd" if grad else "fwd", dtype=jnp.dtype(dt).name, ms=ms,
                                 vs_first=base / ms, tflops=flop / ms / 1e9, device=dev))
                print(f"{name:36s} {jnp.dtype(dt).name:8s} {impl:5s}: {ms:9.3f} ms ({base / ms:.2f}x, "
                      f"{flop / ms / 1e9:6.1f} TFLOP/s)", flush=True)
                if out:
                    write_json_atomic(out, dict(device=dev, rows=rows, complete=False))
    print(f"\n| case | phase | dtype | impl | ms | vs {impls[0]} | TFLOP/s |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['phase']} | {r['dtype']} | {r['impl']} | {r['ms']:.3f} | {r['vs_first']:.2f}x "
              f"| {r['tflops']:.1f} |")
    if out:
        write_json_atomic(out, dict(device=dev, rows=rows, complete=True))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None)
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--impls", default="", help="comma list of xla | xla8 | fold: time the model's conv shapes with each")
    args = ap.parse_args()
    if args.impls:
        impls = args.impls.split(",")
        bad = set(impls) - {"xla", "xla8", "fold"}
        if bad:
            ap.error(f"--impls: unknown {sorted(bad)} (xla, xla8, fold)")
        return run_impls(impls, SMALL_CASES if args.small else MODEL_CASES, args.n, args.out, str(jax.devices()[0]))
    if args.small:
        cases = [("head conv0, F=32", (64, 8, 8, 8), 36, 32, 1, False),
                 ("tower conv0", (2, 16, 16, 4), 33, 8, 1, True)]
    else:
        cases = [("head conv0, F=32 (paper config)", (2048, 16, 16, 16), 36, 32, 1, False),
                 ("head conv0, F=16 (bench_mpc)", (2048, 16, 16, 16), 20, 32, 1, False),
                 ("tower conv0 (view3d / agg3d)", (24, 64, 64, 16), 33, 8, 1, True)]
    dev = str(jax.devices()[0])
    rows = []
    key = jax.random.PRNGKey(0)
    for name, shape, c_in, c_out, stride, grad in cases:
        for dt in (jnp.float32, jnp.bfloat16):
            x = jax.random.normal(key, shape + (c_in,), dt)
            k = (jax.random.normal(key, (3, 3, 3, c_in, c_out)) * 0.05).astype(dt)
            base = None
            for to in (0, 8, 16):
                cp = _padded(c_in, to)
                if to == 16 and cp == _padded(c_in, 8):
                    continue                     # padding to 16 is the same as to 8 here
                ms = _time(case_fn(stride, grad, pad_channels=to), (x, k), args.n) * 1e3
                base = ms if to == 0 else base
                rows.append(dict(case=name, shape=list(shape), c_in=c_in, c_padded=cp, c_out=c_out, stride=stride,
                                 phase="fwd+bwd" if grad else "fwd", dtype=jnp.dtype(dt).name, ms=ms,
                                 speedup=base / ms, device=dev))
                print(f"{name:34s} {jnp.dtype(dt).name:8s} C {c_in:3d} -> {cp:3d}: {ms:9.3f} ms "
                      f"({base / ms:.2f}x)", flush=True)
                if args.out:
                    write_json_atomic(args.out, dict(device=dev, rows=rows, complete=False))
    print("\n| case | phase | dtype | C in | padded to | ms | speed-up |\n|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['phase']} | {r['dtype']} | {r['c_in']} | {r['c_padded']} | {r['ms']:.3f} "
              f"| {r['speedup']:.2f}x |")
    if args.out:
        write_json_atomic(args.out, dict(device=dev, rows=rows, complete=True))


if __name__ == "__main__":
    main()
