"""Tiny checkpoints and datasets for the predict / export / packaging tests."""
from __future__ import annotations

from pathlib import Path

import torch

from articu_ops.rig import load_rig
from train.checkpoint import save_checkpoint
from train.config import Config
from train.nets import SurroundModel


def write_checkpoint(out: Path, rig_name: str = "articulated_10cam", height: int = 32, width: int = 64,
                     with_rig: bool = True, seed: int = 0, config_rig: str = None) -> Path:
    """An untrained model's checkpoint, as train.train writes it (random weights, seeded).
    ``config_rig``: the ``data.rig`` recorded (a dataset factory's rig need not be it)."""
    cfg = Config()
    cfg.data.rig, cfg.data.height, cfg.data.width = config_rig or rig_name, height, width
    rig = load_rig(rig_name)
    torch.manual_seed(seed)
    model = SurroundModel(rig, cfg.model, cfg.objective.taus)
    opt = torch.optim.Adam(model.parameters())
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    return save_checkpoint(Path(out), model, opt, sched, 0, cfg, keep_step_file=False, rig=rig if with_rig else None)


def generate(out: Path, frames: int = 3, sequences: int = 1, height: int = 24, width: int = 40, rig: str = "articulated_10cam",
             speed: float = 5.0) -> Path:
    from train.data import generate as gen
    rc = gen.main(["--out", str(out), "--sequences", str(sequences), "--frames", str(frames), "--height", str(height),
                   "--width", str(width), "--rig", rig, "--movers", "0", "--lidar-azimuth-steps", "64",
                   "--speed", str(speed), "--quiet", "--threads", "2"])
    assert rc in (0, None)
    return Path(out)
