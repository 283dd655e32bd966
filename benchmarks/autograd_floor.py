"""The time floor of one forward+backward call on this device, timed as benchmarks.run
times a case (harness.time_fn: events around the call, one sync at the end).

A loss of one cheap elementwise op and a sum, backward through ``torch.autograd.grad``: its
kernels take microseconds, so what is measured is the host work of the call (dispatch, the
autograd engine's hand-off to its device thread and back). Pointwise ops whose kernels take
less than this floor cannot be timed faster than it, whatever their kernels do.

python -m benchmarks.autograd_floor --device cuda [--shape 10,3,384,640]
"""
import argparse

import torch

from benchmarks import harness


def floor_cases(shape, device):
    x = torch.rand(*shape, device=device, requires_grad=True)
    return {
        "x.sum() forward": lambda: x.detach().sum(),
        "x.sum() forward+backward": lambda: torch.autograd.grad(x.sum(), [x]),
        "(2 * x).sum() forward+backward": lambda: torch.autograd.grad((2 * x).sum(), [x]),
    }


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", choices=("cpu", "cuda"), required=True)
    p.add_argument("--shape", default="10,3,384,640")
    a = p.parse_args(argv)
    harness.set_threads()
    shape = tuple(int(s) for s in a.shape.split(","))
    budget = harness.Budget(warmup=10, min_repeats=50, max_repeats=400, seconds=1.0)
    print(f"# autograd floor, {harness.device_name(a.device)}, x of shape {shape}\n")
    print("| call | median ms | min ms | p90 ms |\n|---|---|---|---|")
    for name, fn in floor_cases(shape, a.device).items():
        t = harness.time_fn(fn, a.device, budget)
        print(f"| {name} | {t['median_ms']:.3f} | {t['min_ms']:.3f} | {t['p90_ms']:.3f} |")


if __name__ == "__main__":
    main()
