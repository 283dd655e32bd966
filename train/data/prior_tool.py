"""Foundation-model depth priors for a public dataset: Depth Anything V2 (``transformers``'
``DepthAnythingForDepthEstimation``) from a LOCAL checkpoint, cached beside the dataset.

    python -m train.data.prior_tool --dataset kitti|ddad|nuscenes --root ROOT --checkpoint DIR \
        [--split ...] [--version v1.0-trainval] [--batch-size 8] [--input-height 518] [--device auto]

Every image a sample of the adapter reads (targets and temporal context) gets
``ROOT/priors/<image path under ROOT>.npy``: float16 ``(h, w)`` relative inverse depth at the
network's resolution (unknown scale and shift per image, as the model outputs it). The
adapters read it with ``prior="cache"`` (resized to the training resolution).

Resumable: images with a cache file are skipped; files are written atomically (temporary name,
then rename). Batched, on the GPU when there is one. Nothing is downloaded: the checkpoint
folder must hold the model's ``config.json`` and weights (e.g. a copy of the
Depth-Anything-V2-Small-hf files).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from train.data import format as fmt
from train.data.adapters.base import OneBodyDataset, prior_file
from train.data.generate import Progress

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PATCH = 14


class CheckpointError(RuntimeError):
    """The local checkpoint is missing or unreadable; the message says where to put it."""


def load_model(checkpoint: os.PathLike, device: torch.device):
    """The Depth Anything model of a local checkpoint folder (never downloads)."""
    ckpt = Path(checkpoint)
    if not (ckpt / "config.json").is_file():
        raise CheckpointError(
            f"no Depth Anything V2 checkpoint at {ckpt} (no config.json): copy the model's files (config.json and "
            f"model.safetensors, e.g. of Depth-Anything-V2-Small-hf) into that folder and pass it as --checkpoint; "
            f"nothing is downloaded at run time")
    try:
        from transformers import DepthAnythingForDepthEstimation
    except ImportError as e:
        raise CheckpointError(f"the prior tool needs the 'transformers' package (see requirements.txt): {e}") from e
    try:
        model = DepthAnythingForDepthEstimation.from_pretrained(str(ckpt), local_files_only=True)
    except Exception as e:
        raise CheckpointError(f"{ckpt}: cannot load a Depth Anything model ({type(e).__name__}: {e})") from e
    return model.to(device).eval()


def network_size(height: int, width: int, input_height: int) -> tuple:
    """Input size: ``input_height`` rounded to the patch size, the width keeping the aspect ratio."""
    h = max(PATCH, int(round(input_height / PATCH)) * PATCH)
    w = max(PATCH, int(round(width * h / height / PATCH)) * PATCH)
    return h, w


def normalise(images: Tensor) -> Tensor:
    """``(B, 3, h, w)`` in [0, 1] -> the network input (ImageNet mean / std)."""
    mean = torch.tensor(IMAGENET_MEAN, dtype=images.dtype, device=images.device)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=images.dtype, device=images.device)[:, None, None]
    return (images - mean) / std


@torch.no_grad()
def predict(model, images: Tensor, input_height: int) -> Tensor:
    """``(B, 1, h, w)`` relative inverse depth of ``images (B, 3, H, W)`` (one size per batch)."""
    h, w = network_size(images.shape[-2], images.shape[-1], input_height)
    x = F.interpolate(images, size=(h, w), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
    return model(pixel_values=normalise(x)).predicted_depth.reshape(images.shape[0], 1, h, w).clamp(min=0)


def write_cache(path: Path, prior: Tensor) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npy")
    np.save(tmp, prior.squeeze(0).to(torch.float16).cpu().numpy())
    os.replace(tmp, path)


def run(dataset: OneBodyDataset, model, device: torch.device, batch_size: int = 8, input_height: int = 518,
        progress: bool = True, limit: Optional[int] = None) -> dict:
    """Cache the priors of every image of ``dataset``; returns ``{"written", "skipped"}``."""
    images = dataset.image_files()
    todo = [p for p in images if not prior_file(dataset.root, p).is_file()]
    if limit is not None:
        todo = todo[:limit]
    bar = Progress(len(images), progress, "images")
    for _ in range(len(images) - len(todo)):
        bar.step(True, "cached")
    for i in range(0, len(todo), batch_size):
        paths = todo[i:i + batch_size]
        loaded = [fmt.read_image(p) for p in paths]
        # One forward per image size in the batch (KITTI's dates differ by a few pixels).
        for size in dict.fromkeys(tuple(x.shape[-2:]) for x in loaded):
            idx = [j for j, x in enumerate(loaded) if tuple(x.shape[-2:]) == size]
            out = predict(model, torch.stack([loaded[j] for j in idx]).to(device), input_height)
            for k, j in enumerate(idx):
                write_cache(prior_file(dataset.root, paths[j]), out[k])
                bar.step(False, paths[j].name)
    return {"written": len(todo), "skipped": len(images) - len(todo)}


def open_dataset(name: str, root: os.PathLike, split: Optional[str], version: str) -> OneBodyDataset:
    if name == "kitti":
        from train.data.adapters.kitti import KittiRaw
        return KittiRaw(root, split)
    if name == "ddad":
        from train.data.adapters.ddad import DDAD
        return DDAD(root, split or "train")
    if name == "nuscenes":
        from train.data.adapters.nuscenes import NuScenes
        return NuScenes(root, version, split, min_translation=0.0)
    raise ValueError(f"prior_tool: argument 'dataset' must be kitti, ddad or nuscenes, got {name!r}")


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.data.prior_tool", description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, choices=["kitti", "ddad", "nuscenes"])
    p.add_argument("--root", required=True, help="dataset folder (the priors go to ROOT/priors/)")
    p.add_argument("--checkpoint", required=True, help="local Depth Anything V2 folder (config.json + weights)")
    p.add_argument("--split", default=None, help="split file / name as the adapter takes it (default: all / train)")
    p.add_argument("--version", default="v1.0-trainval", help="nuScenes table version")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--input-height", type=int, default=518, help="network input height (multiple of 14)")
    p.add_argument("--device", default="auto", help="auto (cuda when present), cpu, cuda, cuda:1 ...")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: all cores)")
    p.add_argument("--limit", type=int, default=None, help="stop after this many images (the rest resume later)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads or os.cpu_count() or 1)
    device = torch.device("cuda" if a.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if a.device == "auto" else a.device))
    try:
        model = load_model(a.checkpoint, device)
    except CheckpointError as e:
        print(f"prior_tool: {e}", file=sys.stderr)
        return 2
    ds = open_dataset(a.dataset, a.root, a.split, a.version)
    stats = run(ds, model, device, a.batch_size, a.input_height, progress=not a.quiet, limit=a.limit)
    print(f"{a.root}: {stats['written']} priors written, {stats['skipped']} already cached")
    return 0


if __name__ == "__main__":
    sys.exit(main())
