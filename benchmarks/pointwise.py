"""Benchmark cases for the pointwise geometric terms (articu_ops.pointwise).

Each term at the paper's scale (10 cameras, 384x640) against its eager reference and
``torch.compile`` of it. The inputs are what the trainer passes: normals from
``depth_to_normals`` of a depth and of the prior's pseudo depth, disparity ``1 / depth``.
The normals are precomputed (``depth_to_normals`` has its own benchmark). Terms without
a differentiable input in training (pseudo depth, ground mask) time the forward only.
"""
import torch

import articu_ops
from articu_ops import pointwise, reference
from benchmarks.harness import Case, intrinsics, smooth_depth

OP = "pointwise"


def shapes(quick: bool):
    return [(2, 96, 160)] if quick else [(10, 384, 640)]


def _max_diff(a, r) -> float:
    a = a if isinstance(a, tuple) else (a,)
    r = r if isinstance(r, tuple) else (r,)
    diffs = [float((x.double() - y.double()).abs().max()) if x.dtype.is_floating_point else float((x != y).sum())
             for x, y in zip(a, r) if x.numel()]
    return max(diffs, default=0.0)


def _first_sum(out):
    return (out[0] if isinstance(out, tuple) else out).sum()


def geometry_inputs(B: int, H: int, W: int, device: str):
    """What the trainer passes the geometric terms: ``(g, depth, K_inv, prior, pseudo,
    normals_est, normals_prior, ground, h_gt)``; ``g`` is the generator, for more inputs."""
    g = torch.Generator().manual_seed(3)
    depth = smooth_depth(B, H, W, device)
    K_inv = torch.linalg.inv(intrinsics(B, H, W, device))
    # A prior: the true disparity with 5% multiplicative noise, arbitrary scale and shift.
    prior = (2.0 / depth * (1 + 0.05 * torch.rand(B, 1, H, W, generator=g).to(device)) + 0.1)
    pseudo = pointwise.pseudo_depth_from_prior(prior)
    normals_est = articu_ops.depth_to_normals(depth, K_inv)
    normals_prior = articu_ops.depth_to_normals(pseudo, K_inv)
    ground = pointwise.ground_mask(normals_prior, pseudo, K_inv)
    h_gt = torch.full((B,), 1.6, device=device)
    return g, depth, K_inv, prior, pseudo, normals_est, normals_prior, ground, h_gt


def cases(device: str, quick: bool):
    for B, H, W in shapes(quick):
        g, depth, K_inv, prior, pseudo, normals_est, normals_prior, ground, h_gt = geometry_inputs(B, H, W, device)
        image = torch.rand(B, 3, H, W, generator=g).to(device)
        shape = f"B{B}x{H}x{W}"
        table = [
            ("pseudo_depth_from_prior", (prior,), (), pointwise.pseudo_depth_from_prior,
             reference.pseudo_depth_from_prior),
            ("target_normal_consistency", (normals_est, normals_prior), (0,), pointwise.target_normal_consistency,
             reference.target_normal_consistency),
            ("edge_aware_smoothness", (1 / depth, image), (0,), pointwise.edge_aware_smoothness,
             reference.edge_aware_smoothness),
            ("disparity_smoothness_consistency", (1 / depth, prior), (0,),
             pointwise.disparity_smoothness_consistency, reference.disparity_smoothness_consistency),
            ("ground_mask", (normals_prior, pseudo, K_inv), (), pointwise.ground_mask, reference.ground_mask),
            ("camera_height_loss", (depth, K_inv, normals_est, ground, h_gt), (0, 2), pointwise.camera_height_loss,
             reference.camera_height_loss),
        ]
        for name, inputs, grad_args, impl, ref in table:
            yield Case(
                op=f"{OP}.{name}",
                shape=shape,
                inputs=inputs,
                grad_args=grad_args,
                impls={"articu": impl, "eager": ref},
                loss=_first_sum,
                check=_max_diff,
            )
