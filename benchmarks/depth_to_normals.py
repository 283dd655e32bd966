"""Benchmark cases for articu_ops.depth_to_normals."""
import torch

import articu_ops
from articu_ops import reference
from benchmarks.harness import Case, geometry_shapes, intrinsics, smooth_depth

OP = "depth_to_normals"


def cases(device: str, quick: bool):
    for B, H, W in geometry_shapes(device, quick):
        depth = smooth_depth(B, H, W, device)
        K_inv = torch.linalg.inv(intrinsics(B, H, W, device))
        w = torch.randn(B, 3, H, W, generator=torch.Generator().manual_seed(2)).to(device)
        yield Case(
            op=OP,
            shape=f"B{B}x{H}x{W}",
            inputs=(depth, K_inv),
            grad_args=(0,),  # depth; the training loop never needs d/dK
            impls={"articu": articu_ops.depth_to_normals, "eager": reference.depth_to_normals},
            loss=lambda n, w=w: (n * w).sum(),
            check=lambda a, r: (a - r).abs().max().item(),
        )
