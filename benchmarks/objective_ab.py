"""A/B timing of the objective forward+backward in one process: the objective before the table of
terms (53cd371, extracted with git show to /tmp/old_objective.py, allow_missing patched out), the
table with the physics options off, and the table with the defaults.

    git show 53cd371:train/objective.py > /tmp/old_objective.py && sed -i s/cfg.allow_missing/False/ /tmp/old_objective.py
    python benchmarks/objective_ab.py 64 112
"""
import sys, time, statistics, dataclasses, importlib.util, torch, warnings
sys.path.insert(0, "/work/main/tests")
from train_fixtures import cached_dataset
from train.train import collate
from train.config import ObjectiveConfig
from train.objective import Objective
spec = importlib.util.spec_from_file_location("old_objective", "/tmp/old_objective.py")
old = importlib.util.module_from_spec(spec); sys.modules["old_objective"] = old; spec.loader.exec_module(old)
torch.set_num_threads(1)
H, W = int(sys.argv[1]), int(sys.argv[2])
ds = cached_dataset(2, H, W, 0)
b = collate([ds[0]])
# the physics options off: the structure alone is compared
cfg = dataclasses.replace(ObjectiveConfig(), prior_affine="zero_shift", ch_min_support=0.0, sdc_occlusion=None,
                          sdc_prior_far=None, sdc_min_support=0.0, sdc_keep=1.0)
objs = {"before (53cd371)": old.Objective(ds.rig, cfg), "table + plans": Objective(ds.rig, cfg),
        "table + plans, physics fixes on": Objective(ds.rig, ObjectiveConfig())}
D = b["depth_gt"].flatten(0, 1); D = torch.where(D > 0, D, torch.full_like(D, 80.0))
T = b["gt_body_motion"].clone()
times = {k: [] for k in objs}
for rep in range(12):
    for k, o in objs.items():
        Dv = D.clone().requires_grad_(); Tv = T.clone().requires_grad_()
        t0 = time.perf_counter(); tot, _, _ = o(b, {0: 1 / Dv}, {0: Dv}, Tv); tot.backward(); dt = time.perf_counter() - t0
        if rep >= 2: times[k].append(dt)
for k, v in times.items():
    print(f"| {k} | {H}x{W} | {statistics.median(v)*1000:.1f} | {min(v)*1000:.1f} |")
