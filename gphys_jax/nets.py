"""Network modules of the paper (flax.linen): 2D and 3D towers, detector, dynamics, view decoder, baselines.

Conventions (docs/ARCHITECTURE.md): channels-last, 3D tensors are f32[B, X, Y, Z, C] with axis order
world x, y, z; quaternions are (w, x, y, z). Every module is pure: `params = m.init(key, ...)`,
`m.apply(params, ...)`. Modules with normalisation take `train: bool`; with `norm='batch'` they also
carry a `batch_stats` collection (apply with `mutable=['batch_stats']` when `train=True`).

Up-sampling is sub-pixel (a 3^k conv to 2^k * C channels, then depth-to-space), never a transposed
conv: see /work/shared/DESIGN.md "Performance rules" for the measurement.

Parameter counts at the defaults (asserted by tests/gphys_jax/test_nets.py::test_param_counts):
  UNet2D (128^2 RGB-D in)          649,696    UNet3D (32 ch in, 32 out)   828,176 (sub-pixel convs
  DynamicsHead (16^3, 32 + 4 ch)   357,959                                 to 8C hold ~90% of it)
  Detector3D (32 ch in)             55,688    ViewDecoder2D (D=16, C=32)  378,339
  XYZMLP (A = 4)                     3,783    MultiView2DNet (V=3, 32^2)  871,911
"""
from __future__ import annotations

import dataclasses
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import flax.linen as nn
import numpy as np

Array = jax.Array

__all__ = [
    "conv3d", "Conv3D", "ConvImpl", "DEFAULT_CONV", "CPU_CONV_IMPLS", "GPU_CONV_IMPLS", "FOLD_S2_MODES",
    "STRIDE2_IMPLS", "FOLD_MIN_FEATURES",
    "depth_to_space_2d", "depth_to_space_3d", "SubpixelUp2D", "SubpixelUp3D", "Norm", "group_count",
    "UNet2D", "UNet3D", "DynamicsHead", "Detector3D", "ViewDecoder2D", "XYZMLP",
    "MultiView2DNet", "motion_from_raw", "MotionOutput",
]


# ----------------------------------------------------------------------------------------------
# 3D convolution (as 2D convolutions where that is faster)

_IMPLS = ("auto", "xla", "im2col", "fold", "s2d")
CPU_CONV_IMPLS = ("fold", "xla")             # `ConvImpl.cpu`'s values
GPU_CONV_IMPLS = ("fold", "fold-all", "xla")  # `ConvImpl.gpu`'s values
FOLD_S2_MODES = ("auto", "stack", "pair")    # `ConvImpl.fold_s2`'s values
STRIDE2_IMPLS = ("auto", "default", "s2d-small", "s2d")   # `ConvImpl.stride2`'s values
FOLD_MIN_FEATURES = 16    # off the CPU, ConvImpl.gpu 'fold' folds convs with at least this many output channels


