"""PyTorch twin of the 'ours' scene encoder (gphys_jax.model.GeometryAwareNet.scene up to M), for speed
comparisons (studies/bench_encoder.py). Not a dependency of the package: torch is imported here only.

Same layers as the JAX model (gphys_jax/nets.py, model.py): per-view UNet2D over RGB-D at output stride 2
-> unproject into the world grid (+ 2 depth-occupancy channels) -> per-view UNet3D -> visibility-masked
mean over views (+ a 'seen' channel) -> aggregate UNet3D -> M. GroupNorm (groups = nets.group_count,
eps 1e-6 as flax), ReLU, sub-pixel x2 up-sampling as a 3^k conv + depth-to-space written with
reshape/permute in the JAX channel order ((dx*2+dy)*2+dz)*C + c (torch.nn.PixelShuffle orders
c*r^2 + ..., which would not take copied weights). Module and attribute names mirror the flax names, so
`load_flax_params` copies a JAX parameter tree 1:1 (kernels transposed to (Cout, Cin, *k)).

Layout: torch tensors are channels-first [N, C, X, Y, Z] (2D: [N, C, H, W]) holding the same axes as the
JAX [N, X, Y, Z, C]; `channels_last=True` stores them channels_last(_3d) in memory.

Two details to get bit-for-bit semantics (`exact=True`, the default):
  - flax 'SAME' padding of a stride-2 3x3 conv on an even size pads (0, 1), not (1, 1): exact mode
    applies F.pad(0, 1) then an unpadded conv. `exact=False` uses the usual symmetric padding=1 (what
    one would write in PyTorch; the same FLOPs, sampling shifted by one input pixel/voxel).
  - the JAX bilinear sampler clamps to the edge pixel inside the image rectangle [0, w] x [0, h] and is
    zero outside, so unprojection is grid_sample(padding_mode='border', align_corners=False) times an
    inside-the-image mask. `unproject_padding='zeros'` uses grid_sample's zeros padding instead (the
    half-pixel border then fades to zero; differs from JAX only in that border).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

MIN_DEPTH = 1e-6  # gphys_jax.geometry.cameras.MIN_DEPTH


def group_count(channels: int, max_groups: int = 8) -> int:
    g = min(max_groups, channels)
    while channels % g:
        g -= 1
    return g


def depth_to_space_3d(x: torch.Tensor) -> torch.Tensor:
    """[N, 8C, X, Y, Z] -> [N, C, 2X, 2Y, 2Z]; channel ((dx*2+dy)*2+dz)*C + c -> (2i+dx, 2j+dy, 2k+dz), c."""
    n, c8, X, Y, Z = x.shape
    c = c8 // 8
    x = x.reshape(n, 2, 2, 2, c, X, Y, Z)
    x = x.permute(0, 4, 5, 1, 6, 2, 7, 3)          # n, c, X, dx, Y, dy, Z, dz
    return x.reshape(n, c, 2 * X, 2 * Y, 2 * Z)


def depth_to_space_2d(x: torch.Tensor) -> torch.Tensor:
    """[N, 4C, H, W] -> [N, C, 2H, 2W]; channel (di*2+dj)*C + c -> (2i+di, 2j+dj), c."""
    n, c4, H, W = x.shape
    c = c4 // 4
    x = x.reshape(n, 2, 2, c, H, W).permute(0, 3, 4, 1, 5, 2)   # n, c, H, di, W, dj
    return x.reshape(n, c, 2 * H, 2 * W)


class GN(nn.Module):
    """GroupNorm holder named like flax's Norm -> 'gn'."""

    def __init__(self, c: int):
        super().__init__()
        self.gn = nn.GroupNorm(group_count(c), c, eps=1e-6)

    def forward(self, x):
        return self.gn(x)


def _conv(nd, cin, cout, k, stride=1, bias=True, exact=True):
    Conv = nn.Conv3d if nd == 3 else nn.Conv2d
    pad = 0 if (stride == 2 and exact) else k // 2
    return Conv(cin, cout, k, stride=stride, padding=pad, bias=bias)


class ConvNormRelu(nn.Module):
    def __init__(self, nd, cin, cout, stride=1, exact=True):
        super().__init__()
        self.nd, self.stride, self.exact = nd, stride, exact
        self.conv = _conv(nd, cin, cout, 3, stride, bias=False, exact=exact)
        self.norm = GN(cout)

    def forward(self, x):
        if self.stride == 2 and self.exact:   # flax SAME for stride 2 on even sizes: pad (0, 1)
            x = F.pad(x, (0, 1) * self.nd)
        return F.relu(self.norm(self.conv(x)))


