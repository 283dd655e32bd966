"""Benchmark cases for articu_ops.depth_consistency / normal_consistency at paper scale.

The 10-camera articulated rig of benchmarks.photometric_loss (384x640):
  sdc: every spatial context (2 ring neighbours + the paper's cross-vehicle partners) at t,
       source depth = the targets' own depths; one mean group per camera.
  sdc_vis: sdc with the objective's default source-visibility tests (taps mask of the source
       depth's 3x3 edges, occluded / seen-through bounds).
  snc: the same rows on normal maps of the estimated depth (gradients to both normal maps).
  sdc_snc: sdc_vis and snc of the objective in one pass (articu_ops.spatial_consistency).
  pnc: the full photometric context set (temporal, WV/CV spatial, spatial-temporal, MVRC)
       on prior normals (no grad; gradients to depth and poses only).
Baselines: the eager reference (whole-image grid_sample per context) and the same reference
with its per-context block (sample_depth / sample_normals) torch.compile'd.

    python -m benchmarks.geometric_consistency --device cuda --out DIR   # determinism cost, one pass vs two
"""
import argparse
import functools
import os
import time
import types

import torch

import articu_ops
from articu_ops import reference
from benchmarks import harness
from benchmarks.harness import Case
from benchmarks.photometric_loss import N_CAMS, _check, _loss_fn, paper_workload
from train.experiments import tree_commit

OP = "geometric_consistency"
BUDGETS = {
    ("cpu", False): harness.Budget(warmup=1, min_repeats=3, max_repeats=30, seconds=1.5),
    ("cpu", True): harness.Budget(warmup=1, min_repeats=2, max_repeats=10, seconds=0.2),
    ("cuda", False): harness.Budget(warmup=3, min_repeats=5, max_repeats=200, seconds=1.0),
    ("cuda", True): harness.Budget(warmup=2, min_repeats=3, max_repeats=20, seconds=0.2),
}
COMPILED_NOTE = "reference loop (eager Python) calling torch.compile'd sample_depth / sample_normals per context"


def spatial_rows(a: dict) -> dict:
    """The spatial rows (source at t) of a photometric workload, sources re-indexed to the
    targets (the pool at t is the targets), one mean group per camera."""
    ctx = a["contexts"].cpu()
    slot = ctx[:, 1] // N_CAMS
    keep = (slot == 1) & (ctx[:, 0] != ctx[:, 1] - N_CAMS)
    rows = ctx[keep].clone()
    rows[:, 1] -= N_CAMS
    rows[:, 2] = rows[:, 0]                       # group = target camera
    dev = a["contexts"].device
    k = keep.nonzero()[:, 0].to(dev)
    return dict(contexts=rows.to(dev), src_T_tgt=a["src_T_tgt"][k].contiguous(), K_src=a["K_src"][k].contiguous(),
                K_tgt_inv=a["K_tgt_inv"][k].contiguous(),
                groups=torch.tensor([[1, 0, 0]] * N_CAMS, dtype=torch.int64, device=dev))


