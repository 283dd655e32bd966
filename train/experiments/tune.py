"""Schedule check for the main job: ``python -m train.experiments.tune --variants base,spatial_x10 [main's options]``.

Trains each variant of the main job's full-objective configuration (``train.main.main_config``
plus the variant's overrides) and evaluates it on the held-out sequence; prints and writes
a table of metric and median-scaled Abs Rel, the raw depth scale (median prediction over
median truth; 1 is metric) and the predicted translation per frame against the true one.
This is how the main job's short-schedule weights were chosen (see its docstring).
"""
from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import torch

from train.config import apply_overrides
from train.evaluate import evaluate
from train.main import ensure_dataset, main_config, parser, train_and_evaluate, untrained_model
from train.datasets import load_dataset
from train.distributed import setup_distributed

VARIANTS = {
    "base": [],
    "spatial_x10": ["objective.w_photo_wv_s=0.3", "objective.w_photo_cv_s=0.3"],
    "spatial_x3": ["objective.w_photo_wv_s=0.1", "objective.w_photo_cv_s=0.1"],
    "ch_x10": ["objective.w_ch=0.1"],
    "ch_x3": ["objective.w_ch=0.03"],
    "spatial_x10_ch_x10": ["objective.w_photo_wv_s=0.3", "objective.w_photo_cv_s=0.3", "objective.w_ch=0.1"],
    "spatial_x3_ch_x3": ["objective.w_photo_wv_s=0.1", "objective.w_photo_cv_s=0.1", "objective.w_ch=0.03"],
    "lr_1e-4": ["train.lr=1e-4"],
    "sdc_x10": ["objective.w_sdc=0.01"],
    "chp": ["objective.ch_normals=prior"],
    "chp_x3": ["objective.ch_normals=prior", "objective.w_ch=0.03"],
    "chp_x10": ["objective.ch_normals=prior", "objective.w_ch=0.1"],
    "chp_x3_spatial_x3": ["objective.ch_normals=prior", "objective.w_ch=0.03", "objective.w_photo_wv_s=0.1",
                          "objective.w_photo_cv_s=0.1"],
}


def main(argv=None):
    p = parser()
    p.prog = "python -m train.experiments.tune"
    p.add_argument("--variants", default="base,spatial_x10,ch_x10,spatial_x10_ch_x10",
                   help="comma-separated subset of: " + ", ".join(VARIANTS) + "; or name=key=value;key=value")
    p.set_defaults(out="runs/tune")
    args = p.parse_args(argv)
    base = main_config(args)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ensure_dataset(Path(base.data.root), base.data.height, base.data.width, args.sequences, args.frames, args.threads)
    d = setup_distributed("cpu" if args.cpu else base.train.device)
    train_set, val_set = load_dataset(base, base.data.split_train), load_dataset(base, base.data.split_val)
    rows = []
    r0 = evaluate(untrained_model(base, train_set.rig).to(d.device), val_set, base.eval, d.device)
    rows.append({"variant": "untrained", "metric": r0["metric"]["mean"], "median": r0["median"]["mean"]})
    for spec in args.variants.split(","):
        name, _, custom = spec.partition("=")
        overrides = custom.split(";") if custom else VARIANTS[name]
        cfg = copy.deepcopy(base)
        apply_overrides(cfg, overrides)
        cfg.train.out = str(out / name)
        cfg.eval.num_vis = 0
        t0 = time.time()
        hist, _, r = train_and_evaluate(cfg, train_set, val_set, d, log=False)
        tail = hist[-max(1, len(hist) // 10):]
        rows.append({"variant": name, "overrides": overrides, "metric": r["metric"]["mean"], "median": r["median"]["mean"],
                     "pose_t": sum(h.get("pose_t", 0.0) for h in tail) / len(tail),
                     "pose_t_gt": tail[-1].get("pose_t_gt", float("nan")), "steps": len(hist), "seconds": time.time() - t0})
        print(json.dumps(rows[-1]), flush=True)
    lines = [f"### Main-job schedule check: {base.data.height}x{base.data.width}, {base.train.max_steps} steps, "
             f"device {d.device}", "",
             "| variant | metric Abs Rel | median Abs Rel | depth scale | d<1.25 (metric) | pose t (m/frame) | s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        pose = f"{r['pose_t']:.2f} (true {r['pose_t_gt']:.2f})" if "pose_t" in r else "-"
        lines.append(f"| {r['variant']} | {r['metric']['abs_rel']:.3f} | {r['median']['abs_rel']:.3f} | "
                     f"{r['metric'].get('scale', float('nan')):.2f} | {r['metric']['a1']:.3f} | {pose} | "
                     f"{r.get('seconds', 0):.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    (out / "tune.md").write_text(text)
    (out / "tune.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
