"""benchmarks/flops.py: its operation counts against closed forms, XLA's own cost analysis, and the
one-to-one correspondence of forward and backward multiply-adds."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import flops
from envs.cli import load_config_file


def _conv(x, k, s):
    return jax.lax.conv_general_dilated(x, k, s, "SAME", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))


X = jax.ShapeDtypeStruct((2, 8, 8, 4, 3), jnp.float32)
K = jax.ShapeDtypeStruct((3, 3, 3, 3, 5), jnp.float32)


def test_same_conv_matches_closed_form_and_xla():
    f = lambda x, k: _conv(x, k, (1, 1, 1))
    (op,) = flops.count_ops(jax.make_jaxpr(f)(X, K))
    # SAME 3-tap, stride 1, n outputs: 3n - 2 (output, tap) pairs land on real input per axis
    closed = 2 * 2 * 5 * 3 * (3 * 8 - 2) * (3 * 8 - 2) * (3 * 4 - 2)
    assert op[3] == closed
    assert op[3] == jax.jit(f).lower(X, K).cost_analysis()["flops"]
    assert op[4] == 4 * (np.prod(X.shape) + np.prod(K.shape) + 2 * 8 * 8 * 4 * 5)


@pytest.mark.parametrize("stride", [(1, 1, 1), (2, 2, 2), (2, 1, 2)])
def test_backward_convs_do_the_forward_work_once_each(stride):
    """The input gradient (written as a conv over an lhs-dilated input) and the kernel gradient each
    need exactly the forward's multiply-adds; counting the dilation holes would give 8x for stride 2."""
    g = jax.grad(lambda x, k: jnp.sum(_conv(x, k, stride) ** 2), argnums=(0, 1))
    ops = flops.count_ops(jax.make_jaxpr(g)(X, K))
    fwd = [o[3] for o in ops if o[0] == "fwd"]
    bwd = [o[3] for o in ops if o[0] == "bwd"]
    assert len(fwd) == 1 and len(bwd) == 2
    assert bwd == [fwd[0], fwd[0]]
    f = lambda x, k: _conv(x, k, stride)
    assert fwd[0] == jax.jit(f).lower(X, K).cost_analysis()["flops"]


def test_dot_and_scan_multiplicity():
    a = jax.ShapeDtypeStruct((4, 6, 7), jnp.float32)
    b = jax.ShapeDtypeStruct((4, 7, 9), jnp.float32)
    (op,) = flops.count_ops(jax.make_jaxpr(lambda a, b: jnp.einsum("bij,bjk->bik", a, b))(a, b))
    assert op[3] == 2 * 4 * 6 * 9 * 7

    def scanned(a, b):
        return jax.lax.scan(lambda c, _: (c, jnp.einsum("bij,bjk->bik", a, b)), 0.0, None, length=5)[1]
    (op,) = flops.count_ops(jax.make_jaxpr(scanned)(a, b))
    assert op[5] == 5


def test_module_of_name_stacks():
    assert flops.module_of("transpose(jvp(GeometryAwareNet.scene))/view3d/down0/conv") == ("bwd", "view3d")
    assert flops.module_of("jvp(GeometryAwareNet.dyn)/dynamics/fc") == ("fwd", "dynamics")
    assert flops.module_of("") == ("fwd", "(outside modules)")
    assert flops.module_of("jvp(GeometryAwareNet.scene)") == ("fwd", "scene (glue)")
    # compiled op_names carry control flow: a scan's body is still the module inside it
    assert flops.module_of("jit(plan)/vmap()/while/body/closed_call/GeometryAwareNet.dyn/dynamics/conv3") == \
        ("fwd", "dynamics")
    assert flops.module_of("jit(plan)/vmap()/while/body/closed_call/vmap()") == ("fwd", "plan")
    # as a 2026-12-20 H200 trace of a plan named its head's convs
    assert flops.module_of("jit(<lambda>)/jit(plan)/vmap()/while/body/eval_jaxpr/GeometryAwareNet.dyn/dynamics/conv0/"
                           "conv_general_dilated") == ("fwd", "dynamics")