def normals_of(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    return articu_ops.depth_to_normals(depth, K_inv[:1].expand(depth.shape[0], 3, 3).contiguous())


def workload(kind: str, H: int, W: int, device, dtype=torch.float32) -> dict:
    a = paper_workload(H, W, device, dtype)
    depth = a["target_depth"]
    if kind == "pnc":
        g = torch.Generator().manual_seed(7)
        pool_depth = 1.0 + 99.0 * torch.rand(3 * N_CAMS, 1, 6, 8, generator=g).to(device, dtype)
        pool_depth = torch.nn.functional.interpolate(pool_depth, size=(H, W), mode="bicubic", align_corners=True)
        pool_depth[N_CAMS:2 * N_CAMS] = depth
        prior = normals_of(pool_depth, a["K_tgt_inv"])
        groups = a["groups"].clone()
        groups[:, 1] = 0                          # no auto-mask outside the photometric term
        return dict(target_normals=prior[N_CAMS:2 * N_CAMS].contiguous(), target_depth=depth, source_normals=prior,
                    contexts=a["contexts"], src_T_tgt=a["src_T_tgt"], K_src=a["K_src"], K_tgt_inv=a["K_tgt_inv"],
                    mvrc=a["mvrc"], groups=groups)
    rows = spatial_rows(a)
    if kind == "sdc_snc":
        n = normals_of(depth, a["K_tgt_inv"])
        return dict(target_depth=depth, source_depth=depth.clone(), target_normals=n, source_normals=n.clone(),
                    contexts=rows["contexts"], src_T_tgt=rows["src_T_tgt"], K_src=rows["K_src"],
                    K_tgt_inv=rows["K_tgt_inv"], groups=rows["groups"])
    if kind in ("sdc", "sdc_vis"):
        return dict(target_depth=depth, source_depth=depth.clone(), contexts=rows["contexts"],
                    src_T_tgt=rows["src_T_tgt"], K_src=rows["K_src"], K_tgt_inv=rows["K_tgt_inv"],
                    groups=rows["groups"])
    n = normals_of(depth, a["K_tgt_inv"])
    return dict(target_normals=n, target_depth=depth, source_normals=n.clone(), contexts=rows["contexts"],
                src_T_tgt=rows["src_T_tgt"], K_src=rows["K_src"], K_tgt_inv=rows["K_tgt_inv"],
                mvrc=torch.zeros(0, 3, dtype=torch.int64, device=device), groups=rows["groups"])


GRAD_ARGS = {"sdc": ("target_depth", "source_depth", "src_T_tgt"),
             "sdc_vis": ("target_depth", "source_depth", "src_T_tgt"),
             "snc": ("target_normals", "target_depth", "source_normals", "src_T_tgt"),
             "pnc": ("target_depth", "src_T_tgt"),
             "sdc_snc": ("target_depth", "source_depth", "target_normals", "source_normals", "src_T_tgt")}
FN = {"sdc": "depth_consistency", "sdc_vis": "depth_consistency", "snc": "normal_consistency",
      "pnc": "normal_consistency", "sdc_snc": "spatial_consistency"}


def compiled_reference(fn_name: str):
    """The reference's own loop with its per-context sampling block compiled."""
    torch._dynamo.reset()
    g = dict(vars(reference), sample_depth=torch.compile(reference.sample_depth),
             sample_normals=torch.compile(reference.sample_normals))

    def rebind(name):
        f = getattr(reference, name)
        g[name] = types.FunctionType(f.__code__, g, f.__name__, f.__defaults__, f.__closure__)
        return g[name]
    for name in ("depth_consistency", "normal_consistency"):   # the pair's reference calls both
        rebind(name)
    return g[fn_name] if fn_name in ("depth_consistency", "normal_consistency") else rebind(fn_name)


def visibility(a: dict) -> dict:
    """The objective's default SDC visibility options (ObjectiveConfig: sdc_edge, sdc_occlusion, sdc_seen_through)."""
    from articu_ops import pointwise
    from train.config import ObjectiveConfig
    cfg = ObjectiveConfig()
    return dict(taps_mask=~pointwise.source_depth_edges(a["source_depth"], cfg.sdc_edge),
                occluded_rel=cfg.sdc_occlusion, seen_through_rel=cfg.sdc_seen_through)


def _pair_loss_fn(G: int, H: int, W: int, device):
    one = _loss_fn(G, H, W, device)
    return lambda out: one(out) + one(out[3:])


def _pair_check(a, r):
    return max(_check(a[:3], r[:3]), _check(a[3:], r[3:]))


def make_case(kind: str, H: int, W: int, device) -> Case:
    a = workload(kind, H, W, device)
    fn_name = FN[kind]
    options = visibility(a) if kind in ("sdc_vis", "sdc_snc") else {}
    pair = kind == "sdc_snc"
    names = list(a)
    C, G = a["contexts"].shape[0], a["groups"].shape[0]
    R = a["mvrc"].shape[0] if "mvrc" in a else 0
    return Case(
        op=f"{OP}:{kind}", shape=f"{N_CAMS}cam-{H}x{W}-C{C}-R{R}-G{G}", inputs=tuple(a.values()),
        grad_args=tuple(names.index(n) for n in GRAD_ARGS[kind]),
        impls={"articu": functools.partial(getattr(articu_ops, fn_name), **options),
               "eager": functools.partial(getattr(reference, fn_name), **options),
               "compiled": functools.partial(compiled_reference(fn_name), **options)},
        loss=(_pair_loss_fn if pair else _loss_fn)(G, H, W, device), check=_pair_check if pair else _check,
        extra={"compiled_impl": COMPILED_NOTE},
    )


def cases(device: str, quick: bool):
    H, W = (96, 160) if (quick or device == "cpu") else (384, 640)
    for kind in ("sdc", "sdc_vis", "snc", "pnc", "sdc_snc"):
        yield make_case(kind, H, W, device)


def _time(fn, device, repeats=20):
    fn()
    harness._sync(device)
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    harness._sync(device)
    return (time.perf_counter() - t) / repeats * 1e3


def determinism_cost(device: str, H: int, W: int) -> str:
    """fwd+bwd ms with the fixed-point scatter (default) against float atomics (CUDA)."""
    lines = ["| term | deterministic (ms) | float atomics (ms) | cost |", "|---|---|---|---|"]
    for kind in ("sdc", "snc"):
        a = workload(kind, H, W, device)
        fn = articu_ops.depth_consistency if kind == "sdc" else articu_ops.normal_consistency
        leaves = {k: a[k].detach().clone().requires_grad_() for k in GRAD_ARGS[kind]}
        res = {}
        for det in (True, False):
            def step():
                loss = fn(**{**a, **leaves, "deterministic": det})[0]
                return torch.autograd.grad(loss.sum(), list(leaves.values()))
            res[det] = _time(step, device)
        lines.append(f"| {kind} | {res[True]:.3f} | {res[False]:.3f} | {res[True] / res[False] - 1:+.1%} |")
    return "\n".join(lines)


def _launches(fn, device) -> int:
    """Kernel launches (CUDA) or dispatched ATen operators (CPU) of one call of fn."""
    from torch.profiler import ProfilerActivity, profile
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    with profile(activities=acts) as prof:
        fn()
        harness._sync(device)
    events = prof.events()
    if device == "cuda":
        return sum(1 for e in events if e.device_type == torch.autograd.DeviceType.CUDA)
    return sum(1 for e in events if e.name.startswith("aten::") and e.cpu_parent is None)


def one_pass_gain(device: str, H: int, W: int) -> str:
    """The objective's SDC (with its visibility options) and SNC: one spatial_consistency
    call against depth_consistency + normal_consistency, fwd+bwd ms and launches."""
    a = workload("sdc_snc", H, W, device)
    vis = visibility(a)
    leaves = {k: a[k].detach().clone().requires_grad_() for k in GRAD_ARGS["sdc_snc"]}
    weight = _pair_loss_fn(a["groups"].shape[0], H, W, device)
    no_mvrc = torch.zeros(0, 3, dtype=torch.int64, device=device)

    def fused():
        x = {**a, **leaves}
        out = articu_ops.spatial_consistency(**x, **vis)
        return torch.autograd.grad(weight(out), list(leaves.values()))

    def apart():
        x = {**a, **leaves}
        rows = {k: x[k] for k in ("contexts", "src_T_tgt", "K_src", "K_tgt_inv", "groups")}
        d = articu_ops.depth_consistency(x["target_depth"], x["source_depth"], **rows, **vis)
        n = articu_ops.normal_consistency(x["target_normals"], x["target_depth"], x["source_normals"], mvrc=no_mvrc,
                                          **rows)
        return torch.autograd.grad(weight((*d, *n)), list(leaves.values()))

    for g, h in zip(fused(), apart()):   # the same gradients, summed in another order
        torch.testing.assert_close(g, h, atol=1e-3, rtol=1e-3)
    t_f, t_a = _time(fused, device), _time(apart, device)
    l_f, l_a = _launches(fused, device), _launches(apart, device)
    unit = "kernel launches" if device == "cuda" else "ATen operators"
    return "\n".join([f"| SDC + SNC fwd+bwd | ms | {unit} |", "|---|---|---|",
                      f"| depth_consistency + normal_consistency | {t_a:.3f} | {l_a} |",
                      f"| spatial_consistency (one pass) | {t_f:.3f} | {l_f} |",
                      f"| gain | {t_a / t_f:.2f}x | {l_a - l_f} fewer |"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--out", default="build/benchmarks")
    args = p.parse_args(argv)
    harness.set_threads()
    H, W = (384, 640) if args.device == "cuda" else (96, 160)
    text = (f"# geometric_consistency: deterministic scatter cost and one pass for SDC + SNC, "
            f"{harness.device_name(args.device)}, 10 cams {H}x{W}, tree {tree_commit()}\n\n"
            f"Command: `python -m benchmarks.geometric_consistency --device {args.device}`\n\n"
            + determinism_cost(args.device, H, W) + "\n\n" + one_pass_gain(args.device, H, W) + "\n")
    print(text)
    os.makedirs(args.out, exist_ok=True)
    harness.write_text_atomic(harness.result_stem(args.out, "geometric_consistency", args.device, "determinism") + ".md",
                              text)


if __name__ == "__main__":
    main()
