"""A/B timing of the objective forward+backward in one process: the objective before the table of
terms (commit 53cd371, extracted with git show; its allow_missing switch patched out), the table
with the physics options off (the same maths), and the table with the defaults.

    git show 53cd371:train/objective.py > /tmp/old_objective.py
    sed -i s/cfg.allow_missing/False/ /tmp/old_objective.py
    python benchmarks/objective_ab.py 64 112 [/tmp/old_objective.py]

``--defaults OLD_COMMIT`` instead times an older objective.py against today's, both with the
default configuration (the same terms; what a change of one call costs or saves), with the
ATen operators one call dispatches and each call's share (``objective.<call>`` ranges):

    git show d706e4f:train/objective.py > /tmp/old_objective.py
    python benchmarks/objective_ab.py 192 320 /tmp/old_objective.py --defaults d706e4f --threads 2
"""
import argparse
import dataclasses
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from train_fixtures import cached_dataset  # noqa: E402

from train.config import ObjectiveConfig  # noqa: E402
from train.objective import Objective  # noqa: E402
from train.train import collate  # noqa: E402


def load_old(path: str):
    spec = importlib.util.spec_from_file_location("old_objective", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["old_objective"] = mod
    spec.loader.exec_module(mod)
    return mod


def _profile(o, b, D, T, reps: int = 5):
    """ATen operators of one forward+backward and the median ms of each objective call's range
    over ``reps`` profiled calls."""
    from torch.profiler import ProfilerActivity, profile

    from train.experiments.benchmark import time_by_call
    parts = []
    for _ in range(reps):
        d, t = D.clone().requires_grad_(), T.clone().requires_grad_()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            total, _, _ = o(b, {0: 1 / d}, {0: d}, t)
            total.backward()
        events = prof.events()
        parts.append(dict(time_by_call(events, cuda=False)))
    calls = {c for p in parts for c in p}
    median = {c: statistics.median(p.get(c, 0.0) for p in parts) for c in calls}
    return sum(e.name.startswith("aten::") for e in events), median, total.item()


def main():
    p = argparse.ArgumentParser(prog="python benchmarks/objective_ab.py")
    p.add_argument("height", type=int)
    p.add_argument("width", type=int)
    p.add_argument("old", nargs="?", default="/tmp/old_objective.py")
    p.add_argument("--defaults", metavar="OLD_COMMIT", help="old vs today's objective, both with the defaults")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, default=12)
    args = p.parse_args()
    H, W = args.height, args.width
    old = load_old(args.old)
    torch.set_num_threads(args.threads)
    ds = cached_dataset(2, H, W, 0)
    b = collate([ds[0]])
    if args.defaults:
        objs = {f"before ({args.defaults})": old.Objective(ds.rig, ObjectiveConfig()),
                "today": Objective(ds.rig, ObjectiveConfig())}
    else:
        same = dataclasses.replace(ObjectiveConfig(), prior_affine="zero_shift", ch_min_support=0.0,
                                   sdc_occlusion=None, sdc_prior_far=None, sdc_min_support=0.0, sdc_keep=1.0)
        objs = {"before (53cd371)": old.Objective(ds.rig, same), "table + plans": Objective(ds.rig, same),
                "table + plans, physics fixes on": Objective(ds.rig, ObjectiveConfig())}
    D = b["depth_gt"].flatten(0, 1)
    D = torch.where(D > 0, D, torch.full_like(D, 80.0))
    T = b["gt_body_motion"].clone()
    times = {k: [] for k in objs}
    for rep in range(args.reps):
        for k, o in objs.items():
            d, t = D.clone().requires_grad_(), T.clone().requires_grad_()
            t0 = time.perf_counter()
            total, _, _ = o(b, {0: 1 / d}, {0: d}, t)
            total.backward()
            if rep >= 2:
                times[k].append(time.perf_counter() - t0)
    for k, v in times.items():
        print(f"| {k} | {H}x{W} | {statistics.median(v) * 1000:.1f} | {min(v) * 1000:.1f} |")
    if args.defaults:
        prof = {k: _profile(o, b, D, T) for k, o in objs.items()}
        calls = sorted({c for _, parts, _ in prof.values() for c in parts if c.startswith("fwd ")})
        print("\n| objective | loss | ATen ops per fwd+bwd | " + " | ".join(calls) + " |")
        print("|---" * (3 + len(calls)) + "|")
        for k, (ops, parts, loss) in prof.items():
            print(f"| {k} | {loss:.6f} | {ops} | " + " | ".join(f"{parts.get(c, 0.0):.1f}" for c in calls) + " |")


if __name__ == "__main__":
    main()
