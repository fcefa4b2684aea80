#!/usr/bin/python3
"""MonoIndoor++ in PyTorch: the reference the C++ graph is checked against.

The module's state_dict keys are exactly the parameter and state names of the
clgraph model (models/monoindoor.cpp and the layer files it uses), so one
safetensors file feeds both. Every switch of MonoIndoorConfig::to_json() is
honoured under the same JSON key. The loss follows Monodepth2's code and the
spec (/work/shared/spec/monoindoor.md, sections 1 and 2, exact forms in 2.8).

Training mode (default): one training-mode forward, the loss and backward, no
optimizer step:
  torch_reference.py --weights W.safetensors --inputs I.safetensors \
      --config C.json --out O.safetensors [--double]
writes disp_0..3, depth_0, scale (with depth factorisation), pose_-1, pose_+1,
loss, photometric, smoothness, consistency (when on) and grad.<name> for
every parameter.

Inference mode: the depth network (and scale network) in eval mode:
  torch_reference.py --mode infer --weights W --image I.safetensors \
      --config C.json --out O.safetensors
reads the tensor "image" [N,3,H,W] and writes disp_0 (disp_1..3 when the
weights hold their dispconvs), depth (full resolution, from disp_0) and scale
(with depth factorisation).

Multi-step training mode: the steps that `clgraph train --dump-steps DIR`
recorded, from the same initial weights, with torch.optim.Adam and the
engine's learning-rate schedule (tools/side_by_side.py drives it):
  torch_reference.py --mode train-steps --steps-dir DIR --steps N --lr X \
      --warmup-steps W --out-log LOG.jsonl [--save-state S.safetensors]
reads DIR/config.json, DIR/initial.safetensors and DIR/step_NNNNNN.safetensors
and writes one JSON line per step (step, lr, loss, photometric, smoothness,
consistency); --save-state writes the parameters, BatchNorm statistics and
Adam moments after the last step under the names of a clgraph checkpoint.
--resume-state CKPT --first-step K starts from such a state instead (a clgraph
checkpoint written after step K-1, its Adam moments included) and runs steps
K..N: the reference continuing the engine's trajectory.

Synthetic training mode: N training steps (forward, loss, backward, Adam) on
random frames at a given size and batch, for measuring time and peak memory
against `clgraph train` (bench/memory_vs_torch.sh):
  torch_reference.py --mode bench-train --height H --width W --batch B \
      --steps N [--monodepth2] [--config C.json]
prints one line per step with its loss and the step's seconds.

  torch_reference.py --list-params [--config C.json]
prints every parameter and state name with its shape as a Markdown table.

Not reproduced bit for bit (switch them off for parity): the automask
tie-breaking noise (the C++ one is a counter-based hash, here torch.randn)
and dropout masks (here torch's own generator).
"""

import argparse
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

try:
    from torchvision.models.resnet import BasicBlock, ResNet
except ImportError:  # a torch without torchvision (the PyPI venv): its ResNet-18, under the same names

    class BasicBlock(nn.Module):
        def __init__(self, cin, cout, stride=1, downsample=None):
            super().__init__()
            self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
            self.bn1 = nn.BatchNorm2d(cout)
            self.relu = nn.ReLU(inplace=True)
            self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
            self.bn2 = nn.BatchNorm2d(cout)
            self.downsample = downsample

        def forward(self, x):
            out = self.relu(self.bn1(self.conv1(x)))
            out = self.bn2(self.conv2(out))
            identity = x if self.downsample is None else self.downsample(x)
            out += identity
            return self.relu(out)

    class ResNet(nn.Module):
        def __init__(self, block, layers):
            super().__init__()
            self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
            self.bn1 = nn.BatchNorm2d(64)
            self.relu = nn.ReLU(inplace=True)
            self.maxpool = nn.MaxPool2d(3, 2, 1)
            cin = 64
            for i, (cout, n) in enumerate(zip((64, 128, 256, 512), layers)):
                stride = 1 if i == 0 else 2
                down = None
                if stride != 1 or cin != cout:
                    down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
                blocks = [block(cin, cout, stride, down)] + [block(cout, cout) for _ in range(n - 1)]
                setattr(self, f"layer{i + 1}", nn.Sequential(*blocks))
                cin = cout
            self.avgpool = nn.AdaptiveAvgPool2d(1)
            self.fc = nn.Linear(512, 1000)


# The tools run from a source tree: no __pycache__ next to them.
sys.dont_write_bytecode = True
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import safetensors_io  # noqa: E402

# --------------------------------------------------------------------------- config

