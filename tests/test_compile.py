"""torch.compile(fullgraph=True) traces through the articu ops (fake kernels + C++ autograd)."""
import torch

import articu_ops
from geometry_cases import intrinsics, small_motion, smooth_depth


def geometry_loss(depth, K_inv, src_T_tgt, K):
    normals = articu_ops.depth_to_normals(depth, K_inv)
    coords, z_src, valid = articu_ops.reproject(depth, K_inv, src_T_tgt, K)
    mask = valid.to(depth.dtype)
    return (normals[:, 2:3] * mask).mean() + (coords.norm(dim=-1, keepdim=True).permute(0, 3, 1, 2) * mask).mean() + (
        z_src * mask
    ).mean()


def test_compile_fullgraph_forward_and_backward(device):
    B, H, W = 2, 12, 16
    K = intrinsics(B, H, W, dtype=torch.float32, device=device)
    args = [
        smooth_depth(B, H, W, torch.float32, device),
        torch.linalg.inv(K),
        small_motion(B, torch.float32, device),
        K,
    ]
    compiled = torch.compile(geometry_loss, fullgraph=True)
    results = []
    for fn in (geometry_loss, compiled):
        depth = args[0].clone().requires_grad_()
        pose = args[2].clone().requires_grad_()
        loss = fn(depth, args[1], pose, args[3])
        results.append((loss.detach(),) + torch.autograd.grad(loss, (depth, pose)))
    for eager_t, compiled_t in zip(*results):
        torch.testing.assert_close(compiled_t, eager_t, atol=1e-5, rtol=1e-4)
