"""Checkpoint I/O of a run: atomic writes, the full training state, and the trained model back."""
from __future__ import annotations

import os
import random
from pathlib import Path
from typing import Any, Dict

import numpy as np
import torch

from train.config import Config
from train.nets import SurroundModel


def rng_state() -> Dict[str, Any]:
    s = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        s["cuda"] = torch.cuda.get_rng_state_all()
    return s


def set_rng_state(s: Dict[str, Any]) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def atomic_save(obj: Any, path: Path) -> None:
    """Write to a temporary file in the same folder, flush to disk, then rename over ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(obj, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def unwrap(model):
    return model.module if hasattr(model, "module") else model


def save_checkpoint(out: Path, model, opt, sched, step: int, cfg: Config, keep_step_file: bool = True) -> Path:
    state = {"model": unwrap(model).state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "step": step, "rng": rng_state(), "config": cfg.to_dict()}
    last = out / "checkpoints" / "last.pt"
    atomic_save(state, last)
    if keep_step_file:
        atomic_save(state, out / "checkpoints" / f"step_{step:07d}.pt")
    return last


def load_model(path: str, rig=None, device="cpu"):
    """A trained :class:`SurroundModel` and its :class:`Config` from a checkpoint."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    cfg = Config.from_dict(state["config"])
    if rig is None:
        from articu_ops.rig import load_rig
        rig = load_rig(cfg.data.rig)
    model = SurroundModel(rig, cfg.model, cfg.objective.taus)
    model.load_state_dict(state["model"])
    return model.to(device), cfg
