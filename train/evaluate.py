"""Depth evaluation: ``python -m train.evaluate --checkpoint RUN/checkpoints/last.pt [--out DIR]``.

Metrics (Eigen et al., as monodepth2 computes them): Abs Rel, Sq Rel, RMSE, RMSE log,
d < 1.25, 1.25^2, 1.25^3 on pixels with ``min_depth < gt < max_depth`` (100 m by default),
the prediction clamped to that range after optional per-image median scaling. Two modes
are always computed: ``metric`` (no scaling, the paper's protocol) and ``median``
(per-image ``median(gt) / median(pred)``). Per image, averaged per camera, then over
cameras. Ground truth: dense depth or LiDAR-projected depth (``eval.gt``); no flip
post-processing. Writes ``metrics.json``, ``metrics.md`` and PNG visualisations; with
``--save-depth`` also every prediction, ``depth/<sample>/<camera>_depth.npy`` (float32 metres) and
``_depth.png`` (16-bit millimetres).

The model is rebuilt from the rig and model configuration stored in the checkpoint; the data's
rig must have the same cameras. ``--preset NAME`` (train/configs) sets the evaluation protocol
and data settings of a dataset (and its ``--dataset-factory``) over the checkpoint's.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Dict, List, Optional

import torch
from torch import Tensor

import articu_ops
from train.checkpoint import load_model
from train.config import EvalConfig
from train.datasets import load_dataset

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
HEADERS = ("Abs Rel", "Sq Rel", "RMSE", "RMSE log", "d<1.25", "d<1.25^2", "d<1.25^3")


def depth_metrics(pred: Tensor, gt: Tensor, min_depth: float = 0.1, max_depth: float = 100.0,
                  median_scaling: bool = False, mask: Optional[Tensor] = None) -> Optional[Dict[str, float]]:
    """Metrics of one image (any shape, same for ``pred`` and ``gt``); None if no pixel is valid."""
    if pred.shape != gt.shape:
        raise ValueError(f"depth_metrics: 'pred' {tuple(pred.shape)} and 'gt' {tuple(gt.shape)} must have the same shape")
    valid = (gt > min_depth) & (gt < max_depth) & torch.isfinite(pred)
    if mask is not None:
        valid = valid & (mask != 0)
    if not bool(valid.any()):
        return None
    g = gt[valid].double()
    p = pred[valid].double()
    scale = float(p.median() / g.median().clamp_min(1e-12))   # the raw prediction's scale (diagnostic)
    if median_scaling:
        p = p * (g.median() / p.median().clamp_min(1e-12))
    p = p.clamp(min_depth, max_depth)
    ratio = torch.maximum(g / p, p / g)
    return {
        "abs_rel": float(((g - p).abs() / g).mean()),
        "sq_rel": float(((g - p) ** 2 / g).mean()),
        "rmse": float(((g - p) ** 2).mean().sqrt()),
        "rmse_log": float(((g.log() - p.log()) ** 2).mean().sqrt()),
        "a1": float((ratio < 1.25).double().mean()),
        "a2": float((ratio < 1.25 ** 2).double().mean()),
        "a3": float((ratio < 1.25 ** 3).double().mean()),
        "scale": scale,
    }


def aggregate(per_image: Dict[str, List[Dict[str, float]]]) -> Dict[str, Dict[str, float]]:
    """{camera: [image metrics]} -> {camera: mean metrics, "mean": mean over cameras}."""
    out = {}
    for cam, rows in per_image.items():
        if rows:
            out[cam] = {m: sum(r[m] for r in rows) / len(rows) for m in METRICS + ("scale",) if m in rows[0]}
            out[cam]["images"] = len(rows)
    cams = [c for c in out]
    if cams:
        out["mean"] = {m: sum(out[c][m] for c in cams) / len(cams) for m in out[cams[0]]}
        out["mean"]["images"] = sum(out[c]["images"] for c in cams)
    return out


@torch.no_grad()
def predict_depth(model, batch: Dict[str, Tensor]) -> Tensor:
    """``(B, n_cams, 1, H, W)`` depth of the images at t (un-augmented)."""
    m = model.module if hasattr(model, "module") else model
    images = batch["images"]
    B, S, n, _, H, W = images.shape
    slot_t = m.slots.index(0)
    disp = m.depth_net(images[:, slot_t].flatten(0, 1).float())[0]
    return m.depth_net.depth(disp.float(), batch["K"].flatten(0, 1).float(), W).view(B, n, 1, H, W)


def evaluate(model, dataset, cfg: EvalConfig = EvalConfig(), device="cpu", out_dir: Optional[str] = None,
             label: str = "", indices: Optional[List[int]] = None, save_depth: bool = False,
             progress: bool = False) -> Dict[str, Dict]:
    """Both modes' per-camera and mean metrics on ``dataset`` (or its samples ``indices``);
    writes files under ``out_dir`` (``save_depth``: also every prediction under ``out_dir/depth``;
    ``progress``: a bar on stderr)."""
    from train.progress import Progress
    if save_depth and not out_dir:
        raise ValueError("evaluate: save_depth needs an out_dir")
    if cfg.gt not in ("dense", "lidar"):
        raise ValueError(f"eval.gt must be 'dense' or 'lidar', got {cfg.gt!r}")
    key = "depth_gt" if cfg.gt == "dense" else "depth_lidar"
    bad = [n for n, t in model.state_dict().items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        raise ValueError(f"evaluate{' ' + label if label else ''}: the model has NaN/inf in {len(bad)} of "
                         f"{len(model.state_dict())} tensors ({', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}); "
                         f"its training diverged: nothing to evaluate")
    was_training = model.training
    gt_images = 0   # images with at least one ground-truth pixel in range
    model.eval()
    slot_t = (model.module if hasattr(model, "module") else model).slots.index(0)
    names = list(dataset.rig.camera_names)
    per = {mode: {c: [] for c in names} for mode in ("metric", "median")}
    vis = []
    source = dataset if indices is None else torch.utils.data.Subset(dataset, indices)
    loader = torch.utils.data.DataLoader(source, batch_size=1, shuffle=False, collate_fn=torch.utils.data.default_collate)
    bar = Progress(len(source), "samples", progress)
    for i, batch in enumerate(loader):
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        pred = predict_depth(model, batch)
        if save_depth:
            save_predictions(Path(out_dir) / "depth", batch, pred, names)
        bar.update()
        gt = batch[key]
        mask = (1 - batch["dynamic"]) if cfg.mask_dynamic and "dynamic" in batch else None
        if cfg.mask_self and "mask" in batch:
            own = batch["mask"][:, slot_t] != 0
            mask = own if mask is None else own & (mask != 0)
        gt_images += int(((gt > cfg.min_depth) & (gt < cfg.max_depth)).flatten(2).any(-1).sum())
        for b in range(pred.shape[0]):
            for c, name in enumerate(names):
                for mode, med in (("metric", False), ("median", True)):
                    r = depth_metrics(pred[b, c], gt[b, c], cfg.min_depth, cfg.max_depth, med,
                                      None if mask is None else mask[b, c])
                    if r is not None:
                        per[mode][name].append(r)
        if len(vis) < cfg.num_vis:
            vis.append((batch, pred))
    bar.close()
    model.train(was_training)
    if not any(per["metric"][c] for c in names):
        if gt_images == 0:
            raise ValueError(f"evaluate: no ground-truth depth within {cfg.min_depth}-{cfg.max_depth} m in any of the "
                             f"{len(dataset)} samples (eval.gt={cfg.gt}: '{key}' is empty; a dataset without "
                             f"{'dense depth files' if cfg.gt == 'dense' else 'LiDAR sweeps'}? try eval.gt="
                             f"{'lidar' if cfg.gt == 'dense' else 'dense'})")
        raise ValueError("evaluate: the predicted depth is NaN/inf wherever there is ground truth")
    results = {mode: aggregate(per[mode]) for mode in per}
    results["protocol"] = {"gt": cfg.gt, "min_depth": cfg.min_depth, "max_depth": cfg.max_depth,
                           "mask_dynamic": cfg.mask_dynamic,
                           "mask_self": cfg.mask_self, "samples": len(source), "label": label}
    if out_dir:
        from train.data.format import write_json_atomic, write_text_atomic
        os.makedirs(out_dir, exist_ok=True)
        write_json_atomic(os.path.join(out_dir, "metrics.json"), results)
        write_text_atomic(Path(out_dir) / "metrics.md", markdown(results, label))
        write_visualisations(vis, os.path.join(out_dir, "vis"), key, m_slot=None)
    return results


def save_predictions(folder: Path, batch: Dict[str, Tensor], pred: Tensor, names: List[str]) -> None:
    """Every image's predicted depth: ``folder/<sample index>/<camera>_depth.npy`` / ``_depth.png``."""
    from train.predict import depth_mm, write_npy, write_png
    for b in range(pred.shape[0]):
        d = folder / f"{int(batch['index'][b]):06d}"
        d.mkdir(parents=True, exist_ok=True)
        for c, name in enumerate(names):
            depth = pred[b, c, 0].float().cpu()
            write_npy(d / f"{name}_depth.npy", depth.numpy())
            write_png(d / f"{name}_depth.png", depth_mm(depth))


