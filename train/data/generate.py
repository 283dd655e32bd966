"""Generate the synthetic articulated-vehicle dataset (format: train/data/FORMAT.md).

    python -m train.data.generate --out DIR --sequences M --frames N [--height H --width W]

Resumable: frames already complete are skipped (each frame is written to a temporary
folder and renamed into place, so an interrupted run leaves no half-written frame; stale
temporaries and frame folders without ``frame.json`` are removed on the next run). Everything
is deterministic in ``--seed`` and the sequence index, so a resumed sequence continues exactly
where it stopped. Every setting and every existing metadata file is checked before anything is
written; ``dataset.json`` is written last, once every sequence is complete, so a refused or
interrupted run leaves an existing dataset as it was.
"""
from __future__ import annotations

import os

# Idle OpenMP workers sleep instead of spinning: the Python steps between renders (PNG
# encoding, the prior) would otherwise compete with spinning threads for the cores.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional

import torch

from articu_ops.rig import Rig, load_rig
from train.data import format as fmt
from train.data.motion import Motion, Path as RoadPath, movers_along, simulate, swept_points, town_path
from train.data.prior import PriorConfig, simulate_prior
from train.data.render import LidarConfig, render_frame
from train.data.scene import Scene, movers_scene, town


@dataclass
class GeneratorConfig:
    rig: str = "articulated_10cam"
    height: int = 384
    width: int = 640
    fps: float = 10.0
    speed: float = 5.0             # m/s of the front body
    movers: int = 3                # oncoming cars per sequence (label 'dynamic')
    supersample: int = 1           # s x s colour samples per pixel
    gain_jitter: float = 0.0       # per-camera exposure gain ~ U(1 - j, 1 + j), fixed per sequence
    noise_std: float = 0.0         # Gaussian sensor noise (image units)
    lidar_azimuth_steps: int = 2048
    seed: int = 0
    prior: PriorConfig = field(default_factory=PriorConfig)


