"""Depth and pose networks of the surround-view model.

* :class:`DepthNet`: torchvision ResNet-18/34 encoder (random init; optional local weights
  file) + a monodepth2-style multi-scale disparity decoder, shared by all cameras (run as
  one batch of B * n_cams images). Depth from the sigmoid disparity with a range and a
  focal-length scaling (CVCDepth / SurroundDepth: ``depth *= fx / focal_scale``), so one
  network serves cameras with different intrinsics.
* :class:`PoseNet`: per body, a pose encoder (ResNet on the stacked frame pair, shared by
  the cameras) per camera, the camera features combined with learnable per-camera weights
  (GeoSurDepth's adaptive joint motion; uniform weights at init = SurroundDepth's average),
  and a decoder to the body's 6-DoF motion ``T_L^{t tau}``; the cameras' motions follow
  from the rig (:func:`articu_ops.poses.distribute_pose`, inside the context composition).
  ``mode="single"``: one camera per body (the paper's C6-C4 variant), whose predicted
  camera motion is moved to the body frame by its extrinsic, ``T_L = E T_C E^-1``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from articu_ops.poses import make_pose, rigid_inverse
from articu_ops.rig import Rig

# ImageNet statistics as monodepth2 normalises its input.
_MEAN, _STD = 0.45, 0.225


def _norm_layer(kind: str):
    if kind == "batch" or kind == "syncbatch":
        return nn.BatchNorm2d          # syncbatch: converted after construction (train.train)
    if kind == "group":
        return lambda c: nn.GroupNorm(min(32, c // 4) if c >= 8 else 1, c)
    raise ValueError(f"model.norm must be 'batch', 'syncbatch' or 'group', got {kind!r}")


# torchvision's ImageNet ResNet weights, as its download names them in the torch hub cache.
IMAGENET_FILES = {18: "resnet18-f37072fd.pth", 34: "resnet34-b627a593.pth"}


def imagenet_weights_file(layers: int) -> str:
    """torchvision's ImageNet weights of ResNet-``layers`` in the local torch hub cache (never downloaded)."""
    path = Path(torch.hub.get_dir()) / "checkpoints" / IMAGENET_FILES[layers]
    if not path.is_file():
        raise FileNotFoundError(
            f"model.weights='imagenet': {path} not found. Put torchvision's ImageNet ResNet-{layers} weights "
            f"file {IMAGENET_FILES[layers]} there (the torch hub cache: $TORCH_HOME/hub/checkpoints, default "
            f"~/.cache/torch/hub/checkpoints), or pass model.weights=PATH to a local state_dict")
    return str(path)


def resnet_encoder(layers: int, in_images: int = 1, norm: str = "batch", weights: Optional[str] = None) -> nn.Module:
    """torchvision ResNet without its head; ``in_images`` stacked RGB images in (pose: 2)."""
    import torchvision

    if layers not in (18, 34):
        raise ValueError(f"model.layers must be 18 or 34, got {layers}")
    net = getattr(torchvision.models, f"resnet{layers}")(weights=None, norm_layer=_norm_layer(norm))
    if weights:
        if weights == "imagenet":
            weights = imagenet_weights_file(layers)
        elif not Path(weights).is_file():
            raise FileNotFoundError(f"model.weights={weights!r}: no such file (a ResNet-{layers} state_dict, "
                                    "or 'imagenet' for torchvision's weights from the local torch hub cache)")
        state = torch.load(weights, map_location="cpu", weights_only=True)
        missing, unexpected = net.load_state_dict(state, strict=False)
        if [k for k in missing if not k.startswith("fc.")]:
            raise ValueError(f"encoder weights {weights}: missing keys {missing[:5]}...")
    if in_images != 1:
        # monodepth2: repeat the RGB filters over the stacked frames, scaled to keep the response.
        w = net.conv1.weight.data
        net.conv1 = nn.Conv2d(3 * in_images, 64, 7, 2, 3, bias=False)
        net.conv1.weight.data = w.repeat(1, in_images, 1, 1) / in_images
    net.fc = nn.Identity()
    return net


def encode(net: nn.Module, x: Tensor) -> List[Tensor]:
    """Five feature levels (1/2 .. 1/32) of a torchvision ResNet."""
    x = net.relu(net.bn1(net.conv1(x)))
    f = [x]
    x = net.layer1(net.maxpool(x))
    f.append(x)
    for layer in (net.layer2, net.layer3, net.layer4):
        x = layer(x)
        f.append(x)
    return f


