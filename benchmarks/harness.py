"""Timing utilities shared by the per-op benchmark files.

A benchmark file defines ``cases(device, quick)`` yielding :class:`Case` objects; each
case carries its inputs, the three implementations and a loss for the backward pass.
:func:`run_case` times every (impl, pass) and returns flat result rows.
"""
import datetime
import json
import os
import platform
import re
import statistics
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

import torch

from train.data.format import write_text_atomic
from train.experiments import tree_commit

IMPLS = ("articu", "eager", "compiled")
PASSES = ("forward", "forward+backward")


# ---------------------------------------------------------------- environment

def set_threads(n: Optional[int] = None) -> int:
    # Explicit so CPU numbers don't depend on torch's own guess (it may pick physical cores only).
    torch.set_num_threads(n or os.cpu_count() or 1)
    return torch.get_num_threads()


def device_name(device: str) -> str:
    if device == "cuda":
        return torch.cuda.get_device_name()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def device_slug(device: str) -> str:
    name = device_name(device)
    if device != "cuda":
        # "Intel(R) Xeon(R) CPU @ 2.20GHz" -> "cpu-intel-xeon"
        name = re.sub(r"\((R|TM|r|tm)\)|\bCPU\b|@.*$", " ", name)
        name = "cpu " + name
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
OPS_RESULTS = os.path.join(RESULTS, "ops")   # op benchmarks; benchmarks/results/README.md indexes every file


def result_stem(out_dir: str, what: str, device: str, *variants: str, threads: Optional[int] = None) -> str:
    """``out_dir/<what>-<device>[-<N>threads][-<variant>...]``, the naming scheme of benchmarks/results.

    ``what``: the op(s) measured, in benchmarks.run's order and joined by ``-`` (``all``: every op),
    or the study's name; ``device``: :func:`device_slug`. CPU results carry their thread count
    (``threads``, default torch's), since their timings depend on it. Names keep to letters,
    digits, ``_``, ``-`` and ``.``.
    """
    parts = [what, device_slug(device)]
    if device != "cuda":
        parts.append(f"{threads or torch.get_num_threads()}threads")
    parts += [v for v in variants if v]
    name = "-".join(parts)
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ValueError(f"result name {name!r}: only letters, digits, '_', '-' and '.' are allowed")
    return os.path.join(out_dir, name)


def _so_mtime() -> Optional[str]:
    import glob

    import articu_ops

    hits = glob.glob(os.path.join(os.path.dirname(articu_ops.__file__), "_C*.so"))
    if not hits:
        return None
    t = datetime.datetime.fromtimestamp(os.path.getmtime(hits[0]), datetime.timezone.utc)
    return t.isoformat(timespec="seconds")


def env_header(device: str) -> dict:
    import articu_ops

    return {
        "device": device,
        "device_name": device_name(device),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "articu_build": articu_ops.build_info(),
        # The tree may be rebuilt in place between runs; the binary's mtime tells which build was timed.
        "articu_so_mtime": _so_mtime(),
        "python": platform.python_version(),
        "threads": torch.get_num_threads(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": tree_commit(),
        # Other work on a shared host skews CPU timings; the load average makes that visible.
        "loadavg_start": os.getloadavg(),
        "peak_memory_note": (
            "peak_mib = max_memory_allocated during one call after warmup, minus memory_allocated "
            "just before it: outputs, saved activations and grads of that call; inputs excluded"
        ) if device == "cuda" else None,
    }


# ---------------------------------------------------------------- timing

@dataclass
class Budget:
    warmup: int
    min_repeats: int
    max_repeats: int
    seconds: float  # measurement budget per (impl, pass); repeats adapt to it


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def time_fn(fn: Callable[[], object], device: str, budget: Budget) -> dict:
    """Per-call times in ms after warmup: median, min, p90 and the repeat count."""
    t0 = time.perf_counter()
    for _ in range(budget.warmup):
        fn()
    _sync(device)
    est = (time.perf_counter() - t0) / max(budget.warmup, 1)
    n = int(min(budget.max_repeats, max(budget.min_repeats, budget.seconds / max(est, 1e-6))))
    times = []
    if device == "cuda":
        # Events measure GPU time of the call; one sync at the end keeps the launch queue full.
        ev = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(n)]
        for s, e in ev:
            s.record()
            fn()
            e.record()
        torch.cuda.synchronize()
        times = [s.elapsed_time(e) for s, e in ev]
    else:
        for _ in range(n):
            t = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return {
        "median_ms": statistics.median(times),
        "min_ms": times[0],
        "p90_ms": times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))],
        "repeats": n,
    }


def peak_mib(fn: Callable[[], object], device: str) -> Optional[float]:
    """Extra CUDA memory one call needs above what is already allocated (inputs etc.)."""
    if device != "cuda":
        return None
    torch.cuda.synchronize()
    base = torch.cuda.memory_allocated()
    torch.cuda.reset_peak_memory_stats()
    fn()
    torch.cuda.synchronize()
    return (torch.cuda.max_memory_allocated() - base) / 2**20


# ---------------------------------------------------------------- cases

@dataclass
class Case:
    op: str
    shape: str                       # e.g. "B6x384x640"
    inputs: Sequence[torch.Tensor]   # positional args, no grad
    grad_args: Sequence[int]         # indices of inputs that get requires_grad for backward
    impls: Dict[str, Callable]       # "articu", "eager" (reference); "compiled" is built here
    loss: Callable                   # outputs -> scalar
    check: Callable                  # (articu_out, ref_out) -> max abs diff of float outputs
    extra: dict = field(default_factory=dict)


