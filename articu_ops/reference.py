"""Pure-PyTorch reference of every articu op: the test oracle and the benchmark baseline.

Written from the maths, vectorised over whole images with ordinary torch ops
(einsum, slicing, ``torch.linalg.cross``), independently of the per-pixel C++
kernels. Autograd through these functions gives the reference gradients.
The same conventions as :mod:`articu_ops.ops` apply.
"""
from typing import Tuple

import torch
from torch import Tensor

# Smallest |n|^2 that counts as a normal (see csrc/include/articu/geometry.h).
_MIN_SQ_NORM = {torch.float64: 1e-200, torch.float32: 1e-30}


def pixel_grid(H: int, W: int, dtype: torch.dtype, device) -> Tensor:
    """Homogeneous pixel centres ``[u, v, 1]`` as a ``(3, H, W)`` tensor (align_corners=True)."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([u, v, torch.ones_like(u)])


def usable_depth(depth: Tensor) -> Tensor:
    """Depths that can be back-projected: finite and positive."""
    return torch.isfinite(depth) & (depth > 0)


def backproject(depth: Tensor, K_inv: Tensor) -> Tensor:
    """``P = D K^-1 [u, v, 1]^T`` for every pixel: ``(B, 3, H, W)`` camera-frame points."""
    _, _, H, W = depth.shape
    rays = torch.einsum("bij,jhw->bihw", K_inv, pixel_grid(H, W, depth.dtype, depth.device))
    return depth * rays


def depth_to_normals(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Reference of :func:`articu_ops.depth_to_normals`."""
    out_dtype = depth.dtype
    if depth.dtype in (torch.float16, torch.bfloat16):
        depth, K_inv = depth.float(), K_inv.float()
    B, _, H, W = depth.shape
    if H < 2 or W < 2:  # no neighbour: all normals undefined (kept in the autograd graph)
        return torch.where(torch.zeros_like(depth, dtype=torch.bool), depth, 0.0).expand(B, 3, H, W).to(out_dtype)
    ok = usable_depth(depth)
    # Unusable depths are replaced before any arithmetic so that no NaN reaches autograd.
    points = backproject(torch.where(ok, depth, torch.ones_like(depth)), K_inv)
    right = torch.cat([torch.arange(1, W), torch.tensor([W - 2])]).to(depth.device)
    below = torch.cat([torch.arange(1, H), torch.tensor([H - 2])]).to(depth.device)
    offset_x = points[:, :, :, right] - points
    offset_y = points[:, :, below, :] - points
    n = torch.linalg.cross(offset_x, offset_y, dim=1)
    sq = (n * n).sum(1, keepdim=True)
    ok = ok & ok[:, :, :, right] & ok[:, :, below, :] & (sq > _MIN_SQ_NORM[depth.dtype]) & torch.isfinite(sq)
    facing = torch.where((n * points).sum(1, keepdim=True) > 0, -1.0, 1.0).to(depth.dtype)
    unit = facing * n / torch.sqrt(torch.where(ok, sq, torch.ones_like(sq)))
    return torch.where(ok, unit, torch.zeros_like(unit)).to(out_dtype)


def reproject(
    depth: Tensor, K_tgt_inv: Tensor, src_T_tgt: Tensor, K_src: Tensor, eps: float = 1e-3
) -> Tuple[Tensor, Tensor, Tensor]:
    """Reference of :func:`articu_ops.reproject`."""
    _, _, H, W = depth.shape
    has_z = usable_depth(depth)
    X = backproject(torch.where(has_z, depth, torch.zeros_like(depth)), K_tgt_inv)
    R, t = src_T_tgt[:, :3, :3], src_T_tgt[:, :3, 3]
    Y = torch.einsum("bij,bjhw->bihw", R, X) + t[:, :, None, None]
    proj = torch.einsum("bij,bjhw->bihw", K_src, Y)
    z, c = Y[:, 2:3], proj[:, 2:3]
    has_coords = has_z & (z > eps) & (c > eps)
    uv = proj[:, :2] / torch.where(has_coords, c, torch.ones_like(c))
    has_coords = has_coords & torch.isfinite(uv).all(1, keepdim=True)
    u, v = uv[:, 0:1], uv[:, 1:2]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    coords = torch.where(has_coords, uv, torch.full_like(uv, -1.0)).permute(0, 2, 3, 1)
    z_src = torch.where(has_z & torch.isfinite(z), z, torch.zeros_like(z))
    return coords, z_src, has_coords & inside
