"""Seconds per training step and peak memory, split into networks and objective.

    python -m train.experiments.benchmark --height 384 --width 640 --batches 1,2,4,8 [--amp] [--out DIR]

Inputs are SAMPLE_SPEC batches of the default 10-camera rig with smooth random images and
priors, all-visible masks and a turning articulation (``--data DIR`` uses real samples of a
generated dataset instead). For each batch size: ``networks`` = depth + pose forward and
backward (loss = a dummy sum of their outputs), ``objective`` = the full objective forward
and backward on detached network outputs, ``step`` = the whole training step (forward,
objective, backward, Adam). Times are medians over ``--steps`` after ``--warmup``
(CUDA synchronised); peak memory is ``torch.cuda.max_memory_allocated`` per part. A batch
size that runs out of memory ends the sweep (the previous one is the largest that fits).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import re
import statistics
import sys
import time
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F

from articu_ops.poses import body_poses, make_pose, rotation_from_ypr
from articu_ops.rig import load_rig
from train.config import Config, apply_overrides
from train.data.format import write_text_atomic
from train.experiments import tree_commit
from train.nets import SurroundModel
from train.graphs import GraphedObjective
from train.objective import CALL_RANGE, Objective
from train.train import configure_networks


def synthetic_batch(rig, B: int, H: int, W: int, taus=(-1, 1), device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    S, n = len(taus) + 1, rig.n_cams

    def smooth(*shape, cells=12):
        coarse = torch.rand(*shape[:-2], cells, cells * W // H, generator=g)
        return F.interpolate(coarse.flatten(0, -3)[:, None], size=(H, W), mode="bicubic", align_corners=False
                             ).view(*shape).clamp(0, 1)

    images = smooth(B, S, n, 3, H, W)
    angle = torch.full((B, S, 1), 0.2)
    ref = torch.stack([body_poses(rig, angle[:, s]) for s in range(S)], 1).float()
    motion = make_pose(rotation_from_ypr(torch.tensor([0.01, 0.0, 0.0])), torch.tensor([0.5, 0.0, 0.0]))
    motion = motion.expand(B, len(taus), rig.n_bodies, 4, 4).clone().float()
    batch = dict(images=images, images_aug=images, K=rig.intrinsics(H, W).float().expand(B, n, 3, 3).clone(),
                 E=rig.E().float().expand(B, n, 4, 4).clone(), ref_T_body=ref, articulation=angle,
                 gt_body_motion=motion, mask=torch.ones(B, S, n, 1, H, W), prior=0.05 + smooth(B, S, n, 1, H, W),
                 depth_gt=10 * smooth(B, n, 1, H, W), camera_height=rig.camera_heights().float().expand(B, n).clone())
    return {k: v.to(device) for k, v in batch.items()}


def _time(fn, steps, warmup, cuda):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        if cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


OBJECTIVES = {   # name: (Objective backend, how it is called: None | "compile" | "graph")
    "articu": ("articu", None),      # the fused ops
    "graphed": ("articu", "graph"),  # the fused ops replayed from CUDA graphs (train.graphs; GPU only)
    "eager": ("eager", None),        # articu_ops.reference: whole-image warps, per-group loops (the peers' way)
    "compiled": ("eager", "compile"),   # torch.compile of the eager objective
    "kornia": ("kornia", None),      # photometric terms with kornia's warp and SSIM (train.experiments.kornia_objective)
}


#: Host-side runtime calls that put work on the GPU (what a CUDA graph replaces by one cudaGraphLaunch).
LAUNCH_CALLS = ("cudaLaunchKernel", "cudaLaunchKernelExC", "cuLaunchKernel", "cuLaunchKernelEx", "cudaGraphLaunch",
                "cudaMemcpyAsync", "cudaMemsetAsync")


def count_launches(fn, cuda: bool) -> dict:
    """One call of ``fn`` under the profiler: on a GPU the host's launch calls (kernels, copies,
    memsets, graph launches) and the device's kernels; on a CPU the ATen operators dispatched."""
    from torch.profiler import ProfilerActivity, profile
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=acts) as prof:
        fn()
        if cuda:
            torch.cuda.synchronize()
    events = prof.events()
    by_call, launches = time_by_call(events, cuda), launches_by_call(events, cuda)
    if not cuda:
        aten = [e for e in events if e.name.startswith("aten::")]
        return {"aten_ops": len(aten), "top": _top([(e.name, 0.0) for e in aten], by_time=False), "by_call": by_call,
                "launches_by_call": launches}
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA
               and not e.name.startswith("Memcpy") and not e.name.startswith("Memset")]
    return {"launch_calls": sum(1 for e in events if e.name in LAUNCH_CALLS), "kernels": len(kernels),
            "kernel_ms": sum(e.time_range.elapsed_us() for e in kernels) / 1e3,
            "top": _top([(e.name, e.time_range.elapsed_us() / 1e3) for e in kernels], by_time=True), "by_call": by_call,
            "launches_by_call": launches}


