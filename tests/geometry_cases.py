"""Cameras, poses and depth maps the op tests share."""
import math

import torch


def intrinsics(B, H, W, dtype=torch.float64, device="cpu", seed=0):
    """Realistic pinhole K (B,3,3) with slightly different cameras per batch element."""
    g = torch.Generator().manual_seed(seed)
    f = (0.8 + 0.2 * torch.rand(B, generator=g, dtype=torch.float64)) * max(W, 2)
    K = torch.zeros(B, 3, 3, dtype=torch.float64)
    K[:, 0, 0] = f
    K[:, 1, 1] = f * (0.95 + 0.1 * torch.rand(B, generator=g, dtype=torch.float64))
    K[:, 0, 2] = (W - 1) / 2 + torch.rand(B, generator=g, dtype=torch.float64) - 0.5
    K[:, 1, 2] = (H - 1) / 2 + torch.rand(B, generator=g, dtype=torch.float64) - 0.5
    K[:, 2, 2] = 1
    return K.to(dtype=dtype, device=device)


def rotation(axis_angle):
    """Rodrigues: (B,3) axis-angle -> (B,3,3), float64."""
    theta = axis_angle.norm(dim=1, keepdim=True).clamp_min(1e-12)
    k = axis_angle / theta
    Kx = torch.zeros(axis_angle.shape[0], 3, 3, dtype=axis_angle.dtype)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    s, c = torch.sin(theta)[:, :, None], torch.cos(theta)[:, :, None]
    return torch.eye(3, dtype=axis_angle.dtype) + s * Kx + (1 - c) * Kx @ Kx


def small_motion(B, dtype=torch.float64, device="cpu", seed=0, angle=0.02, shift=0.1):
    """Random rigid a_T_b (B,4,4) with small rotation and translation (a camera rig's scale)."""
    g = torch.Generator().manual_seed(seed)
    T = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    T[:, :3, :3] = rotation(angle * (2 * torch.rand(B, 3, generator=g, dtype=torch.float64) - 1))
    T[:, :3, 3] = shift * (2 * torch.rand(B, 3, generator=g, dtype=torch.float64) - 1)
    return T.to(dtype=dtype, device=device)


def smooth_depth(B, H, W, dtype=torch.float64, device="cpu", seed=0, near=2.0, far=30.0, noise=0.02):
    """A smooth positive depth surface with mild noise (no flips of the normal's orientation)."""
    g = torch.Generator().manual_seed(seed)
    v = torch.linspace(0, 1, H, dtype=torch.float64)[:, None]
    u = torch.linspace(0, 1, W, dtype=torch.float64)[None, :]
    base = []
    for _ in range(B):
        a, b, c = torch.rand(3, generator=g, dtype=torch.float64)
        surf = near + (far - near) * (0.3 + 0.4 * a * u + 0.2 * b * v + 0.1 * torch.sin(2 * math.pi * (u + c * v)))
        base.append(surf)
    depth = torch.stack(base)[:, None] if base else torch.zeros(0, 1, H, W, dtype=torch.float64)
    depth = depth * (1 + noise * torch.rand(depth.shape, generator=g, dtype=torch.float64))
    return depth.to(dtype=dtype, device=device)


def plane_depth(K, normal, offset, H, W):
    """z-depth of the plane n . X = offset seen through K (B,3,3): D = offset / (n . K^-1 p)."""
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype), torch.arange(W, dtype=K.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)])
    rays = torch.einsum("bij,jhw->bihw", torch.linalg.inv(K), pix)
    return (offset / torch.einsum("bi,bihw->bhw", normal, rays))[:, None]