# MonoIndoorConfig's defaults (models/monoindoor.h), under to_json()'s keys.
DEFAULTS = {
    "height": 256,
    "width": 320,
    "batch": 12,
    "num_scales": 4,
    "residual_pose": True,
    "residual_iterations": 1,
    "depth_factorization": True,
    "factorization_alt_b": False,
    "coord_encoding": True,
    "depth_consistency": True,
    "consistency_weight": 0.035,
    "scale_attention": True,
    "scale_probabilistic": True,
    "scale_d_max": 10.0,
    "scale_bins": 11,
    "attention_heads": 1,
    "attention_key_dim": 64,
    "attention_scale_logits": False,
    "scale_dropout": 0.5,
    "scale_min_fraction": 0.05,
    "ssim_weight": 0.85,
    "smoothness_weight": 1e-3,
    "min_depth": 0.1,
    "max_depth": 10.0,
    "relative_min_depth": 0.01,
    "automask_noise": True,
    "automask_noise_std": 1e-5,
    "coarse_photometric_scale": 0,
    "coarse_photometric_weight": 1.0,
    "detach_virtual_views": False,
    "intermediate_view_loss": False,
    "random_coord_init": False,
    # The engine may batch both sources' pose-encoder calls (with per-call
    # batch-norm statistics); the reference always makes separate calls,
    # which is the same maths, so the parity test checks the batching.
    "batch_pose_calls": True,
    "seed": 0,
}

MONODEPTH2 = dict(
    residual_pose=False,
    depth_factorization=False,
    coord_encoding=False,
    depth_consistency=False,
    scale_attention=False,
    scale_probabilistic=False,
)


def load_config(path=None, overrides=None):
    cfg = dict(DEFAULTS)
    given = {}
    if path:
        with open(path) as f:
            given = json.load(f)
        if not isinstance(given, dict):
            raise SystemExit(f"{path}: the model configuration must be a JSON object")
    given.update(overrides or {})
    for k, v in given.items():
        if k not in DEFAULTS:
            raise SystemExit(f"unknown model setting '{k}' (known: {', '.join(sorted(DEFAULTS))})")
        cfg[k] = v
    if cfg["height"] % 32 or cfg["width"] % 32:
        raise SystemExit(f"height and width must be multiples of 32, got {cfg['height']}x{cfg['width']}")
    if not 1 <= cfg["num_scales"] <= 4:
        raise SystemExit("num_scales must be 1 to 4")
    return cfg


# --------------------------------------------------------------------------- networks


def resnet18_body(in_channels):
    """torchvision's resnet18 without the classifier (names conv1, bn1,
    layer1..4), conv1 widened to in_channels for the multi-image pose input."""
    net = ResNet(BasicBlock, [2, 2, 2, 2])
    if in_channels != 3:
        net.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
    del net.fc
    del net.avgpool
    return net


def resnet_features(net, x):
    """Features f0..f4 of spec 1.2 (the caller normalises the input)."""
    f0 = net.relu(net.bn1(net.conv1(x)))
    f1 = net.layer1(net.maxpool(f0))
    f2 = net.layer2(f1)
    f3 = net.layer3(f2)
    f4 = net.layer4(f3)
    return [f0, f1, f2, f3, f4]


class Conv3x3(nn.Module):
    """Monodepth2's Conv3x3: ReflectionPad2d(1) then a 3x3 conv with bias."""

    def __init__(self, cin, cout):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(cin, cout, 3)

    def forward(self, x):
        return self.conv(self.pad(x))