class SubpixelUp(nn.Module):
    def __init__(self, nd, cin, cout):
        super().__init__()
        self.nd = nd
        self.conv = _conv(nd, cin, (2 ** nd) * cout, 3)

    def forward(self, x):
        x = self.conv(x)
        return depth_to_space_3d(x) if self.nd == 3 else depth_to_space_2d(x)


class UNet2D(nn.Module):
    """nets.UNet2D: [N, Cin, H, W] -> [N, out, H/s, W/s]."""

    def __init__(self, cin=4, features: Sequence[int] = (32, 64, 128), out_features=32, out_stride=2,
                 exact=True):
        super().__init__()
        self.features, n = tuple(features), len(features)
        self.out_level = out_stride.bit_length() - 1
        prev = cin
        for l, f in enumerate(self.features):
            if l == 0:
                setattr(self, "down0", ConvNormRelu(2, prev, f, 1, exact))
            else:
                setattr(self, f"down{l}a", ConvNormRelu(2, prev, f, 2, exact))
                setattr(self, f"down{l}b", ConvNormRelu(2, f, f, 1, exact))
            prev = f
        for l in range(n - 2, self.out_level - 1, -1):
            f = self.features[l]
            setattr(self, f"up{l}", SubpixelUp(2, prev, f))
            setattr(self, f"up{l}_norm", GN(f))
            setattr(self, f"up{l}_conv", ConvNormRelu(2, 2 * f, f, 1, exact))
            prev = f
        self.out = nn.Conv2d(prev, out_features, 1)

    def forward(self, x):
        skips = []
        for l in range(len(self.features)):
            if l == 0:
                x = self.down0(x)
            else:
                x = getattr(self, f"down{l}b")(getattr(self, f"down{l}a")(x))
            skips.append(x)
        for l in range(len(self.features) - 2, self.out_level - 1, -1):
            x = F.relu(getattr(self, f"up{l}_norm")(getattr(self, f"up{l}")(x)))
            x = torch.cat([x, skips[l]], 1)
            x = getattr(self, f"up{l}_conv")(x)
        return self.out(x)


class UNet3D(nn.Module):
    """nets.UNet3D: [N, Cin, X, Y, Z] -> [N, out, X, Y, Z]."""

    def __init__(self, cin, channels: Sequence[int] = (8, 16, 32, 64), out_features=32, exact=True):
        super().__init__()
        self.channels = tuple(channels)
        prev, skip_ch = cin, [cin]
        for l, c in enumerate(self.channels):
            setattr(self, f"down{l}", ConvNormRelu(3, prev, c, 2, exact))
            skip_ch.append(c)
            prev = c
        skip_ch.pop()
        up_ch = tuple(self.channels[-2::-1]) + (self.channels[0],)
        for l, c in enumerate(up_ch):
            setattr(self, f"up{l}", SubpixelUp(3, prev, c))
            setattr(self, f"up{l}_norm", GN(c))
            prev = c + skip_ch[-1 - l]
        self.n_up = len(up_ch)
        self.out = nn.Conv3d(prev, out_features, 1)

    def forward(self, x):
        skips = [x]
        for l in range(len(self.channels)):
            x = getattr(self, f"down{l}")(x)
            skips.append(x)
        skips.pop()
        for l in range(self.n_up):
            x = F.relu(getattr(self, f"up{l}_norm")(getattr(self, f"up{l}")(x)))
            x = torch.cat([x, skips[-1 - l]], 1)
        return self.out(x)


