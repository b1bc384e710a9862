"""Scene-encoder speed, JAX vs PyTorch: fwd and fwd+bwd of multi-view RGB-D -> scene memory M.

    python studies/bench_encoder.py --out encoder.json                    # GPU, paper shape
    python studies/bench_encoder.py --out encoder.json --torch-compile    # + torch.compile rows
    python studies/bench_encoder.py --small --out /tmp/enc_small.json     # CPU check, < 1 min
    # locally torch lives in another venv: --torch-site /tmp/tvenv/lib/python3.11/site-packages

The encoder is the 'ours' model's `GeometryAwareNet.scene` up to M (per-view UNet2D over RGB-D at
stride 2 -> unproject + depth occupancy -> per-view UNet3D -> masked view mean -> aggregate UNet3D),
paper shape by default: batch 8, 3 views, 128x128, 64x64x16 grid, F = 32. The PyTorch twin is
benchmarks/torch_twin.py's SceneEncoderTorch (benchmarks/bench_torch.py times the whole training forward,
with the dynamics head, against eager and torch.compile). fwd = M (JAX: jit; torch: no_grad); fwd+bwd = grads of mean(M) w.r.t.
the encoder parameters. bf16 = JAX compute_dtype bfloat16 (f32 params cast inside, f32 M) vs torch
autocast(bfloat16) (f32 params). f32 uses each framework's default GPU math (TF32 convolutions in
both: cuDNN allow_tf32 is torch's default, XLA's default precision allows TF32); the agreement check
runs with TF32 off in both.

Timing: JAX calls blocked with block_until_ready, torch timed with CUDA events (perf_counter on CPU),
cudnn.benchmark on; median of --iters after --warmup calls, alternating between two input sets.
Torch rows: default (symmetric padding=1 strided convs, what one writes in PyTorch; same FLOPs),
'exact' (flax SAME (0, 1) padding via F.pad, the numerically identical model), and channels_last_3d.
Before timing, the JAX parameters are copied into the torch model and M compared on one input
(relative L2 error; f32 expected ~1e-6..1e-5). Prints a table; writes JSON to --out.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.bench_train import look_at  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="")
    p.add_argument("--small", action="store_true", help="tiny shape on the CPU (a check, not a measurement)")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--views", type=int, default=None)
    p.add_argument("--iters", type=int, default=None)
    p.add_argument("--warmup", type=int, default=None)
    p.add_argument("--dtypes", default=None, help="comma list of f32 | bf16 (default both; --small: f32)")
    p.add_argument("--frameworks", default="jax,torch")
    p.add_argument("--torch-variants", default=None,
                   help="comma list of default | exact | channels_last (default all three; --small: default)")
    p.add_argument("--torch-compile", action="store_true", help="also time torch.compile(default variant)")
    p.add_argument("--torch-site", default=os.environ.get("GPHYS_TORCH_SITE", ""),
                   help="a site-packages dir holding torch, appended to sys.path")
    p.add_argument("--no-check", action="store_true", help="skip the JAX/torch agreement check")
    p.add_argument("--check-batch", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def shape_config(small: bool):
    if small:   # 4 cm x 4 cm x 1 cm voxels, real channel counts
        return dict(B=1, V=2, H=32, W=32, lo=(-0.32, -0.32, -0.02), hi=(0.32, 0.32, 0.14), shape=(16, 16, 16),
                    iters=2, warmup=1)
    return dict(B=8, V=3, H=128, W=128, lo=(-0.32, -0.32, -0.02), hi=(0.32, 0.32, 0.14), shape=(64, 64, 16),
                iters=30, warmup=5)


# ----------------------------------------------------------------------------------------------
# inputs (numpy; cameras as in envs: 1 m from (0, 0, 0.1), looking along -z, +y up)


def make_inputs(B, V, H, W, seed):
    rng = np.random.default_rng(seed)
    f = (H / 2) / np.tan(np.deg2rad(45.0) / 2)
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], np.float32)
    Ks = np.broadcast_to(K, (B, V, 3, 3)).copy()
    T = np.zeros((B, V, 4, 4), np.float32)
    for b in range(B):
        for v in range(V):
            az = np.deg2rad(rng.uniform(-90, 90))
            el = np.deg2rad(rng.choice([20.0, 40.0, 60.0]))
            eye = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)]) + [0, 0, 0.1]
            T[b, v] = look_at(eye)
    rgb = rng.uniform(0, 1, (B, V, H, W, 3)).astype(np.float32)
    depth = rng.uniform(0.7, 1.3, (B, V, H, W)).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.1] = 0.0          # no-return pixels
    return rgb, depth, Ks, T


# ----------------------------------------------------------------------------------------------
# JAX


_JAX_CACHE: dict = {}


def jax_encoder(sc, dtype: str, seed: int):
    """-> (encoder params, jitted fwd, jitted fwd+bwd, parameter count); cached per (shape, dtype, seed)."""
    key = (tuple(sorted((k, str(v)) for k, v in sc.items())), dtype, seed)
    if key not in _JAX_CACHE:
        _JAX_CACHE[key] = _jax_encoder(sc, dtype, seed)
    return _JAX_CACHE[key]


def _jax_encoder(sc, dtype: str, seed: int):
    import jax
    import jax.numpy as jnp
    from gphys_jax import geometry as geo
    from gphys_jax.kinds.ours import GeometryAwareNet
    from gphys_jax.model import ModelConfig, init_params

    grid = geo.GridSpec(sc["lo"], sc["hi"], sc["shape"])
    cfg = ModelConfig(kind="ours", grid=grid, image_hw=(sc["H"], sc["W"]), view_prediction=False,
                      compute_dtype="bfloat16" if dtype == "bf16" else "float32")
    params = init_params(cfg, jax.random.PRNGKey(seed)).variables["params"]
    enc = {k: params[k] for k in ("unet2d", "view3d", "agg3d")}
    rest = {k: v for k, v in params.items() if k not in enc}
    net = GeometryAwareNet(cfg)
    dt = cfg.dtype

    def encode(enc, rgb, depth, K, T):
        p = {**rest, **enc}
        if dt != jnp.float32:
            p = jax.tree.map(lambda x: x.astype(dt), p)
        vv = jnp.ones(depth.shape[:2], bool)
        m, _, _ = net.apply({"params": p}, rgb, depth, K, T, vv, method=GeometryAwareNet.scene)
        return m.astype(jnp.float32)          # the detector's outputs are dead code under jit

    fwd = jax.jit(encode)
    # loss = mean(M); the runtime factor `one` (= 1.0) keeps XLA from constant-folding the backward
    # pass of the constant cotangent (it spent seconds doing that on the CPU)
    fwdbwd_ = jax.jit(jax.value_and_grad(lambda e, one, *a: jnp.mean(encode(e, *a)) * one))
    fwdbwd = lambda e, *a: fwdbwd_(e, jnp.float32(1.0), *a)
    n = int(sum(np.prod(x.shape) for x in jax.tree.leaves(enc)))
    return enc, fwd, fwdbwd, n


def time_jax(fn, args_sets, iters, warmup):
    import jax
    for i in range(warmup):
        jax.block_until_ready(fn(*args_sets[i % len(args_sets)]))
    ts = []
    for i in range(iters):
        a = args_sets[i % len(args_sets)]
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), ts


# ----------------------------------------------------------------------------------------------
# PyTorch


def torch_model(sc, variant, device):
    from benchmarks import torch_twin as te
    m = te.SceneEncoderTorch(sc["lo"], sc["hi"], sc["shape"], exact=(variant != "default"),
                             channels_last=(variant == "channels_last"))
    return m.to(device)


def time_torch(step, n_sets, iters, warmup, device):
    import torch
    for i in range(warmup):
        step(i % n_sets)
    ts = []
    cuda = device.type == "cuda"
    if cuda:
        torch.cuda.synchronize()
    for i in range(iters):
        if cuda:
            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            e0.record()
            step(i % n_sets)
            e1.record()
            e1.synchronize()
            ts.append(e0.elapsed_time(e1))
        else:
            t0 = time.perf_counter()
            step(i % n_sets)
            ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), ts


def torch_steps(model, tin, dtype, device):
    import torch
    ac = lambda: torch.autocast(device.type, dtype=torch.bfloat16, enabled=(dtype == "bf16"))
    params = list(model.parameters())

    def fwd(i):
        with torch.no_grad(), ac():
            return model(*tin[i])

    def fwdbwd(i):
        for p in params:
            p.grad = None
        with ac():
            m = model(*tin[i])
        loss = m.float().mean()
        loss.backward()
        return loss

    return fwd, fwdbwd


# ----------------------------------------------------------------------------------------------


def agreement(sc, args, device):
    """Copy the JAX params into the torch model ('exact' variant) and compare M (f32, TF32 off)."""
    import jax
    import torch
    from benchmarks import torch_twin as te
    B = min(args.check_batch, sc["B"])
    rgb, depth, K, T = make_inputs(B, sc["V"], sc["H"], sc["W"], args.seed + 100)
    enc, fwd, _, n_jax = jax_encoder(sc, "f32", args.seed)
    import contextlib
    try:
        prec = jax.default_matmul_precision("highest")     # no TF32 in the reference run
    except Exception:  # noqa: BLE001
        prec = contextlib.nullcontext()
    with prec:
        m_jax = np.asarray(fwd(enc, rgb, depth, K, T))
    tm = torch_model(sc, "exact", device)
    n_t = te.param_count(tm)
    copied = te.load_flax_params(tm, jax.device_get(enc))
    old = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
    torch.backends.cudnn.allow_tf32 = torch.backends.cuda.matmul.allow_tf32 = False
    try:
        with torch.no_grad():
            t = [torch.from_numpy(x).to(device) for x in (rgb, depth, K, T)]
            m_t = tm(*t).permute(0, 2, 3, 4, 1).cpu().numpy()
            # the unprojection step alone, on random features
            f2 = torch.randn(B * sc["V"], 32, sc["H"] // 2, sc["W"] // 2, device=device)
            vox_t, vis_t = tm.unproject(f2, t[2].reshape(-1, 3, 3), t[3].reshape(-1, 4, 4), (sc["H"], sc["W"]))
            occ_t = tm.depth_occupancy(t[1].reshape(-1, sc["H"], sc["W"]), t[2].reshape(-1, 3, 3),
                                       t[3].reshape(-1, 4, 4))
    finally:
        torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = old
    from gphys_jax import geometry as geo
    grid = geo.GridSpec(sc["lo"], sc["hi"], sc["shape"])
    f2j = f2.permute(0, 2, 3, 1).cpu().numpy()
    vox_j = np.asarray(geo.unproject(f2j, K.reshape(-1, 3, 3), T.reshape(-1, 4, 4), grid,
                                     image_hw=(sc["H"], sc["W"])))
    occ_j = np.asarray(geo.depth_occupancy(depth.reshape(-1, sc["H"], sc["W"]), K.reshape(-1, 3, 3),
                                           T.reshape(-1, 4, 4), grid))
    rel = lambda a, b: float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))
    out = {
        "params_jax": n_jax, "params_torch": n_t, "tensors_copied": copied,
        "rel_err_M": rel(m_t, m_jax), "max_abs_err_M": float(np.max(np.abs(m_t - m_jax))),
        "rel_err_unproject": rel(vox_t.permute(0, 2, 3, 4, 1).cpu().numpy(), vox_j),
        "occupancy_mismatch_frac": float(np.mean(occ_t.permute(0, 2, 3, 4, 1).cpu().numpy() != occ_j)),
        "visible_frac": float(vis_t.float().mean()),
        "batch": B,
    }
    return out


def main(argv=None):
    args = parse_args(argv)
    if args.torch_site:
        sys.path.append(args.torch_site)
    sc = shape_config(args.small)
    for k, a in (("B", args.batch), ("V", args.views), ("iters", args.iters), ("warmup", args.warmup)):
        if a is not None:
            sc[k] = a
    if args.small:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    frameworks = [f for f in args.frameworks.split(",") if f]
    dtypes = [d for d in (args.dtypes or ("f32" if args.small else "f32,bf16")).split(",") if d]
    have_torch = False
    if "torch" in frameworks:
        try:
            import torch
            have_torch = True
        except ImportError:
            print("torch not importable: torch rows skipped (pass --torch-site DIR)", file=sys.stderr)
    device = None
    if have_torch:
        device = torch.device("cuda" if torch.cuda.is_available() and not args.small else "cpu")
        torch.backends.cudnn.benchmark = True
        torch.manual_seed(args.seed)

    B, V, H, W = sc["B"], sc["V"], sc["H"], sc["W"]
    res = {"shape": {k: v for k, v in sc.items()}, "jax": jax.__version__, "jax_device": str(jax.devices()[0]),
           "python": platform.python_version(), "rows": []}
    if have_torch:
        res.update(torch=torch.__version__, torch_device=str(device),
                   torch_cudnn_allow_tf32=torch.backends.cudnn.allow_tf32,
                   torch_cuda_device=torch.cuda.get_device_name() if device.type == "cuda" else None)
    print(f"shape: batch {B} x {V} views x {H}x{W} -> grid {sc['shape']}; JAX {jax.__version__} on "
          f"{jax.devices()[0]}" + (f"; torch {torch.__version__} on {device}" if have_torch else ""))

    if have_torch and "jax" in frameworks and not args.no_check:
        t0 = time.time()
        chk = agreement(sc, args, device)
        res["check"] = chk
        print(f"params: JAX {chk['params_jax']:,}  torch {chk['params_torch']:,}  "
              f"({'equal' if chk['params_jax'] == chk['params_torch'] else 'DIFFERENT'}); "
              f"M rel err {chk['rel_err_M']:.2e} (max abs {chk['max_abs_err_M']:.2e}); unproject rel err "
              f"{chk['rel_err_unproject']:.2e}; occupancy mismatch {chk['occupancy_mismatch_frac']:.1e} "
              f"[{time.time() - t0:.1f} s]")
        assert chk["params_jax"] == chk["params_torch"], "parameter counts differ"

    sets = [make_inputs(B, V, H, W, args.seed + i) for i in range(2)]
    rows = res["rows"]
    if "jax" in frameworks:
        import jax.numpy as jnp
        for dt in dtypes:
            enc, fwd, fwdbwd, n = jax_encoder(sc, dt, args.seed)
            dev_sets = [(enc,) + tuple(jnp.asarray(x) for x in s) for s in sets]
            t0 = time.time()
            jax.block_until_ready(fwd(*dev_sets[0]))
            jax.block_until_ready(fwdbwd(*dev_sets[0]))
            compile_s = time.time() - t0
            f_ms, f_all = time_jax(fwd, dev_sets, sc["iters"], sc["warmup"])
            b_ms, b_all = time_jax(fwdbwd, dev_sets, sc["iters"], sc["warmup"])
            loss, grads = fwdbwd(*dev_sets[0])
            finite = bool(np.isfinite(float(loss)) and all(bool(jnp.all(jnp.isfinite(g)))
                                                           for g in jax.tree.leaves(grads)))
            rows.append(dict(framework="jax", variant="jit", precision=dt, fwd_ms=f_ms, fwdbwd_ms=b_ms,
                             examples_per_s=B / b_ms * 1e3, params=n, compile_s=compile_s, finite=finite,
                             fwd_all=f_all, fwdbwd_all=b_all))
            print(f"  jax {dt}: fwd {f_ms:.2f} ms, fwd+bwd {b_ms:.2f} ms (compile {compile_s:.1f} s)")
    if have_torch:
        variants = [v for v in (args.torch_variants or ("default" if args.small else
                                                         "default,exact,channels_last")).split(",") if v]
        if args.torch_compile:
            variants.append("compile")
        for variant in variants:
            for dt in dtypes:
                base = "default" if variant == "compile" else variant
                model = torch_model(sc, base, device)
                n = sum(p.numel() for p in model.parameters())
                run_model = model
                if variant == "compile":
                    try:
                        run_model = torch.compile(model)
                    except Exception as e:  # noqa: BLE001
                        rows.append(dict(framework="torch", variant=variant, precision=dt, error=repr(e)))
                        continue
                tin = [tuple(torch.from_numpy(x).to(device) for x in s) for s in sets]
                fwd, fwdbwd = torch_steps(run_model, tin, dt, device)
                try:
                    t0 = time.time()
                    fwd(0)
                    fwdbwd(0)
                    setup_s = time.time() - t0
                    f_ms, f_all = time_torch(fwd, len(tin), sc["iters"], sc["warmup"], device)
                    b_ms, b_all = time_torch(fwdbwd, len(tin), sc["iters"], sc["warmup"], device)
                except Exception as e:  # noqa: BLE001  (torch.compile failures surface at the first call)
                    rows.append(dict(framework="torch", variant=variant, precision=dt, error=repr(e)[:500]))
                    print(f"  torch {variant} {dt}: failed: {e!r}"[:300])
                    continue
                loss = fwdbwd(0)
                finite = bool(torch.isfinite(loss)) and all(bool(torch.isfinite(p.grad).all())
                                                            for p in model.parameters() if p.grad is not None)
                rows.append(dict(framework="torch", variant=variant, precision=dt, fwd_ms=f_ms, fwdbwd_ms=b_ms,
                                 examples_per_s=B / b_ms * 1e3, params=n, compile_s=setup_s, finite=finite,
                                 fwd_all=f_all, fwdbwd_all=b_all))
                print(f"  torch {variant} {dt}: fwd {f_ms:.2f} ms, fwd+bwd {b_ms:.2f} ms")
                del model, run_model, tin
                if device.type == "cuda":
                    torch.cuda.empty_cache()

    # ratios: JAX over the torch default variant (> 1: JAX slower)
    ok = [r for r in rows if "error" not in r]
    res["ratios"] = {}
    for dt in dtypes:
        j = [r for r in ok if r["framework"] == "jax" and r["precision"] == dt]
        for r in ok:
            if r["framework"] == "torch" and r["precision"] == dt and j:
                res["ratios"][f"{dt}/{r['variant']}"] = {"fwd": j[0]["fwd_ms"] / r["fwd_ms"],
                                                        "fwdbwd": j[0]["fwdbwd_ms"] / r["fwdbwd_ms"]}
    print()
    print(f"{'framework':<10} {'variant':<14} {'prec':<5} {'fwd ms':>9} {'fwd+bwd ms':>11} {'ex/s':>9} "
          f"{'JAX/this fwd':>13} {'JAX/this f+b':>13} {'finite':>7}")
    for r in rows:
        if "error" in r:
            print(f"{r['framework']:<10} {r['variant']:<14} {r['precision']:<5} error: {r['error'][:60]}")
            continue
        rt = res["ratios"].get(f"{r['precision']}/{r['variant']}") if r["framework"] == "torch" else None
        rs = f"{rt['fwd']:>13.2f} {rt['fwdbwd']:>13.2f}" if rt else f"{'':>13} {'':>13}"
        print(f"{r['framework']:<10} {r['variant']:<14} {r['precision']:<5} {r['fwd_ms']:>9.2f} "
              f"{r['fwdbwd_ms']:>11.2f} {r['examples_per_s']:>9.1f} {rs} {str(r['finite']):>7}")
    if args.out:
        from envs.fileio import write_json_atomic
        write_json_atomic(args.out, dict(res, complete=True))   # `complete`: experiments.reproduce skips it
        print(f"wrote {args.out}")
    return res


if __name__ == "__main__":
    main()
