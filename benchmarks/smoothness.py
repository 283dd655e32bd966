"""Benchmark cases for the fused smoothness op (articu_ops.smoothness).

Edge-aware smoothness, DSC and both terms of one disparity in one call, at the paper's
scale (10 cameras, 384x640), against the eager references (articu_ops.reference) and
``torch.compile`` of them. Inputs as the trainer passes them: disparity ``1 / depth``, the
target image and a prior disparity (true disparity with noise, arbitrary scale and shift).
"""
import torch

import articu_ops
from articu_ops import reference
from benchmarks import harness
from benchmarks.harness import Case, smooth_depth

OP = "smoothness"
# The CPU eager reference at 10x384x640 takes ~0.1-0.3 s a call: fewer repeats than the default.
BUDGETS = {
    ("cpu", False): harness.Budget(warmup=1, min_repeats=3, max_repeats=10, seconds=1.0),
    ("cpu", True): harness.Budget(warmup=1, min_repeats=3, max_repeats=10, seconds=0.2),
    ("cuda", False): harness.Budget(warmup=10, min_repeats=20, max_repeats=200, seconds=1.0),
    ("cuda", True): harness.Budget(warmup=3, min_repeats=5, max_repeats=20, seconds=0.2),
}


def shapes(quick: bool):
    return [(2, 96, 160)] if quick else [(10, 384, 640)]


def _as_tuple(x):
    return x if isinstance(x, tuple) else (x,)


def _max_diff(a, r) -> float:
    return max(float((x.double() - y.double()).abs().max()) for x, y in zip(_as_tuple(a), _as_tuple(r)))


def _total(out):
    # No `0 +` start: one op fewer per call, for every implementation alike.
    parts = [t.sum() for t in _as_tuple(out)]
    return sum(parts[1:], parts[0])


def cases(device: str, quick: bool):
    for B, H, W in shapes(quick):
        g = torch.Generator().manual_seed(3)
        depth = smooth_depth(B, H, W, device)
        disp = 1 / depth
        prior = (2.0 / depth * (1 + 0.05 * torch.rand(B, 1, H, W, generator=g).to(device)) + 0.1)
        image = torch.rand(B, 3, H, W, generator=g).to(device)
        table = [
            ("edge_aware_smoothness", (disp, image), lambda d, i: articu_ops.smoothness(d, i)[0],
             reference.edge_aware_smoothness),
            ("disparity_smoothness_consistency", (disp, prior),
             lambda d, p: articu_ops.smoothness(d, prior_disp=p)[1], reference.disparity_smoothness_consistency),
            ("both", (disp, image, prior), lambda d, i, p: articu_ops.smoothness(d, i, p),
             lambda d, i, p: (reference.edge_aware_smoothness(d, i), reference.disparity_smoothness_consistency(d, p))),
        ]
        for name, inputs, impl, ref in table:
            yield Case(op=f"{OP}.{name}", shape=f"B{B}x{H}x{W}", inputs=inputs, grad_args=(0,),
                       impls={"articu": impl, "eager": ref}, loss=_total, check=_max_diff)
