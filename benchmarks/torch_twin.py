"""PyTorch twin of the 'ours' model up to its predicted motion, for speed comparisons against JAX
(benchmarks/bench_torch.py; studies/bench_encoder.py times the scene encoder alone). Not a dependency of
the package: torch is imported here only.

Same layers and maths as the JAX model (gphys_jax/nets.py, kinds/ours.py, kinds/frames.py, action.py,
geometry/): `SceneEncoderTorch` is GeometryAwareNet.scene up to M: per-view UNet2D over RGB-D at output
stride 2 -> unproject into the world grid (+ 2 depth-occupancy channels) -> per-view UNet3D ->
visibility-masked mean over views (+ a 'seen' channel) -> aggregate UNet3D -> M. `OursTorch` adds what
training's single step does after it (kinds.ours._perceive with gt boxes, then _predict): a crop of M
around each object (`crop_scale` times the scene voxel, trilinear), with `push_frame` the crop turned by
minus the push's yaw about its centre (trilinear) and the push turned with it, the action's gripper mask
and flow at the crop points (x `action_gain`), `DynamicsHeadTorch` on [crop, action fields], and the
motion turned back into the world frame. GroupNorm (groups = nets.group_count, eps 1e-6 as flax), ReLU,
sub-pixel x2 up-sampling as a 3^k conv + depth-to-space written with reshape/permute in the JAX channel
order ((dx*2+dy)*2+dz)*C + c (torch.nn.PixelShuffle orders c*r^2 + ..., which would not take copied
weights). Module and attribute names mirror the flax names, so `load_flax_params` copies a JAX parameter
tree 1:1 (kernels transposed to (Cout, Cin, *k); the head's dense kernel also reordered from JAX's
channels-last flattening to torch's channels-first one).

Layout: torch tensors are channels-first [N, C, X, Y, Z] (2D: [N, C, H, W]) holding the same axes as the
JAX [N, X, Y, Z, C]; `channels_last=True` stores them channels_last(_3d) in memory.

Trilinear sampling (`trilinear`): JAX's `geometry.trilinear` puts voxel i's centre at continuous
coordinate i and lets corners outside the volume contribute zero; that is `F.grid_sample(mode='bilinear',
padding_mode='zeros', align_corners=True)` with coordinates normalised as 2 i / (n - 1) - 1 and given in
(z, y, x) order (grid_sample's last coordinate indexes the first spatial axis). Geometry (projection,
crop and turn coordinates, sampling, action fields, the frame turn of the motion) runs in f32 with
autocast off, as JAX computes it in f32; under autocast the networks run in the autocast dtype.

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
    """nets.group_count: the GroupNorm group count of `channels` (the largest divisor <= max_groups)."""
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
    """GroupNorm holder named like flax's Norm -> 'gn': [N, C, ...] -> [N, C, ...]."""

    def __init__(self, c: int):
        super().__init__()
        self.gn = nn.GroupNorm(group_count(c), c, eps=1e-6)

    def forward(self, x):
        return self.gn(x)