class ConvBlock(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = Conv3x3(cin, cout)
        self.nonlin = nn.ELU(inplace=False)

    def forward(self, x):
        return self.nonlin(self.conv(x))


ENC_CHANNELS = [64, 64, 128, 256, 512]
DEC_CHANNELS = [16, 32, 64, 128, 256]


def make_depth_decoder():
    """Monodepth2's DepthDecoder.decoder ModuleList, in its order: upconv(4,0),
    upconv(4,1), ..., upconv(0,1), dispconv(0..3) (spec 1.4)."""
    mods = []
    for i in range(4, -1, -1):
        cin = ENC_CHANNELS[4] if i == 4 else DEC_CHANNELS[i + 1]
        mods.append(ConvBlock(cin, DEC_CHANNELS[i]))
        cin = DEC_CHANNELS[i] + (ENC_CHANNELS[i - 1] if i > 0 else 0)
        mods.append(ConvBlock(cin, DEC_CHANNELS[i]))
    for s in range(4):
        mods.append(Conv3x3(DEC_CHANNELS[s], 1))
    return nn.ModuleList(mods)


def decode(mods, feats):
    """Features f0..f4 -> [disp_0, ..., disp_3], disp_s at H/2^s."""
    x = feats[4]
    disps = [None] * 4
    k = 0
    for i in range(4, -1, -1):
        x = mods[k](x)
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        if i > 0:
            x = torch.cat([x, feats[i - 1]], 1)
        x = mods[k + 1](x)
        k += 2
        if i < 4:
            disps[i] = torch.sigmoid(mods[10 + i](x))
    return disps


class PoseDecoder(nn.Module):
    """Monodepth2's PoseDecoder (separate_resnet, 2 predictions; spec 1.6)."""

    def __init__(self, cin=512):
        super().__init__()
        self.net = nn.ModuleList(
            [nn.Conv2d(cin, 256, 1), nn.Conv2d(256, 256, 3, 1, 1), nn.Conv2d(256, 256, 3, 1, 1), nn.Conv2d(256, 12, 1)]
        )

    def forward(self, f4):
        x = F.relu(self.net[0](f4))
        x = F.relu(self.net[1](x))
        x = F.relu(self.net[2](x))
        x = self.net[3](x)
        out = 0.01 * x.mean(3).mean(2).view(-1, 2, 1, 6)
        return out[:, 0, :, :3], out[:, 0, :, 3:]  # [N,1,3] each: only prediction 0 is used


class PoseEncoder(nn.Module):
    """Monodepth2's ResnetEncoder wrapper: its ResNet sits under `encoder`."""

    def __init__(self, in_channels):
        super().__init__()
        self.encoder = resnet18_body(in_channels)

    def forward(self, x):
        return resnet_features(self.encoder, x)


class SpatialAttention(nn.Module):
    """Spec 2.3 steps 1-4 in the exact form of 2.8: logit(i, j) = q_i.k_j +
    q_i.r_h[y_j - y_i] + q_i.r_w[x_j - x_i], softmax over j, W_SF G + F."""

    def __init__(self, channels, dk, h_max, w_max, heads, scale_logits):
        super().__init__()
        self.heads, self.scale_logits = heads, scale_logits
        self.h_max, self.w_max = h_max, w_max
        self.query = nn.Linear(channels, dk)
        self.key = nn.Linear(channels, dk)
        self.value = nn.Linear(channels, channels)
        self.out = nn.Linear(channels, channels)
        dkh = dk // heads
        self.rel_h = nn.Parameter(torch.randn(2 * h_max - 1, dkh) / math.sqrt(dkh))
        self.rel_w = nn.Parameter(torch.randn(2 * w_max - 1, dkh) / math.sqrt(dkh))

    def _split(self, x, n, t):
        c = x.shape[2] // self.heads
        return x.reshape(n, t, self.heads, c).transpose(1, 2).reshape(n * self.heads, t, c)

    def forward(self, f):
        n, d, h, w = f.shape
        if h > self.h_max or w > self.w_max:
            raise ValueError(f"attention: feature map {h}x{w} exceeds the tables' {self.h_max}x{self.w_max}")
        t = h * w
        tokens = f.reshape(n, d, t).transpose(1, 2)
        q = self._split(self.query(tokens), n, t)
        k = self._split(self.key(tokens), n, t)
        v = self._split(self.value(tokens), n, t)
        ys = torch.arange(h, device=f.device).repeat_interleave(w)
        xs = torch.arange(w, device=f.device).repeat(h)
        idx_h = (ys[None, :] - ys[:, None] + self.h_max - 1).expand(q.shape[0], t, t)
        idx_w = (xs[None, :] - xs[:, None] + self.w_max - 1).expand(q.shape[0], t, t)
        rel = torch.gather(q @ self.rel_h.t(), 2, idx_h) + torch.gather(q @ self.rel_w.t(), 2, idx_w)
        logits = q @ k.transpose(1, 2) + rel
        if self.scale_logits:
            logits = logits / math.sqrt(q.shape[2])
        g = torch.softmax(logits, -1) @ v
        g = g.reshape(n, self.heads, t, -1).transpose(1, 2).reshape(n, t, d)
        return self.out(g).transpose(1, 2).reshape(n, d, h, w) + f


class ResBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv1 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c)
        self.conv2 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c)

    def forward(self, x):
        h = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(h)) + x)


class ScaleRegressor(nn.Module):
    """Spec 2.3 steps 5-7 (exact form 2.8): attention, two residual blocks,
    global average pool, three FCs with dropout, soft-argmin over the bins."""

    def __init__(self, cfg, channels=512):
        super().__init__()
        self.cfg = cfg
        if cfg["scale_attention"]:
            self.attention = SpatialAttention(
                channels,
                cfg["attention_key_dim"],
                cfg["height"] // 32,
                cfg["width"] // 32,
                cfg["attention_heads"],
                cfg["attention_scale_logits"],
            )
        self.res = nn.ModuleList([ResBlock(channels), ResBlock(channels)])
        p = cfg["scale_dropout"]
        out = cfg["scale_bins"] if cfg["scale_probabilistic"] else 1
        self.fc = nn.Sequential(
            nn.Linear(channels, 1024),
            nn.ReLU(),
            nn.Dropout(p),
            nn.Linear(1024, 1024),
            nn.ReLU(),
            nn.Dropout(p),
            nn.Linear(1024, out),
        )

    def forward(self, f4):
        cfg = self.cfg
        x = self.attention(f4) if cfg["scale_attention"] else f4
        for b in self.res:
            x = b(x)
        logits = self.fc(x.mean((2, 3)))
        d_max = cfg["scale_d_max"]
        if cfg["scale_probabilistic"]:
            nb = cfg["scale_bins"]
            bins = torch.tensor(
                [d_max * i / (nb - 1) if nb > 1 else d_max for i in range(nb)], dtype=logits.dtype, device=logits.device
            )
            s = (torch.softmax(logits, -1) * bins[None]).sum(1, keepdim=True)
        else:
            s = F.softplus(logits)
        s = torch.clamp(s, min=cfg["scale_min_fraction"] * d_max, max=1e30)
        return s.view(-1, 1, 1, 1)


