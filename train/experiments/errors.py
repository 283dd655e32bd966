"""Where a trained network's depth error sits: held-out error by true depth, surface, camera.

    python -m train.experiments.errors --checkpoint RUN/checkpoints/last.pt [--checkpoint ...] --out DIR

For each checkpoint, on its held-out split and with the evaluation's protocol (dense ground truth
within ``eval.min_depth``-``eval.max_depth``, the rig's own bodies left out), every valid pixel's
relative error ``|D - D*| / D*`` (no scaling, the paper's protocol) is pooled by group:

* true depth bins (0-5, 5-10, 10-20, 20-40, 40-100 m);
* surface: ground (the true depth's normal within 15 degrees of the camera's y-axis, below it),
  other static surfaces, moving objects (the label ``dynamic``);
* camera (with how much of what it sees is non-ground structure, and how much of that is within 5 m).

Per group: share of the pixels, mean relative error, share of the summed error, the median of
``D / D*`` (a scale bias of the group) and the mean relative error once that bias is divided out
(what is left is shape noise, not scale). ``--prior-oracle`` adds the same for the prior at t with its
affine map fitted per image to the true disparity: the error of following the prior's shape exactly
(the photometric terms can do better, the prior's disparity term pulls towards it). Per surface, the
mean distance of the prediction and of the truth from the prior in the prior term's own space (each
disparity minus its median, over its mean absolute deviation, per image): a prediction much farther
from the prior than the truth is has not taken up the prior's shape. The pooled pixel
mean differs from the table's Abs Rel, a mean over cameras of per-image means. Writes ``errors.json`` and ``errors.md`` under ``--out``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Dict, List

import torch

BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 100.0)
GROUND_DEG = 15.0


def _standardised(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """``x (n, 1, H, W)`` in the prior's disparity term's own normalisation, over the pixels ``ok``."""
    from articu_ops.pointwise import standardised_disparity
    return standardised_disparity(x, ok.flatten(1))[0].view_as(x)


def _summary(err: torch.Tensor, ratio: torch.Tensor, total_pixels: int, total_err: float) -> Dict[str, float]:
    if err.numel() == 0:
        return {"pixels": 0}
    bias = float(ratio.median())
    debiased = (ratio / bias - 1).abs()
    return {"pixels": int(err.numel()), "pixel_share": err.numel() / total_pixels, "abs_rel": float(err.mean()),
            "error_share": float(err.sum()) / total_err, "median_ratio": bias, "abs_rel_debiased": float(debiased.mean()),
            "a1": float((torch.maximum(ratio, 1 / ratio) < 1.25).double().mean())}


def prior_oracle_depth(batch: Dict[str, torch.Tensor], slot_t: int, min_depth: float, max_depth: float) -> torch.Tensor:
    """``(1, n, 1, H, W)`` depth of the prior at t with its affine map fitted per image to the *true*
    disparity (robust least squares): the depth of the prior's shape at the best scale and shift."""
    from articu_ops.pointwise import fit_prior_affine
    prior = batch["prior"][0, slot_t].double()
    gt = batch["depth_gt"][0].double()
    ok = (gt > min_depth) & (gt < max_depth)
    scale, shift = fit_prior_affine(prior, torch.where(ok, 1 / gt.clamp_min(1e-6), torch.zeros_like(gt)), ok)
    disp = (prior - shift.view(-1, 1, 1, 1)) / scale.view(-1, 1, 1, 1)
    return torch.where(disp > 1 / max_depth, 1 / disp.clamp_min(1e-12), torch.full_like(disp, max_depth))[None]


