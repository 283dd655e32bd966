"""Depth evaluation protocols of the public benchmarks: per-image error metrics against LiDAR
ground truth inside ``(min_depth, max_depth]``, optional per-image median scaling (the
scale-ambiguous monocular protocol) and the Garg crop of KITTI's Eigen split.

Metrics (per image, then averaged over images): ``abs_rel = mean |d - g| / g``,
``sq_rel = mean (d - g)^2 / g``, ``rmse``, ``rmse_log``, ``a1 / a2 / a3`` (fraction with
``max(d / g, g / d) < 1.25^k``). The prediction is resized to the ground truth's size first
(bilinear), scaled by ``median(g) / median(d)`` when median scaling, then clamped to
``[min_depth, max_depth]``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional

import torch
import torch.nn.functional as F
from torch import Tensor

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


@dataclass(frozen=True)
class EvalProtocol:
    min_depth: float = 1e-3
    max_depth: float = 80.0
    median_scaling: bool = False
    garg_crop: bool = False


# KITTI Eigen split: monocular, scale-ambiguous: median-scaled, 80 m cap, Garg crop.
KITTI_EIGEN = EvalProtocol(1e-3, 80.0, median_scaling=True, garg_crop=True)
# DDAD: full 200 m range, or the paper's 100 m cap; surround-view depth is metric.
DDAD = EvalProtocol(1e-3, 200.0)
DDAD_CAP100 = EvalProtocol(1e-3, 100.0)
# nuScenes: 80 m, metric.
NUSCENES = EvalProtocol(1e-3, 80.0)


def garg_crop_mask(height: int, width: int, device=None) -> Tensor:
    """``(height, width)`` bool: the crop of Garg et al. used with the Eigen split (rows
    40.8 %-99.2 %, columns 3.6 %-96.4 % of the image)."""
    m = torch.zeros(height, width, dtype=torch.bool, device=device)
    m[int(0.40810811 * height):int(0.99189189 * height), int(0.03594771 * width):int(0.96405229 * width)] = True
    return m


def depth_metrics(pred: Tensor, gt: Tensor, protocol: EvalProtocol = EvalProtocol(),
                  valid: Optional[Tensor] = None) -> Dict[str, Tensor]:
    """Mean metrics over images of ``pred (N, 1, h, w)`` and ``gt (N, 1, H, W)`` (0 = none);
    ``valid (N, 1, H, W)`` optionally restricts pixels further (e.g. not ``dynamic``).
    Returns float64 scalars, plus ``"ratio"`` (mean median-scaling factor, 1 without it) and
    ``"n_images"`` (images with at least one valid pixel; the others are skipped)."""
    if pred.dim() != 4 or pred.shape[1] != 1 or gt.dim() != 4 or gt.shape[1] != 1 or pred.shape[0] != gt.shape[0]:
        raise ValueError(f"depth_metrics: 'pred' and 'gt' must have shapes (N, 1, h, w) and (N, 1, H, W), "
                         f"got {tuple(pred.shape)} and {tuple(gt.shape)}")
    N, _, H, W = gt.shape
    if tuple(pred.shape[-2:]) != (H, W):
        pred = F.interpolate(pred.to(torch.float64), size=(H, W), mode="bilinear", align_corners=False)
    pred, gt = pred.to(torch.float64), gt.to(torch.float64)
    keep = (gt > protocol.min_depth) & (gt <= protocol.max_depth)
    if protocol.garg_crop:
        keep &= garg_crop_mask(H, W, gt.device)
    if valid is not None:
        keep &= valid.to(torch.bool)
    rows = []
    for i in range(N):
        g, d = gt[i][keep[i]], pred[i][keep[i]]
        if g.numel() == 0:
            continue
        ratio = (g.median() / d.median().clamp(min=1e-9)) if protocol.median_scaling else g.new_tensor(1.0)
        d = (d * ratio).clamp(protocol.min_depth, protocol.max_depth)
        thresh = torch.maximum(d / g, g / d)
        rows.append(torch.stack([((d - g).abs() / g).mean(), ((d - g) ** 2 / g).mean(), ((d - g) ** 2).mean().sqrt(),
                                 ((d.log() - g.log()) ** 2).mean().sqrt(), (thresh < 1.25).double().mean(),
                                 (thresh < 1.25 ** 2).double().mean(), (thresh < 1.25 ** 3).double().mean(), ratio]))
    if not rows:
        raise ValueError("depth_metrics: no image has ground truth inside the protocol's depth range")
    m = torch.stack(rows).mean(0)
    out = {k: m[j] for j, k in enumerate(METRICS)}
    out["ratio"] = m[-1]
    out["n_images"] = torch.tensor(len(rows))
    return out


__all__ = ["EvalProtocol", "KITTI_EIGEN", "DDAD", "DDAD_CAP100", "NUSCENES", "METRICS", "garg_crop_mask",
           "depth_metrics"]
