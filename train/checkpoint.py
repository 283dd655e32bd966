"""Checkpoint I/O of a run: atomic writes, the full training state, and the trained model back."""
from __future__ import annotations

import dataclasses
import os
import random
import warnings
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


def save_checkpoint(out: Path, model, opt, sched, step: int, cfg: Config, keep_step_file: bool = True,
                    rig=None) -> Path:
    """``rig``: the rig trained on; stored so that the model is rebuilt for it, not for ``data.rig``."""
    state = {"model": unwrap(model).state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "step": step, "rng": rng_state(), "config": cfg.to_dict()}
    if rig is not None:
        state["rig"] = rig.to_dict()
    last = out / "checkpoints" / "last.pt"
    atomic_save(state, last)
    if keep_step_file:
        atomic_save(state, out / "checkpoints" / f"step_{step:07d}.pt")
    return last


def check_same_rig(trained, rig, path) -> None:
    """The model's per-camera weights follow the rig's cameras: refuse another rig, naming both."""
    if tuple(trained.camera_names) != tuple(rig.camera_names) or trained.n_bodies != rig.n_bodies:
        raise ValueError(f"{path}: checkpoint of rig '{trained.name}' (cameras {', '.join(trained.camera_names)}; "
                         f"{trained.n_bodies} bodies), but the data is of rig '{rig.name}' (cameras "
                         f"{', '.join(rig.camera_names)}; {rig.n_bodies} bodies)")


def checkpoint_rig(state: Dict[str, Any], cfg: Config, path):
    """The rig stored in a checkpoint; older checkpoints without one fall back to ``data.rig`` with a warning."""
    from articu_ops.rig import Rig, load_rig
    if "rig" in state:
        return Rig.from_dict(state["rig"], source=f"{path}:rig")
    warnings.warn(f"{path}: checkpoint has no rig definition (written by an older version); rebuilding the model "
                  f"for data.rig={cfg.data.rig!r}", stacklevel=3)
    return load_rig(cfg.data.rig)


def load_model(path: str, rig=None, device="cpu"):
    """A trained :class:`SurroundModel` and its :class:`Config` from a checkpoint, built for the rig and
    model configuration stored in it. ``rig`` (the data's rig), if given, must have the same cameras."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    state = torch.load(path, map_location="cpu", weights_only=False)
    for key in ("model", "config"):
        if key not in state:
            raise ValueError(f"{path}: not a training checkpoint (no '{key}' entry)")
    cfg = Config.from_dict(state["config"])
    trained = checkpoint_rig(state, cfg, path)
    if rig is not None:
        check_same_rig(trained, rig, path)
    # The trained weights replace any initialisation: do not read pretrained encoder files again.
    model = SurroundModel(trained, dataclasses.replace(cfg.model, weights=None), cfg.objective.taus)
    model.load_state_dict(state["model"])
    model.rig = trained
    return model.to(device), cfg
