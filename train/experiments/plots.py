"""Learning curves and bar plots of a sweep (:mod:`train.experiments.sweep`).

    python -m train.experiments.plots runs/sweep/sweep.json [--out DIR] [--variants a,b]

``learning_curves.png``: held-out metric and median-scaled Abs Rel and d<1.25 against steps
(one line per variant, the mean over seeds, the seeds' range shaded), and every loss term
(log scale) of the first variant. ``bars.png``: the final metric and median-scaled Abs Rel
of every variant, mean and spread over seeds. Needs matplotlib.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Dict, List


def _mean_curve(per_seed: Dict, key: str):
    curves = [{c["step"]: c[key] for c in r.get("curve", []) if key in c} for r in per_seed.values()]
    steps = sorted(set().union(*[set(c) for c in curves])) if curves else []
    xs, mean, lo, hi = [], [], [], []
    for s in steps:
        vals = [c[s] for c in curves if s in c]
        if vals:
            xs.append(s)
            mean.append(sum(vals) / len(vals))
            lo.append(min(vals))
            hi.append(max(vals))
    return xs, mean, lo, hi


def _save(fig, path: Path) -> None:
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)


def plot(summary: Dict, out: Path, variants: List[str]) -> List[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = summary["runs"]
    variants = [v for v in variants if v in runs] or list(runs)
    fig, axes = plt.subplots(2, 3, figsize=(17, 9))
    for ax, key, title in ((axes[0, 0], "metric_abs_rel", "held-out metric Abs Rel"),
                           (axes[0, 1], "median_abs_rel", "held-out median-scaled Abs Rel"),
                           (axes[1, 0], "metric_a1", "held-out metric d<1.25"),
                           (axes[1, 1], "scale", "predicted / true median depth")):
        for v in variants:
            xs, m, lo, hi = _mean_curve(runs[v], key)
            if xs:
                line, = ax.plot(xs, m, label=v)
                ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    first = runs[variants[0]]
    losses = next(iter(first.values())).get("loss_curve", [])
    ax = axes[0, 2]
    if losses:
        keys = [k for k in losses[0] if k not in ("step", "epoch", "lr", "pose_t", "pose_t_gt")]
        for k in keys:
            ax.plot([r["step"] for r in losses], [max(abs(r[k]), 1e-8) for r in losses], label=k, lw=0.9)
        ax.set_yscale("log")
        ax.legend(fontsize=6, ncol=2)
    ax.set_title(f"loss terms ({variants[0]}, first seed)")
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
    ax = axes[1, 2]
    if losses and "pose_t" in losses[0]:
        ax.plot([r["step"] for r in losses], [r["pose_t"] for r in losses], label="predicted")
        if "pose_t_gt" in losses[0]:
            ax.plot([r["step"] for r in losses], [r["pose_t_gt"] for r in losses], label="true")
        ax.legend(fontsize=7)
    ax.set_title("body translation per frame (m)")
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
    fig.suptitle(summary.get("header", "").splitlines()[0].lstrip("# "))
    paths = [out / "learning_curves.png"]
    _save(fig, paths[0])
    plt.close(fig)

    rows = [r for r in summary.get("table", []) if r["variant"] in variants]
    if rows:
        fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.1 * len(rows) + 4), 4.5))
        for ax, key in zip(axes, ("metric_abs_rel", "median_abs_rel")):
            vals = [r[key] or (float("nan"), 0.0) for r in rows]
            ax.bar(range(len(rows)), [v[0] for v in vals], yerr=[v[1] for v in vals], capsize=3, color="tab:blue")
            ax.set_xticks(range(len(rows)))
            ax.set_xticklabels([r["variant"] for r in rows], rotation=40, ha="right", fontsize=8)
            ax.set_title(key.replace("_", " ") + " (mean ± std over seeds)")
            finite = [v[0] for v in vals if v[0] == v[0] and v[0] > 0]
            if finite and max(finite) > 10 * min(finite):   # a degenerate row (scale lost) would hide the rest
                ax.set_yscale("log")
            ax.grid(axis="y", alpha=0.3)
        paths.append(out / "bars.png")
        _save(fig, paths[1])
        plt.close(fig)
    return paths


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.plots", description=__doc__.split("\n\n")[0])
    p.add_argument("sweep_json")
    p.add_argument("--out")
    p.add_argument("--variants", default="")
    a = p.parse_args(argv)
    summary = json.loads(Path(a.sweep_json).read_text())
    out = Path(a.out) if a.out else Path(a.sweep_json).parent
    out.mkdir(parents=True, exist_ok=True)
    for path in plot(summary, out, [v for v in a.variants.split(",") if v]):
        print(path)


if __name__ == "__main__":
    main()