@torch.no_grad()
def breakdown(model, dataset, cfg, device="cpu", source: str = "network") -> Dict:
    """Pooled per-pixel errors of ``model`` on ``dataset`` by depth bin, surface and camera
    (``source="prior"``: of the prior with its affine map fitted to the truth instead)."""
    if source not in ("network", "prior"):
        raise ValueError(f"breakdown: 'source' must be 'network' or 'prior', got {source!r}")
    from articu_ops import depth_to_normals
    from articu_ops.pointwise import ground_mask
    from train.evaluate import predict_depth
    model.eval()
    slot_t = (model.module if hasattr(model, "module") else model).slots.index(0)
    names = list(dataset.rig.camera_names)
    cols: Dict[str, List[torch.Tensor]] = {k: [] for k in ("err", "ratio", "gt", "surface", "camera", "prior_net",
                                                             "prior_truth")}
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, shuffle=False,
                                         collate_fn=torch.utils.data.default_collate)
    for batch in loader:
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        if source == "network":
            pred = predict_depth(model, batch)[0].double()      # (n, 1, H, W)
        else:
            pred = prior_oracle_depth(batch, slot_t, cfg.eval.min_depth, cfg.eval.max_depth)[0]
        gt = batch["depth_gt"][0].double()
        valid = (gt > cfg.eval.min_depth) & (gt < cfg.eval.max_depth) & torch.isfinite(pred)
        if cfg.eval.mask_self and "mask" in batch:
            valid &= batch["mask"][0, slot_t] != 0
        K_inv = torch.linalg.inv(batch["K"][0].double())
        ground = ground_mask(depth_to_normals(torch.where(valid, gt, torch.zeros_like(gt)), K_inv), gt, K_inv,
                             GROUND_DEG)
        surface = torch.where(ground, 0, 1)
        if "dynamic" in batch:
            surface = torch.where(batch["dynamic"][0] != 0, 2, surface)
        p = pred.clamp(cfg.eval.min_depth, cfg.eval.max_depth)
        cam = torch.arange(len(names), device=gt.device).view(-1, 1, 1, 1).expand_as(gt)
        cols["err"].append(((p - gt).abs() / gt)[valid])
        cols["ratio"].append((p / gt)[valid])
        cols["gt"].append(gt[valid])
        cols["surface"].append(surface[valid])
        cols["camera"].append(cam[valid])
        if "prior" in batch:   # how far the prediction and the truth are from the prior's shape (the term's space)
            own = batch["mask"][0, slot_t] != 0 if "mask" in batch else torch.ones_like(valid)
            t_prior = _standardised(batch["prior"][0, slot_t].double(), own)
            t_pred = _standardised(1 / p, own)
            t_true = _standardised(torch.where(gt > 0, 1 / gt.clamp_min(cfg.eval.min_depth), torch.zeros_like(gt)), own)
            cols["prior_net"].append((t_pred - t_prior).abs()[valid])
            cols["prior_truth"].append((t_true - t_prior).abs()[valid])
    c = {k: torch.cat(v).cpu() for k, v in cols.items() if v}
    n, total = c["err"].numel(), float(c["err"].sum())
    out = {"all": _summary(c["err"], c["ratio"], n, total), "depth": {}, "surface": {}, "camera": {}}
    # Per bin, and the counterfactual of each bin's scale bias removed (what a per-distance recalibration leaves).
    fixed = torch.empty_like(c["err"])
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (c["gt"] >= lo) & (c["gt"] < hi)
        out["depth"][f"{lo:g}-{hi:g} m"] = _summary(c["err"][m], c["ratio"][m], n, total)
        if m.any():
            fixed[m] = (c["ratio"][m] / c["ratio"][m].median() - 1).abs()
    out["abs_rel_per_bin_debiased"] = float(fixed.mean())
    for code, name in ((0, "ground"), (1, "other static"), (2, "moving objects")):
        m = c["surface"] == code
        out["surface"][name] = _summary(c["err"][m], c["ratio"][m], n, total)
        if "prior_net" in c and m.any():
            out["surface"][name]["prior_residual"] = float(c["prior_net"][m].mean())
            out["surface"][name]["prior_residual_truth"] = float(c["prior_truth"][m].mean())
    for i, name in enumerate(names):
        m = c["camera"] == i
        out["camera"][name] = _summary(c["err"][m], c["ratio"][m], n, total)
        if m.any():   # what the camera sees: how much non-ground structure, and how near
            structure = m & (c["surface"] != 0)
            out["camera"][name]["structure_share"] = float(structure.sum()) / float(m.sum())
            out["camera"][name]["structure_near_share"] = float((structure & (c["gt"] < BINS[1])).sum()) / max(
                1.0, float(structure.sum()))
    return out