BACKWARD_RANGE = "autograd::engine::evaluate_function: "


def _call_part(e) -> str:
    """The objective call (``fwd <call>``) or autograd node (``bwd <Node>``) an event runs under."""
    node = None
    while e is not None:
        if e.name.startswith(CALL_RANGE):
            return "fwd " + e.name[len(CALL_RANGE):]
        if node is None and e.name.startswith(BACKWARD_RANGE):
            node = "bwd " + re.sub(r"^torch::autograd::CppNode<(?:.*::)?(\w+)>$", r"\1", e.name[len(BACKWARD_RANGE):])
        e = e.cpu_parent
    return node or "other"


def launches_by_call(events, cuda: bool) -> dict:
    """``{part: n}`` (parts as :func:`time_by_call`): host launch calls on a GPU, ATen operators on a CPU."""
    counted: dict = {}
    for e in events:
        if e.device_type == torch.autograd.DeviceType.CPU and (e.name in LAUNCH_CALLS if cuda else
                                                                e.name.startswith("aten::")):
            key = _call_part(e)
            counted[key] = counted.get(key, 0) + 1
    return counted


def time_by_call(events, cuda: bool) -> list:
    """``[[part, ms], ...]`` largest first: each operator's own time (device time on a GPU, CPU time
    on a CPU) charged to the objective call whose range (``objective.<call>``) holds it in the
    forward, or to the autograd node it runs under in the backward (``bwd <Node>``); anything
    else is ``other``. The parts sum to the profiled total."""
    agg: dict = {}
    for e in events:
        if e.device_type != torch.autograd.DeviceType.CPU:
            continue
        us = e.self_device_time_total if cuda else e.self_cpu_time_total
        if us:
            key = _call_part(e)
            agg[key] = agg.get(key, 0.0) + us / 1e3
    return sorted(([k, round(v, 4)] for k, v in agg.items()), key=lambda kv: -kv[1])


def _top(items, by_time: bool, k: int = 12) -> list:
    """The ``k`` largest ``[name, calls, ms]`` of (name, ms) items, by total time or by count: where the
    objective's GPU time goes, or which ATen operators it dispatches most."""
    agg: dict = {}
    for name, ms in items:
        name = name if len(name) <= 90 else name[:87] + "..."
        calls, total = agg.get(name, (0, 0.0))
        agg[name] = (calls + 1, total + ms)
    rows = sorted(agg.items(), key=lambda kv: -(kv[1][1] if by_time else kv[1][0]))[:k]
    return [[name, calls, round(total, 4)] for name, (calls, total) in rows]