def test_train_step_count_agrees_with_xla_and_attributes_every_module():
    """On the tiny config: conv + dot FLOPs are nearly all of XLA's whole-step count (the rest is
    elementwise work), and every trainable module of 'ours' shows up, forward and backward."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    config, _ = load_config_file(os.path.join(here, "experiments", "configs", "tiny.py"))
    r = flops.analyse(config, "ours", "f32", 2, flops.CARDS["h100"])
    assert 0.9 * r["xla_flops"] < r["conv_dot_flops"] <= r["xla_flops"]
    seen = {(row["module"], row["phase"]) for row in r["rows"]}
    for m in ("unet2d", "view3d", "agg3d", "detector", "dynamics"):
        assert (m, "fwd") in seen and (m, "bwd") in seen, (m, sorted(seen))
    assert r["roofline_examples_per_s"] == pytest.approx(2 / r["roofline_step_s"])


def test_fused_kernel_traffic_matches_xla_on_a_compiled_program():
    """`fused_bytes` reads a compiled module's kernels (result + operands); its total must agree
    with XLA's own post-fusion 'bytes accessed' on a small conv net's gradient."""
    def loss(x, k1, k2):
        h = jax.nn.relu(_conv(x, k1, (2, 2, 2)))
        h = h / (1e-3 + jnp.mean(h, axis=(1, 2, 3), keepdims=True))
        return jnp.sum(_conv(h, k2, (1, 1, 1)) ** 2)
    x = jax.ShapeDtypeStruct((2, 16, 16, 8, 3), jnp.float32)
    k1 = jax.ShapeDtypeStruct((3, 3, 3, 3, 8), jnp.float32)
    k2 = jax.ShapeDtypeStruct((3, 3, 3, 8, 8), jnp.float32)
    compiled = jax.jit(jax.grad(loss, argnums=(0, 1, 2))).lower(x, k1, k2).compile()
    ops = flops.fused_bytes(compiled.as_text())
    ours = sum(o[3] for o in ops)
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    assert len(ops) >= 3
    assert ours == pytest.approx(ca["bytes accessed"], rel=0.1)
    # the input gradient alone moves at least the input and its gradient, once each
    assert ours >= 2 * 4 * np.prod(x.shape)


def test_cli_overrides_change_the_count_and_bad_keys_are_named(capsys):
    base = flops.main(["--small", "--kinds", "ours", "--dtypes", "f32"])["results"][0]
    lean = flops.main(["--small", "--kinds", "ours", "--dtypes", "f32", "--set", "model.det_features=4"])["results"][0]
    det = lambda r: sum(x["flops"] for x in r["rows"] if x["module"] == "detector")   # noqa: E731
    other = lambda r: sum(x["flops"] for x in r["rows"] if x["module"] != "detector")  # noqa: E731
    assert det(lean) < 0.75 * det(base)
    assert other(lean) == pytest.approx(other(base))
    with pytest.raises(SystemExit, match="det_features"):
        flops.main(["--small", "--kinds", "ours", "--set", "model.det_featurs=4"])


GPU_LIKE_HLO = """HloModule jit_f

%command_buffer (p0: f32[4,8], p1: f32[8,8]) -> f32[4,8] {
  %p0 = f32[4,8]{1,0} parameter(0)
  %p1 = f32[8,8]{1,0} parameter(1)
  %cc = (f32[4,8]{1,0}, u8[1024]{0}) custom-call(%p0, %p1), custom_call_target="__cublas$gemm", metadata={op_name="jit(f)/jvp(Net.scene)/view3d/down0/conv/dot_general"}
  ROOT %gte = f32[4,8]{1,0} get-tuple-element(%cc), index=0
}