@dataclasses.dataclass(frozen=True)
class ConvImpl:
    """How `conv3d(impl='auto')` computes a 3D convolution: implementation switches that give the same
    numbers up to summation order. The model takes them from its config (`ModelConfig.conv_impl_cpu`,
    `conv_impl_gpu`, `conv_fold_s2`, `conv_pad_channels`), so they are in the jit cache key and saved
    with a run; `conv3d` documents each rule and why it is the default.

    cpu: 'fold' | 'xla', kernels other than 1^3 on the CPU backend.
    gpu: off the CPU: 'fold' (F >= FOLD_MIN_FEATURES output channels folded, 'xla' below), 'fold-all'
        (every conv folded) or 'xla' (every conv as XLA's 3D convolution, cuDNN).
    fold_s2: how a folded conv lays out a 3-tap, stride-2 x axis of even length: 'stack' (the 3 strided
        x-slices stacked on the channel axis, 1.5x the input), 'pair' (`_conv3d_fold_pair`: the x axis
        split into pairs moved onto the channel axis, 1x, with the third tap as more output channels) or
        'auto' ('stack' on the CPU backend, 'pair' off it).
    pad_channels: k > 0: impl 'xla' zero-pads the input's channels and the kernel's input axis to a
        multiple of k first (a shape that tensor-core kernels take); 0: no padding.
    stride2: 3^3 convs of stride 2 on every axis of even length: 'default' (the rules above), 's2d' (every
        such conv as `_conv3d_s2d`: space-to-depth, one matmul, eight shifted adds), 's2d-small' (only those
        with fewer than FOLD_MIN_FEATURES output channels, which 'fold' leaves to cuDNN off the CPU) or
        'auto' ('s2d-small' off the CPU backend, 'default' on it).
    """
    cpu: str = "fold"
    gpu: str = "fold"
    fold_s2: str = "auto"
    pad_channels: int = 0
    stride2: str = "auto"

    def __post_init__(self):
        for name, allowed in (("cpu", CPU_CONV_IMPLS), ("gpu", GPU_CONV_IMPLS), ("fold_s2", FOLD_S2_MODES),
                              ("stride2", STRIDE2_IMPLS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"ConvImpl.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not isinstance(self.pad_channels, int) or self.pad_channels < 0:
            raise ValueError(f"ConvImpl.pad_channels must be an int >= 0, got {self.pad_channels!r}")


DEFAULT_CONV = ConvImpl()


def conv3d(x: Array, kernel: Array, strides: Sequence[int] = (1, 1, 1), impl: str = "auto",
           rules: ConvImpl = DEFAULT_CONV) -> Array:
    """'SAME'-padded 3D convolution, channels-last: x f32[B, X, Y, Z, C], kernel f32[kx, ky, kz, C, F]
    -> f32[B, ceil(X / sx), ceil(Y / sy), ceil(Z / sz), F]; the same numbers as
    `lax.conv_general_dilated(x, kernel, strides, 'SAME', ('NDHWC', 'DHWIO', 'NDHWC'))` (and `nn.Conv`).

    impl 'xla': that lax call (cuDNN on a GPU). 'im2col': the kx*ky*kz shifted, strided views of the
    padded input concatenated on the channel axis, then one matmul with the flattened kernel.
    impl 's2d' (3^3 kernel, stride 2 on every axis, even sizes only): `_conv3d_s2d`, each 2^3 block of the
    input as 8C channels of one voxel, one matmul to the 8 block offsets' partial sums, eight shifted adds.
    impl 'fold': the x axis folded into the batch: the kx strided x-slices of the x-padded input stacked on the
    channel axis (f32[B * X', Y, Z, kx * C], kx / sx times the input), then one 2D convolution over (y, z)
    with the kernel as f32[ky, kz, kx * C, F]: the backend's 2D convolution instead of its 3D one. The same
    numbers up to summation order.
    'auto' (default), decided at trace time from `jax.default_backend()` (so a program jitted onto CPU
    devices of a GPU machine follows the CPU rule) and `rules` (`ConvImpl`):
    - A 1^3 kernel of stride 1 is a matmul over the channel axis, on every backend. Why: cuDNN ran the
      per-view tower's 1^3 output conv several times slower than its data traffic needs
      (`benchmarks/profile_step.py`).
    - On the CPU backend, other kernels follow `rules.cpu`: 'fold' (default) or 'xla'. Why: XLA's CPU 3D
      convolution is slow and its 2D one is not; folding every conv made the quickstart's train step,
      `perceive` and MPC plans several times faster.
    - Off the CPU, `rules.gpu`: 'fold' (default) for F >= `FOLD_MIN_FEATURES` output channels and 'xla'
      below it, 'fold-all', or 'xla' for all. Why: on the GPU, 'fold' beat cuDNN's 3D conv at every paper-model 3^3
      shape with F >= 16 (`studies/bench_conv.py --impls`), while at the towers' first conv (34 and 33 -> 8,
      stride 2) it tied alone and lost inside the model, where building its stacked input from the
      unprojection cost more than the conv (`benchmarks/profile_step.py`).
    - With `rules.stride2` 's2d' ('s2d-small': only F < FOLD_MIN_FEATURES), a 3^3 conv of stride 2 on even
      sizes is impl 's2d'; 'auto' (default) is 's2d-small' off the CPU backend and 'default' on it. Why:
      cuDNN ran the towers' first convs (34 and 33 -> 8, stride 2) far below the card's memory bandwidth
      (`benchmarks/profile_step.py`), and as one matmul that reads the input once they made ours' train step
      faster in bf16 and in f32; 's2d' for every such conv made the MPC plan slower, and on the CPU neither
      changed the quickstart's step.
    - A folded stride-2 x axis is laid out as `rules.fold_s2` says. Why 'auto' picks 'pair' off the CPU: it
      made the MPC plan of the stride-2 bf16 head faster on the GPU and left the train step as it was; on
      the CPU its backward pass is slower, so training there keeps 'stack'.
    The measured figures: benchmarks/RESULTS.md and docs/archive/BENCHMARKS-history.md.
    With `rules.pad_channels` = k > 0, impl 'xla' zero-pads the input's channels and the kernel's input axis
    to a multiple of k first: the same numbers, a shape that tensor-core kernels take (the model's counts
    that are not multiples of 8: 34 = features + 2 occupancy channels, the per-view tower's input; 33 =
    features + seen, the aggregate tower's; 36 = F + the action's 4 fields, the head's).
    """
    if impl not in _IMPLS:
        raise ValueError(f"conv3d impl must be one of {_IMPLS}, got {impl!r}")
    if x.ndim != 5 or kernel.ndim != 5 or kernel.shape[3] != x.shape[-1]:
        raise ValueError(f"conv3d wants x [B, X, Y, Z, C] and kernel [kx, ky, kz, C, F], got {x.shape} and {kernel.shape}")
    strides = tuple(int(s) for s in strides)
    ks = kernel.shape[:3]
    B, C = x.shape[0], x.shape[-1]
    pads, outs = [], []
    for n, k, st in zip(x.shape[1:4], ks, strides):
        o = -(-n // st)
        tot = max((o - 1) * st + k - n, 0)
        pads.append((tot // 2, tot - tot // 2))
        outs.append(o)
    pointwise = ks == (1, 1, 1) and strides == (1, 1, 1)
    if impl == "auto" and pointwise:   # a 1^3 conv is a matmul over channels, on every backend
        return x @ kernel.reshape(C, -1)
    s2d_fits = ks == (3, 3, 3) and strides == (2, 2, 2) and all(n % 2 == 0 for n in x.shape[1:4])
    stride2 = rules.stride2
    if stride2 == "auto":
        stride2 = "default" if jax.default_backend() == "cpu" else "s2d-small"
    if impl == "auto" and s2d_fits and (stride2 == "s2d" or (
            stride2 == "s2d-small" and kernel.shape[-1] < FOLD_MIN_FEATURES)):
        impl = "s2d"
    if impl == "s2d":
        if not s2d_fits:
            raise ValueError(f"conv3d impl 's2d' wants a 3^3 kernel of stride 2 on even sizes, got kernel "
                             f"{ks}, strides {strides}, x {x.shape}")
        return _conv3d_s2d(x, kernel)
    if impl == "auto":
        if jax.default_backend() == "cpu":
            impl = rules.cpu
        elif rules.gpu == "xla":
            impl = "xla"
        else:
            impl = "fold" if rules.gpu == "fold-all" or kernel.shape[-1] >= FOLD_MIN_FEATURES else "xla"
    if impl == "fold":
        return _conv3d_fold(x, kernel, strides, pads, outs, rules.fold_s2)
    if impl == "xla":
        k = rules.pad_channels
        if k > 0 and C % k:
            cp = -(-C // k) * k
            x = jnp.pad(x, ((0, 0),) * 4 + ((0, cp - C),))
            kernel = jnp.pad(kernel, ((0, 0),) * 3 + ((0, cp - C), (0, 0)))
        return jax.lax.conv_general_dilated(x, kernel, strides, "SAME",
                                            dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    if pointwise:
        return x @ kernel.reshape(C, -1)
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)))
    cols = [jax.lax.slice(xp, (0, a, b, c, 0),
                          (B, a + (outs[0] - 1) * strides[0] + 1, b + (outs[1] - 1) * strides[1] + 1,
                           c + (outs[2] - 1) * strides[2] + 1, C), (1, *strides, 1))
            for a in range(ks[0]) for b in range(ks[1]) for c in range(ks[2])]
    return jnp.concatenate(cols, axis=-1) @ kernel.reshape(-1, kernel.shape[-1])


def _conv3d_fold(x: Array, kernel: Array, strides: Tuple[int, ...], pads, outs, fold_s2: str = "auto") -> Array:
    """conv3d impl 'fold' (see there): x f32[B, X, Y, Z, C], kernel f32[kx, ky, kz, C, F], 'SAME' `pads` and
    output sizes `outs` per axis -> f32[B, X', Y', Z', F]; `fold_s2` as `ConvImpl.fold_s2`."""
    B, X, Y, Z, C = x.shape
    kx, ky, kz, _, F = kernel.shape
    sx, xo = strides[0], outs[0]
    if fold_s2 not in FOLD_S2_MODES:
        raise ValueError(f"conv3d fold_s2 must be one of {FOLD_S2_MODES}, got {fold_s2!r}")
    mode = fold_s2 if fold_s2 != "auto" else ("stack" if jax.default_backend() == "cpu" else "pair")
    if mode == "pair" and kx == 3 and sx == 2 and X % 2 == 0 and tuple(pads[0]) == (0, 1):
        return _conv3d_fold_pair(x, kernel, strides, pads, outs)
    xp = jnp.pad(x, ((0, 0), pads[0], (0, 0), (0, 0), (0, 0)))
    cols = [jax.lax.slice_in_dim(xp, a, a + (xo - 1) * sx + 1, sx, axis=1) for a in range(kx)]
    xs = (cols[0] if kx == 1 else jnp.concatenate(cols, axis=-1)).reshape(B * xo, Y, Z, kx * C)
    k2 = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(ky, kz, kx * C, F)   # input channel a * C + c
    y = jax.lax.conv_general_dilated(xs, k2, strides[1:], [pads[1], pads[2]],
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return y.reshape(B, xo, outs[1], outs[2], F)


def _conv3d_fold_pair(x: Array, kernel: Array, strides: Tuple[int, ...], pads, outs) -> Array:
    """`_conv3d_fold` for a 3-tap x axis of even length X at stride 2 ('SAME': output o reads x = 2o, 2o + 1 and
    2o + 2, the last zero past the end), without the 1.5x stacked copy: x's pairs (2o, 2o + 1) become 2C channels
    of one 2D input (a transpose, 1x), and one 2D conv gives 2F channels: taps 0 and 1 of pair o, and tap 2 read
    from pair o + 1's first half, added one output slice down. f32[B, X, Y, Z, C], kernel f32[3, ky, kz, C, F]
    -> f32[B, X / 2, Y', Z', F]."""
    B, X, Y, Z, C = x.shape
    _, ky, kz, _, F = kernel.shape
    xo = X // 2
    x2 = x.reshape(B, xo, 2, Y, Z, C).transpose(0, 1, 3, 4, 2, 5).reshape(B * xo, Y, Z, 2 * C)   # channel p * C + c
    k01 = jnp.transpose(kernel[:2], (1, 2, 0, 3, 4)).reshape(ky, kz, 2 * C, F)
    k2 = jnp.concatenate([kernel[2], jnp.zeros_like(kernel[2])], axis=2)                        # pair o + 1, p = 0
    y = jax.lax.conv_general_dilated(x2, jnp.concatenate([k01, k2], -1), strides[1:], [pads[1], pads[2]],
                                     dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y = y.reshape(B, xo, outs[1], outs[2], 2 * F)
    nxt = jnp.pad(y[:, 1:, :, :, F:], ((0, 0), (0, 1), (0, 0), (0, 0), (0, 0)))
    return y[..., :F] + nxt


# A 3-tap, stride-2 'SAME' axis of even length: output o reads 2o, 2o + 1 and 2o + 2, i.e. tap a reads position
# p of block o + d with a = p + 2d. _S2D_TAP[p, d, a] = 1 for those (p, d, a), 0 otherwise.
_S2D_TAP = np.zeros((2, 2, 3), np.float32)
_S2D_TAP[0, 0, 0] = _S2D_TAP[1, 0, 1] = _S2D_TAP[0, 1, 2] = 1.0


def _conv3d_s2d(x: Array, kernel: Array) -> Array:
    """conv3d impl 's2d': a 3^3, stride-2 'SAME' conv of even sizes as space-to-depth and one matmul.
    x f32[B, X, Y, Z, C] (X, Y, Z even), kernel f32[3, 3, 3, C, F] -> f32[B, X / 2, Y / 2, Z / 2, F].

    Each 2^3 block of x becomes one voxel of 8C channels (a transpose); one matmul with the kernel laid out
    as f32[8C, 8F] gives, per block, the partial sums it contributes to the outputs at block offsets
    d in {0, 1}^3 (output o reads block o at positions 0 and 1 and block o + 1 at position 0, per axis); the
    output is the sum of those eight partials, each shifted by its d (zero past the end). The same numbers as
    the 3D conv up to summation order; the matmul accumulates in f32 at least.
    """
    return _conv3d_s2d_blocks(space_to_depth_3d(x), kernel)


def _conv3d_s2d_blocks(xs: Array, kernel: Array) -> Array:
    """`_conv3d_s2d` from its input already as 2^3 blocks (`space_to_depth_3d`, the 'blocks' layout of
    `UNet3D(blocks=True)`): xs f32[B, X / 2, Y / 2, Z / 2, 8C], kernel f32[3, 3, 3, C, F]
    -> f32[B, X / 2, Y / 2, Z / 2, F]. No transpose: the matmul reads the blocks as they lie."""
    B, x2, y2, z2, C8 = xs.shape
    C, F = kernel.shape[3], kernel.shape[-1]
    if C8 != 8 * C:
        raise ValueError(f"_conv3d_s2d_blocks: {C8} block channels for a kernel of {C} input channels (want 8C)")
    t = jnp.asarray(_S2D_TAP, kernel.dtype)
    k8 = jnp.einsum("pda,qeb,rfg,abgcn->pqrcdefn", t, t, t, kernel).reshape(8 * C, 8 * F)
    part = _matmul_wide(xs, k8).reshape(B, x2, y2, z2, 2, 2, 2, F)
    part = jnp.pad(part, ((0, 0), (0, 1), (0, 1), (0, 1), (0, 0), (0, 0), (0, 0), (0, 0)))
    y = sum(part[:, dx:dx + x2, dy:dy + y2, dz:dz + z2, dx, dy, dz]
            for dx in (0, 1) for dy in (0, 1) for dz in (0, 1))
    return y.astype(xs.dtype)


@jax.custom_vjp
def _matmul_wide(a: Array, b: Array) -> Array:
    """a [..., K] @ b [K, N] accumulated and returned at a's dtype promoted to at least f32 (`_conv3d_s2d`'s
    partial sums). Its gradient in a is computed at a's dtype (a bf16 matmul, f32 accumulation inside), not as
    an f32 matmul cast down afterwards: the cotangent reaching it is a shifted copy of the conv output's, so
    exact at that dtype, and the space-to-depth transpose after it then moves half the bytes. Why: in ours'
    bf16 train step that transpose read the f32 gradient at a fraction of the card's bandwidth
    (`benchmarks/profile_step.py`). The gradient in b accumulates in f32 at least, returned at b's dtype."""
    return jnp.matmul(a, b, preferred_element_type=jnp.promote_types(a.dtype, jnp.float32))


def _matmul_wide_fwd(a, b):
    return _matmul_wide(a, b), (a, b)


def _matmul_wide_bwd(res, g):
    a, b = res
    gl = g.astype(a.dtype)
    da = jnp.matmul(gl, b.astype(a.dtype).T)
    a2, g2 = a.reshape(-1, a.shape[-1]), gl.reshape(-1, g.shape[-1])
    db = jnp.matmul(a2.T, g2, preferred_element_type=jnp.promote_types(a.dtype, jnp.float32))
    return da, db.astype(b.dtype)


_matmul_wide.defvjp(_matmul_wide_fwd, _matmul_wide_bwd)


class Conv3D(nn.Module):
    """`nn.Conv` for 3D kernels with 'SAME' padding, computed by `conv3d` (fast on the CPU as well).

    Its parameters are nn.Conv's, with the same names, shapes, initialisers and creation order
    (kernel f32[kx, ky, kz, C, features] lecun-normal, bias f32[features] zeros), so params and
    checkpoints of either load into the other and `init` draws the same values.
    f32[B, X, Y, Z, C] -> f32[B, X', Y', Z', features] (X' = ceil(X / stride), ...).

    `extra` f32[B, X, Y, Z, E] (optional): the conv of concat([x, extra], -1), computed as
    conv(x, kernel[..., :C, :]) + conv(extra, kernel[..., C:, :]) with one kernel of C + E input
    channels (the same params as the concatenated call). The same numbers; under `vmap`, a part whose
    input is not batched (the object crop shared by all MPC candidates at a rollout's first push) is
    computed once instead of once per candidate. `impl` and `conv` (`ConvImpl`) pick how `conv3d` computes it.
    `blocks_in` (a 3^3 stride-2 conv only): x is the input in the 'blocks' layout (`space_to_depth_3d`),
    f32[B, X / 2, Y / 2, Z / 2, 8C], computed as `_conv3d_s2d_blocks` (the same params).
    The bias is added by `_bias_add`, whose gradient sums over rows of up to 1,024 values, not down one
    narrow column per channel (the same sum in another order).
    """
    features: int
    kernel_size: Sequence[int] = (3, 3, 3)
    strides: Sequence[int] = (1, 1, 1)
    use_bias: bool = True
    kernel_init: nn.initializers.Initializer = nn.initializers.lecun_normal()
    bias_init: nn.initializers.Initializer = nn.initializers.zeros_init()
    impl: str = "auto"
    conv: ConvImpl = DEFAULT_CONV
    blocks_in: bool = False

    @nn.compact
    def __call__(self, x: Array, extra: Optional[Array] = None) -> Array:
        ks = tuple(self.kernel_size)
        if x.ndim != 5 or len(ks) != 3:
            raise ValueError(f"Conv3D wants f32[B, X, Y, Z, C] and a 3D kernel, got {x.shape} and {ks}")
        if self.blocks_in:   # x is f32[B, X / 2, Y / 2, Z / 2, 8C], the 'blocks' layout of a [B, X, Y, Z, C] input
            if ks != (3, 3, 3) or tuple(self.strides) != (2, 2, 2) or extra is not None or x.shape[-1] % 8:
                raise ValueError(f"Conv3D(blocks_in=True) is a 3^3 stride-2 conv of 8C block channels, got kernel "
                                 f"{ks}, strides {tuple(self.strides)}, x {x.shape}")
            kernel = self.param("kernel", self.kernel_init, ks + (x.shape[-1] // 8, self.features), jnp.float32)
            bias = self.param("bias", self.bias_init, (self.features,), jnp.float32) if self.use_bias else None
            x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias)
            y = _conv3d_s2d_blocks(x, kernel)
            return y if bias is None else _bias_add(y, bias)
        if extra is not None and (extra.ndim != 5 or extra.shape[:4] != x.shape[:4]):
            raise ValueError(f"Conv3D: extra must be f32[B, X, Y, Z, E] beside x {x.shape}, got {extra.shape}")
        c = x.shape[-1]
        c_all = c + (0 if extra is None else extra.shape[-1])
        kernel = self.param("kernel", self.kernel_init, ks + (c_all, self.features), jnp.float32)
        bias = self.param("bias", self.bias_init, (self.features,), jnp.float32) if self.use_bias else None
        if extra is None:
            x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias)
            y = conv3d(x, kernel, self.strides, self.impl, self.conv)
        else:
            x, extra, kernel, bias = nn.dtypes.promote_dtype(x, extra, kernel, bias)
            y = (conv3d(x, kernel[..., :c, :], self.strides, self.impl, self.conv)
                 + conv3d(extra, kernel[..., c:, :], self.strides, self.impl, self.conv))
        return y if bias is None else _bias_add(y, bias)


# ----------------------------------------------------------------------------------------------
# depth-to-space and sub-pixel up-sampling


def depth_to_space_3d(x: Array) -> Array:
    """Rearranges f32[..., X, Y, Z, 8C] into f32[..., 2X, 2Y, 2Z, C].

    Channel `((dx * 2 + dy) * 2 + dz) * C + c` of voxel (i, j, k) goes to output voxel
    (2i + dx, 2j + dy, 2k + dz), channel c.
    """
    if x.ndim < 4:
        raise ValueError(f"depth_to_space_3d wants [..., X, Y, Z, 8C], got shape {x.shape}")
    *lead, X, Y, Z, C8 = x.shape
    if C8 % 8:
        raise ValueError(f"depth_to_space_3d: channels {C8} not divisible by 8")
    C = C8 // 8
    L = len(lead)
    x = x.reshape(*lead, X, Y, Z, 2, 2, 2, C)
    x = jnp.transpose(x, tuple(range(L)) + (L, L + 3, L + 1, L + 4, L + 2, L + 5, L + 6))
    return x.reshape(*lead, 2 * X, 2 * Y, 2 * Z, C)


def space_to_depth_3d(x: Array) -> Array:
    """`depth_to_space_3d`'s inverse: f32[..., 2X, 2Y, 2Z, C] -> f32[..., X, Y, Z, 8C], voxel (2i + dx, 2j + dy,
    2k + dz), channel c to voxel (i, j, k), channel ((dx * 2 + dy) * 2 + dz) * C + c (the 'blocks' layout)."""
    if x.ndim < 4 or any(n % 2 for n in x.shape[-4:-1]):
        raise ValueError(f"space_to_depth_3d wants [..., X, Y, Z, C] of even X, Y, Z, got shape {x.shape}")
    *lead, X, Y, Z, C = x.shape
    L = len(lead)
    x = x.reshape(*lead, X // 2, 2, Y // 2, 2, Z // 2, 2, C)
    x = jnp.transpose(x, tuple(range(L)) + (L, L + 2, L + 4, L + 1, L + 3, L + 5, L + 6))
    return x.reshape(*lead, X // 2, Y // 2, Z // 2, 8 * C)


def depth_to_space_2d(x: Array) -> Array:
    """Rearranges f32[..., H, W, 4C] into f32[..., 2H, 2W, C].

    Channel `(di * 2 + dj) * C + c` of pixel (i, j) goes to output pixel (2i + di, 2j + dj), channel c.
    """
    if x.ndim < 3:
        raise ValueError(f"depth_to_space_2d wants [..., H, W, 4C], got shape {x.shape}")
    *lead, H, W, C4 = x.shape
    if C4 % 4:
        raise ValueError(f"depth_to_space_2d: channels {C4} not divisible by 4")
    C = C4 // 4
    L = len(lead)
    x = x.reshape(*lead, H, W, 2, 2, C)
    x = jnp.transpose(x, tuple(range(L)) + (L, L + 2, L + 1, L + 3, L + 4))
    return x.reshape(*lead, 2 * H, 2 * W, C)


class SubpixelUp3D(nn.Module):
    """x2 up-sampling: Conv3D(3^3, 8 * features) then depth-to-space. f32[B,X,Y,Z,C] -> f32[B,2X,2Y,2Z,features];
    with `blocks_out`, the conv's output as it is: the up-sampled result in the 'blocks' layout
    (`space_to_depth_3d`), f32[B, X, Y, Z, 8 * features]."""
    features: int
    kernel: int = 3
    conv: ConvImpl = DEFAULT_CONV
    blocks_out: bool = False

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = Conv3D(8 * self.features, (self.kernel,) * 3, conv=self.conv, name="conv")(x)
        return x if self.blocks_out else depth_to_space_3d(x)


class SubpixelUp2D(nn.Module):
    """x2 up-sampling: Conv2D(3^2, 4 * features) then depth-to-space. f32[B,H,W,C] -> f32[B,2H,2W,features]."""
    features: int
    kernel: int = 3

    @nn.compact
    def __call__(self, x: Array) -> Array:
        x = nn.Conv(4 * self.features, (self.kernel,) * 2, padding="SAME", name="conv")(x)
        return depth_to_space_2d(x)


# ----------------------------------------------------------------------------------------------
# normalisation


def group_count(channels: int, max_groups: int = 8) -> int:
    """The largest number of groups <= min(max_groups, channels) that divides `channels`."""
    g = min(max_groups, channels)
    while channels % g:
        g -= 1
    return g


class Norm(nn.Module):
    """Normalisation factory: kind 'group' (default), 'batch' or 'none'. Shape-preserving, f32[..., C].

    The paper used batch norm. We default to group norm (groups = `group_count(C)`) because batch
    statistics make the model stateful and batch-dependent, which complicates pure, vmapped rollouts
    over MPC candidates. `kind='batch'` uses running averages unless `train=True`; then apply with
    `mutable=['batch_stats']`.
    """
    kind: str = "group"

    @nn.compact
    def __call__(self, x: Array, train: bool = False) -> Array:
        if self.kind == "group":
            return nn.GroupNorm(num_groups=group_count(x.shape[-1]), name="gn")(x)
        if self.kind == "batch":
            return nn.BatchNorm(use_running_average=not train, momentum=0.9, name="bn")(x)
        if self.kind == "none":
            return x
        raise ValueError(f"Norm kind must be 'group', 'batch' or 'none', got {self.kind!r}")


class _ConvNormRelu(nn.Module):
    features: int
    kernel: Tuple[int, ...]
    stride: int = 1
    norm: str = "group"
    conv: ConvImpl = DEFAULT_CONV          # 3D kernels only
    blocks_in: bool = False                # 3D only: x in the 'blocks' layout (`Conv3D.blocks_in`)

    @nn.compact
    def __call__(self, x: Array, train: bool = False) -> Array:
        nd = len(self.kernel)
        kw = dict(strides=(self.stride,) * nd, use_bias=self.norm == "none", name="conv")
        x = (Conv3D(self.features, self.kernel, conv=self.conv, blocks_in=self.blocks_in, **kw) if nd == 3
             else nn.Conv(self.features, self.kernel, **kw))(x)
        return nn.relu(Norm(self.norm, name="norm")(x, train))


def _check_divisible(name: str, sizes: Sequence[int], factor: int, what: str) -> None:
    bad = [s for s in sizes if s % factor]
    if bad:
        raise ValueError(f"{name}: {what} {tuple(sizes)} must each be divisible by {factor} "
                         f"(the tower halves them {factor.bit_length() - 1} times)")


# ----------------------------------------------------------------------------------------------
# 2D tower


class UNet2D(nn.Module):
    """Per-view 2D encoder-decoder over RGB-D or depth: f32[B, H, W, Cin] -> f32[B, H/s, W/s, out_features].

    Level 0 is a 3x3 conv at full resolution (features[0]); level l > 0 is a stride-2 3x3 conv
    (features[l]) followed by a 3x3 conv. The decoder up-samples (sub-pixel) from the bottleneck only
    down to the output stride `s = out_stride` (a power of 2, <= 2^(len(features)-1)), concatenating
    the matching encoder level each time, so unprojection works on a smaller map (128^2 -> 64^2 at
    s = 2). A final 1x1 conv (no norm, no activation) gives `out_features` channels.
    Cin is anything (4 for RGB-D, 1 for depth only). H, W must be divisible by 2^(len(features)-1).
    Sampling grid: each stride-2 'SAME' conv (even input size) pads one pixel after the end only, so output
    pixel i of level l is centred on input pixel s*i + s - 1 (s = 2^l), not on the s x s block's centre;
    `geometry.unproject` rescales K to that grid (`geometry.strided_intrinsics`), and
    tests/gphys_jax/test_unproject_alignment.py ties the two together.
    """
    features: Sequence[int] = (32, 64, 128)
    out_features: int = 32
    out_stride: int = 2
    norm: str = "group"

    @nn.compact
    def __call__(self, x: Array, train: bool = False) -> Array:
        if x.ndim != 4:
            raise ValueError(f"UNet2D wants f32[B, H, W, C], got shape {x.shape}")
        n = len(self.features)
        down = 2 ** (n - 1)
        _check_divisible("UNet2D", x.shape[1:3], down, "image size (H, W)")
        s = self.out_stride
        if s < 1 or s & (s - 1) or s > down:
            raise ValueError(f"UNet2D: out_stride must be a power of 2 in [1, {down}], got {s}")
        skips = []
        for l, f in enumerate(self.features):
            if l == 0:
                x = _ConvNormRelu(f, (3, 3), 1, self.norm, name=f"down{l}")(x, train)
            else:
                x = _ConvNormRelu(f, (3, 3), 2, self.norm, name=f"down{l}a")(x, train)
                x = _ConvNormRelu(f, (3, 3), 1, self.norm, name=f"down{l}b")(x, train)
            skips.append(x)
        out_level = s.bit_length() - 1
        for l in range(n - 2, out_level - 1, -1):
            x = SubpixelUp2D(self.features[l], name=f"up{l}")(x)
            x = nn.relu(Norm(self.norm, name=f"up{l}_norm")(x, train))
            x = jnp.concatenate([x, skips[l]], axis=-1)
            x = _ConvNormRelu(self.features[l], (3, 3), 1, self.norm, name=f"up{l}_conv")(x, train)
        return nn.Conv(self.out_features, (1, 1), name="out")(x)


# ----------------------------------------------------------------------------------------------
# 3D tower


def _per_voxel(fn, x: Array) -> Array:
    """`fn` (a shape-preserving op over the channel axis, e.g. `Norm`) on a 'blocks' tensor f32[..., 8C] seen
    as f32[..., 8, C]: each block's 8 sub-voxels as one more axis, so the op sees C channels as on the
    spatial tensor (a group norm's statistics are over the same voxels)."""
    *lead, C8 = x.shape
    return fn(x.reshape(*lead, 8, C8 // 8)).reshape(*lead, C8)


def blocks_concat(a: Array, b: Array) -> Array:
    """The channel concatenation of two 'blocks' tensors f32[..., 8A], f32[..., 8B] -> f32[..., 8(A + B)],
    per sub-voxel: the blocks of concat([spatial a, spatial b], -1)."""
    *lead, A8 = a.shape
    B8 = b.shape[-1]
    return jnp.concatenate([a.reshape(*lead, 8, A8 // 8), b.reshape(*lead, 8, B8 // 8)], -1).reshape(
        *lead, A8 + B8)


class UNet3D(nn.Module):
    """3D encoder-decoder tower (appendix): f32[B, X, Y, Z, Cin] -> f32[B, X, Y, Z, out_features].

    Encoder: len(channels) 3^3 convs of stride 2 (default 8, 16, 32, 64), each norm + ReLU.
    Decoder: as many sub-pixel x2 up-samplings (channels mirrored: 32, 16, 8, 8), each norm + ReLU
    and concatenated with the encoder level of matching resolution (the last one with the input
    itself); a final 1^3 conv to `out_features`. X, Y, Z must be divisible by 2^len(channels)
    (16 by default: 64x64x16 -> bottleneck 4x4x1; a 16^3 object crop -> 1x1x1). `conv`: how its 3D convs
    are computed (`ConvImpl`).
    `blocks`: input and output at full resolution in the 'blocks' layout (`space_to_depth_3d`),
    f32[B, X / 2, Y / 2, Z / 2, 8C] -> f32[B, X / 2, Y / 2, Z / 2, 8 * out_features]: the first conv reads
    the blocks as they lie (`_conv3d_s2d_blocks`) and the last up-sampling keeps its conv's output
    (no depth-to-space), so no full-resolution transpose is made. The same params and, up to summation
    order, the same numbers as the spatial tower with `conv_stride2='s2d'`'s first conv.
    """
    channels: Sequence[int] = (8, 16, 32, 64)
    out_features: int = 32
    norm: str = "group"
    conv: ConvImpl = DEFAULT_CONV
    blocks: bool = False

    @nn.compact
    def __call__(self, x: Array, train: bool = False) -> Array:
        if x.ndim != 5:
            raise ValueError(f"UNet3D wants f32[B, X, Y, Z, C], got shape {x.shape}")
        full = x.shape[1:4] if not self.blocks else tuple(2 * n for n in x.shape[1:4])
        _check_divisible("UNet3D", full, 2 ** len(self.channels), "grid shape (X, Y, Z)")
        if self.blocks and x.shape[-1] % 8:
            raise ValueError(f"UNet3D(blocks=True) wants f32[B, X / 2, Y / 2, Z / 2, 8C], got shape {x.shape}")
        skips = [x]
        for l, c in enumerate(self.channels):
            x = _ConvNormRelu(c, (3, 3, 3), 2, self.norm, self.conv, blocks_in=self.blocks and l == 0,
                              name=f"down{l}")(x, train)
            skips.append(x)
        skips.pop()  # the bottleneck is x itself
        up_ch = tuple(self.channels[-2::-1]) + (self.channels[0],)
        for l, c in enumerate(up_ch):
            last = self.blocks and l == len(up_ch) - 1   # full resolution, kept as blocks
            x = SubpixelUp3D(c, conv=self.conv, blocks_out=last, name=f"up{l}")(x)
            if last:
                x = nn.relu(_per_voxel(lambda t: Norm(self.norm, name=f"up{l}_norm")(t, train), x))
                x = blocks_concat(x, skips[-1 - l])
            else:
                x = nn.relu(Norm(self.norm, name=f"up{l}_norm")(x, train))
                x = jnp.concatenate([x, skips[-1 - l]], axis=-1)
        if self.blocks:   # a 1^3 conv is one matmul per voxel: the blocks' sub-voxels as one more axis
            B, a, b, c, C8 = x.shape
            y = Conv3D(self.out_features, (1, 1, 1), conv=self.conv, name="out")(x.reshape(B, a, b, c * 8, C8 // 8))
            return y.reshape(B, a, b, c, 8 * self.out_features)
        return Conv3D(self.out_features, (1, 1, 1), conv=self.conv, name="out")(x)


# ----------------------------------------------------------------------------------------------
# shared motion output (DynamicsHead and baselines)

# A tiny final-layer init so that an untrained head predicts (dp, dq) ~ (0, identity).
_small_init = nn.initializers.variance_scaling(1e-4, "fan_in", "truncated_normal")


def motion_from_raw(raw: Array, dp_scale: float) -> Tuple[Array, Array]:
    """Maps f32[..., 7] to (dp f32[..., 3] metres, dq f32[..., 4] unit wxyz quaternion).

    dp = dp_scale * raw[:3]; dq = normalise(raw[3:] + (1, 0, 0, 0)), so raw = 0 means no motion.
    No w >= 0 canonicalisation: eq. 1 and the metrics are sign-invariant.
    """
    dp = dp_scale * raw[..., :3]
    q = raw[..., 3:7] + jnp.array([1.0, 0.0, 0.0, 0.0], raw.dtype)
    dq = q * jax.lax.rsqrt(jnp.sum(q * q, axis=-1, keepdims=True) + 1e-12)
    return dp, dq


class MotionOutput(nn.Module):
    """Dense(7) with a tiny init, then `motion_from_raw`: f32[..., H] -> (dp f32[..., 3], dq f32[..., 4])."""
    dp_scale: float = 0.05

    @nn.compact
    def __call__(self, h: Array) -> Tuple[Array, Array]:
        raw = nn.Dense(7, kernel_init=_small_init, name="raw")(h)
        return motion_from_raw(raw, self.dp_scale)


# ----------------------------------------------------------------------------------------------
# object-centric dynamics (Figure 1 D)


class DynamicsHead(nn.Module):
    """Object-centric single-step 3D motion predictor.

    Inputs: `crop` f32[B, S, S, S, C] (object-centred crop of the scene memory, S = 16 by default)
    and optionally `action` f32[B, S, S, S, A] (gripper occupancy 1 ch + gripper 3D flow 3 ch, in
    the same crop); if `action` is None, `crop` must already hold those channels. Optionally `vec`
    f32[B, D]: numbers joined to the flattened conv features before the dense layer (the model's
    `dyn_push_vector`: the push start/end relative to the object, as 'xyz' sees it; not in the paper).
    Four 3^3 convs without normalisation (the appendix lists "32, 32, 64" for four layers: we use
    32, 32, 64, 64), ReLU, strides (1, 2, 2, 2): 16^3 -> 2^3 x 64 = 512 features; flatten;
    Dense(256) (+ LayerNorm with `fc_norm`, off by default as in the paper) + ReLU;
    `MotionOutput` (Dense(7)).
    Returns dp f32[B, 3] (metres, raw scaled by `dp_scale` so init predicts ~0) and dq f32[B, 4]
    (unit quaternion, biased to identity at init). `conv`: how its 3D convs are computed (`ConvImpl`).
    """
    conv_channels: Sequence[int] = (32, 32, 64, 64)
    conv_strides: Sequence[int] = (1, 2, 2, 2)
    hidden: int = 256
    dp_scale: float = 0.05
    fc_norm: bool = False         # LayerNorm between the dense layer and its ReLU (as MultiView2DNet)
    conv: ConvImpl = DEFAULT_CONV

    @nn.compact
    def __call__(self, crop: Array, action: Optional[Array] = None,
                 vec: Optional[Array] = None) -> Tuple[Array, Array]:
        if crop.ndim != 5:
            raise ValueError(f"DynamicsHead wants crop f32[B, X, Y, Z, C], got shape {crop.shape}")
        if len(self.conv_channels) != len(self.conv_strides):
            raise ValueError("DynamicsHead: conv_channels and conv_strides differ in length")
        x = crop
        for l, (c, s) in enumerate(zip(self.conv_channels, self.conv_strides)):
            conv = Conv3D(c, (3, 3, 3), strides=(s,) * 3, conv=self.conv, name=f"conv{l}")
            # the first conv sees [crop, action] (split: Conv3D's `extra`, the same numbers and params)
            x = nn.relu(conv(x, action.astype(x.dtype)) if l == 0 and action is not None else conv(x))
        x = x.reshape(x.shape[0], -1)
        if vec is not None:
            if vec.ndim != 2 or vec.shape[0] != x.shape[0]:
                raise ValueError(f"DynamicsHead wants vec f32[B, D] with B = {x.shape[0]}, got shape {vec.shape}")
            x = jnp.concatenate([x, vec.astype(x.dtype)], -1)
        x = nn.Dense(self.hidden, name="fc")(x)
        x = nn.relu(nn.LayerNorm(name="fc_norm")(x) if self.fc_norm else x)
        return MotionOutput(self.dp_scale, name="head")(x)


# ----------------------------------------------------------------------------------------------
# 3D detector


class Detector3D(nn.Module):
    """Single-stage, centre-based (CenterNet-style) 3D detector with a voxel mask head.

    Input: scene memory f32[B, X, Y, Z, F]. A trunk of two 3^3 conv + norm + ReLU layers (`features`
    channels), then per-voxel 1^3 heads. Returns a dict:
      'heatmap' f32[B, X, Y, Z]     objectness logits; target: a Gaussian (sigma in voxels) around
                                    each object's centre voxel, exactly 1 at that voxel
                                    (`losses.detection_targets`); loss: `losses.heatmap_focal_loss`.
      'size'    f32[B, X, Y, Z, 3]  box extent (hi - lo) in voxel units, read at the centre voxel.
      'offset'  f32[B, X, Y, Z, 3]  sub-voxel centre offset, (continuous centre index - centre voxel
                                    index), in voxel units, in [-0.5, 0.5]; read at the centre voxel.
      'mask'    f32[B, X, Y, Z]     per-voxel object-occupancy logits (any object; instances are
                                    assigned to the nearest detected centre elsewhere).
    Size and offset losses are L1 masked at the centre voxels (`losses.masked_l1_loss`).
    The heatmap bias starts at -2.19 (sigmoid = 0.1), the usual focal-loss prior. `conv`: how its trunk's
    3D convs are computed (`ConvImpl`).
    """
    features: int = 32
    norm: str = "group"
    conv: ConvImpl = DEFAULT_CONV

    @nn.compact
    def __call__(self, m: Array, train: bool = False) -> dict:
        if m.ndim != 5:
            raise ValueError(f"Detector3D wants f32[B, X, Y, Z, F], got shape {m.shape}")
        x = _ConvNormRelu(self.features, (3, 3, 3), 1, self.norm, self.conv, name="trunk0")(m, train)
        x = _ConvNormRelu(self.features, (3, 3, 3), 1, self.norm, self.conv, name="trunk1")(x, train)
        # The four 1^3 heads (Conv3D's params, names and init draws) as ONE matmul to 8 channels, its bias
        # gradient summed over wide rows (`_bias_add`). Why: a bias gradient is a sum over every voxel of the
        # batch (millions), which XLA ran as a slow narrow reduction per head (a profile: docs/archive/BENCHMARKS-history.md).
        c = x.shape[-1]
        heads = (("heatmap", 1, nn.initializers.constant(-2.19)), ("size", 3, nn.initializers.zeros_init()),
                 ("offset", 3, nn.initializers.zeros_init()), ("mask", 1, nn.initializers.zeros_init()))
        kb = [_ConvParams(f, (1, 1, 1), bias_init=init, name=name)(c) for name, f, init in heads]
        kernel = jnp.concatenate([k.reshape(c, -1) for k, _ in kb], axis=-1)       # f32[C, 8]
        bias = jnp.concatenate([b for _, b in kb])
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias)
        y = _bias_add(x @ kernel, bias)
        return {"heatmap": y[..., 0], "size": y[..., 1:4], "offset": y[..., 4:7], "mask": y[..., 7]}


class _ConvParams(nn.Module):
    """Declares `Conv3D`'s parameters (same names, shapes, initialisers, creation order) and returns them:
    (kernel f32[kx, ky, kz, C, features], bias f32[features]) for C input channels."""
    features: int
    kernel_size: Sequence[int] = (1, 1, 1)
    bias_init: nn.initializers.Initializer = nn.initializers.zeros_init()

    @nn.compact
    def __call__(self, c: int) -> Tuple[Array, Array]:
        kernel = self.param("kernel", nn.initializers.lecun_normal(), tuple(self.kernel_size) + (c, self.features),
                            jnp.float32)
        return kernel, self.param("bias", self.bias_init, (self.features,), jnp.float32)


@jax.custom_vjp
def _bias_add(y: Array, b: Array) -> Array:
    """y f32[..., F] + b f32[F]; the gradient of b is summed over rows of up to 1,024 values (R voxels x F
    channels, R a power of 2 dividing the voxel count) and then over R, not down one narrow column per channel."""
    return y + b


def _bias_add_fwd(y, b):
    return y + b, None


def _bias_add_bwd(_, g):
    F = g.shape[-1]
    n = g.size // F
    r = 1
    while r * 2 * F <= 1024 and n % (r * 2) == 0:
        r *= 2
    db = jnp.sum(g.reshape(n // r, r * F).astype(jnp.float32), axis=0).reshape(r, F).sum(0)
    return g, db.astype(g.dtype)       # b has y's dtype (promote_dtype)


_bias_add.defvjp(_bias_add_fwd, _bias_add_bwd)


# ----------------------------------------------------------------------------------------------
# view prediction


class ViewDecoder2D(nn.Module):
    """Decodes a projected feature tensor f32[B, H', W', D, C] (features sampled on D depth planes of
    the target camera) to RGB f32[B, H, W, 3] in [0, 1], H = H' * 2^(len(features) - 1).

    D is folded into channels ([B, H', W', D*C]); a 3x3 conv (features[0]) + norm + ReLU; then for
    each further entry a sub-pixel x2 up-sampling + norm + ReLU and a 3x3 conv + norm + ReLU; a final
    1x1 conv to 3 channels and a sigmoid.
    """
    features: Sequence[int] = (64, 32)
    norm: str = "group"

    @nn.compact
    def __call__(self, feats: Array, train: bool = False) -> Array:
        if feats.ndim != 5:
            raise ValueError(f"ViewDecoder2D wants f32[B, H, W, D, C], got shape {feats.shape}")
        B, H, W, D, C = feats.shape
        x = feats.reshape(B, H, W, D * C)
        x = _ConvNormRelu(self.features[0], (3, 3), 1, self.norm, name="in")(x, train)
        for l, f in enumerate(self.features[1:]):
            x = SubpixelUp2D(f, name=f"up{l}")(x)
            x = nn.relu(Norm(self.norm, name=f"up{l}_norm")(x, train))
            x = _ConvNormRelu(f, (3, 3), 1, self.norm, name=f"conv{l}")(x, train)
        return nn.sigmoid(nn.Conv(3, (1, 1), name="rgb")(x))


# ----------------------------------------------------------------------------------------------
# baselines


class XYZMLP(nn.Module):
    """'XYZ' baseline (appendix): four Dense(32) + ReLU layers on the object's pose and the action,
    then `MotionOutput` (Dense(7)).

    Inputs: pos f32[B, 3], quat f32[B, 4] (wxyz), action f32[B, A], and optionally `neighbour`
    f32[B, 7] (the other object's pos + quat in 2-object scenes). Returns dp f32[B, 3], dq f32[B, 4].
    """
    hidden: Sequence[int] = (32, 32, 32, 32)
    dp_scale: float = 0.05

    @nn.compact
    def __call__(self, pos: Array, quat: Array, action: Array,
                 neighbour: Optional[Array] = None) -> Tuple[Array, Array]:
        parts = [pos, quat, action] + ([] if neighbour is None else [neighbour])
        x = jnp.concatenate(parts, axis=-1)
        for l, h in enumerate(self.hidden):
            x = nn.relu(nn.Dense(h, name=f"fc{l}")(x))
        return MotionOutput(self.dp_scale, name="head")(x)


class MultiView2DNet(nn.Module):
    """'2D multi-view' baseline (appendix): object-centred image patches per view through a 7-layer CNN.

    Inputs: patches f32[B, V, h, w, Cin] (RGB-D, Cin = 4), action f32[B, A], T_wc f32[B, V, 4, 4]
    (or [B, V, 3, 4]) camera-to-world poses. V is fixed per model (the dense layer's input size).
    CNN (weights shared across views): channels 16, 32, 32, 64, 64, 128, 128 (the paper lists six
    sizes for seven layers; we repeat 128 for the last), kernels 3, 5, 3, 5, 3, 5, 3, strides
    2, 1, 2, 1, 2, 1, 2 (h / 16: 32^2 -> 2^2, 64^2 -> 4^2), each norm + ReLU. Per view: flatten,
    concatenate the action and the flattened top 3x4 of T_wc; concatenate views; Dense(256),
    LayerNorm (`fc_norm`, our addition: without it the dense layer died on paper_1obj), ReLU;
    `MotionOutput` (Dense(7)). Returns dp f32[B, 3], dq f32[B, 4].
    """
    channels: Sequence[int] = (16, 32, 32, 64, 64, 128, 128)
    kernels: Sequence[int] = (3, 5, 3, 5, 3, 5, 3)
    strides: Sequence[int] = (2, 1, 2, 1, 2, 1, 2)
    hidden: int = 256
    dp_scale: float = 0.05
    norm: str = "group"
    fc_norm: bool = True          # LayerNorm before the dense layer's ReLU (see __call__; False = as in the paper)

    @nn.compact
    def __call__(self, patches: Array, action: Array, T_wc: Array,
                 train: bool = False) -> Tuple[Array, Array]:
        if patches.ndim != 5:
            raise ValueError(f"MultiView2DNet wants patches f32[B, V, h, w, C], got {patches.shape}")
        if not len(self.channels) == len(self.kernels) == len(self.strides):
            raise ValueError("MultiView2DNet: channels, kernels and strides differ in length")
        B, V = patches.shape[:2]
        x = patches.reshape(B * V, *patches.shape[2:])
        for l, (c, k, s) in enumerate(zip(self.channels, self.kernels, self.strides)):
            x = _ConvNormRelu(c, (k, k), s, self.norm, name=f"conv{l}")(x, train)
        x = x.reshape(B, V, -1)
        pose = T_wc[..., :3, :4].reshape(B, V, 12).astype(x.dtype)
        act = jnp.broadcast_to(action[:, None, :].astype(x.dtype), (B, V, action.shape[-1]))
        x = jnp.concatenate([x, act, pose], axis=-1).reshape(B, -1)
        x = nn.Dense(self.hidden, name="fc")(x)
        # LayerNorm between the dense layer and its ReLU (not in the paper, which normalises its conv
        # layers only). The dense input is mostly non-negative ReLU features (fan-in ~1.6k), so Adam's
        # near-uniform early steps on the kernel shift every unit's pre-activation the same way for
        # every input. On paper_1obj (256 trajectories, seed 0) all 256 units were dead by step 100,
        # on the GPU and on the CPU alike, and the net predicted a constant (about zero motion).
        # Normalising the pre-activations across units keeps about half of them active per input.
        x = nn.LayerNorm(name="fc_norm")(x) if self.fc_norm else x
        x = nn.relu(x)
        return MotionOutput(self.dp_scale, name="head")(x)