def grid_centres(lo, hi, shape) -> np.ndarray:
    """f32[X, Y, Z, 3] world voxel centres, computed as GridSpec.centres (float64, then float32)."""
    size = [(h - l) / s for l, h, s in zip(lo, hi, shape)]
    axes = [np.asarray(l + (np.arange(n) + 0.5) * s, np.float32) for l, n, s in zip(lo, shape, size)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def project(K, T_wc, pts):
    """geometry.cameras.project, batched: K [N, 3, 3], T_wc [N, 4, 4], pts [P, 3] -> uv [N, P, 2], z [N, P]."""
    R, t = T_wc[:, :3, :3], T_wc[:, :3, 3]
    xc = torch.matmul(pts[None] - t[:, None], R)             # R^T (p - t)
    z = -xc[..., 2]
    zs = torch.where(z.abs() < MIN_DEPTH, torch.full_like(z, MIN_DEPTH), z)
    a, b = xc[..., 0] / zs, -xc[..., 1] / zs
    k = lambda i, j: K[:, i, j, None]
    u = k(0, 0) * a + k(0, 1) * b + k(0, 2)
    v = k(1, 0) * a + k(1, 1) * b + k(1, 2)
    return torch.stack([u, v], -1), z


class SceneEncoderTorch(nn.Module):
    """rgb f32[B, V, H, W, 3] (in [0, 1]), depth f32[B, V, H, W] (0 = no return), K f32[B, V, 3, 3],
    T_wc f32[B, V, 4, 4] -> M f32[B, F, X, Y, Z] (channels-first; `.permute(0, 2, 3, 4, 1)` for JAX's)."""

    def __init__(self, grid_lo=(-0.32, -0.32, -0.02), grid_hi=(0.32, 0.32, 0.14), grid_shape=(64, 64, 16),
                 unet2d_features=(32, 64, 128), feat2d=32, out_stride=2, unet3d_channels=(8, 16, 32, 64),
                 feat_view=32, feat=32, depth_only=False, exact=True, unproject_padding="border",
                 channels_last=False):
        super().__init__()
        self.grid_shape = tuple(grid_shape)
        size = [(h - l) / s for l, h, s in zip(grid_lo, grid_hi, grid_shape)]
        self.band = math.sqrt(sum(s * s for s in size))          # GridSpec.voxel_diag
        self.register_buffer("pts", torch.from_numpy(grid_centres(grid_lo, grid_hi, grid_shape).reshape(-1, 3)),
                             persistent=False)
        self.depth_only = depth_only
        self.padding = unproject_padding
        self.channels_last = channels_last
        self.unet2d = UNet2D(1 if depth_only else 4, unet2d_features, feat2d, out_stride, exact)
        self.view3d = UNet3D(feat2d + 2, unet3d_channels, feat_view, exact)
        self.agg3d = UNet3D(feat_view + 1, unet3d_channels, feat, exact)
        if channels_last:
            for m in self.modules():
                if isinstance(m, (nn.Conv2d, nn.Conv3d)):
                    fmt = torch.channels_last_3d if isinstance(m, nn.Conv3d) else torch.channels_last
                    m.weight.data = m.weight.data.contiguous(memory_format=fmt)

    def _cl3(self, x):
        return x.contiguous(memory_format=torch.channels_last_3d) if self.channels_last else x

    def unproject(self, f2, K, T_wc, image_hw):
        """f2 [N, C, h, w], K [N, 3, 3] for image_hw, T_wc [N, 4, 4] -> (vox [N, C, X, Y, Z], vis [N, 1, X, Y, Z])."""
        N, C, h, w = f2.shape
        H, W = image_hw
        sx, sy = W // w, H // h
        ox, oy = (sx - 1) / 2.0, (sy - 1) / 2.0
        # geometry.strided_intrinsics: feature pixel i of a stride-s conv tower is centred on image pixel s*i + s - 1
        Ks = torch.stack([(K[:, 0] - ox * K[:, 2]) / sx, (K[:, 1] - oy * K[:, 2]) / sy, K[:, 2]], 1)
        with torch.autocast(K.device.type, enabled=False):                             # geometry in f32
            uv, z = project(Ks, T_wc, self.pts)
        u, v = uv[..., 0], uv[..., 1]
        # the image's own rectangle in feature coordinates (geometry.unproject), then clamp as bilinear_image
        inside = ((u >= -ox / sx) & (u <= w - ox / sx) & (v >= -oy / sy) & (v <= h - oy / sy) & (z > MIN_DEPTH))
        u, v = u.clamp(0.0, float(w)), v.clamp(0.0, float(h))
        g = torch.stack([2.0 * u / w - 1.0, 2.0 * v / h - 1.0], -1)                    # align_corners=False
        g = torch.where(inside[..., None], g, torch.zeros_like(g))
        # coordinates and weights in f32 even under autocast (as the JAX sampler), result in f2's dtype
        with torch.autocast(K.device.type, enabled=False):
            out = F.grid_sample(f2.float(), g[:, None], mode="bilinear", padding_mode=self.padding,
                                align_corners=False).to(f2.dtype)
        vis = inside.to(out.dtype)[:, None, None]                                       # [N, 1, 1, P]
        out = out * vis
        return out.reshape(N, C, *self.grid_shape), vis.reshape(N, 1, *self.grid_shape)

    def depth_occupancy(self, depth, K, T_wc):
        """depth [N, H, W], K for (H, W) -> f32[N, 2, X, Y, Z] (occupied, free); nearest-pixel depth."""
        N, H, W = depth.shape
        with torch.autocast(K.device.type, enabled=False):
            uv, z = project(K, T_wc, self.pts)
        j = torch.floor(uv[..., 0].clamp(-1.0, W + 1.0)).long()
        i = torch.floor(uv[..., 1].clamp(-1.0, H + 1.0)).long()
        inside = (j >= 0) & (j < W) & (i >= 0) & (i < H)
        idx = i.clamp(0, H - 1) * W + j.clamp(0, W - 1)
        dv = torch.gather(depth.reshape(N, H * W), 1, idx)
        ok = inside & (z > MIN_DEPTH) & (dv > 0)
        occ = ok & ((z - dv).abs() < self.band)
        free = ok & (z <= dv - self.band)
        return torch.stack([occ, free], 1).to(depth.dtype).reshape(N, 2, *self.grid_shape)

    def forward(self, rgb, depth, K, T_wc):
        B, V, H, W = depth.shape
        X, Y, Z = self.grid_shape
        d = depth[..., None]
        x = d if self.depth_only else torch.cat([rgb, d], -1)
        x = x.reshape(B * V, H, W, -1).permute(0, 3, 1, 2)                    # NCHW view
        x = x.contiguous(memory_format=torch.channels_last) if self.channels_last else x.contiguous()
        f2 = self.unet2d(x)
        Kf, Tf = K.reshape(B * V, 3, 3), T_wc.reshape(B * V, 4, 4)
        vox, vis = self.unproject(f2, Kf, Tf, (H, W))
        occ = self.depth_occupancy(depth.reshape(B * V, H, W), Kf, Tf)
        x3 = self._cl3(torch.cat([vox, occ.to(vox.dtype)], 1))
        f3 = self.view3d(x3)
        f3 = f3.reshape(B, V, *f3.shape[1:])
        wgt = vis.reshape(B, V, 1, X, Y, Z).to(f3.dtype)
        cnt = wgt.sum(1)
        mean = (f3 * wgt).sum(1) / cnt.clamp(min=1.0)
        seen = cnt.clamp(max=1.0)
        return self.agg3d(self._cl3(torch.cat([mean, seen], 1)))


def param_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def load_flax_params(model: SceneEncoderTorch, params: dict) -> int:
    """Copy a flax params tree {'unet2d': .., 'view3d': .., 'agg3d': ..} into `model` (names mirror each
    other; kernels (*k, Cin, Cout) -> (Cout, Cin, *k); GroupNorm scale -> weight). Returns tensors copied;
    raises KeyError on a missing flax leaf or a shape mismatch, ValueError if flax leaves are left over."""
    used = set()
    n = 0
    with torch.no_grad():
        for name, p in model.named_parameters():
            parts = name.split(".")
            leaf = parts[-1]
            if leaf == "weight":
                leaf = "kernel" if p.ndim > 1 else "scale"
            node = params
            for k in parts[:-1] + [leaf]:
                node = node[k]
            a = np.asarray(node, np.float32)
            if a.ndim > 1:
                nd = a.ndim - 2
                a = np.transpose(a, (nd + 1, nd) + tuple(range(nd)))
            if tuple(a.shape) != tuple(p.shape):
                raise KeyError(f"{name}: flax shape {a.shape} vs torch {tuple(p.shape)}")
            p.copy_(torch.from_numpy(np.ascontiguousarray(a)).to(p.device))
            used.add(tuple(parts[:-1] + [leaf]))
            n += 1

    def leaves(d, pre=()):
        for k, v in d.items():
            if isinstance(v, dict) or hasattr(v, "items"):
                yield from leaves(v, pre + (k,))
            else:
                yield pre + (k,)
    extra = [l for l in leaves(params) if l not in used]
    if extra:
        raise ValueError(f"flax leaves without a torch twin: {extra[:5]} ...")
    return n
