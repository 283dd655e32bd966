"""Benchmark cases for the fused normal terms op (articu_ops.normal_terms).

Target-view normal consistency, camera height loss and both in one call, at the paper's
scale (10 cameras, 384x640), against the eager references (articu_ops.reference) and
``torch.compile`` of them. Inputs from benchmarks/pointwise.py (``geometry_inputs``): normals of a depth and of
the prior's pseudo depth, the prior's ground mask, a 1.6 m camera height.
"""

import articu_ops
from articu_ops import reference
from benchmarks.harness import Case
from benchmarks.pointwise import geometry_inputs
from benchmarks.smoothness import BUDGETS, _max_diff, _total, shapes  # noqa: F401  (same budgets)

OP = "normal_terms"


def cases(device: str, quick: bool):
    for B, H, W in shapes(quick):
        _, depth, K_inv, _, _, est, pri, ground, h_gt = geometry_inputs(B, H, W, device)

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
