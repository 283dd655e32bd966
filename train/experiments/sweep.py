"""Many trainings of one dataset at once, resumable across calls: variants x seeds.

    python -m train.experiments.sweep --out runs/sweep --data data/syn --height 128 --width 224 \\
        --generate 6,60 --steps 2000 --seeds 0,1 --jobs 4 \\
        --variant full --variant row:no_ch --variant "photo_gt:train.gt_motion=true;objective.w_sdc=0" \\
        --set train.batch_size=4 --set train.eval_every=250

Every (variant, seed) is one ``python -m train.train --eval`` process in ``<out>/<variant>/s<seed>``;
``--jobs`` of them share the device. A variant is ``NAME`` (no change), ``row:ROW`` (a row of
:mod:`train.experiments.ablations`, turned into its config overrides) or
``NAME:section.key=value;...``. A run whose last logged step is the schedule's end and that
has its evaluation is done and skipped by a rerun; an unfinished one continues from its last
checkpoint (``--resume``), so consecutive calls of the same command on the same machine add
up to the whole sweep. ``--budget-minutes`` stops every run in time (each checkpoints first).
Writes ``sweep.json`` (config overrides, seeds, final metrics, learning curves, per-term loss
curves) and ``sweep.md`` (mean and spread over seeds). Plots: :mod:`train.experiments.plots`.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Tuple

from train.config import Config, apply_overrides


def _fmt(v) -> str:
    if isinstance(v, (tuple, list)):
        return ",".join(str(x) for x in v)
    return str(v)


def config_diff(base: Config, other: Config) -> List[str]:
    """``section.key=value`` overrides that turn ``base`` into ``other``."""
    out = []
    a, b = base.to_dict(), other.to_dict()
    for section in b:
        for k, v in b[section].items():
            if a[section].get(k) != v:
                out.append(f"{section}.{k}={_fmt(v)}")
    return out


def parse_variant(spec: str, base: Config) -> Tuple[str, List[str]]:
    if spec.startswith("row:"):
        from train.experiments.ablations import ROWS
        row = spec[4:]
        if row not in ROWS:
            raise SystemExit(f"sweep: unknown ablation row {row!r}; known: {', '.join(ROWS)}")
        return row, config_diff(base, ROWS[row][2](base))
    name, _, rest = spec.partition(":")
    if not name or "/" in name:
        raise SystemExit(f"sweep: bad variant name in {spec!r}")
    sets = [s for s in rest.split(";") if s]
    apply_overrides(Config.from_dict(base.to_dict()), sets)   # fail early on a bad key
    return name, sets


def last_step(run: Path) -> int:
    m = run / "metrics.jsonl"
    if not m.exists():
        return 0
    lines = [l for l in m.read_text().splitlines() if l.strip()]
    return json.loads(lines[-1])["step"] if lines else 0


def read_jsonl(path: Path) -> List[Dict]:
    if not path.exists():
        return []
    return [json.loads(l) for l in path.read_text().splitlines() if l.strip()]


def summarise(out: Path, variants: Dict[str, List[str]], seeds: List[int], header: str) -> Dict:
    runs, rows = {}, []
    for name, sets in variants.items():
        per_seed = {}
        for s in seeds:
            run = out / name / f"s{s}"
            metrics = run / "eval" / "metrics.json"
            rec = {"overrides": sets, "seed": s, "steps": last_step(run), "done": metrics.exists(),
                   "curve": read_jsonl(run / "eval_curve.jsonl")}
            losses = read_jsonl(run / "metrics.jsonl")
            every = max(1, len(losses) // 200)   # the loss curve thinned to ~200 points
            rec["loss_curve"] = losses[::every] + (losses[-1:] if losses and (len(losses) - 1) % every else [])
            if metrics.exists():
                res = json.loads(metrics.read_text())
                rec["final"] = {f"{mode}_{k}": res[mode]["mean"][k] for mode in ("metric", "median")
                                for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "scale")
                                if k in res[mode].get("mean", {})}
            per_seed[str(s)] = rec
        runs[name] = per_seed
        finals = [r["final"] for r in per_seed.values() if "final" in r]
        if finals:
            row = {"variant": name, "seeds": len(finals)}
            for k in ("metric_abs_rel", "metric_a1", "median_abs_rel", "median_a1", "metric_scale"):
                vals = [f[k] for f in finals if k in f]
                row[k] = (statistics.fmean(vals), statistics.pstdev(vals) if len(vals) > 1 else 0.0) if vals else None
            rows.append(row)
    lines = [header, "", "| variant | seeds | metric Abs Rel | metric d<1.25 | median-scaled Abs Rel | median-scaled d<1.25 | "
             "scale (pred/gt median) | overrides |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        cell = lambda k: "-" if r[k] is None else f"{r[k][0]:.3f} ± {r[k][1]:.3f}"
        sets = "; ".join(variants[r["variant"]]) or "(base)"
        lines.append(f"| {r['variant']} | {r['seeds']} | {cell('metric_abs_rel')} | {cell('metric_a1')} | "
                     f"{cell('median_abs_rel')} | {cell('median_a1')} | {cell('metric_scale')} | `{sets}` |")
    lines += ["", "Mean ± population standard deviation over the seeds; metric = no scaling (the paper's protocol)."]
    summary = {"header": header, "seeds": seeds, "variants": variants, "runs": runs, "table": rows}
    from train.data.format import write_json_atomic, write_text_atomic
    write_json_atomic(out / "sweep.json", summary)
    write_text_atomic(out / "sweep.md", "\n".join(lines) + "\n")
    return summary


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.sweep", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=224)
    p.add_argument("--generate", metavar="SEQUENCES,FRAMES[,SUPERSAMPLE]",
                   help="generate the dataset if missing (train.data.generate, all cores)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seeds", default="0")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--variant", action="append", default=[])
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="for every run")
    p.add_argument("--budget-minutes", type=float, help="wall-clock budget of this call for all runs")
    p.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    p.add_argument("--summarise-only", action="store_true")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    base = Config()
    common = [f"data.root={a.data}", f"data.height={a.height}", f"data.width={a.width}", f"train.max_steps={a.steps}",
              "train.lr_step_unit=step", f"train.lr_step={max(1, int(0.8 * a.steps))}",
              f"train.log_every={max(1, a.steps // 20)}", f"train.ckpt_every={max(1, a.steps // 10)}",
              "train.image_every=0"] + a.set
    apply_overrides(base, common)
    variants = dict(parse_variant(v, base) for v in (a.variant or ["full"]))
    seeds = [int(s) for s in a.seeds.split(",") if s]
    import torch
    device = torch.cuda.get_device_name() if torch.cuda.is_available() else f"CPU ({a.threads} threads)"
    header = (f"## Sweep: {a.height}x{a.width}, {a.steps} steps, seeds {seeds}\n\nDevice: {device}. Data: `{a.data}`. "
              f"Common overrides: `{'; '.join(common)}`.")
    if a.summarise_only:
        summarise(out, variants, seeds, header)
        return
    started = time.time()   # the budget covers the dataset's generation too
    if a.generate and not (Path(a.data) / "dataset.json").exists():
        seq, frames, *ss = a.generate.split(",")
        cmd = [sys.executable, "-m", "train.data.generate", "--out", a.data, "--sequences", seq, "--frames", frames,
               "--height", str(a.height), "--width", str(a.width), "--threads", str(a.threads)]
        if ss:
            cmd += ["--supersample", ss[0]]
        t0 = time.time()
        subprocess.run(cmd, check=True)
        print(f"sweep: dataset generated in {time.time() - t0:.0f} s", flush=True)
    todo = [(n, s) for n in variants for s in seeds
            if not ((out / n / f"s{s}" / "eval" / "metrics.json").exists() and last_step(out / n / f"s{s}") >= a.steps)]
    deadline = None if a.budget_minutes is None else started + 60 * a.budget_minutes
    threads = max(1, a.threads // max(1, a.jobs))
    running: List[Tuple[subprocess.Popen, str]] = []
    queue = list(todo)
    while queue or running:
        while queue and len(running) < a.jobs:
            name, s = queue.pop(0)
            run = out / name / f"s{s}"
            sets = common + variants[name] + [f"train.seed={s}", f"train.threads={threads}"]
            if deadline is not None:
                # Evenly share what is left among the runs still to start, a minute kept for evaluation.
                waves = math.ceil((len(queue) + 1) / a.jobs)
                left = (deadline - time.time()) / 60 - 1.0
                sets.append(f"train.max_minutes={max(0.2, left / waves):.2f}")
            cmd = [sys.executable, "-m", "train.train", "--out", str(run), "--eval"] + \
                [x for kv in sets for x in ("--set", kv)]
            if (run / "config.json").exists():   # continued (from step 0 when it has no checkpoint yet)
                cmd.append("--resume")
            run.mkdir(parents=True, exist_ok=True)
            log = open(run / "train.log", "a")
            running.append((subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), f"{name}/s{s}"))
            print(f"sweep: started {name}/s{s}" + (" (resumed)" if "--resume" in cmd else ""), flush=True)
        time.sleep(2)
        for proc, tag in list(running):
            if proc.poll() is not None:
                running.remove((proc, tag))
                print(f"sweep: {tag} exited {proc.returncode}", flush=True)
        summarise(out, variants, seeds, header)
    print((out / "sweep.md").read_text())


if __name__ == "__main__":
    main()
