"""Benchmark cases for articu_ops.reproject."""
import torch

import articu_ops
from articu_ops import reference
from benchmarks.harness import Case, geometry_shapes, intrinsics, small_motion, smooth_depth

OP = "reproject"


def _check(a, r):
    # Float outputs only; coords are compared where both impls call the pixel valid.
    both = a[2] & r[2]
    dc = (a[0] - r[0]).abs().amax(-1, keepdim=True).permute(0, 3, 1, 2)[both]
    return max(dc.max().item() if dc.numel() else 0.0, (a[1] - r[1]).abs().max().item())


def cases(device: str, quick: bool):
    g = torch.Generator().manual_seed(3)
    for B, H, W in geometry_shapes(device, quick):
        depth = smooth_depth(B, H, W, device)
        K = intrinsics(B, H, W, device)
        wc = torch.randn(B, H, W, 2, generator=g).to(device)
        wz = torch.randn(B, 1, H, W, generator=g).to(device)
        yield Case(
            op=OP,
            shape=f"B{B}x{H}x{W}",
            inputs=(depth, torch.linalg.inv(K), small_motion(B, device), K),
            grad_args=(0, 2),  # depth and pose: what the depth and pose nets train through
            impls={"articu": articu_ops.reproject, "eager": reference.reproject},
            loss=lambda out, wc=wc, wz=wz: (out[0] * wc).sum() + (out[1] * wz).sum(),
            check=_check,
        )