ENTRY %main (a: f32[4,8], b: f32[8,8]) -> f32[4,8] {
  %a = f32[4,8]{1,0} parameter(0)
  %b = f32[8,8]{1,0} parameter(1)
  %f = f32[4,8]{1,0} fusion(%a), kind=kLoop, calls=%fused, metadata={op_name="jit(f)/mul"}
  ROOT %call = f32[4,8]{1,0} call(%f, %b), to_apply=%command_buffer
}
"""


def test_fused_bytes_walks_into_called_computations_and_skips_workspaces():
    """A GPU module runs its kernels inside command-buffer computations reached by `call`; a cuBLAS /
    cuDNN custom call returns a u8 workspace beside its result. Hand-counted: the fusion moves
    128 + 128 bytes; the gemm reads 128 + 256 and writes 128 (its 1,024-byte workspace is scratch)."""
    ops = flops.fused_bytes(GPU_LIKE_HLO)
    assert [(o[1], o[2], o[3]) for o in ops] == [("(outside modules)", "fusion", 256),
                                                ("view3d", "custom-call", 512)]


def test_plan_count_is_the_heads_work_times_candidates_and_pushes():
    """One MPC step's FLOPs (random shooting, tiny config, traced only). The best sequence's final positions
    come from the population's rollouts (nothing is rolled out again), and at the first push the head's
    first conv over the perceived crops (F channels) runs once per object for all N candidates
    (`nets.Conv3D`'s split form under the rollout's vmap); everything else runs once per candidate, push
    and object. So head(N, H) = O c + N O (H full - c), with full = the training step's forward head
    count per object-example and c = that conv's closed-form count (flops.py counts in-bounds taps only)."""
    config, _ = load_config_file(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                              "experiments", "configs", "tiny.py"))
    head = lambda r: sum(x["flops"] for x in r["rows"] if x["module"] == "dynamics")   # noqa: E731
    t = flops.analyse(config, "ours", "f32", 2, flops.CARDS["h100"])
    fwd_head = sum(x["flops"] for x in t["rows"] if x["module"] == "dynamics" and x["phase"] == "fwd")
    full = fwd_head / (2 * int(config.data.n_objects))
    m = config.model
    S = int(m.crop_size)
    assert tuple(m.dyn_strides)[0] == 1
    # crop part of the first conv: 2 x F x C0 FLOPs per in-bounds tap; 'SAME' 3-taps on S voxels: 3S - 2
    c = 2 * int(m.feat) * int(m.dyn_channels[0]) * (3 * S - 2) ** 3
    for N, H in ((8, 1), (16, 1), (16, 3)):
        r = flops.analyse_plan(config, "ours", N, H, flops.CARDS["h100"])
        O = r["objects"]
        assert head(r) == pytest.approx(O * c + N * O * (H * full - c), rel=1e-6), (N, H)
    assert 0 < c < full


def test_bf16_train_step_has_no_bf16_scatter_add():
    """Every scatter-add in ours' bf16 train step (the transposes of the unprojection, crop and view
    projection gathers) accumulates in float32, while its convolutions stay bf16: bf16 scatter-adds
    made the bf16 backward far slower than f32's on a GPU (docs/archive/BENCHMARKS-history.md).
    Tiny config, traced only."""
    config, _ = load_config_file(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                              "experiments", "configs", "tiny.py"))
    jaxpr, _ = flops.trace_step(config, "ours", "bf16", 2)
    found = {"scatter-add": [], "conv_general_dilated": []}
    for e, _ in flops.equations(jaxpr):
        if e.primitive.name in found:
            found[e.primitive.name].append(str(e.invars[0].aval.dtype))
    assert found["scatter-add"] and set(found["scatter-add"]) == {"float32"}, found["scatter-add"]
    assert set(found["conv_general_dilated"]) == {"bfloat16"}, set(found["conv_general_dilated"])
