"""Benchmark cases for the fused normal terms op (articu_ops.normal_terms).

Target-view normal consistency, camera height loss and both in one call, at the paper's
scale (10 cameras, 384x640), against the eager references (articu_ops.reference) and
``torch.compile`` of them. Inputs as in benchmarks/pointwise.py: normals of a depth and of
the prior's pseudo depth, the prior's ground mask, a 1.6 m camera height.
"""
import torch

import articu_ops
from articu_ops import pointwise, reference
from benchmarks.harness import Case, intrinsics, smooth_depth
from benchmarks.smoothness import BUDGETS, _max_diff, _total, shapes  # noqa: F401  (same budgets)

OP = "normal_terms"


def cases(device: str, quick: bool):
    for B, H, W in shapes(quick):
        g = torch.Generator().manual_seed(3)
        depth = smooth_depth(B, H, W, device)
        K_inv = torch.linalg.inv(intrinsics(B, H, W, device))
        prior = (2.0 / depth * (1 + 0.05 * torch.rand(B, 1, H, W, generator=g).to(device)) + 0.1)
        pseudo = pointwise.pseudo_depth_from_prior(prior)
        est = articu_ops.depth_to_normals(depth, K_inv)
        pri = articu_ops.depth_to_normals(pseudo, K_inv)
        ground = pointwise.ground_mask(pri, pseudo, K_inv)
        h_gt = torch.full((B,), 1.6, device=device)

        def fused(est, depth):
            nc, nc_valid, ch, ch_valid = articu_ops.normal_terms(est, pri, None, depth, K_inv, ground, h_gt)
            return nc, ch

        def fused_reference(est, depth):
            return (reference.target_normal_consistency(est, pri)[0],
                    reference.camera_height_loss(depth, K_inv, est, ground, h_gt)[0])

        table = [
            ("target_normal_consistency", (est, pri), (0,), lambda a, b: articu_ops.normal_terms(a, b)[0],
             lambda a, b: reference.target_normal_consistency(a, b)[0]),
            ("camera_height_loss", (depth, est), (0, 1),
             lambda d, n: articu_ops.normal_terms(n, depth=d, K_inv=K_inv, ground=ground, h_gt=h_gt)[2],
             lambda d, n: reference.camera_height_loss(d, K_inv, n, ground, h_gt)[0]),
            ("both", (est, depth), (0, 1), fused, fused_reference),
        ]
        for name, inputs, grad_args, impl, ref in table:
            yield Case(op=f"{OP}.{name}", shape=f"B{B}x{H}x{W}", inputs=inputs, grad_args=grad_args,
                       impls={"articu": impl, "eager": ref}, loss=_total, check=_max_diff)