class MonoIndoor(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.encoder = resnet18_body(3)
        self.decoder = make_depth_decoder()  # registered as `decoder.N.*`
        if cfg["depth_factorization"]:
            self.scale = ScaleRegressor(cfg)
        self.pose_encoder = PoseEncoder(8 if cfg["coord_encoding"] else 6)
        self.pose = PoseDecoder()
        if cfg["residual_pose"]:
            self.pose_residual = PoseDecoder()

    # -- depth network (spec 1.2-1.5, 1.8, 2.2)
    def predict_depth(self, color_aug, num_scales):
        cfg = self.cfg
        feats = resnet_features(self.encoder, normalise(color_aug))
        disps = decode(self.decoder, feats)
        scale = self.scale(feats[4]) if cfg["depth_factorization"] else None
        h, w = color_aug.shape[2:]
        depths = []
        for s in range(num_scales):
            up = disps[s] if s == 0 else F.interpolate(disps[s], [h, w], mode="bilinear", align_corners=False)
            if not cfg["depth_factorization"]:
                depth = disp_to_depth(up, cfg["min_depth"], cfg["max_depth"])[1]
            elif cfg["factorization_alt_b"]:
                depth = 1.0 / (1.0 / scale + (1.0 / cfg["min_depth"] - 1.0 / scale) * up)
            else:
                depth = scale * disp_to_depth(up, cfg["relative_min_depth"], 1.0)[1]
            depths.append(depth)
        return {"disp": disps, "depth": depths, "scale": scale}

    # -- pose network on an ordered pair (spec 1.3, 1.6, 1.7, 2.5)
    def pose_call(self, first, second, decoder, invert, coords):
        x = normalise(torch.cat([first, second], 1))
        if coords is not None:
            x = torch.cat([x, coords], 1)
        axisangle, translation = decoder(self.pose_encoder(x)[4])
        return transformation_from_parameters(axisangle, translation, invert)

    def coarse_photometric(self, color, depth, K, inv_K, final):
        """The extra term of coarse_photometric_scale (models/monoindoor.h):
        the automasked minimum reprojection at 1 / 2^s, as the engine's."""
        cfg, s = self.cfg, self.cfg["coarse_photometric_scale"]

        def down(x):
            for _ in range(s):
                x = F.interpolate(x, size=(x.shape[2] // 2, x.shape[3] // 2), mode="bilinear", align_corners=False)
            return x

        f = 2.0**s
        rows = torch.ones(4, 4, dtype=K.dtype)
        rows[:2] = 1 / f
        cols = torch.ones(4, 4, dtype=K.dtype)
        cols[:, :2] = f
        Kc, inv_Kc = K * rows, inv_K * cols
        target, d = down(color[0]), down(depth)
        alpha = cfg["ssim_weight"]
        sources = [down(color[1]), down(color[2])]
        identity = torch.cat([photometric_error(src, target, alpha) for src in sources], 1)
        if cfg["automask_noise"]:
            identity = identity + torch.randn_like(identity) * cfg["automask_noise_std"]
        reproj = [photometric_error(warp(src, d, Kc, inv_Kc, T), target, alpha) for src, T in zip(sources, final)]
        return torch.min(torch.cat([identity] + reproj, 1), dim=1)[0].mean()

    def training_step(self, inp):
        """One forward pass and the loss (spec 1.9-1.12, 2.1-2.6), as
        build_monoindoor_step. Frames: 0 target, 1 source -1, 2 source +1."""
        cfg = self.cfg
        color = [inp["color_0"], inp["color_-1"], inp["color_+1"]]
        aug = [inp["color_aug_0"], inp["color_aug_-1"], inp["color_aug_+1"]]
        scaled = [color[0]] + [inp[f"color_0_scale{s}"] for s in (1, 2, 3)]
        K, inv_K = inp["K"], inp["inv_K"]
        n, _, h, w = color[0].shape
        ns = cfg["num_scales"]
        target = self.predict_depth(aug[0], ns)
        depth_t = target["depth"][0]
        coords = coord_channels(n, h, w, color[0].dtype) if cfg["coord_encoding"] else None

        chains, final = [], []
        for s in range(2):
            f = s + 1
            if s == 0:  # frame -1: pair in temporal order, pose inverted
                t0 = self.pose_call(aug[f], aug[0], self.pose, True, coords)
            else:
                t0 = self.pose_call(aug[0], aug[f], self.pose, False, coords)
            chain, total, view, step_pose = [t0], t0, aug[f], t0
            if cfg["residual_pose"]:
                for _ in range(cfg["residual_iterations"]):
                    view = warp(view, depth_t, K, inv_K, step_pose)
                    if cfg["detach_virtual_views"]:
                        view = view.detach()
                    delta = self.pose_call(aug[0], view, self.pose_residual, False, coords)
                    total = total @ delta
                    chain.append(total)
                    step_pose = delta
            chains.append(chain)
            final.append(total)

        sources = []
        if cfg["depth_consistency"]:
            sources = [self.predict_depth(aug[1], ns), self.predict_depth(aug[2], ns)]

        alpha = cfg["ssim_weight"]
        identity = torch.cat([photometric_error(color[1], color[0], alpha), photometric_error(color[2], color[0], alpha)], 1)
        if cfg["automask_noise"]:
            identity = identity + torch.randn_like(identity) * cfg["automask_noise_std"]
        photometric, smoothness, consistency, totals = [], [], [], []
        for sc in range(ns):
            depth = target["depth"][sc]
            reproj = []
            for s in range(2):
                poses = chains[s] if cfg["intermediate_view_loss"] else chains[s][-1:]
                for T in poses:
                    reproj.append(photometric_error(warp(color[s + 1], depth, K, inv_K, T), color[0], alpha))
            combined = torch.cat([identity] + reproj, 1)
            loss_s = torch.min(combined, dim=1)[0].mean()
            smooth_s = smooth_loss(target["disp"][sc], scaled[sc])
            total_s = loss_s + smooth_s * (cfg["smoothness_weight"] / 2**sc)
            photometric.append(loss_s)
            smoothness.append(smooth_s)
            if cfg["depth_consistency"]:
                ld = 0.5 * (
                    depth_consistency(depth, sources[0]["depth"][sc], K, inv_K, final[0])
                    + depth_consistency(depth, sources[1]["depth"][sc], K, inv_K, final[1])
                )
                consistency.append(ld)
                total_s = total_s + ld * cfg["consistency_weight"]
            totals.append(total_s)

        def average(v):
            return sum(v[1:], v[0]) / len(v)

        out = {f"disp_{s}": target["disp"][s] for s in range(4)}
        out["depth_0"] = depth_t
        if target["scale"] is not None:
            out["scale"] = target["scale"]
        out["pose_-1"], out["pose_+1"] = final
        out["loss"] = average(totals).reshape(1)
        if cfg["coarse_photometric_scale"] > 0:
            out["loss"] = out["loss"] + cfg["coarse_photometric_weight"] * self.coarse_photometric(
                color, depth_t, K, inv_K, final).reshape(1)
        out["photometric"] = average(photometric).reshape(1)
        out["smoothness"] = average(smoothness).reshape(1)
        if consistency:
            out["consistency"] = average(consistency).reshape(1)
        return out


# --------------------------------------------------------------------------- geometry and losses


def normalise(x):
    return (x - 0.45) / 0.225


def disp_to_depth(sigma, min_depth, max_depth):
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    disp = lo + (hi - lo) * sigma
    return disp, 1.0 / disp


def coord_channels(n, h, w, dtype):
    """[N,2,H,W]: row index then column index, each scaled to [-1, 1]."""
    rows = torch.tensor([-1.0 + 2.0 * i / (h - 1) if h > 1 else -1.0 for i in range(h)], dtype=torch.float64)
    cols = torch.tensor([-1.0 + 2.0 * j / (w - 1) if w > 1 else -1.0 for j in range(w)], dtype=torch.float64)
    c = torch.stack([rows[:, None].expand(h, w), cols[None, :].expand(h, w)], 0).to(dtype)
    return c[None].expand(n, 2, h, w).contiguous()


def rot_from_axisangle(vec):
    """Monodepth2's rot_from_axisangle (spec 1.7): vec [N,1,3] -> [N,4,4]."""
    angle = torch.norm(vec, 2, 2, True)
    axis = vec / (angle + 1e-7)
    ca, sa = torch.cos(angle), torch.sin(angle)
    C = 1 - ca
    x, y, z = axis[..., 0:1], axis[..., 1:2], axis[..., 2:3]
    xs, ys, zs = x * sa, y * sa, z * sa
    xC, yC, zC = x * C, y * C, z * C
    xyC, yzC, zxC = x * yC, y * zC, z * xC
    rot = torch.zeros((vec.shape[0], 4, 4), dtype=vec.dtype, device=vec.device)
    rot[:, 0, 0] = torch.squeeze(x * xC + ca)
    rot[:, 0, 1] = torch.squeeze(xyC - zs)
    rot[:, 0, 2] = torch.squeeze(zxC + ys)
    rot[:, 1, 0] = torch.squeeze(xyC + zs)
    rot[:, 1, 1] = torch.squeeze(y * yC + ca)
    rot[:, 1, 2] = torch.squeeze(yzC - xs)
    rot[:, 2, 0] = torch.squeeze(zxC - ys)
    rot[:, 2, 1] = torch.squeeze(yzC + xs)
    rot[:, 2, 2] = torch.squeeze(z * zC + ca)
    rot[:, 3, 3] = 1
    return rot


def transformation_from_parameters(axisangle, translation, invert):
    """Monodepth2's transformation_from_parameters: axisangle, translation
    [N,1,3] -> [N,4,4]; invert gives [R^T | -R^T t]."""
    R = rot_from_axisangle(axisangle)
    t = translation.clone()
    if invert:
        R = R.transpose(1, 2)
        t = t * -1
    T = torch.zeros((t.shape[0], 4, 4), dtype=t.dtype, device=t.device)
    T[:, 0, 0] = T[:, 1, 1] = T[:, 2, 2] = T[:, 3, 3] = 1
    T[:, :3, 3, None] = t.contiguous().view(-1, 3, 1)
    return R @ T if invert else T @ R


def backproject(depth, inv_K):
    """Monodepth2's BackprojectDepth: [N,1,H,W] -> homogeneous [N,4,H*W]."""
    n, _, h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(h * w, dtype=depth.dtype)], 0)
    cam = inv_K[:, :3, :3] @ pix[None].expand(n, 3, h * w)
    cam = depth.reshape(n, 1, -1) * cam
    return torch.cat([cam, torch.ones(n, 1, h * w, dtype=depth.dtype)], 1)


def project(points, K, T, h, w):
    """Monodepth2's Project3D in pixel units: (u', v') [N,H,W,2] and the
    source-camera depth z = (T X)_z [N,1,H,W]."""
    n = points.shape[0]
    cam = (K @ T)[:, :3, :] @ points
    pix = cam[:, :2, :] / (cam[:, 2:3, :] + 1e-7)
    z = (T @ points)[:, 2:3, :]
    return pix.view(n, 2, h, w).permute(0, 2, 3, 1), z.view(n, 1, h, w)


def sample(image, coords):
    """Sampling at pixel-index coordinates with border clamping (spec 1.8):
    grid_sample(align_corners=True, padding_mode='border') on 2u/(W-1) - 1."""
    h, w = image.shape[2:]
    grid = torch.stack([2 * coords[..., 0] / (w - 1) - 1, 2 * coords[..., 1] / (h - 1) - 1], -1)
    return F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=True)