def markdown(label: str, r: Dict) -> str:
    a = r["all"]
    lines = [f"### {label}", "",
             f"{a['pixels']} held-out pixels; pooled Abs Rel {a['abs_rel']:.3f} (d<1.25 {a['a1']:.3f}), median "
             f"D/D* {a['median_ratio']:.3f}; with each depth bin's own scale bias divided out: "
             f"{r['abs_rel_per_bin_debiased']:.3f}.", ""]
    for key, title in (("depth", "true depth"), ("surface", "surface"), ("camera", "camera")):
        cam = key == "camera"
        res = key == "surface" and any("prior_residual" in s for s in r[key].values())
        extra = (" non-ground % of its pixels | of which < 5 m % |" if cam else
                 " prior's shape vs prediction | vs truth |" if res else "")
        lines += [f"| {title} | pixels % | Abs Rel | share of error % | median D/D* | Abs Rel, bias out | d<1.25 |{extra}",
                  "|---|---|---|---|---|---|---|" + ("---|---|" if cam or res else "")]
        for name, s in r[key].items():
            if not s["pixels"]:
                lines.append(f"| {name} | 0 | - | - | - | - | - |" + (" - | - |" if cam or res else ""))
                continue
            more = f" {100 * s['structure_share']:.0f} | {100 * s['structure_near_share']:.0f} |" if cam else ""
            if res:
                more = f" {s.get('prior_residual', float('nan')):.3f} | {s.get('prior_residual_truth', float('nan')):.3f} |"
            lines.append(f"| {name} | {100 * s['pixel_share']:.1f} | {s['abs_rel']:.3f} | {100 * s['error_share']:.1f} | "
                         f"{s['median_ratio']:.3f} | {s['abs_rel_debiased']:.3f} | {s['a1']:.3f} |{more}")
        lines.append("")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.experiments.errors", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", action="append", required=True, help="LABEL=PATH or PATH; repeat for several")
    p.add_argument("--out", required=True)
    p.add_argument("--set", action="append", default=[], help="config overrides (data.*, eval.*)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--prior-oracle", action="store_true",
                   help="also the first checkpoint's data with the prior's depth, its affine map fitted to the truth")
    args = p.parse_args(argv)
    from train.checkpoint import load_model
    from train.config import apply_overrides
    from train.data.format import write_json_atomic, write_text_atomic
    from train.datasets import load_dataset
    torch.set_num_threads(args.threads)
    results, text = {}, [f"# Held-out depth error by true depth, surface and camera\n\nCommand: "
                         f"`python -m train.experiments.errors {' '.join(sys.argv[1:] if argv is None else argv)}`\n"]
    for spec in args.checkpoint:
        label, _, path = spec.rpartition("=")
        label = label or Path(path).parent.parent.name
        model, cfg = load_model(path)
        apply_overrides(cfg, args.set)
        ds = load_dataset(cfg, cfg.data.split_val, None, training=False)
        results[label] = breakdown(model, ds, cfg)
        results[label]["checkpoint"] = path
        text.append(markdown(label, results[label]))
        print(text[-1], flush=True)
        if args.prior_oracle and "prior oracle" not in results:
            results["prior oracle"] = breakdown(model, ds, cfg, source="prior")
            text.append(markdown("prior oracle: the prior, affine map fitted to the true disparity per image",
                                 results["prior oracle"]))
            print(text[-1], flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "errors.json", results)
    write_text_atomic(out / "errors.md", "\n".join(text))


if __name__ == "__main__":
    main()
