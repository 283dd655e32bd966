"""Dataset factories for the trainer's ``--dataset-factory module:function(cfg, split)``:

    python -m train.train --dataset-factory train.data.adapters.factories:ddad --set data.root=/data/ddad ...

They read ``cfg.data.root``, ``cfg.data.height`` / ``width``, ``cfg.data.augment`` (training
split only), ``cfg.objective.taus``, ``cfg.train.seed``; ``split`` is a split name or a split
file (see each function). The prior cache (``ROOT/priors``, ``python -m train.data.prior_tool``)
is used when present, else the prior is zeros.
"""
from __future__ import annotations

from pathlib import Path

from train.data.adapters.base import PRIOR_DIR
from train.data.format import DatasetError
from train.data.loader import ColourAugment

# KITTI split files looked up under ROOT/splits/ for the split names (monodepth2's layout).
KITTI_SPLITS = {"train": "eigen_zhou/train_files.txt", "val": "eigen_zhou/val_files.txt",
                "test": "eigen/test_files.txt"}


def _common(cfg, split: str, root: Path) -> dict:
    is_train = split == getattr(cfg.data, "split_train", "train")
    return dict(height=cfg.data.height, width=cfg.data.width, taus=tuple(cfg.objective.taus),
                augment=ColourAugment() if is_train and getattr(cfg.data, "augment", False) else None,
                prior="cache" if (root / PRIOR_DIR).is_dir() else "none", seed=getattr(cfg.train, "seed", 0))


def kitti(cfg, split: str):
    """KITTI raw: ``split`` a split file, or train / val / test -> ROOT/splits/ (:data:`KITTI_SPLITS`)."""
    from train.data.adapters.kitti import KittiRaw
    root = Path(cfg.data.root)
    path = Path(split) if Path(split).is_file() else root / "splits" / KITTI_SPLITS.get(split, split)
    if not path.is_file():
        raise DatasetError(f"{path}: missing split file for KITTI split {split!r} (pass a split file path, or put "
                           f"the Eigen / Zhou split files under {root / 'splits'})")
    return KittiRaw(root, path, **_common(cfg, split, root))


def ddad(cfg, split: str):
    """DDAD: ``split`` train / val (the scene splits of ddad.json); masks from ROOT/masks if present."""
    from train.data.adapters.ddad import DDAD
    root = Path(cfg.data.root)
    masks = root / "masks"
    return DDAD(root, split, mask_dir=masks if masks.is_dir() else None, **_common(cfg, split, root))


def nuscenes(cfg, split: str):
    """nuScenes: ``split`` a split file (sample tokens / scene names), or a name -> ROOT/splits/<name>.txt;
    the table version is the only ``v1.0-*`` folder of the root (else v1.0-trainval)."""
    from train.data.adapters.nuscenes import NuScenes
    root = Path(cfg.data.root)
    path = Path(split) if Path(split).is_file() else root / "splits" / f"{split}.txt"
    if not path.is_file():
        raise DatasetError(f"{path}: missing split file for nuScenes split {split!r} (a list of sample tokens "
                           f"or scene names, e.g. SurroundDepth's / VFDepth's)")
    versions = sorted(p.name for p in root.glob("v1.0-*") if p.is_dir())
    version = versions[0] if len(versions) == 1 else "v1.0-trainval"
    return NuScenes(root, version, path, **_common(cfg, split, root))


__all__ = ["kitti", "ddad", "nuscenes", "KITTI_SPLITS"]
