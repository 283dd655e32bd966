"""A simulated monocular foundation-model prior (e.g. a Depth-Anything-like relative depth
network) made from the exact depth.

Such networks output *relative inverse depth* (disparity up to an unknown affine map per
image), with blurred depth discontinuities and smooth, image-scale errors rather than
pixel noise. :func:`simulate_prior` reproduces those properties, per image:

1. ``inv = 1 / depth`` (sky / no depth: 0, i.e. infinitely far);
2. **edge smoothing**: a near-Gaussian blur (three box filters) of ``inv`` with
   ``sigma = edge_sigma * W`` pixels (default 0.4 % of the width, 2.6 px at 640) blends
   across discontinuities;
3. **structured noise**: ``inv *= exp(noise * n(u, v))`` with ``n`` a unit-variance random
   field on a coarse ``noise_cells`` grid, bicubically upsampled (low frequency: whole
   regions are too near or too far, like a network's systematic errors);
4. **unknown scale and shift**: ``prior = a * inv / q98(inv) + b`` with
   ``a ~ U(scale_range)``, ``b ~ U(shift_range)``; the normalisation by the 98th percentile
   makes it relative (a network knows no metric scale).

The result is non-negative float32, larger = nearer. ``a`` and ``b`` are returned so tests
can undo them; a trainer must treat them as unknown (fit them per image, e.g. by least
squares against the predicted inverse depth).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class PriorConfig:
    edge_sigma: float = 0.004          # blur sigma as a fraction of the image width
    noise: float = 0.08                # std of the log-multiplicative structured noise
    noise_cells: Tuple[int, int] = (4, 6)
    scale_range: Tuple[float, float] = (0.5, 2.0)
    shift_range: Tuple[float, float] = (0.0, 0.3)


def _gaussian_blur(x: Tensor, sigma: float) -> Tensor:
    """Three box filters of width ``w = round(sqrt(4 sigma^2 + 1))`` (odd): variance
    ``3 (w^2 - 1) / 12 ~ sigma^2``, a close Gaussian at a fraction of a convolution's cost."""
    w = int(round(math.sqrt(4 * sigma * sigma + 1)))
    w += 1 - w % 2
    if sigma <= 0 or w < 3:
        return x
    for _ in range(3):
        x = F.avg_pool2d(x, w, stride=1, padding=w // 2, count_include_pad=False)
    return x


def simulate_prior(depth: Tensor, config: PriorConfig = PriorConfig(),
                   generator: Optional[torch.Generator] = None) -> Tuple[Tensor, Tensor, Tensor]:
    """Foundation-model-like priors of ``depth (N, 1, H, W)`` (metres, 0 = none).

    Returns ``prior (N, 1, H, W)`` float32 relative inverse depth, and the per-image
    ``scale (N,)`` (``a / q98``) and ``shift (N,)``: ``prior = scale * inv' + shift`` with
    ``inv'`` the blurred, noisy inverse depth in 1/m."""
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"simulate_prior: argument 'depth' must have shape (N, 1, H, W), got {tuple(depth.shape)}")
    N, _, H, W = depth.shape
    d = depth.to(torch.float32)  # float32: conv2d has fast CPU kernels for it, not for float64
    inv = torch.where(d > 0, 1.0 / d.clamp(min=1e-6), torch.zeros_like(d))
    inv = _gaussian_blur(inv, config.edge_sigma * W)
    ch, cw = config.noise_cells
    field = torch.randn(N, 1, ch, cw, generator=generator, dtype=torch.float32)
    field = F.interpolate(field, size=(H, W), mode="bicubic", align_corners=False)
    field = field / field.flatten(1).std(1).clamp(min=1e-6)[:, None, None, None]
    inv = inv * torch.exp(config.noise * field)
    flat = inv.flatten(1)[:, ::7]  # a strided subset: the percentile barely moves, sorting gets cheap
    q = torch.quantile(flat, 0.98, dim=1).clamp(min=1e-6)
    u = torch.rand(2, N, generator=generator, dtype=torch.float32)
    a = config.scale_range[0] + (config.scale_range[1] - config.scale_range[0]) * u[0]
    b = config.shift_range[0] + (config.shift_range[1] - config.shift_range[0]) * u[1]
    scale = a / q
    prior = scale[:, None, None, None] * inv + b[:, None, None, None]
    return prior.to(torch.float32), scale.to(torch.float32), b.to(torch.float32)
