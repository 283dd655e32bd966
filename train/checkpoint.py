"""Checkpoint I/O of a run: atomic writes, the full training state, and the trained model back.

A run's ``checkpoints/`` holds ``last.pt`` and the newest ``train.keep_checkpoints`` step files
``step_XXXXXXX.pt``. Every file is written to ``<name>.tmp<pid>`` and renamed, so a killed writer
leaves at most a temporary file (removed by the next run once that process is gone), never a
half-written checkpoint. A checkpoint that does not load (truncated, corrupt, missing fields) is
skipped with a warning for the newest intact one (:func:`load_latest`).
"""
from __future__ import annotations

import dataclasses
import os
import random
import re
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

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


class CheckpointError(ValueError):
    """A checkpoint file is missing, truncated or corrupt; the message names the file."""


REQUIRED = ("model", "optimizer", "scheduler", "step", "rng", "config")
_STEP_FILE = re.compile(r"step_(\d+)\.pt$")
_TMP_FILE = re.compile(r"\.tmp-?(\d+)$")     # <name>.tmp<pid> (torch files), .<name>.tmp-<pid> (JSON)


def read_checkpoint(path, required=REQUIRED) -> Dict[str, Any]:
    """The state dict of a checkpoint, or a :class:`CheckpointError` naming the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file (a training checkpoint was expected)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:   # zip / pickle / EOF errors of a truncated or foreign file
        raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: not a training checkpoint (a {type(state).__name__}, expected a dict)")
    missing = [k for k in required if k not in state]
    if missing:
        raise CheckpointError(f"{path}: not a training checkpoint (missing {', '.join(missing)})")
    return state


def step_files(folder: Path) -> List[Tuple[int, Path]]:
    """``(step, path)`` of the ``step_XXXXXXX.pt`` files in ``folder``, oldest first."""
    out = []
    for p in Path(folder).glob("step_*.pt"):
        m = _STEP_FILE.search(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def load_latest(out: Path) -> Optional[Tuple[Dict[str, Any], Path]]:
    """The newest intact checkpoint of run folder ``out``: ``last.pt`` or a newer step file (a
    writer killed between the two renames), else the step files newest first; each file that
    does not load is skipped with a warning. None when there is no checkpoint file at all;
    :class:`CheckpointError` when there are some but none loads."""
    folder = Path(out) / "checkpoints"
    last = folder / "last.pt"
    steps = list(reversed(step_files(folder)))
    if not last.is_file() and not steps:
        return None
    problems: List[str] = []
    best: Optional[Tuple[Dict[str, Any], Path]] = None
    if last.is_file():
        try:
            best = (read_checkpoint(last), last)
        except CheckpointError as e:
            problems.append(str(e))
    for n, p in steps:
        if best is not None and n <= int(best[0]["step"]):
            break
        try:
            best = (read_checkpoint(p), p)
            break
        except CheckpointError as e:
            problems.append(str(e))
    if best is None:
        raise CheckpointError("no intact checkpoint in " + str(folder) + ":\n  " + "\n  ".join(problems))
    for msg in problems:
        warnings.warn(f"{msg}; using {best[1]} (step {best[0]['step']}) instead", RuntimeWarning, stacklevel=2)
    return best


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return False     # this process is not writing now: its own leftovers are stale
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(folder: Path) -> List[Path]:
    """Delete ``*.tmp<pid>`` files in ``folder`` whose writing process no longer runs; returns them."""
    removed = []
    for p in Path(folder).glob("*.tmp*"):
        m = _TMP_FILE.search(p.name)
        if m and p.is_file() and not _pid_alive(int(m.group(1))):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def prune_step_files(folder: Path, keep: Optional[int]) -> List[Path]:
    """Delete all but the newest ``keep`` step files (None: keep all); returns the deleted ones."""
    if keep is None:
        return []
    old = step_files(folder)[:-keep] if keep > 0 else step_files(folder)
    for _, p in old:
        p.unlink(missing_ok=True)
    return [p for _, p in old]


def unwrap(model):
    return model.module if hasattr(model, "module") else model


def save_checkpoint(out: Path, model, opt, sched, step: int, cfg: Config, keep_step_file: bool = True,
                    extra: Optional[Dict[str, Any]] = None, rig=None) -> Path:
    """``last.pt`` and (``keep_step_file``) ``step_XXXXXXX.pt``; then only the newest
    ``cfg.train.keep_checkpoints`` step files are kept. ``rig``: the rig trained on, stored so
    that the model is rebuilt for it, not for ``data.rig``."""
    state = {"model": unwrap(model).state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
             "step": step, "rng": rng_state(), "config": cfg.to_dict(), **(extra or {})}
    if rig is not None:
        state["rig"] = rig.to_dict()
    folder = out / "checkpoints"
    last = folder / "last.pt"
    if not keep_step_file:
        atomic_save(state, last)
        return last
    step_file = folder / f"step_{step:07d}.pt"
    atomic_save(state, step_file)
    # last.pt as a second name of the same file (written once); a copy where links are not supported
    tmp = last.with_name(last.name + f".tmp{os.getpid()}")
    tmp.unlink(missing_ok=True)
    try:
        os.link(step_file, tmp)
        os.replace(tmp, last)
    except OSError:
        tmp.unlink(missing_ok=True)
        atomic_save(state, last)
    prune_step_files(folder, cfg.train.keep_checkpoints)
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
    state = read_checkpoint(path, required=("model", "config"))
    cfg = Config.from_dict(state["config"])
    trained = checkpoint_rig(state, cfg, path)
    if rig is not None:
        check_same_rig(trained, rig, path)
    # The trained weights replace any initialisation: do not read pretrained encoder files again.
    model = SurroundModel(trained, dataclasses.replace(cfg.model, weights=None), cfg.objective.taus)
    model.load_state_dict(state["model"])
    model.rig = trained
    return model.to(device), cfg
