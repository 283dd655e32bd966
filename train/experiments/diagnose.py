"""Why does the depth network not learn? Controlled experiments on the objective's landscape.

``free-depth``: no network. The depth of every camera of a few samples is a free per-pixel
variable (log-depth), started from a constant or from the ground truth times a factor,
and optimised with Adam on chosen objective terms, with the ground-truth body motions.
If the objective's minimum is the true depth and its basin is wide enough, the error falls
to a few percent; where it stalls tells which cause to rule in (gradient locality of
single-scale bilinear warps, resolution, auto-mask, textureless regions). ``--pyramid``
parameterises the depth at 1/8, 1/4, 1/2 and full resolution (upsampled sum, coarse to fine)
as a multi-scale decoder effectively does.

    python -m train.experiments.diagnose --data data/synthetic --height 64 --width 112 \\
        --terms photo_t --init const:10 --iters 300 [--pyramid] [--samples 0,5] [--out runs/diag]

Writes ``diagnose.json`` (the Abs Rel / median-scaled Abs Rel / loss curve) under ``--out``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Dict, List

import torch
import torch.nn.functional as F

from train.config import Config, apply_overrides
from train.datasets import load_dataset
from train.objective import Objective
from train.train import collate


def abs_rel(pred: torch.Tensor, gt: torch.Tensor, median: bool = False) -> float:
    """Per-image Abs Rel on 0.1 < gt < 100, averaged over images."""
    out = []
    for p, g in zip(pred, gt):
        m = (g > 0.1) & (g < 100)
        if not bool(m.any()):
            continue
        pv, gv = p[m], g[m]
        if median:
            pv = pv * (gv.median() / pv.median())
        out.append(float(((pv - gv).abs() / gv).mean()))
    return sum(out) / max(len(out), 1)


class FreeDepth(torch.nn.Module):
    """Per-pixel log-depth, optionally as a coarse-to-fine pyramid (sum of upsampled levels)."""

    def __init__(self, init: torch.Tensor, pyramid: bool):
        super().__init__()
        H, W = init.shape[-2:]
        self.size = (H, W)
        if pyramid:
            sizes = [(max(1, H // f), max(1, W // f)) for f in (8, 4, 2)]
            base = F.interpolate(init.log(), size=sizes[0], mode="area")
            self.levels = torch.nn.ParameterList([torch.nn.Parameter(base)] +
                                                 [torch.nn.Parameter(torch.zeros(init.shape[0], 1, *s)) for s in sizes[1:]] +
                                                 [torch.nn.Parameter(torch.zeros_like(init))])
        else:
            self.levels = torch.nn.ParameterList([torch.nn.Parameter(init.log().clone())])

    def forward(self) -> torch.Tensor:
        x = 0
        for p in self.levels:
            x = x + (p if p.shape[-2:] == self.size else
                     F.interpolate(p, size=self.size, mode="bilinear", align_corners=False))
        return x.exp()


def run_free_depth(cfg: Config, rig, batch: Dict[str, torch.Tensor], terms: List[str], init: str, iters: int, lr: float,
                   pyramid: bool, log_every: int) -> Dict:
    weights = {f"w_{k}": 0.0 for k in cfg.objective.term_weights()}
    for t in terms:
        name, _, w = t.partition("=")
        weights[f"w_{name}"] = float(w) if w else 1.0
    ocfg = dataclasses.replace(cfg.objective, **weights)
    objective = Objective(rig, ocfg)
    gt = batch["depth_gt"].flatten(0, 1)
    kind, _, val = init.partition(":")
    if kind == "const":
        start = torch.full_like(gt, float(val))
    elif kind == "gt":
        start = torch.where(gt > 0, gt, torch.full_like(gt, 80.0)) * float(val)
    else:
        raise ValueError(f"--init must be const:<metres> or gt:<factor>, got {init!r}")
    depth_var = FreeDepth(start, pyramid)
    opt = torch.optim.Adam(depth_var.parameters(), lr=lr)
    motion = batch["gt_body_motion"]
    curve = []
    for it in range(iters + 1):
        D = depth_var()
        loss, parts, _ = objective(batch, {0: 1.0 / D}, {0: D}, motion)
        if it % log_every == 0 or it == iters:
            with torch.no_grad():
                rec = {"iter": it, "loss": float(loss), "abs_rel": abs_rel(D, gt), "abs_rel_median": abs_rel(D, gt, True),
                       **{k: float(v) for k, v in parts.items()}}
            curve.append(rec)
            print(json.dumps(rec), flush=True)
        if it == iters:
            break
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return {"terms": terms, "init": init, "pyramid": pyramid, "lr": lr, "iters": iters, "curve": curve}


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.diagnose", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=112)
    p.add_argument("--samples", default="0")
    p.add_argument("--terms", default="photo_t", help="comma list of term[=weight]")
    p.add_argument("--init", default="const:10")
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--pyramid", action="store_true")
    p.add_argument("--log-every", type=int, default=25)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out")
    p.add_argument("--set", action="append", default=[])
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    cfg = Config()
    cfg.data.root, cfg.data.height, cfg.data.width = a.data, a.height, a.width
    cfg.data.augment = False
    apply_overrides(cfg, a.set)
    ds = load_dataset(cfg, cfg.data.split_train, training=False)
    batch = collate([ds[int(i)] for i in a.samples.split(",")])
    t0 = time.time()
    res = run_free_depth(cfg, ds.rig, batch, a.terms.split(","), a.init, a.iters, a.lr, a.pyramid, a.log_every)
    res.update(seconds=time.time() - t0, height=a.height, width=a.width, samples=a.samples, overrides=a.set)
    if a.out:
        from train.data.format import write_json_atomic
        Path(a.out).mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(a.out) / "diagnose.json", res)


if __name__ == "__main__":
    main()
