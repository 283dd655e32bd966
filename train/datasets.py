"""The datasets a run trains and evaluates on: train.data's on-disk rig dataset split by sequence,
or a ``module:function(cfg, split)`` factory (tests, adapters of public datasets)."""
from __future__ import annotations

import importlib
import json
from pathlib import Path
from typing import Optional

from train.config import Config


def load_dataset(cfg: Config, split: str, factory: Optional[str] = None, training: Optional[bool] = None):
    """The rig dataset of ``split``: ``factory`` ``module:function(cfg, split)`` if given (tests,
    custom data), else the on-disk dataset of train.data (``training``: :func:`rig_dataset`)."""
    if factory:
        mod, fn = factory.split(":")
        return getattr(importlib.import_module(mod), fn)(cfg, split)
    return rig_dataset(cfg, split, training)


def rig_dataset(cfg: Config, split: str, training: Optional[bool] = None):
    """train.data's RigDataset of ``data.root``: the last ``data.val_sequences`` sequences are
    the evaluation split (``data.split_val``), the others the training split. ``training``: the
    samples a training loop reads (compact, without the evaluation targets: ``RigDataset``'s
    ``compact`` and ``targets``; the loop expands them on its device with
    :func:`train.data.loader.expand_compact`); default: on the training split only."""
    from train.data.loader import ColourAugment, RigDataset
    root = Path(cfg.data.root)
    meta = json.loads((root / "dataset.json").read_text())
    seqs = list(meta["sequences"])
    n_val = cfg.data.val_sequences
    if not 0 < n_val < len(seqs):
        raise ValueError(f"data.val_sequences={n_val}: the dataset {root} has {len(seqs)} sequences; "
                         "need at least one for each split")
    if split not in (cfg.data.split_train, cfg.data.split_val):
        raise ValueError(f"unknown split {split!r} (data.split_train={cfg.data.split_train!r}, "
                         f"data.split_val={cfg.data.split_val!r})")
    is_train = split == cfg.data.split_train
    training = is_train if training is None else training
    return RigDataset(root, cfg.data.height, cfg.data.width, taus=cfg.objective.taus,
                      pose_source=cfg.data.ref_pose_source, mask_source=cfg.data.mask_source,
                      augment=ColourAugment() if is_train and cfg.data.augment else None,
                      sequences=seqs[:-n_val] if is_train else seqs[-n_val:], seed=cfg.train.seed,
                      targets=not training, compact=training, decode_cache=cfg.data.decode_cache)
