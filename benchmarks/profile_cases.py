"""Where the time of a benchmark case goes: GPU kernel time vs the wall time of one call.

    python -m benchmarks.profile_cases --ops smoothness,normal_terms [--impls articu,eager] [--pass forward+backward]

For each case of the named benchmark modules, runs the implementation under
``torch.profiler`` and prints, per call: wall time (host issue rate with the queue full),
summed kernel time, the number of kernel launches, the kernels that take the most time and
the host-side ops that take the most CPU time (self time: where the host time goes).
A call whose wall time is far above its kernel time is bound by host overhead (Python,
dispatcher, autograd, launches), not by the kernels. ``--device cpu`` profiles the host side
alone (no kernels).
"""
import argparse
import importlib
import time

import torch
from torch.profiler import ProfilerActivity, profile

from benchmarks.harness import _make_callable


def profile_call(fn, device: str = "cuda", iters: int = 20):
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(5):
        fn()
    sync()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    sync()
    wall_ms = (time.perf_counter() - t0) / iters * 1e3
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    with profile(activities=activities) as prof:
        for _ in range(iters):
            fn()
        sync()
    events = prof.key_averages()
    kernels = [e for e in events if e.device_type == torch.autograd.DeviceType.CUDA]
    total_us = sum(e.self_device_time_total for e in kernels) / iters
    launches = sum(e.count for e in kernels) / iters
    top = sorted(kernels, key=lambda e: -e.self_device_time_total)[:6]
    host = sorted((e for e in events if e.device_type == torch.autograd.DeviceType.CPU),
                  key=lambda e: -e.self_cpu_time_total)[:8]
    return (wall_ms, total_us / 1e3, launches, [(e.key[:70], e.self_device_time_total / iters) for e in top],
            [(e.key[:70], e.self_cpu_time_total / iters, e.count / iters) for e in host])


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.profile_cases")
    p.add_argument("--ops", default="smoothness,normal_terms")
    p.add_argument("--impls", default="articu,eager")
    p.add_argument("--pass", dest="pass_", default="forward+backward", choices=["forward", "forward+backward"])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--device", default="cuda", choices=["cuda", "cpu"])
    args = p.parse_args(argv)
    for op in args.ops.split(","):
        mod = importlib.import_module(f"benchmarks.{op}")
        for case in mod.cases(args.device, args.quick):
            for impl in args.impls.split(","):
                fn = _make_callable(case.impls[impl], case, args.pass_)
                wall, kern, launches, top, host = profile_call(fn, args.device)
                print(f"{case.op} {case.shape} {impl} {args.pass_}: wall {wall:.3f} ms, kernels {kern:.3f} ms, "
                      f"{launches:.0f} launches", flush=True)
                for name, us in top:
                    print(f"    {us:8.1f} us  {name}")
                print("    host self time per call:")
                for name, us, n in host:
                    print(f"    {us:8.1f} us  {n:4.1f}x  {name}")


if __name__ == "__main__":
    main()