def measure(cfg: Config, rig, B: int, device, steps: int, warmup: int, batch=None, variant: str = "articu",
            launches: bool = True):
    cuda = device.type == "cuda"
    torch.manual_seed(0)
    model = configure_networks(SurroundModel(rig, cfg.model, cfg.objective.taus).to(device), cfg.train, device)
    backend, wrap = OBJECTIVES[variant]
    if wrap == "graph" and not cuda:
        raise ValueError("benchmark: the 'graphed' objective needs a CUDA device")
    if backend == "kornia":
        import train.experiments.kornia_objective  # noqa: F401  (registers the backend)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        objective = Objective(rig, cfg.objective, backend=backend)
    call_obj = call_step = objective
    if wrap == "compile":
        call_obj = call_step = torch.compile(objective)
    elif wrap == "graph":   # one capture per caller: the objective part gets float leaves, the step bf16 ones
        call_obj, call_step = GraphedObjective(objective), GraphedObjective(objective)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = batch or synthetic_batch(rig, B, cfg.data.height, cfg.data.width, cfg.objective.taus, device)
    amp = cfg.train.amp and cuda
    out = {"batch": B, "objective_variant": variant}

    def forward():
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=amp):
            return model(batch["images_aug"], batch["K"])

    def nets():
        disp, depth, motion = forward()
        (sum(d.float().mean() for d in disp.values()) + sum(d.mean() for d in depth.values()) + motion.sum()).backward()

    disp, depth, motion = forward()
    dd = {s: v.detach().float().requires_grad_() for s, v in disp.items()}
    dp = {s: v.detach().float().requires_grad_() for s, v in depth.items()}
    mo = motion.detach().float().requires_grad_()
    del disp, depth, motion

    def obj():
        loss, _, _ = call_obj(batch, dd, dp, mo)
        loss.backward()

    def step():
        disp, depth, motion = forward()
        loss, _, _ = call_step(batch, disp, depth, motion)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    if wrap:   # the first call compiles or captures: timed apart from the steady state
        t0 = time.perf_counter()
        obj()
        out[f"{wrap}_s"] = time.perf_counter() - t0
    for name, fn in (("networks", nets), ("objective", obj), ("step", step)):
        if cuda:
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats()
        out[f"{name}_s"] = _time(fn, steps, warmup, cuda)
        if cuda:
            out[f"{name}_peak_gib"] = torch.cuda.max_memory_allocated() / 2 ** 30
        model.zero_grad(set_to_none=True)
    if launches:
        for name, fn in (("objective", obj), ("step", step)):
            out.update({f"{name}_{k}": v for k, v in count_launches(fn, cuda).items()})
        model.zero_grad(set_to_none=True)
    out["dropped_terms"] = sorted(objective.dropped)
    out["samples_per_s"] = B / out["step_s"]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.benchmark", description=__doc__.split("\n\n")[0])
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--batches", default="1,2,4,8")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--amp", action="store_true")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", help="folder for benchmark.json / benchmark.md")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--objectives", default="articu", help="comma list of: " + ", ".join(OBJECTIVES))
    args = p.parse_args(argv)
    variants = [v for v in args.objectives.split(",") if v]
    unknown = [v for v in variants if v not in OBJECTIVES]
    if unknown:
        raise SystemExit(f"benchmark: unknown objectives {unknown}; known: {', '.join(OBJECTIVES)}")
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    cfg = Config()
    cfg.data.height, cfg.data.width, cfg.train.amp = args.height, args.width, args.amp
    apply_overrides(cfg, args.set)
    rig = load_rig(cfg.data.rig)
    device = torch.device(args.device)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {args.threads} threads"
    rows = []
    for variant in variants:
        if OBJECTIVES[variant][1] == "graph" and device.type != "cuda":
            print(f"benchmark: {variant} skipped: CUDA graphs need a CUDA device", flush=True)
            continue
        for B in [int(b) for b in args.batches.split(",")]:
            try:
                r = measure(cfg, rig, B, device, args.steps, args.warmup, variant=variant)
            except ImportError as e:   # an optional variant's package (kornia) is missing
                print(f"benchmark: {variant} skipped: {e}", flush=True)
                break
            except torch.OutOfMemoryError:
                print(f"benchmark: {variant} batch {B} does not fit on {name}", flush=True)
                rows.append({"batch": B, "objective_variant": variant, "oom": True})
                if device.type == "cuda":
                    torch.cuda.empty_cache()
                break
            rows.append(r)
            print(json.dumps(r), flush=True)
            if device.type == "cuda":
                torch.cuda.empty_cache()
    head = (f"### Training step at {args.height}x{args.width}, {rig.n_cams} cameras, full objective, "
            f"{'bf16 AMP' if args.amp else 'fp32'}, ResNet-{cfg.model.layers}; {name}\n\n"
            "Objective: articu = the fused ops; eager = articu_ops.reference (whole-image warps, per-group loops, "
            "as the peers write the losses); compiled = torch.compile of eager (compile time apart); kornia = eager with "
            "the photometric terms on kornia's warp_frame_depth and ssim_loss; graphed = articu replayed from CUDA "
            "graphs (capture time apart).\n")
    lines = [head, "| objective | batch | step s | samples/s | networks s | objective s | step peak GiB | "
             "networks peak GiB | objective peak GiB |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = r["objective_variant"]
        if r.get("oom"):
            lines.append(f"| {v} | {r['batch']} | out of memory | | | | | | |")
            continue
        g = lambda k: f"{r[k]:.2f}" if k in r else "-"  # noqa: E731
        lines.append(f"| {v} | {r['batch']} | {r['step_s']:.3f} | {r['samples_per_s']:.1f} | {r['networks_s']:.3f} | "
                     f"{r['objective_s']:.3f} | {g('step_peak_gib')} | {g('networks_peak_gib')} | {g('objective_peak_gib')} |")
    if device.type == "cuda":
        lines += ["", "Largest batch that fits (step peak memory; the first out-of-memory batch bounds the card's):"]
        for v in variants:
            ok = [r for r in rows if r["objective_variant"] == v and not r.get("oom")]
            fit24 = max((r["batch"] for r in ok if r.get("step_peak_gib", 1e9) <= 24), default=None)
            oom = [r["batch"] for r in rows if r["objective_variant"] == v and r.get("oom")]
            card = f"{max(r['batch'] for r in ok)}" if ok else "none"
            lines.append(f"- {v}: 24 GB: {fit24}; this card: {card}" + (f" (batch {oom[0]} out of memory)" if oom else
                                                                          " (no batch tried ran out of memory)"))
    counted = [r for r in rows if "step_launch_calls" in r or "step_aten_ops" in r]
    if counted:
        what = "launch calls (host) / kernels (device)" if device.type == "cuda" else "ATen operators"
        lines += ["", f"Per call, {what}:", "", "| objective | batch | objective fwd+bwd | whole step |", "|---|---|---|---|"]
        for r in counted:
            if device.type == "cuda":
                lines.append(f"| {r['objective_variant']} | {r['batch']} | {r['objective_launch_calls']} / "
                             f"{r['objective_kernels']} | {r['step_launch_calls']} / {r['step_kernels']} |")
            else:
                lines.append(f"| {r['objective_variant']} | {r['batch']} | {r['objective_aten_ops']} | "
                             f"{r['step_aten_ops']} |")
    tops = [r for r in rows if "objective_top" in r]
    if tops:
        r = max(tops, key=lambda r: r["batch"])   # the largest batch: where the per-sample time goes
        if device.type == "cuda":
            lines += ["", f"The objective's kernels by device time, {r['objective_variant']} at batch {r['batch']} "
                      f"(fwd+bwd: {r['objective_kernels']} kernels, {r['objective_kernel_ms']:.2f} ms of kernel time):",
                      "", "| kernel | calls | ms |", "|---|---|---|"]
            lines += [f"| `{n}` | {c} | {t:.3f} |" for n, c, t in r["objective_top"]]
        else:
            lines += ["", f"The objective's most dispatched ATen operators, {r['objective_variant']} at batch "
                      f"{r['batch']}:", "", "| operator | calls |", "|---|---|"]
            lines += [f"| `{n}` | {c} |" for n, c, _ in r["objective_top"]]
    calls = [r for r in rows if r.get("objective_by_call")]
    if calls:
        r = max(calls, key=lambda r: r["batch"])
        what = "device time of its kernels" if device.type == "cuda" else "CPU time of its operators"
        count = "host launch calls" if device.type == "cuda" else "ATen operators"
        launches = r.get("objective_launches_by_call", {})
        lines += ["", f"The objective's fwd+bwd by call, {r['objective_variant']} at batch {r['batch']} ({what}, and "
                  f"its {count}; fwd = the call's forward, bwd = the autograd node's backward):", "",
                  f"| part | ms | {count} |", "|---|---|---|"]
        lines += [f"| {n} | {t:.3f} | {launches.get(n, '-')} |" for n, t in r["objective_by_call"][:24]]
    if any("compile_s" in r for r in rows):
        lines.append("\nCompile time of the first compiled call (s): " + ", ".join(
            f"batch {r['batch']} {r['compile_s']:.0f}" for r in rows if "compile_s" in r))
    if any("graph_s" in r for r in rows):
        lines.append("\nCUDA-graph capture of the first graphed call (s): " + ", ".join(
            f"batch {r['batch']} {r['graph_s']:.1f}" for r in rows if "graph_s" in r))
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        env = {"device": name, "command": "python -m train.experiments.benchmark " + " ".join(
                   argv if argv is not None else sys.argv[1:]),
               "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "torch": torch.__version__, "git_commit": tree_commit(), "loadavg_start": load_start,
               "loadavg_end": os.getloadavg()}
        write_text_atomic(Path(args.out) / "benchmark.json", json.dumps({**env, "rows": rows}, indent=2))
        write_text_atomic(Path(args.out) / "benchmark.md", text)


if __name__ == "__main__":
    main()