def markdown(results: Dict, label: str = "") -> str:
    lines = []
    proto = results.get("protocol", {})
    for mode in ("metric", "median"):
        r = results.get(mode, {})
        if not r:
            continue
        lines.append(f"### {label + ': ' if label else ''}{mode} ({'no scaling' if mode == 'metric' else 'per-image median scaling'}, "
                     f"{proto.get('gt', '')} GT, {proto.get('min_depth', '')}-{proto.get('max_depth', '')} m)\n")
        lines.append("| camera | " + " | ".join(HEADERS) + " |")
        lines.append("|---" * (len(HEADERS) + 1) + "|")
        for cam, v in r.items():
            lines.append(f"| {'**mean**' if cam == 'mean' else cam} | " + " | ".join(f"{v[m]:.3f}" for m in METRICS) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"


def comparison_table(rows: Dict[str, Dict], mode: str = "metric") -> str:
    """Markdown rows ``name | metrics`` of several evaluations (their camera means)."""
    out = ["| model | " + " | ".join(HEADERS) + " |", "|---" * (len(HEADERS) + 1) + "|"]
    for name, res in rows.items():
        v = res[mode]["mean"]
        out.append(f"| {name} | " + " | ".join(f"{v[m]:.3f}" for m in METRICS) + " |")
    return "\n".join(out) + "\n"


def write_visualisations(vis, folder: str, key: str, m_slot=None) -> None:
    """Per sample one PNG: rows image / predicted depth / ground truth / predicted normals."""
    from train import vis as V
    os.makedirs(folder, exist_ok=True)
    for k, (batch, pred) in enumerate(vis):
        images = batch["images"]
        S, n = images.shape[1], images.shape[2]
        img = images[0, S // 2].float().cpu()
        K_inv = torch.linalg.inv(batch["K"][0].float())
        normals = articu_ops.depth_to_normals(pred[0].float(), K_inv)
        gt = batch[key][0].float()
        inv_p = torch.where(pred[0] > 0, 1 / pred[0].clamp_min(1e-6), torch.zeros_like(pred[0]))
        hi = float(torch.quantile(inv_p.flatten().float().cpu(), 0.95)) if inv_p.numel() else 1.0
        depth_c = V.colorize(inv_p, 0.0, hi)
        gt_inv = torch.where(gt > 0, 1 / gt.clamp_min(1e-6), torch.zeros_like(gt))
        gt_c = V.colorize(gt_inv, 0.0, hi, gt > 0)
        rows = torch.cat([img, depth_c, gt_c, V.normal_colors(normals)])        # (4n, 3, H, W), row-major by kind
        V.write_png(os.path.join(folder, f"sample_{k:02d}_{int(batch['index'][0])}.png"), V.grid(rows, n))


def evaluate_checkpoint(path: str, dataset, cfg: EvalConfig, out_dir: Optional[str] = None, device="cpu", label="",
                        save_depth: bool = False, progress: bool = False):
    model, _ = load_model(path, dataset.rig, device)
    return evaluate(model, dataset, cfg, device, out_dir, label, save_depth=save_depth, progress=progress)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m train.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--out", help="folder for metrics.json / metrics.md / vis (default: next to the checkpoint)")
    p.add_argument("--preset", help="preset of train/configs whose eval.* and data.* settings (but the resolution) and "
                                    "dataset factory apply over the checkpoint's, e.g. ddad, nuscenes, kitti")
    p.add_argument("--set", action="append", default=[], help="config overrides (eval.*, data.*)")
    p.add_argument("--dataset-factory", help="module:function(cfg, split)")
    p.add_argument("--split", help="dataset split (default data.split_val)")
    p.add_argument("--device", default="auto", help="auto (GPU if visible) | cpu | cuda | cuda:N")
    p.add_argument("--save-depth", action="store_true", help="keep every prediction under OUT/depth")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    from train.checkpoint import CheckpointError, check_same_rig
    from train.config import apply_overrides
    from train.predict import pick_device
    device = pick_device(args.device)
    try:
        model, cfg = load_model(args.checkpoint, device=device)
        factory = args.dataset_factory
        if args.preset:
            from train.configs import apply_preset
            size = (cfg.data.height, cfg.data.width)           # the network's resolution stays the trained one
            preset_factory = apply_preset(cfg, args.preset, sections=["eval", "data"])
            cfg.data.height, cfg.data.width = size
            factory = factory or preset_factory
        apply_overrides(cfg, args.set)
        cfg.validate()
        ds = load_dataset(cfg, args.split or cfg.data.split_val, factory, training=False)
    except (CheckpointError, ValueError, KeyError, FileNotFoundError) as e:   # DatasetError / ConfigError: ValueError
        raise SystemExit(f"train.evaluate: error: {e}")
    check_same_rig(model.rig, ds.rig, args.checkpoint)   # a ValueError naming both rigs
    out = args.out or str(Path(args.checkpoint).parent.parent / "eval")
    try:
        res = evaluate(model, ds, cfg.eval, device, out, save_depth=args.save_depth, progress=not args.quiet)
    except ValueError as e:   # a NaN model, no ground truth
        raise SystemExit(f"train.evaluate: error: {e}")
    print(markdown(res))


if __name__ == "__main__":
    main()