def validate(cfg: GeneratorConfig, sequences: int, frames: int) -> None:
    """Every setting in range, or one ValueError listing each bad one (nothing is written before)."""
    errs = []

    def need(ok, name, expected, value):
        if not ok:
            errs.append(f"'{name}' must be {expected}, got {value!r}")

    def finite(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    def integer(v):
        return isinstance(v, int) and not isinstance(v, bool)

    need(integer(sequences) and sequences >= 1, "sequences", "an integer >= 1", sequences)
    need(integer(frames) and frames >= 1, "frames", "an integer >= 1", frames)
    need(integer(cfg.height) and cfg.height >= 8, "height", "an integer >= 8", cfg.height)
    need(integer(cfg.width) and cfg.width >= 8, "width", "an integer >= 8", cfg.width)
    need(finite(cfg.fps) and cfg.fps > 0, "fps", "a finite number > 0", cfg.fps)
    need(finite(cfg.speed) and cfg.speed > 0, "speed", "a finite number > 0 (m/s)", cfg.speed)
    need(integer(cfg.movers) and cfg.movers >= 0, "movers", "an integer >= 0", cfg.movers)
    need(integer(cfg.supersample) and cfg.supersample >= 1, "supersample", "an integer >= 1", cfg.supersample)
    need(finite(cfg.gain_jitter) and 0 <= cfg.gain_jitter < 1, "gain_jitter", "a number in [0, 1)", cfg.gain_jitter)
    need(finite(cfg.noise_std) and cfg.noise_std >= 0, "noise_std", "a finite number >= 0", cfg.noise_std)
    need(integer(cfg.lidar_azimuth_steps) and cfg.lidar_azimuth_steps >= 8, "lidar_azimuth_steps",
         "an integer >= 8", cfg.lidar_azimuth_steps)
    need(integer(cfg.seed) and cfg.seed >= 0, "seed", "an integer >= 0", cfg.seed)
    if errs:
        raise ValueError("generate: " + "; ".join(errs))


def sequence_seed(cfg: GeneratorConfig, index: int) -> int:
    return cfg.seed * 100003 + index


@dataclass
class SequenceSetup:
    rig: Rig
    path: RoadPath
    motion: Motion
    scene: Scene
    movers: torch.Tensor           # (n_frames, n_movers, 3)
    gain: torch.Tensor             # (n_cams,)


def setup_sequence(cfg: GeneratorConfig, index: int, n_frames: int, rig: Optional[Rig] = None) -> SequenceSetup:
    """Path, motion, town and moving cars of sequence ``index`` (deterministic)."""
    rig = rig or load_rig(cfg.rig)
    seed = sequence_seed(cfg, index)
    length = cfg.speed * n_frames / cfg.fps + 10.0
    path = town_path(length, seed=seed)
    motion = simulate(rig, path, n_frames, cfg.fps, cfg.speed)
    scene = town(path, swept_points(rig, motion), seed=seed)
    movers = movers_along(path, cfg.movers, n_frames, cfg.fps, seed + 1, ego_s=motion.s)
    g = torch.Generator().manual_seed(seed + 2)
    gain = 1 + cfg.gain_jitter * (2 * torch.rand(rig.n_cams, generator=g, dtype=torch.float64) - 1)
    return SequenceSetup(rig, path, motion, scene, movers, gain)


def _matrix(T: torch.Tensor) -> List[List[float]]:
    return [[float(v) for v in row] for row in T]


def render_sequence_frame(cfg: GeneratorConfig, setup: SequenceSetup, index: int, k: int) -> Dict:
    """Everything written for frame ``k`` of a sequence, as tensors and JSON fields."""
    rig = setup.rig
    scene = setup.scene + movers_scene(setup.movers[k]) if cfg.movers else setup.scene
    g = torch.Generator().manual_seed(sequence_seed(cfg, index) * 7919 + k)
    out = render_frame(rig, scene, setup.motion.world_T_body[k], cfg.height, cfg.width,
                       LidarConfig(azimuth_steps=cfg.lidar_azimuth_steps), cfg.supersample,
                       setup.gain if cfg.gain_jitter > 0 else None, cfg.noise_std, g)
    prior, scale, shift = simulate_prior(out["depth"], cfg.prior, g)
    meta = {
        "index": k,
        "timestamp": float(setup.motion.timestamp[k]),
        "world_T_body": {b.name: _matrix(setup.motion.world_T_body[k, i]) for i, b in enumerate(rig.bodies)},
        "articulation": [float(a) for a in setup.motion.articulation[k]],
        "gain": {c.name: float(setup.gain[i]) if cfg.gain_jitter > 0 else 1.0 for i, c in enumerate(rig.cameras)},
        # The prior's hidden affine map (evaluation only; a trainer must not read it).
        "prior_affine": {c.name: [float(scale[i]), float(shift[i])] for i, c in enumerate(rig.cameras)},
    }
    return {"meta": meta, "image": out["image"], "depth": out["depth"], "label": out["label"], "prior": prior,
            "lidar": {b.name: out["lidar"][i] for i, b in enumerate(rig.bodies)}}


def sequence_name(index: int) -> str:
    return f"seq_{index:04d}"


def _sequence_meta(cfg: GeneratorConfig, rig: Rig, index: int, n_frames: int) -> Dict:
    return {
        "n_frames": n_frames,
        "fps": cfg.fps,
        "image_size": {"height": cfg.height, "width": cfg.width},
        "cameras": list(rig.camera_names),
        "bodies": [b.name for b in rig.bodies],
        "lidars": {b.name: b.lidar for b in rig.bodies},
        "depth_scale": fmt.DEPTH_SCALE,
        "generator": {"config": asdict(cfg), "sequence_seed": sequence_seed(cfg, index)},
    }


class Progress:
    """One status line on stderr, rewritten in place (no dependency on a progress-bar package)."""

    def __init__(self, total: int, enabled: bool = True, unit: str = "frames"):
        self.total, self.enabled, self.done, self.skipped, self.t0 = total, enabled, 0, 0, time.monotonic()
        self.unit = unit

    def step(self, skipped: bool, label: str):
        self.done += 1
        self.skipped += int(skipped)
        if not self.enabled:
            return
        made = self.done - self.skipped
        dt = time.monotonic() - self.t0
        rate = made / dt if dt > 0 and made else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.nan
        bar = "#" * int(30 * self.done / max(self.total, 1))
        sys.stderr.write(f"\r[{bar:<30}] {self.done}/{self.total} {self.unit} ({self.skipped} skipped) "
                         f"{rate:.2f} {self.unit}/s ETA {eta:.0f} s  {label}   ")
        if self.done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def generate(out: os.PathLike, sequences: int, frames: int, cfg: GeneratorConfig = GeneratorConfig(),
             progress: bool = True, stop_after: Optional[int] = None) -> Dict[str, int]:
    """Write ``sequences`` x ``frames`` into ``out``; returns ``{"written": .., "skipped": ..}``.

    ``stop_after`` stops after writing that many frames (tests of resumption)."""
    validate(cfg, sequences, frames)
    out = Path(out)
    rig = load_rig(cfg.rig)
    # Every check before the first write: a refused run changes nothing.
    rig_file = out / fmt.RIG_JSON
    if rig_file.exists() and fmt.read_json(rig_file) != json.loads(json.dumps(rig.to_dict())):
        raise ValueError(f"{rig_file}: the folder holds a dataset of another rig; use a new --out folder")
    names = [sequence_name(i) for i in range(sequences)]
    ds_file = out / fmt.DATASET_JSON
    old = list(fmt.field(fmt.read_json(ds_file), "sequences", ds_file)) if ds_file.exists() else []
    metas = [_sequence_meta(cfg, rig, i, frames) for i in range(sequences)]
    for name, meta in zip(names, metas):
        seq_file = out / name / fmt.SEQUENCE_JSON
        if seq_file.exists() and fmt.read_json(seq_file) != json.loads(json.dumps(meta)):
            raise ValueError(f"{seq_file}: written with other parameters (frames, size or generator "
                             f"settings); use a new --out folder or the same arguments")
    out.mkdir(parents=True, exist_ok=True)
    if not rig_file.exists():
        fmt.write_json_atomic(rig_file, rig.to_dict())
    fmt.remove_stale_temporaries(out)
    bar = Progress(sequences * frames, progress)
    written = skipped = 0
    for i, name in enumerate(names):
        seq_dir = out / name
        seq_dir.mkdir(exist_ok=True)
        fmt.remove_stale_temporaries(seq_dir)
        n_bad = fmt.remove_incomplete_frames(seq_dir)
        if n_bad and progress:
            print(f"generate: {seq_dir}: removed {n_bad} incomplete frame folder(s) (no {fmt.FRAME_JSON}); "
                  f"writing them again", file=sys.stderr)
        seq_file = seq_dir / fmt.SEQUENCE_JSON
        if not seq_file.exists():
            fmt.write_json_atomic(seq_file, metas[i])
        todo = [k for k in range(frames) if not fmt.frame_complete(seq_dir / fmt.frame_name(k))]
        for k in range(frames):
            if k not in todo:
                skipped += 1
                bar.step(True, name)
        if not todo:
            continue
        setup = setup_sequence(cfg, i, frames, rig)
        for k in todo:
            if stop_after is not None and written >= stop_after:
                return {"written": written, "skipped": skipped}
            f = render_sequence_frame(cfg, setup, i, k)
            fmt.write_frame(seq_dir / fmt.frame_name(k), f["meta"], f["image"], f["depth"], f["label"], f["prior"],
                            f["lidar"], rig.camera_names, {b.name: b.lidar for b in rig.bodies})
            written += 1
            bar.step(False, name)
    # Last: the listing, once every sequence it adds is complete.
    fmt.write_json_atomic(ds_file, {"format": fmt.FORMAT_NAME, "version": fmt.FORMAT_VERSION, "rig": fmt.RIG_JSON,
                                    "sequences": sorted(set(old) | set(names))})
    return {"written": written, "skipped": skipped}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.data.generate", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="dataset folder (created; resumed if it exists)")
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=250, help="frames per sequence")
    p.add_argument("--height", type=int, default=384)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--rig", default="articulated_10cam", help="rig name in articu_ops/rigs/ or a rig JSON path")
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--speed", type=float, default=5.0, help="m/s")
    p.add_argument("--movers", type=int, default=3, help="oncoming cars per sequence")
    p.add_argument("--supersample", type=int, default=1)
    p.add_argument("--gain-jitter", type=float, default=0.0, help="per-camera exposure gain spread")
    p.add_argument("--noise-std", type=float, default=0.0, help="Gaussian image noise")
    p.add_argument("--lidar-azimuth-steps", type=int, default=2048)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads or os.cpu_count() or 1)
    cfg = GeneratorConfig(rig=a.rig, height=a.height, width=a.width, fps=a.fps, speed=a.speed, movers=a.movers,
                          supersample=a.supersample, gain_jitter=a.gain_jitter, noise_std=a.noise_std,
                          lidar_azimuth_steps=a.lidar_azimuth_steps, seed=a.seed)
    t = time.monotonic()
    try:
        stats = generate(a.out, a.sequences, a.frames, cfg, progress=not a.quiet)
    except (ValueError, OSError) as e:   # DatasetError is a ValueError
        print(f"python -m train.data.generate: error: {e}", file=sys.stderr)
        return 2
    print(f"{a.out}: {stats['written']} frames written, {stats['skipped']} already there, "
          f"{time.monotonic() - t:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