class _ConvBlock(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, padding_mode="replicate")
        self.act = nn.ELU(inplace=True)

    def forward(self, x):
        return self.act(self.conv(x))


class DepthDecoder(nn.Module):
    """monodepth2's decoder: upsample + skip at each level, sigmoid disparity at the wanted scales."""
    def __init__(self, enc_channels: Sequence[int], scales: Sequence[int] = (0,)):
        super().__init__()
        self.scales = tuple(sorted(set(scales)))
        if not self.scales or min(self.scales) < 0 or max(self.scales) > 3:
            raise ValueError(f"model.scales must be a subset of 0..3, got {tuple(scales)}")
        dec = [16, 32, 64, 128, 256]
        self.up0, self.up1 = nn.ModuleList(), nn.ModuleList()
        for i in range(4, -1, -1):
            cin = enc_channels[-1] if i == 4 else dec[i + 1]
            self.up0.append(_ConvBlock(cin, dec[i]))
            self.up1.append(_ConvBlock(dec[i] + (enc_channels[i - 1] if i > 0 else 0), dec[i]))
        # Heads only for the scales used (no unused parameters under DDP).
        self.heads = nn.ModuleDict({str(s): nn.Conv2d(dec[s], 1, 3, padding=1, padding_mode="replicate")
                                    for s in self.scales})

    def forward(self, feats: List[Tensor]) -> Dict[int, Tensor]:
        out, x = {}, feats[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = F.interpolate(self.up0[k](x), scale_factor=2, mode="nearest")
            if i > 0:
                skip = feats[i - 1]
                if x.shape[-2:] != skip.shape[-2:]:
                    x = F.interpolate(x, size=skip.shape[-2:], mode="nearest")
                x = torch.cat([x, skip], 1)
            x = self.up1[k](x)
            if i in self.scales:
                # Heads in float32 under AMP: a bf16 sigmoid near depth 10 m would quantise depth at ~0.4%.
                with torch.autocast(x.device.type, enabled=False):
                    out[i] = torch.sigmoid(self.heads[str(i)](x.float()))
        return out


def disp_to_depth(disp: Tensor, min_depth: float, max_depth: float) -> Tensor:
    """monodepth2: sigmoid output -> depth in [min_depth, max_depth] (before focal scaling)."""
    lo, hi = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (lo + (hi - lo) * disp)


class DepthNet(nn.Module):
    memory_format = torch.contiguous_format   # SurroundModel.channels_last() switches it

    def __init__(self, layers: int = 18, scales: Sequence[int] = (0,), norm: str = "batch",
                 weights: Optional[str] = None, min_depth: float = 0.1, max_depth: float = 120.0,
                 focal_scale: float = 300.0, focal_ref_width: int = 640, init_depth: Optional[float] = None):
        super().__init__()
        self.encoder = resnet_encoder(layers, 1, norm, weights)
        self.decoder = DepthDecoder([64, 64, 128, 256, 512], scales)
        if init_depth is not None:
            if not min_depth < init_depth < max_depth:
                raise ValueError(f"model.init_depth must lie in (min_depth, max_depth) = ({min_depth}, {max_depth}), got {init_depth}")
            lo, hi = 1.0 / max_depth, 1.0 / min_depth
            s = (1.0 / init_depth - lo) / (hi - lo)
            for head in self.decoder.heads.values():
                nn.init.constant_(head.bias, math.log(s / (1 - s)))
        self.min_depth, self.max_depth = min_depth, max_depth
        self.focal_scale, self.focal_ref_width = focal_scale, focal_ref_width

    def forward(self, images: Tensor) -> Dict[int, Tensor]:
        """``(N, 3, H, W)`` in [0, 1] -> {scale: (N, 1, H / 2^s, W / 2^s) sigmoid disparity}."""
        H, W = images.shape[-2:]
        images = images.contiguous(memory_format=self.memory_format)
        if H % 32 or W % 32:
            # ResNet strides: pad to a multiple of 32, crop the outputs back.
            Hp, Wp = math.ceil(H / 32) * 32, math.ceil(W / 32) * 32
            images = F.pad(images, (0, Wp - W, 0, Hp - H), mode="replicate")
            out = self.decoder(encode(self.encoder, (images - _MEAN) / _STD))
            return {s: d[..., : math.ceil(H / 2 ** s), : math.ceil(W / 2 ** s)] for s, d in out.items()}
        return self.decoder(encode(self.encoder, (images - _MEAN) / _STD))

    def depth(self, disp: Tensor, K: Tensor, width: int) -> Tensor:
        """Depth ``(N, 1, h, w)`` from disparity: range, then ``* fx' / focal_scale`` with fx'
        the focal length of ``K (N, 3, 3)`` (for images ``width`` wide) rescaled to the reference width."""
        fx = K[:, 0, 0].to(disp.dtype) * (self.focal_ref_width / width)
        return disp_to_depth(disp, self.min_depth, self.max_depth) * (fx / self.focal_scale).view(-1, 1, 1, 1)


def axis_angle_to_matrix(v: Tensor) -> Tensor:
    """Rodrigues ``(..., 3)`` -> ``(..., 3, 3)``, smooth at 0 (Taylor terms for tiny angles)."""
    theta2 = (v * v).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / torch.where(small, torch.ones_like(theta2), theta2))
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2)
    eye = torch.eye(3, dtype=v.dtype, device=v.device).expand_as(Kx)
    return eye + a * Kx + b * (Kx @ Kx)


