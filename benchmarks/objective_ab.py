"""A/B timing of the objective forward+backward in one process: the objective before the table of
terms (commit 53cd371, extracted with git show; its allow_missing switch patched out), the table
with the physics options off (the same maths), and the table with the defaults.

    git show 53cd371:train/objective.py > /tmp/old_objective.py
    sed -i s/cfg.allow_missing/False/ /tmp/old_objective.py
    python benchmarks/objective_ab.py 64 112 [/tmp/old_objective.py]
"""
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


def main():
    H, W = int(sys.argv[1]), int(sys.argv[2])
    old = load_old(sys.argv[3] if len(sys.argv) > 3 else "/tmp/old_objective.py")
    torch.set_num_threads(1)
    ds = cached_dataset(2, H, W, 0)
    b = collate([ds[0]])
    same = dataclasses.replace(ObjectiveConfig(), prior_affine="zero_shift", ch_min_support=0.0, sdc_occlusion=None,
                               sdc_prior_far=None, sdc_min_support=0.0, sdc_keep=1.0)
    objs = {"before (53cd371)": old.Objective(ds.rig, same), "table + plans": Objective(ds.rig, same),
            "table + plans, physics fixes on": Objective(ds.rig, ObjectiveConfig())}
    D = b["depth_gt"].flatten(0, 1)
    D = torch.where(D > 0, D, torch.full_like(D, 80.0))
    T = b["gt_body_motion"].clone()
    times = {k: [] for k in objs}
    for rep in range(12):
        for k, o in objs.items():
            d, t = D.clone().requires_grad_(), T.clone().requires_grad_()
            t0 = time.perf_counter()
            total, _, _ = o(b, {0: 1 / d}, {0: d}, t)
            total.backward()
            if rep >= 2:
                times[k].append(time.perf_counter() - t0)
    for k, v in times.items():
        print(f"| {k} | {H}x{W} | {statistics.median(v) * 1000:.1f} | {min(v) * 1000:.1f} |")


if __name__ == "__main__":
    main()
