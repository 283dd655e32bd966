"""The main job: ``python -m train.main`` (``bash scripts/main.sh`` sets up first).

1. Generates the default synthetic dataset into ``data.root`` if it is missing
   (``python -m train.data.generate``; a few short sequences at the training resolution).
2. Trains the full ArticuSurDepth objective on a short CPU schedule.
3. Trains the within-vehicle-only baseline (no cross-vehicle contexts, no VPC) the same way.
4. Evaluates the untrained network, the baseline and the full model on the held-out
   sequence (metric and median-scaled, dense ground truth, per camera then averaged), prints
   the table, writes ``results.md`` / ``results.json`` and PNG visualisations per model.

Defaults fit a 2-core CPU in about 15 minutes (see ``--steps``, ``--height/--width``);
``--max-minutes`` caps each training run's wall-clock time as a safety net (the step
count reached is printed). Everything else is the config (``--set section.key=value``).
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import torch

from train.config import Config, apply_overrides, within_vehicle_only
from train.evaluate import comparison_table, evaluate, markdown
from train.checkpoint import load_model
from train.datasets import load_dataset
from train.distributed import setup_distributed
from train.train import train

DEFAULT_DATA = dict(sequences=3, frames=36, val_sequences=1)


def ensure_dataset(root: Path, height: int, width: int, sequences: int, frames: int, threads: int) -> None:
    if (root / "dataset.json").exists():
        print(f"main: dataset found at {root}", flush=True)
        return
    print(f"main: generating the synthetic dataset into {root} ({sequences} sequences x {frames} frames, {height}x{width})",
          flush=True)
    cmd = [sys.executable, "-m", "train.data.generate", "--out", str(root), "--sequences", str(sequences),
           "--frames", str(frames), "--height", str(height), "--width", str(width), "--threads", str(threads)]
    t0 = time.time()
    subprocess.run(cmd, check=True)
    print(f"main: dataset generated in {time.time() - t0:.0f} s", flush=True)


def untrained_model(cfg: Config, rig):
    from train.nets import SurroundModel
    torch.manual_seed(cfg.train.seed)          # the same initialisation the training runs start from
    return SurroundModel(rig, cfg.model, cfg.objective.taus)


def main_config(args) -> Config:
    """The main job's configuration: the short CPU schedule on top of the defaults."""
    cfg = Config()
    cfg.data.height, cfg.data.width = args.height, args.width
    cfg.data.root = args.data
    cfg.train.max_steps = args.steps
    cfg.train.lr_step_unit, cfg.train.lr_step = "step", max(1, int(args.steps * 0.8))
    cfg.train.log_every = max(1, args.steps // 15)
    cfg.train.ckpt_every = args.steps
    cfg.train.image_every = max(1, args.steps // 3)
    cfg.train.threads = args.threads
    cfg.train.max_minutes = args.max_minutes
    cfg.model.pose_scale = 0.5                 # CPU schedule: pose encoder at half resolution
    cfg.train.lr = 3e-4                        # short schedule: 3x the paper's 1e-4 (decayed x0.1 at 80%)
    # CH and the prior's disparity at their defaults (w_ch 0.1 with the net's own normals, w_prior_disp 1):
    # the prior holds the shape, CH the scale, from the first steps (benchmarks/results/training/learning-cpu-*.md).
    cfg.eval.num_vis = 3
    apply_overrides(cfg, args.set)
    return cfg


def train_and_evaluate(cfg: Config, train_set, val_set, d, eval_dir=None, label: str = "", log: bool = True):
    """Trains ``cfg`` into ``cfg.train.out``, evaluates its last checkpoint on ``val_set``;
    returns (per-step history, training seconds, evaluation results)."""
    t0 = time.time()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hist = train(cfg, train_set, d=d, log=log)
    seconds = time.time() - t0
    model, _ = load_model(str(Path(cfg.train.out) / "checkpoints" / "last.pt"), train_set.rig, d.device)
    return hist, seconds, evaluate(model, val_set, cfg.eval, d.device, eval_dir, label)


def run(args) -> dict:
    t_start = time.time()
    cfg = main_config(args)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ensure_dataset(Path(cfg.data.root), cfg.data.height, cfg.data.width, args.sequences, args.frames, args.threads)
    d = setup_distributed("cpu" if args.cpu else cfg.train.device)
    train_set = load_dataset(cfg, cfg.data.split_train)
    val_set = load_dataset(cfg, cfg.data.split_val)
    print(f"main: {len(train_set)} training samples, {len(val_set)} evaluation samples, "
          f"{train_set.rig.n_cams} cameras at {cfg.data.height}x{cfg.data.width}; "
          f"{cfg.train.max_steps} steps per run, {args.threads} threads", flush=True)

    runs = {"full objective": cfg}
    base = copy.deepcopy(cfg)
    base.objective = within_vehicle_only(base.objective)
    runs["within-vehicle only"] = base
    results, timing = {}, {}
    model0 = untrained_model(cfg, train_set.rig).to(d.device)
    results["untrained"] = evaluate(model0, val_set, cfg.eval, d.device, str(out / "untrained" / "eval"), "untrained")
    for name, c in runs.items():
        slug = name.replace(" ", "_").replace("-", "_")
        c.train.out = str(out / slug)
        hist, seconds, results[name] = train_and_evaluate(c, train_set, val_set, d, str(Path(c.train.out) / "eval"), name)
        timing[name] = {"seconds": seconds, "steps": len(hist), "s_per_step": seconds / max(1, len(hist))}
        print(f"main: {name}: {timing[name]['steps']} steps in {timing[name]['seconds']:.0f} s", flush=True)

    runs_text = ", ".join(f"{k} {v['steps']} steps ({v['s_per_step']:.1f} s/step)" for k, v in timing.items())
    table = ["## Main job results", "",
             f"Synthetic articulated 10-camera benchmark, {cfg.data.height}x{cfg.data.width}, "
             f"{len(train_set)} training / {len(val_set)} evaluation samples, dense ground truth "
             f"{cfg.eval.min_depth}-{cfg.eval.max_depth} m, per camera then averaged. "
             f"Each run: {runs_text}, "
             f"{args.threads} CPU threads. Total {time.time() - t_start:.0f} s.", "",
             "### Metric (no scaling; the paper's protocol)", "", comparison_table(results, "metric"),
             "### Per-image median scaling", "", comparison_table(results, "median")]
    text = "\n".join(table)
    print("\n" + text, flush=True)
    (out / "results.md").write_text(text + "\n" + "\n".join(markdown(r, k) for k, r in results.items()))
    (out / "results.json").write_text(json.dumps({"results": results, "timing": timing,
                                                  "config": cfg.to_dict()}, indent=2))
    for mode in ("metric", "median"):
        a_un, a_full = (results[k][mode]["mean"]["abs_rel"] for k in ("untrained", "full objective"))
        print(f"main: {mode} Abs Rel: trained {a_full:.3f} vs untrained {a_un:.3f}: "
              f"{'better' if a_full < a_un else 'NOT better'}", flush=True)
    print(f"main: visualisations under {out}/*/eval/vis", flush=True)
    return {"results": results, "timing": timing}


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train.main", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/main")
    p.add_argument("--data", default="data/synthetic_main", help="dataset folder (generated if missing)")
    p.add_argument("--height", type=int, default=64)
    p.add_argument("--width", type=int, default=112)
    p.add_argument("--sequences", type=int, default=DEFAULT_DATA["sequences"])
    p.add_argument("--frames", type=int, default=DEFAULT_DATA["frames"])
    p.add_argument("--steps", type=int, default=150, help="optimiser steps per training run")
    p.add_argument("--max-minutes", type=float, default=5.5, help="wall-clock cap of each training run")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--cpu", action="store_true", help="train on the CPU even if a GPU is visible")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    return p


def main(argv=None):
    run(parser().parse_args(argv))


if __name__ == "__main__":
    main()