class PoseDecoder(nn.Module):
    """monodepth2's pose decoder: squeeze, two 3x3 convs, 6 numbers, global mean, scaled
    (rotation x rot_scale as axis-angle, translation x trans_scale metres)."""
    def __init__(self, channels: int, n_taus: int, rot_scale: float = 0.01, trans_scale: float = 0.01):
        super().__init__()
        self.n_taus, self.rot_scale, self.trans_scale = n_taus, rot_scale, trans_scale
        self.net = nn.Sequential(
            nn.Conv2d(channels, 256, 1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(256, 6, 1),
        )

    def forward(self, feat: Tensor) -> Tensor:
        """``(N, C, h, w)`` -> ``(N, 4, 4)`` rigid motions (float32 even under AMP)."""
        with torch.autocast(feat.device.type, enabled=False):
            out = self.net(feat.float()).mean((2, 3))
            return make_pose(axis_angle_to_matrix(self.rot_scale * out[:, :3]), self.trans_scale * out[:, 3:])


class PoseNet(nn.Module):
    """Body motions ``(B, n_taus, n_bodies, 4, 4)`` from the image pairs (t, tau) of a rig."""
    memory_format = torch.contiguous_format   # SurroundModel.channels_last() switches it

    def __init__(self, rig: Rig, n_taus: int, layers: int = 18, norm: str = "batch", weights: Optional[str] = None,
                 mode: str = "joint", pose_cameras: Sequence[str] = ("C6", "C4"), input_scale: float = 1.0,
                 rot_scale: float = 0.01, trans_scale: float = 0.01):
        super().__init__()
        self.input_scale = input_scale
        if mode not in ("joint", "single"):
            raise ValueError(f"model.pose must be 'joint' or 'single', got {mode!r}")
        self.mode, self.n_taus = mode, n_taus
        self.n_bodies, self.n_cams = rig.n_bodies, rig.n_cams
        self.encoder = resnet_encoder(layers, 2, norm, weights)
        self.decoder = PoseDecoder(512, n_taus, rot_scale, trans_scale)
        cam_body = rig.cam_body()
        self.register_buffer("cam_body", cam_body, persistent=False)
        if mode == "joint":
            # Adaptive joint motion: softmax over each body's cameras of learnable logits.
            self.camera_logits = nn.Parameter(torch.zeros(rig.n_cams))
            self.register_buffer("cams", torch.arange(rig.n_cams), persistent=False)
            # Each body's cameras as index buffers: selecting them in forward needs no host sync.
            for b in range(rig.n_bodies):
                self.register_buffer(f"body_cams_{b}", (cam_body == b).nonzero().flatten(), persistent=False)
        else:
            if len(pose_cameras) != rig.n_bodies:
                raise ValueError(f"model.pose_cameras must name one camera per body ({rig.n_bodies}), got {tuple(pose_cameras)}")
            idx = [rig.camera_index(n) for n in pose_cameras]
            for b, i in enumerate(idx):
                if int(cam_body[i]) != b:
                    raise ValueError(f"model.pose_cameras[{b}] = {pose_cameras[b]} is not on body {rig.bodies[b].name}")
            self.register_buffer("cams", torch.tensor(idx), persistent=False)
            self.register_buffer("E_single", rig.E(torch.float32)[idx], persistent=False)

    def forward(self, images: Tensor, slot_t: int, slots_tau: Sequence[int]) -> Tensor:
        """``images (B, n_slots, n_cams, 3, H, W)``; pairs (slot t, slot tau) for every tau."""
        B = images.shape[0]
        cams = self.cams
        n = cams.numel()
        tgt = images[:, slot_t, cams]                                            # (B, n, 3, H, W)
        pairs = torch.stack([torch.cat([tgt, images[:, s, cams]], 2) for s in slots_tau], 1)   # (B, T, n, 6, H, W)
        x = ((pairs.flatten(0, 2) - _MEAN) / _STD).contiguous(memory_format=self.memory_format)
        if self.input_scale != 1.0:
            x = F.interpolate(x, scale_factor=self.input_scale, mode="bilinear", align_corners=False, antialias=True)
        feat = encode(self.encoder, x)[-1]
        feat = feat.view(B, self.n_taus, n, *feat.shape[1:])
        if self.mode == "joint":
            body_feats = []
            for b in range(self.n_bodies):
                sel = getattr(self, f"body_cams_{b}")
                w = torch.softmax(self.camera_logits.index_select(0, sel), 0).to(feat.dtype)
                body_feats.append((feat.index_select(2, sel) * w.view(1, 1, -1, 1, 1, 1)).sum(2))
            T = self.decoder(torch.stack(body_feats, 2).flatten(0, 2).float())
            return T.view(B, self.n_taus, self.n_bodies, 4, 4)
        # single: camera motion -> body (LiDAR) motion, T_L = E T_C E^-1.
        T_C = self.decoder(feat.flatten(0, 2).float()).view(B, self.n_taus, n, 4, 4)
        E = self.E_single.to(T_C.dtype)
        with torch.autocast(T_C.device.type, enabled=False):
            return E @ T_C @ rigid_inverse(E)


class SurroundModel(nn.Module):
    """Depth + pose networks in one module (one DDP wrapper; forward returns what the loss needs)."""
    def __init__(self, rig: Rig, cfg, taus: Sequence[int]):
        super().__init__()
        self.depth_net = DepthNet(cfg.layers, cfg.scales, cfg.norm, cfg.weights, cfg.min_depth, cfg.max_depth,
                                  cfg.focal_scale, cfg.focal_ref_width, cfg.init_depth)
        self.slots = tuple(sorted(set(taus) | {0}))
        self.taus = tuple(taus)
        self.pose_net = PoseNet(rig, len(taus), cfg.layers, cfg.norm, cfg.weights, cfg.pose, cfg.pose_cameras,
                                cfg.pose_scale, cfg.pose_rot_scale, cfg.pose_trans_scale)

    def channels_last(self) -> "SurroundModel":
        """Weights and network inputs in channels-last memory order (faster convolutions on
        tensor cores); the outputs are the same up to summation order."""
        self.to(memory_format=torch.channels_last)
        self.depth_net.memory_format = self.pose_net.memory_format = torch.channels_last
        return self

    def forward(self, images_aug: Tensor, K: Tensor, with_pose: bool = True):
        """``images_aug (B, n_slots, n_cams, 3, H, W)``, ``K (B, n_cams, 3, 3)`` ->
        (disp {scale: (B*n_cams, 1, h, w)}, depth {scale: (B*n_cams, 1, H, W)} at full resolution,
        body_motion (B, n_taus, n_bodies, 4, 4) or None)."""
        B, S, n, _, H, W = images_aug.shape
        slot_t = self.slots.index(0)
        disp = self.depth_net(images_aug[:, slot_t].flatten(0, 1))
        Kf = K.flatten(0, 1)
        depth = {}
        for s, d in disp.items():
            full = d if s == 0 else F.interpolate(d, size=(H, W), mode="bilinear", align_corners=False)
            depth[s] = self.depth_net.depth(full.float(), Kf, W)
        motion = None
        if with_pose:
            motion = self.pose_net(images_aug, slot_t, [self.slots.index(t) for t in self.taus])
        return disp, depth, motion