def warp(source, depth, K, inv_K, T):
    coords, _ = project(backproject(depth, inv_K), K, T, depth.shape[2], depth.shape[3])
    return sample(source, coords)


def ssim(x, y):
    """Monodepth2's SSIM module (spec 1.9): per-channel clamp((1-SSIM)/2)."""
    pad, pool = nn.ReflectionPad2d(1), nn.AvgPool2d(3, 1)
    x, y = pad(x), pad(y)
    mu_x, mu_y = pool(x), pool(y)
    sigma_x = pool(x**2) - mu_x**2
    sigma_y = pool(y**2) - mu_y**2
    sigma_xy = pool(x * y) - mu_x * mu_y
    C1, C2 = 0.01**2, 0.03**2
    n = (2 * mu_x * mu_y + C1) * (2 * sigma_xy + C2)
    d = (mu_x**2 + mu_y**2 + C1) * (sigma_x + sigma_y + C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(pred, target, alpha):
    l1 = torch.abs(target - pred).mean(1, True)
    return alpha * ssim(pred, target).mean(1, True) + (1 - alpha) * l1


def smooth_loss(disp, img):
    """Monodepth2's get_smooth_loss on the mean-normalised disparity."""
    disp = disp / (disp.mean(2, True).mean(3, True) + 1e-7)
    gdx = torch.abs(disp[:, :, :, :-1] - disp[:, :, :, 1:])
    gdy = torch.abs(disp[:, :, :-1, :] - disp[:, :, 1:, :])
    gix = torch.mean(torch.abs(img[:, :, :, :-1] - img[:, :, :, 1:]), 1, keepdim=True)
    giy = torch.mean(torch.abs(img[:, :, :-1, :] - img[:, :, 1:, :]), 1, keepdim=True)
    return (gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()


def depth_consistency(depth_t, depth_s, K, inv_K, T):
    """Spec 2.6 (SC-Depth style): mean over valid pixels of |z - D_src| /
    (z + D_src), valid = the projection lies inside the image."""
    h, w = depth_t.shape[2:]
    coords, z = project(backproject(depth_t, inv_K), K, T, h, w)
    u, v = coords[..., 0], coords[..., 1]
    valid = ((u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).unsqueeze(1)
    sampled = sample(depth_s, coords)
    # Invalid pixels are masked out of both the value and the denominator so
    # that a point behind the camera (z + s near 0) cannot poison the backward.
    den = torch.where(valid, z + sampled, torch.ones_like(z))
    term = torch.where(valid, torch.abs(z - sampled) / den, torch.zeros_like(z))
    count = torch.clamp(valid.to(z.dtype).sum(), min=1.0)
    return term.sum() / count


# --------------------------------------------------------------------------- I/O


def load_weights(model, path, dtype, required_prefixes=None, optional_prefixes=()):
    """Loads parameters and BN running statistics. The file must hold every
    key of the module (or, with required_prefixes, every key under those,
    less the optional ones, which are loaded when present) and nothing the
    module lacks; num_batches_tracked is not part of the clgraph model and is
    left alone. Returns the keys loaded."""
    tensors, _ = safetensors_io.read(path)
    state = model.state_dict()
    keys = [k for k in state if not k.endswith("num_batches_tracked")]
    if required_prefixes is not None:
        keys = [k for k in keys if any(k.startswith(p) for p in required_prefixes)]
    optional = [k for k in keys if any(k.startswith(p) for p in optional_prefixes)]
    keys = [k for k in keys if k not in optional or k in tensors]
    missing = [k for k in keys if k not in tensors]
    unknown = [k for k in tensors if k not in state]
    if missing or unknown:
        raise SystemExit(
            f"{path}: does not match the model: missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unknown[:5]}{'...' if len(unknown) > 5 else ''}"
        )
    with torch.no_grad():
        for k in keys:
            arr = tensors[k]
            if tuple(arr.shape) != tuple(state[k].shape):
                raise SystemExit(f"{path}: '{k}' has shape {list(arr.shape)}, the model expects {list(state[k].shape)}")
            state[k].copy_(torch.from_numpy(np.asarray(arr, dtype=np.float64)).to(dtype))
    return set(keys)


def load_inputs(path, dtype, names):
    tensors, _ = safetensors_io.read(path)
    missing = [n for n in names if n not in tensors]
    if missing:
        raise SystemExit(f"{path}: missing inputs {missing}")
    return {n: torch.from_numpy(np.asarray(tensors[n], dtype=np.float64)).to(dtype) for n in names}


def to_numpy(t, dtype):
    return t.detach().cpu().numpy().astype(dtype)


INPUT_NAMES = [
    "color_0",
    "color_-1",
    "color_+1",
    "color_aug_0",
    "color_aug_-1",
    "color_aug_+1",
    "color_0_scale1",
    "color_0_scale2",
    "color_0_scale3",
    "K",
    "inv_K",
]


def learning_rate(base, warmup_steps, step):
    """learning_rate() of train/trainer.cpp before its epoch drop: linear
    warm-up over the first warmup_steps steps (1-based), then constant."""
    if warmup_steps > 0 and step < warmup_steps:
        return base * step / warmup_steps
    return base


def train_steps(a, cfg, model, dtype):
    """Runs the dumped steps; returns the process exit status."""
    steps_dir = a.steps_dir
    first = a.first_step
    start = a.resume_state or os.path.join(steps_dir, "initial.safetensors")
    if a.resume_state and first < 2:
        raise SystemExit("--resume-state needs --first-step K >= 2 (the state is that after step K-1)")
    # The engine's Adam updates every parameter the backward reaches, with one
    # step count for all; torch's Adam skips parameters whose grad is None, so
    # gradients are zeroed, not freed, to keep the two counts equal.
    opt = torch.optim.Adam(model.parameters(), lr=a.lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
    if a.resume_state:
        tensors, _ = safetensors_io.read(start)
        state = model.state_dict()
        missing = [k for k in state if not k.endswith("num_batches_tracked") and k not in tensors]
        if missing:
            raise SystemExit(f"{start}: not a checkpoint of this model: missing {missing[:5]}")
        with torch.no_grad():
            for k in state:
                if not k.endswith("num_batches_tracked"):
                    state[k].copy_(torch.from_numpy(np.asarray(tensors[k], dtype=np.float64)).to(dtype))
        for name, p in model.named_parameters():
            if f"optimizer.{name}.exp_avg" in tensors:
                opt.state[p] = {
                    "step": torch.tensor(float(first - 1)),
                    "exp_avg": torch.from_numpy(np.asarray(tensors[f"optimizer.{name}.exp_avg"], np.float64)).to(dtype),
                    "exp_avg_sq": torch.from_numpy(
                        np.asarray(tensors[f"optimizer.{name}.exp_avg_sq"], np.float64)
                    ).to(dtype),
                }
    else:
        load_weights(model, start, dtype)
    model.train()
    with open(a.out_log, "w") as log:
        for step in range(first, a.steps + 1):
            path = os.path.join(steps_dir, f"step_{step:06d}.safetensors")
            if not os.path.exists(path):
                print(f"{path}: missing; stopping after {step - 1} steps", file=sys.stderr)
                return 1
            lr = learning_rate(a.lr, a.warmup_steps, step)
            for group in opt.param_groups:
                group["lr"] = lr
            inp = load_inputs(path, dtype, INPUT_NAMES)
            opt.zero_grad(set_to_none=False)
            res = model.training_step(inp)
            res["loss"].sum().backward()
            opt.step()
            rec = {"step": step, "lr": lr}
            for k in ("loss", "photometric", "smoothness", "consistency"):
                if k in res:
                    rec[k] = float(res[k].detach().reshape(-1)[0])
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if not math.isfinite(rec["loss"]):
                print(f"the loss became {rec['loss']} at step {step}; stopping", file=sys.stderr)
                return 1
    if a.save_state:
        npdtype = np.float64 if a.double else np.float32
        out = {k: to_numpy(v, npdtype) for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
        for name, p in model.named_parameters():
            st = opt.state.get(p, {})
            for moment in ("exp_avg", "exp_avg_sq"):
                if moment in st:
                    out[f"optimizer.{name}.{moment}"] = to_numpy(st[moment], npdtype)
        safetensors_io.write(a.save_state, out, {"step": str(a.steps)})
    return 0


def synthetic_inputs(n, h, w, dtype, gen):
    """Random frames in [0, 1] and the intrinsics of a 0.58/1.92 camera
    (Monodepth2's KITTI-normalised focal lengths)."""
    inp = {}
    for name in ("color_0", "color_-1", "color_+1", "color_aug_0", "color_aug_-1", "color_aug_+1"):
        inp[name] = torch.rand((n, 3, h, w), generator=gen, dtype=dtype)
    for s in (1, 2, 3):
        inp[f"color_0_scale{s}"] = F.interpolate(inp["color_0"], [h >> s, w >> s], mode="area")
    K = torch.eye(4, dtype=dtype)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 0.58 * w, 1.92 * h, 0.5 * w, 0.5 * h
    inp["K"] = K[None].repeat(n, 1, 1)
    inp["inv_K"] = torch.linalg.inv(K)[None].repeat(n, 1, 1)
    return inp


def bench_train(a, model, dtype):
    """Synthetic training steps; returns the process exit status."""
    import time

    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
    model.train()
    for step in range(1, a.steps + 1):
        inp = synthetic_inputs(a.batch, a.height, a.width, dtype, gen)
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=False)
        res = model.training_step(inp)
        res["loss"].sum().backward()
        opt.step()
        loss = float(res["loss"].detach().reshape(-1)[0])
        del res
        print(f"step {step}/{a.steps} loss {loss:.5f} {time.perf_counter() - t0:.3f} s", flush=True)
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=["train", "infer", "train-steps", "bench-train"], default="train")
    ap.add_argument("--weights", help="safetensors with every parameter and BN statistic")
    ap.add_argument("--inputs", help="train mode: safetensors with " + ", ".join(INPUT_NAMES))
    ap.add_argument("--image", help="infer mode: safetensors holding 'image' [N,3,H,W]")
    ap.add_argument("--config", help="model configuration JSON (MonoIndoorConfig::to_json keys)")
    ap.add_argument("--out", help="output safetensors")
    ap.add_argument("--double", action="store_true", help="run in float64 (outputs stored as F64)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--list-params", action="store_true", help="print parameter names and shapes as Markdown")
    ap.add_argument("--steps-dir", help="train-steps mode: a clgraph train --dump-steps folder")
    ap.add_argument("--steps", type=int, help="train-steps mode: how many steps to run")
    ap.add_argument("--lr", type=float, default=1e-4, help="train-steps mode: Adam learning rate")
    ap.add_argument("--warmup-steps", type=int, default=0, help="train-steps mode: linear warm-up steps")
    ap.add_argument("--out-log", help="train-steps mode: JSON lines of each step's loss terms")
    ap.add_argument("--save-state", help="train-steps mode: weights and Adam moments after the last step")
    ap.add_argument("--resume-state", help="train-steps mode: start from this clgraph checkpoint (after step K-1)")
    ap.add_argument("--first-step", type=int, default=1, help="train-steps mode: with --resume-state, K")
    ap.add_argument("--height", type=int, help="bench-train mode: training height (overrides --config)")
    ap.add_argument("--width", type=int, help="bench-train mode: training width (overrides --config)")
    ap.add_argument("--batch", type=int, help="bench-train mode: batch size (overrides --config)")
    ap.add_argument("--monodepth2", action="store_true", help="bench-train mode: every MonoIndoor++ switch off")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.mode == "bench-train":
        if not (a.height and a.width and a.batch and a.steps):
            ap.error("--mode bench-train needs --height, --width, --batch and --steps")
        overrides = dict(MONODEPTH2) if a.monodepth2 else {}
        overrides.update(height=a.height, width=a.width, batch=a.batch)
        cfg = load_config(a.config, overrides)
        dtype = torch.float64 if a.double else torch.float32
        return bench_train(a, MonoIndoor(cfg).to(dtype), dtype)
    if a.mode == "train-steps":
        if not (a.steps_dir and a.steps and a.out_log):
            ap.error("--mode train-steps needs --steps-dir, --steps and --out-log")
        a.config = a.config or os.path.join(a.steps_dir, "config.json")
    cfg = load_config(a.config)
    model = MonoIndoor(cfg)
    if a.list_params:
        print("| name | shape | kind |\n|---|---|---|")
        params = dict(model.named_parameters())
        for k, v in model.state_dict().items():
            if not k.endswith("num_batches_tracked"):
                print(f"| `{k}` | {list(v.shape)} | {'param' if k in params else 'state'} |")
        return 0
    dtype = torch.float64 if a.double else torch.float32
    npdtype = np.float64 if a.double else np.float32
    model = model.to(dtype)
    if a.mode == "train-steps":
        return train_steps(a, cfg, model, dtype)
    if not (a.weights and a.config and a.out):
        ap.error("--weights, --config and --out are required")
    if a.mode == "infer":
        if not a.image:
            ap.error("--mode infer needs --image")
        prefixes = ["encoder.", "decoder."] + (["scale."] if cfg["depth_factorization"] else [])
        # The coarse dispconvs (decoder.11-13) only feed disp_1..3, which
        # inference does not need: a checkpoint may leave them out.
        coarse = ["decoder.11.", "decoder.12.", "decoder.13."]
        loaded = load_weights(model, a.weights, dtype, prefixes, coarse)
        image = load_inputs(a.image, dtype, ["image"])["image"]
        model.eval()
        with torch.no_grad():
            p = model.predict_depth(image, 1)
        out = {
            f"disp_{s}": to_numpy(p["disp"][s], npdtype)
            for s in range(4)
            if s == 0 or f"decoder.{10 + s}.conv.weight" in loaded
        }
        out["depth"] = to_numpy(p["depth"][0], npdtype)
        if p["scale"] is not None:
            out["scale"] = to_numpy(p["scale"], npdtype)
        safetensors_io.write(a.out, out, {"mode": "infer"})
        return 0
    if not a.inputs:
        ap.error("train mode needs --inputs")
    load_weights(model, a.weights, dtype)
    inp = load_inputs(a.inputs, dtype, INPUT_NAMES)
    model.train()
    res = model.training_step(inp)
    model.zero_grad(set_to_none=True)
    res["loss"].sum().backward()
    out = {k: to_numpy(v, npdtype) for k, v in res.items()}
    for name, p in model.named_parameters():
        g = p.grad if p.grad is not None else torch.zeros_like(p)
        out["grad." + name] = to_numpy(g, npdtype)
    safetensors_io.write(a.out, out, {"mode": "train", "dtype": "F64" if a.double else "F32"})
    return 0


if __name__ == "__main__":
    sys.exit(main())
