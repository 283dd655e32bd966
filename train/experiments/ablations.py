"""The paper's ablations and comparison rows replayed on the synthetic benchmark.

    python -m train.experiments.ablations --out runs/ablations [--steps 400 --height 128 --width 224] [--rows a,b]

Every row trains from the same seed with the same schedule, is evaluated on the held-out
sequence (metric, the paper's protocol; median too) and is appended to
``<out>/ablations.md`` / ``ablations.json`` as soon as it finishes (a rerun skips rows
already done). Rows (paper tables in brackets):

* cross-vehicle contexts [Table III]: none / type 0 / type 1 / type 2 / all (``S_i`` = type-i
  CV contexts in the spatial and spatial-temporal photometric terms and everything built on
  them);
* surface normals [Table IV]: w/o PNC; with GeoSurDepth's depth-interpolation ~L_NC instead
  of L_SNC (direct interpolation);
* camera height [Table V]: w/o CH; CH with the ground mask from the estimated normals;
* the prior's disparity (ours, not in the paper): w/o it, i.e. the paper's objective;
* pose [Table VI]: J_f-J_r (joint per body) with / without VPC; C6-C4 (one camera per body)
  with / without VPC;
* comparison rows [Table II, as the paper adapted the peers to the articulated rig]:
  CVCDepth-like (photometric T / S / ST within vehicle, MVRC, SDC, smoothness; one front
  camera per body for pose, C5 and C0), GeoSurDepth-like (the same plus NC, DSC, ~L_NC,
  joint pose per body).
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
from typing import Dict, List

import torch

from train.config import Config, apply_overrides, within_vehicle_only
from train.evaluate import HEADERS, METRICS, evaluate
from train.checkpoint import load_model
from train.datasets import load_dataset
from train.distributed import setup_distributed
from train.train import train

ALL_PNC = ("w_pnc_t", "w_pnc_s", "w_pnc_st", "w_pnc_mvrc")


def _obj(cfg: Config, **kw) -> Config:
    c = copy.deepcopy(cfg)
    for k, v in kw.items():
        setattr(c.objective, k, v)
    return c


def _cv(types):
    return dict(cv_spatial=tuple(types), cv_spatial_temporal=tuple(types))


def _peer(cfg: Config, geosur: bool) -> Config:
    c = copy.deepcopy(cfg)
    c.objective = within_vehicle_only(c.objective)
    for k in ALL_PNC + ("w_ch", "w_snc", "w_nc", "w_dsc", "w_prior_disp"):
        setattr(c.objective, k, 0.0)
    if geosur:
        c.objective.w_nc, c.objective.w_dsc = cfg.objective.w_nc, cfg.objective.w_dsc
        c.objective.w_snc, c.objective.snc_mode = cfg.objective.w_snc, "depth"
    else:
        c.model.pose, c.model.pose_cameras = "single", ("C5", "C0")
    return c


def _single(cfg: Config, **kw) -> Config:
    c = _obj(cfg, **kw)
    c.model.pose, c.model.pose_cameras = "single", ("C6", "C4")
    return c


ROWS: Dict[str, tuple] = {
    # name: (table, description, config transform)
    "full": ("all", "Ours (full objective)", lambda c: copy.deepcopy(c)),
    "cv_none": ("cv", "S0 - S1 - S2 off (no CV contexts)", lambda c: _obj(c, **_cv(()))),
    "cv_0": ("cv", "S0 only", lambda c: _obj(c, **_cv((0,)))),
    "cv_1": ("cv", "S1 only", lambda c: _obj(c, **_cv((1,)))),
    "cv_2": ("cv", "S2 only", lambda c: _obj(c, **_cv((2,)))),
    "no_pnc": ("normals", "w/o L_PNC", lambda c: _obj(c, **{k: 0.0 for k in ALL_PNC})),
    "nc_depth_interp": ("normals", "with ~L_NC (depth interpolation) instead of L_SNC", lambda c: _obj(c, snc_mode="depth")),
    "no_ch": ("height", "w/o L_CH", lambda c: _obj(c, w_ch=0.0)),
    "no_prior_disp": ("prior", "w/o the prior's disparity (the paper's objective)", lambda c: _obj(c, w_prior_disp=0.0)),
    "ch_estimated_mask": ("height", "L_CH with the ground mask from estimated normals", lambda c: _obj(c, ch_mask="estimated")),
    "no_vpc": ("pose", "J_f-J_r w/o L_VPC", lambda c: _obj(c, w_vpc=0.0)),
    "c6c4": ("pose", "C6-C4 with L_VPC", lambda c: _single(c)),
    "c6c4_no_vpc": ("pose", "C6-C4 w/o L_VPC", lambda c: _single(c, w_vpc=0.0)),
    "cvcdepth": ("peers", "CVCDepth-like (T/S/ST WV, MVRC, SDC, smoothness; front-camera pose)", lambda c: _peer(c, False)),
    "geosurdepth": ("peers", "GeoSurDepth-like (+ NC, DSC, ~L_NC, joint pose)", lambda c: _peer(c, True)),
}


def table(done: Dict[str, Dict], header: str) -> str:
    lines = [header, "", "| row | table | " + " | ".join(HEADERS) + " | steps | s/step |",
             "|---" * (len(HEADERS) + 4) + "|"]
    for name, r in done.items():
        m = r["metrics"]["metric"]["mean"]
        lines.append(f"| {ROWS[name][1]} | {ROWS[name][0]} | " + " | ".join(f"{m[k]:.3f}" for k in METRICS)
                     + f" | {r['steps']} | {r['s_per_step']:.2f} |")
    lines += ["", "Median-scaled Abs Rel: " + ", ".join(
        f"{n} {r['metrics']['median']['mean']['abs_rel']:.3f}" for n, r in done.items()), ""]
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.ablations", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/ablations")
    p.add_argument("--data", default="data/synthetic_ablation")
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=224)
    p.add_argument("--sequences", type=int, default=5)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--max-minutes", type=float, default=None, help="wall-clock cap per row")
    p.add_argument("--budget-minutes", type=float, default=None,
                   help="wall-clock budget of all rows still to run: each row's training cap is its share of what is "
                        "left after the measured per-row overhead (model set-up, evaluation), so every row finishes")
    p.add_argument("--rows", default=",".join(ROWS), help="comma-separated subset of: " + ", ".join(ROWS))
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--jobs", type=int, default=1,
                   help="rows trained by this many processes at once (a small model leaves one GPU mostly idle); "
                        "each takes every jobs-th row, the tables are merged in row order")
    args = p.parse_args(argv)
    rows = [r for r in args.rows.split(",") if r]
    unknown = [r for r in rows if r not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; known: {', '.join(ROWS)}")
    torch.set_num_threads(args.threads)
    base = Config()
    base.data.root, base.data.height, base.data.width = args.data, args.height, args.width
    base.train.max_steps, base.train.batch_size, base.train.max_minutes = args.steps, args.batch_size, args.max_minutes
    base.train.lr_step_unit, base.train.lr_step = "step", max(1, int(0.8 * args.steps))
    base.train.log_every, base.train.ckpt_every, base.train.image_every = max(1, args.steps // 10), args.steps, 0
    base.train.amp = torch.cuda.is_available()
    apply_overrides(base, args.set)
    from train.main import ensure_dataset
    ensure_dataset(Path(args.data), args.height, args.width, args.sequences, args.frames, args.threads)
    if args.jobs > 1:
        return run_parallel(args, argv if argv is not None else sys.argv[1:], rows)
    d = setup_distributed(base.train.device)
    train_set, val_set = load_dataset(base, base.data.split_train), load_dataset(base, base.data.split_val)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = out / "ablations.json"
    done = json.loads(record.read_text())["rows"] if record.exists() else {}
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else f"CPU ({args.threads} threads)"
    header = (f"## Ablations on the synthetic benchmark\n\nDevice: {device}. {args.height}x{args.width}, "
              f"{len(train_set)} training / {len(val_set)} evaluation samples, {args.steps} steps x batch "
              f"{args.batch_size}, lr {base.train.lr} (x{base.train.lr_gamma} at step {base.train.lr_step}), "
              f"AMP {base.train.amp}; metric evaluation (dense GT, {base.eval.min_depth}-{base.eval.max_depth} m), "
              "per camera then averaged.")
    todo = [n for n in rows if n not in done]
    deadline = None if args.budget_minutes is None else time.time() + 60 * args.budget_minutes
    overhead_s = 10.0   # per-row time besides training; re-measured after every row
    for i, name in enumerate(todo):
        cfg = ROWS[name][2](base)
        cfg.train.out = str(out / name)
        if deadline is not None:
            share = (deadline - time.time()) / (len(todo) - i) - overhead_s
            cap = max(share, 5.0) / 60
            cfg.train.max_minutes = cap if cfg.train.max_minutes is None else min(cap, cfg.train.max_minutes)
        t0 = time.time()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            hist = train(cfg, train_set, d=d)
        secs = time.time() - t0
        if not d.main:
            continue
        model, _ = load_model(str(out / name / "checkpoints" / "last.pt"), train_set.rig, d.device)
        res = evaluate(model, val_set, cfg.eval, d.device, str(out / name / "eval"), name)
        done[name] = {"metrics": res, "steps": len(hist), "s_per_step": secs / max(1, len(hist)),
                      "dropped_terms": sorted(train_objective_dropped(cfg, train_set.rig))}
        overhead_s = time.time() - t0 - secs
        record.write_text(json.dumps({"header": header, "rows": done}, indent=2))
        (out / "ablations.md").write_text(table(done, header))
        print(f"ablations: {name}: Abs Rel {res['metric']['mean']['abs_rel']:.3f} ({len(hist)} steps, {secs:.0f} s)",
              flush=True)
    if d.main:
        print(table(done, header))


def _without(argv: List[str], flags) -> List[str]:
    """argv without the given options and their values (``--flag value`` or ``--flag=value``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a in flags:
            skip = True
        elif not any(a.startswith(f + "=") for f in flags):
            out.append(a)
    return out


def run_parallel(args, argv: List[str], rows: List[str]) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base_argv = _without(argv, ("--jobs", "--rows", "--out", "--threads"))
    threads = max(1, (args.threads or 1) // args.jobs)
    procs = []
    for k in range(args.jobs):
        part = rows[k::args.jobs]
        if part:
            cmd = [sys.executable, "-m", "train.experiments.ablations", *base_argv, "--rows", ",".join(part),
                   "--out", str(out / f"part{k}"), "--threads", str(threads)]
            procs.append(subprocess.Popen(cmd))
    failed = [p.args for p in procs if p.wait() != 0]
    done, header = {}, ""
    parts = [json.loads(f.read_text()) for f in sorted(out.glob("part*/ablations.json"))]
    for name in rows:   # the table in row order, whichever process trained the row
        for part in parts:
            if name in part["rows"]:
                done[name], header = part["rows"][name], part["header"]
    header += f" Rows trained by {args.jobs} processes at once on one device."
    (out / "ablations.json").write_text(json.dumps({"header": header, "rows": done}, indent=2))
    (out / "ablations.md").write_text(table(done, header))
    print(table(done, header))
    if failed:
        raise SystemExit(f"ablations: {len(failed)} of {len(procs)} processes failed")


def train_objective_dropped(cfg: Config, rig) -> List[str]:
    from train.objective import Objective
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return list(Objective(rig, cfg.objective).dropped)


if __name__ == "__main__":
    main()