def same_pads(n: int, k: int, s: int) -> tuple:
    """flax/XLA 'SAME' padding (lo, hi) of one axis of size n for a k-tap conv at stride s."""
    o = -(-n // s)
    tot = max((o - 1) * s + k - n, 0)
    return tot // 2, tot - tot // 2


def pad_same(x: torch.Tensor, k: int, s: int, nd: int) -> torch.Tensor:
    """x [N, C, *spatial] zero-padded as 'SAME' pads it for a k-tap conv at stride s (nd spatial axes;
    F.pad's order: last axis first)."""
    pads = []
    for n in reversed(x.shape[2:2 + nd]):
        pads.extend(same_pads(int(n), k, s))
    return F.pad(x, pads) if any(pads) else x


def _conv(nd, cin, cout, k, stride=1, bias=True, exact=True):
    Conv = nn.Conv3d if nd == 3 else nn.Conv2d
    pad = 0 if (stride > 1 and exact) else k // 2
    return Conv(cin, cout, k, stride=stride, padding=pad, bias=bias)


class ConvNormRelu(nn.Module):
    """nets._ConvNormRelu, 3^nd kernel: [N, Cin, *S] -> [N, Cout, *ceil(S / stride)] (conv, GroupNorm, ReLU)."""

    def __init__(self, nd, cin, cout, stride=1, exact=True):
        super().__init__()
        self.nd, self.stride, self.exact = nd, stride, exact
        self.conv = _conv(nd, cin, cout, 3, stride, bias=False, exact=exact)
        self.norm = GN(cout)

    def forward(self, x):
        if self.stride > 1 and self.exact:    # flax SAME for stride 2 on even sizes: pad (0, 1)
            x = pad_same(x, 3, self.stride, self.nd)
        return F.relu(self.norm(self.conv(x)))


class SubpixelUp(nn.Module):
    """nets.SubpixelUp2D/3D: [N, Cin, *S] -> [N, Cout, *2S] (3^nd conv to 2^nd Cout channels, depth-to-space)."""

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


# ----------------------------------------------------------------------------------------------
# object crops, the push frame and the dynamics head (kinds/core.py, kinds/frames.py, kinds/ours.py)


def trilinear(vol: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """geometry.trilinear, batched: vol f32[N, C, X, Y, Z], coords f32[N, P0, P1, P2, 3] (continuous voxel
    coordinates (x, y, z), voxel i's centre at i) -> f32[N, C, P0, P1, P2]. Corners outside the volume
    contribute zero (grid_sample's zeros padding with align_corners=True is that convention). In f32
    whatever vol's dtype, as JAX computes it. X, Y, Z >= 2."""
    dims = vol.shape[2:]
    if min(dims) < 2:
        raise ValueError(f"trilinear: every spatial axis needs 2 or more voxels, got {tuple(dims)}")
    scale = torch.tensor([2.0 / (n - 1) for n in dims], dtype=torch.float32, device=vol.device)
    g = (coords.float() * scale - 1.0).flip(-1)          # grid_sample reads (z, y, x): its x indexes the last axis
    return F.grid_sample(vol.float(), g, mode="bilinear", padding_mode="zeros", align_corners=True)


def quat_from_yaw(yaw: torch.Tensor) -> torch.Tensor:
    """geometry.quat_from_yaw: f32[...] radians about +z -> f32[..., 4] (w, x, y, z)."""
    h = 0.5 * yaw
    z = torch.zeros_like(h)
    return torch.stack([torch.cos(h), z, z, torch.sin(h)], -1)


def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """geometry.quat_to_mat: unit f32[..., 4] (w, x, y, z) -> f32[..., 3, 3] (R @ v rotates v)."""
    w, x, y, z = q.unbind(-1)
    r = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1)
    return r.reshape(q.shape[:-1] + (3, 3))


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """geometry.quat_mul, the Hamilton product a * b: f32[..., 4] x2 -> f32[..., 4]."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """geometry.quat_conj: f32[..., 4] -> f32[..., 4] (w, -x, -y, -z)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """geometry.quat_rotate: unit q f32[..., 4], v f32[..., 3] -> R(q) v f32[..., 3]."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def push_frame(pos: torch.Tensor, action: torch.Tensor):
    """kinds.frames.push_frame: pos f32[B, O, 3], action f32[B, 4] (x0, y0, x1, y1) -> (yaw f32[B] of the
    push direction, the push turned by -yaw about each object's centre f32[B, O, 4])."""
    d = action[:, 2:] - action[:, :2]
    yaw = torch.atan2(d[:, 1], d[:, 0])
    c, s = torch.cos(-yaw)[:, None], torch.sin(-yaw)[:, None]
    ctr = pos[..., :2]

    def rot(v):
        r = v - ctr
        return ctr + torch.stack([c * r[..., 0] - s * r[..., 1], s * r[..., 0] + c * r[..., 1]], -1)

    return yaw, torch.cat([rot(action[:, None, :2].expand_as(ctr)), rot(action[:, None, 2:].expand_as(ctr))], -1)


def from_push_frame(dp: torch.Tensor, dq: torch.Tensor, yaw: torch.Tensor):
    """kinds.frames.from_push_frame: dp f32[..., 3], dq f32[..., 4] predicted in the push frame, yaw f32[...]
    (broadcast against dp[..., 0]) -> (R_z(yaw) dp, q_z(yaw) dq q_z(yaw)^-1) in the world frame."""
    q = quat_from_yaw(yaw.expand(dp.shape[:-1]))
    return quat_rotate(q, dp), quat_mul(quat_mul(q, dq), quat_conj(q))


def motion_from_raw(raw: torch.Tensor, dp_scale: float):
    """nets.motion_from_raw: f32[..., 7] -> (dp f32[..., 3] = dp_scale raw[:3], dq f32[..., 4] =
    normalise(raw[3:] + (1, 0, 0, 0)))."""
    dp = dp_scale * raw[..., :3]
    q = raw[..., 3:7] + raw.new_tensor([1.0, 0.0, 0.0, 0.0])
    return dp, q * torch.rsqrt(torch.sum(q * q, -1, keepdim=True) + 1e-12)


class MotionOutputTorch(nn.Module):
    """nets.MotionOutput: Dense(7) named 'raw', then `motion_from_raw` in f32: f32[N, H] -> (dp f32[N, 3],
    dq f32[N, 4])."""

    def __init__(self, hidden: int, dp_scale: float):
        super().__init__()
        self.dp_scale = dp_scale
        self.raw = nn.Linear(hidden, 7)

    def forward(self, h):
        return motion_from_raw(self.raw(h).float(), self.dp_scale)


class DynamicsHeadTorch(nn.Module):
    """nets.DynamicsHead (without `vec` and `fc_norm`): x f32[N, Cin, S, S, S] (crop channels, then the 4 action
    channels: its first conv is flax's conv of [crop, action]) -> (dp f32[N, 3], dq f32[N, 4]). 3^3 convs with
    bias and ReLU at `strides`, flatten (channels-first: `load_flax_params` reorders the dense kernel),
    Dense(hidden) + ReLU, `MotionOutputTorch`."""

    def __init__(self, cin: int, channels: Sequence[int] = (32, 32, 64, 64), strides: Sequence[int] = (1, 2, 2, 2),
                 hidden: int = 256, dp_scale: float = 0.05, crop_size: int = 16, exact: bool = True):
        super().__init__()
        if len(channels) != len(strides):
            raise ValueError("DynamicsHeadTorch: channels and strides differ in length")
        self.strides, self.exact = tuple(strides), exact
        prev, n = cin, crop_size
        for l, (c, st) in enumerate(zip(channels, strides)):
            setattr(self, f"conv{l}", _conv(3, prev, c, 3, st, bias=True, exact=exact))
            prev, n = c, -(-n // st)
        self.out_shape = (prev, n, n, n)          # the last conv's output per example: flax flattens (x, y, z, c)
        self.fc = nn.Linear(prev * n ** 3, hidden)
        self.head = MotionOutputTorch(hidden, dp_scale)

    def forward(self, x):
        for l, st in enumerate(self.strides):
            if st > 1 and self.exact:
                x = pad_same(x, 3, st, 3)
            x = F.relu(getattr(self, f"conv{l}")(x))
        return self.head(F.relu(self.fc(torch.flatten(x, 1))))

    def fc_kernel_from_flax(self, kernel: np.ndarray) -> np.ndarray:
        """flax 'fc' kernel f32[X*Y*Z*C, H] (rows in (x, y, z, c) order) -> torch weight f32[H, C*X*Y*Z]."""
        c, X, Y, Z = self.out_shape
        return kernel.reshape(X, Y, Z, c, -1).transpose(3, 0, 1, 2, 4).reshape(c * X * Y * Z, -1).T


class OursTorch(SceneEncoderTorch):
    """'ours' up to its predicted motion, as training's single step computes it (kinds.ours._perceive with gt
    boxes, then _predict): M = the scene encoder's (`SceneEncoderTorch`), a crop of M at each object, turned
    into the push's frame (`push_frame`), the action fields, `DynamicsHeadTorch`, the motion back in the world
    frame, zero motion for invalid objects.

    forward(rgb f32[B, V, H, W, 3], depth f32[B, V, H, W], K f32[B, V, 3, 3], T_wc f32[B, V, 4, 4],
    pos f32[B, O, 3] (object centres, world metres), action f32[B, 4] (x0, y0, x1, y1), valid bool[B, O])
    -> (dp f32[B, O, 3], dq f32[B, O, 4]). Keyword arguments besides the encoder's are ModelConfig's fields
    of the same meaning (`softness` = ModelConfig.softness, metres).
    """

    def __init__(self, grid_lo=(-0.32, -0.32, -0.02), grid_hi=(0.32, 0.32, 0.14), grid_shape=(64, 64, 16), *,
                 crop_size=16, crop_scale=1.0, dyn_channels=(32, 32, 64, 64), dyn_strides=(1, 2, 2, 2),
                 dyn_hidden=256, dp_scale=0.05, push_frame=True, effector_radius=0.01, effector_length=0.10,
                 push_height=0.02, softness=0.005, flow_scale=10.0, action_gain=1.0, exact=True,
                 channels_last=False, **encoder_kw):
        super().__init__(grid_lo, grid_hi, grid_shape, exact=exact, channels_last=channels_last, **encoder_kw)
        feat = encoder_kw.get("feat", 32)
        self.crop_size, self.use_push_frame = int(crop_size), bool(push_frame)
        self.radius, self.length, self.height = effector_radius, effector_length, push_height
        self.softness, self.flow_scale, self.gain = softness, flow_scale, action_gain
        vs = np.asarray([(h - l) / s for l, h, s in zip(grid_lo, grid_hi, grid_shape)], np.float32)
        cvox = vs * np.float32(crop_scale)                          # as JAX: f32(voxel) * scale, in f32
        k = np.arange(self.crop_size, dtype=np.float32) - np.float32((self.crop_size - 1) / 2.0)
        off = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1) * cvox   # action.crop_points' offsets
        for name, a in (("lo", np.asarray(grid_lo, np.float32)), ("vs", vs), ("crop_voxel", cvox), ("crop_off", off)):
            self.register_buffer(name, torch.from_numpy(np.ascontiguousarray(a, np.float32)), persistent=False)
        self.dynamics = DynamicsHeadTorch(feat + 4, dyn_channels, dyn_strides, dyn_hidden, dp_scale,
                                          self.crop_size, exact)
        if channels_last:
            for m in self.dynamics.modules():
                if isinstance(m, nn.Conv3d):
                    m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last_3d)

    def crop_objects(self, m: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """kinds.core.crop_objects: M f32[B, C, X, Y, Z], pos f32[B, O, 3] -> f32[B * O, C, S, S, S], trilinear
        samples of M at each object's S^3 crop points (crop voxel = crop_scale x the scene voxel)."""
        B, O = pos.shape[:2]
        S = self.crop_size
        pts = pos[:, :, None, None, None, :].float() + self.crop_off              # [B, O, S, S, S, 3] world
        idx = (pts - self.lo) / self.vs - 0.5                                     # geometry.world_to_voxel
        out = trilinear(m, idx.reshape(B, O * S, S, S, 3))                        # [B, C, O * S, S, S]
        C = out.shape[1]
        return out.reshape(B, C, O, S, S, S).transpose(1, 2).reshape(B * O, C, S, S, S)

    def turn(self, crops: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """kinds.frames.turn_crops (geometry.rotate_crop by quat_from_yaw(-yaw)): crops f32[N, C, S, S, S],
        yaw f32[N] -> f32[N, C, S, S, S]; output(x) = input(c + R^T (x - c)) in metric offsets from the centre."""
        N, S = crops.shape[0], self.crop_size
        R = quat_to_mat(quat_from_yaw(-yaw))                                       # [N, 3, 3]
        c = (S - 1) / 2.0
        src = torch.matmul(self.crop_off.reshape(1, -1, 3), R) / self.crop_voxel + c   # row form of R^T off
        return trilinear(crops, src.reshape(N, S, S, S, 3))

    def action_fields(self, pos: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """kinds.ours._action_fields (action.action_fields at action.crop_points): pos f32[B, O, 3], action
        f32[B, O, 4] (one push per object) -> f32[B * O, 4, S, S, S]: gripper mask and flow, x action_gain."""
        B, O = pos.shape[:2]
        S = self.crop_size
        pts = pos[:, :, None, None, None, :].float() + self.crop_off              # [B, O, S, S, S, 3]
        a = action.float()[:, :, None, None, None, :]
        a0, ab = a[..., 0:2], a[..., 2:4] - a[..., 0:2]
        pxy = pts[..., :2]
        t = torch.sum((pxy - a0) * ab, -1) / torch.clamp(torch.sum(ab * ab, -1), min=1e-12)
        t = torch.clamp(t, 0.0, 1.0)
        dxy2 = torch.sum((pxy - (a0 + t[..., None] * ab)) ** 2, -1)
        z = pts[..., 2]
        dz = torch.clamp(torch.maximum(self.height - z, z - (self.height + self.length)), min=0.0)
        d = torch.sqrt(dxy2 + dz * dz + 1e-12)                                    # action.capsule_distance
        mask = torch.sigmoid((self.radius - d) / self.softness)
        disp = torch.cat([ab, torch.zeros_like(ab[..., :1])], -1)
        f = torch.cat([mask[..., None], self.flow_scale * mask[..., None] * disp], -1)
        f = f if self.gain == 1.0 else self.gain * f
        return f.reshape(B * O, S, S, S, 4).permute(0, 4, 1, 2, 3)

    def motion(self, m, pos, action, valid, parts: dict | None = None):
        """kinds.ours._predict on the crops of M: M f32[B, F, X, Y, Z], pos f32[B, O, 3], action f32[B, 4],
        valid bool[B, O] -> (dp f32[B, O, 3], dq f32[B, O, 4]), world frame. `parts`, a dict, gets the
        intermediates: crops, turned, fields ([B * O, C, S, S, S]), yaw [B]."""
        B, O = pos.shape[:2]
        with torch.autocast(pos.device.type, enabled=False):                      # geometry in f32, as JAX
            crops = self.crop_objects(m, pos)
            if self.use_push_frame:
                yaw, act = push_frame(pos.float(), action.float())
                turned = self.turn(crops, yaw.repeat_interleave(O))
            else:
                yaw, act, turned = None, action.float()[:, None].expand(B, O, 4), crops
            fields = self.action_fields(pos, act)
        dp, dq = self.dynamics(self._cl3(torch.cat([turned, fields], 1)))
        with torch.autocast(pos.device.type, enabled=False):
            dp, dq = dp.float().reshape(B, O, 3), dq.float().reshape(B, O, 4)
            if yaw is not None:
                dp, dq = from_push_frame(dp, dq, yaw[:, None])
            v = valid[..., None]
            dp = torch.where(v, dp, torch.zeros_like(dp))
            dq = torch.where(v, dq, dq.new_tensor([1.0, 0.0, 0.0, 0.0]).expand_as(dq))
        if parts is not None:
            parts.update(crops=crops, turned=turned, fields=fields, yaw=yaw)
        return dp, dq

    def forward(self, rgb, depth, K, T_wc, pos, action, valid):
        """See the class docstring: -> (dp f32[B, O, 3], dq f32[B, O, 4])."""
        return self.motion(super().forward(rgb, depth, K, T_wc), pos, action, valid)

    def parts(self, rgb, depth, K, T_wc, pos, action, valid) -> dict:
        """forward's intermediates: {'M': f32[B, F, X, Y, Z], 'crops', 'turned', 'fields', 'yaw', 'dp', 'dq'}."""
        out = {"M": super().forward(rgb, depth, K, T_wc)}
        out["dp"], out["dq"] = self.motion(out["M"], pos, action, valid, out)
        return out


def param_count(model: nn.Module) -> int:
    """The number of parameters of a torch module."""
    return sum(p.numel() for p in model.parameters())


def torch_arrays(model: nn.Module, params: dict) -> dict:
    """A flax params tree (or one of its shape, e.g. its gradients) in `model`'s layout: {torch parameter name:
    f32 ndarray of that parameter's shape}. Names mirror each other ('unet2d.down0.conv.weight' <-> params
    ['unet2d']['down0']['conv']['kernel']); kernels (*k, Cin, Cout) -> (Cout, Cin, *k), dense kernels
    transposed (the dynamics head's 'fc' also reordered, `DynamicsHeadTorch.fc_kernel_from_flax`); GroupNorm
    scale -> weight. Raises KeyError on a missing flax leaf or a shape mismatch, ValueError if flax leaves
    are left over."""
    used, out = set(), {}
    for name, p in model.named_parameters():
        parts = name.split(".")
        leaf = parts[-1]
        if leaf == "weight":
            leaf = "kernel" if p.ndim > 1 else "scale"
        node = params
        for k in parts[:-1] + [leaf]:
            node = node[k]
        a = np.array(node, np.float32)                      # a copy: writable, float32
        owner = model.get_submodule(".".join(parts[:-2])) if len(parts) > 2 else model
        if isinstance(owner, DynamicsHeadTorch) and parts[-2] == "fc" and leaf == "kernel":
            a = owner.fc_kernel_from_flax(a)
        elif a.ndim > 1:
            nd = a.ndim - 2
            a = np.transpose(a, (nd + 1, nd) + tuple(range(nd)))
        if tuple(a.shape) != tuple(p.shape):
            raise KeyError(f"{name}: flax shape {a.shape} vs torch {tuple(p.shape)}")
        out[name] = np.ascontiguousarray(a)
        used.add(tuple(parts[:-1] + [leaf]))

    def leaves(d, pre=()):
        for k, v in d.items():
            if isinstance(v, dict) or hasattr(v, "items"):
                yield from leaves(v, pre + (k,))
            else:
                yield pre + (k,)
    extra = [l for l in leaves(params) if l not in used]
    if extra:
        raise ValueError(f"flax leaves without a torch twin: {extra[:5]} ...")
    return out


def load_flax_params(model: nn.Module, params: dict) -> int:
    """Copy a flax params tree ({'unet2d', 'view3d', 'agg3d'} for `SceneEncoderTorch`, + 'dynamics' for
    `OursTorch`) into `model` through `torch_arrays`. Returns the number of tensors copied."""
    arrays = torch_arrays(model, params)
    with torch.no_grad():
        for name, p in model.named_parameters():
            p.copy_(torch.from_numpy(arrays[name]).to(p.device))
    return len(arrays)