def _make_callable(fn, case: Case, pass_: str):
    if pass_ == "forward":
        args = list(case.inputs)
        return lambda: fn(*args)
    args = [t.detach().clone().requires_grad_(i in case.grad_args) for i, t in enumerate(case.inputs)]
    wrt = [args[i] for i in case.grad_args]

    def step():
        # autograd.grad instead of .backward(): no accumulation into .grad between repeats.
        return torch.autograd.grad(case.loss(fn(*args)), wrt)

    return step


def _err(e: Exception) -> str:
    first = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {first}"[:300]


def run_case(case: Case, device: str, budget: Budget, compile_: bool = True) -> List[dict]:
    impls = dict(case.impls)
    if compile_:
        torch._dynamo.reset()  # fresh caches per case: static shapes, no recompile-limit carry-over
        impls["compiled"] = torch.compile(case.impls["eager"])

    try:
        with torch.no_grad():
            diff = case.check(case.impls["articu"](*case.inputs), case.impls["eager"](*case.inputs))
    except Exception as e:  # noqa: BLE001
        diff = _err(e)

    rows = []
    for pass_ in PASSES:
        for impl in IMPLS:
            row = {"op": case.op, "shape": case.shape, "pass": pass_, "impl": impl, **case.extra}
            if impl not in impls:
                rows.append({**row, "skipped": "--quick / --no-compile"})
                continue
            if pass_ != "forward" and not case.grad_args:
                rows.append({**row, "skipped": "no differentiable input"})
                continue
            fn = _make_callable(impls[impl], case, pass_)
            # Any failure (a compile error above all, but also OOM or an op bug) becomes an error
            # row, so one batched GPU run still reports everything else.
            try:
                if impl == "compiled":
                    # First call compiles this pass's graph: not timed, its duration is recorded.
                    t = time.perf_counter()
                    fn()
                    _sync(device)
                    row["compile_s"] = time.perf_counter() - t
                row.update(time_fn(fn, device, budget))
                row["peak_mib"] = peak_mib(fn, device)
            except Exception as e:  # noqa: BLE001
                traceback.print_exc()
                row = {**row, "error": _err(e)}
            if impl == "articu" and pass_ == "forward":
                row["max_abs_diff_vs_eager"] = diff
            rows.append(row)
            del fn
            if device == "cuda":
                torch.cuda.empty_cache()
        _add_speedups(rows, pass_)
    return rows


def _add_speedups(rows: List[dict], pass_: str) -> None:
    by_impl = {r["impl"]: r for r in rows if r["pass"] == pass_ and "median_ms" in r}
    a = by_impl.get("articu")
    if not a:
        return
    for other in ("eager", "compiled"):
        if other in by_impl:
            # articu's speedup over `other`, stored on both rows for easy filtering.
            s = by_impl[other]["median_ms"] / a["median_ms"]
            a[f"speedup_vs_{other}"] = s
            by_impl[other]["articu_speedup"] = s


# ---------------------------------------------------------------- shared inputs

def smooth_depth(B: int, H: int, W: int, device: str, seed: int = 0) -> torch.Tensor:
    """Positive, smooth depth (road-like ramp + low-frequency bumps) with mild noise, metres."""
    g = torch.Generator().manual_seed(seed)
    v = torch.linspace(0, 1, H)[:, None]
    u = torch.linspace(0, 1, W)[None, :]
    phase = torch.rand(B, 1, 1, 1, generator=g) * 6.28
    base = 4.0 + 20.0 * (1 - v) ** 2                      # far at the top, near at the bottom
    bumps = 1.5 * torch.sin(6.28 * 1.5 * u + phase) * torch.cos(6.28 * v + 0.5 * phase)
    noise = 0.02 * torch.randn(B, 1, H, W, generator=g)
    return (base + bumps + noise).clamp_min(0.5).to(device)


def intrinsics(B: int, H: int, W: int, device: str) -> torch.Tensor:
    K = torch.tensor([[0.8 * W, 0.0, (W - 1) / 2], [0.0, 0.8 * W, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return K.expand(B, 3, 3).contiguous().to(device)


def small_motion(B: int, device: str, seed: int = 1) -> torch.Tensor:
    """src_T_tgt: ~1-2 degree rotation and ~0.3 m mostly-forward translation (one frame of driving)."""
    g = torch.Generator().manual_seed(seed)
    w = (torch.rand(B, 3, generator=g) - 0.5) * 0.05       # axis-angle, rad
    theta = w.norm(dim=1, keepdim=True)[:, :, None]
    k = w / w.norm(dim=1, keepdim=True)
    Kx = torch.zeros(B, 3, 3)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    R = torch.eye(3) + torch.sin(theta) * Kx + (1 - torch.cos(theta)) * Kx @ Kx   # Rodrigues
    T = torch.eye(4).repeat(B, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = torch.tensor([0.05, 0.02, 0.3]) + 0.02 * torch.randn(B, 3, generator=g)
    return T.to(device)


def write_results(stem: str, payload: dict, markdown: str, wall_s: float) -> None:
    """Writes stem.json and stem.md and prints the table: the one place results are saved."""
    os.makedirs(os.path.dirname(stem) or ".", exist_ok=True)
    write_text_atomic(stem + ".json", json.dumps(payload, indent=1))
    write_text_atomic(stem + ".md", markdown)
    print(markdown)
    print(f"wrote {stem}.json, {stem}.md ({wall_s:.1f}s)")


def geometry_shapes(device: str, quick: bool):
    """(B, H, W) of the per-image geometry ops: DDAD (6) and articulated (10) rigs at 384x640 on CUDA."""
    if quick:
        return [(2, 96, 160)]
    if device == "cuda":
        return [(6, 384, 640), (10, 384, 640)]
    return [(2, 192, 320), (6, 384, 640)]
