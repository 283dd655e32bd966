"""Validate a whole rig dataset (train/data/FORMAT.md) and report every problem at once.

    python -m train.data.check DIR [--sequences SEQ ...] [--quiet]

Checks the listing (``dataset.json``: format, version, rig, sequences present), the rig,
every ``sequence.json`` (fields, cameras and bodies matching the rig, one image size for the
dataset), the frame folders against ``n_frames`` (missing, incomplete, extra), and every frame:
``frame.json`` fields, index, increasing timestamps, finite rigid ``world_T_body`` poses,
articulation angles (finite, radians, within +-90 deg), each camera's files (readable, the
sequence's image size, labels 0-3, a finite positive ``prior_max``) and the LiDAR sweeps
(readable, ``(P, >=3)``; NaN "no return" points are counted, not an error). Exit code 1 when
any problem is found, 0 otherwise; warnings (stale temporary files, unlisted sequence folders,
dropped NaN points) do not change it.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np

from train.data import format as fmt
from train.data.format import DatasetError


@dataclass
class Report:
    errors: List[str] = field(default_factory=list)
    warnings: List[str] = field(default_factory=list)
    frames: int = 0

    @property
    def ok(self) -> bool:
        return not self.errors


def _try(report: Report, fn: Callable, *args):
    """``fn(*args)``, or None with its DatasetError recorded."""
    try:
        return fn(*args)
    except DatasetError as e:
        report.errors.append(str(e))
        return None


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_dataset(root, sequences: Optional[List[str]] = None) -> Report:
    """Every problem of the dataset at ``root`` (see the module docstring)."""
    from articu_ops.rig import Rig, RigError
    from train.data.render import LABEL_DYNAMIC

    root = Path(root)
    r = Report()
    if not root.is_dir():
        r.errors.append(f"{root}: no such dataset folder")
        return r
    for p in list(root.glob(".*.tmp-*")) + list(root.glob(".tmp-*")):
        r.warnings.append(f"{p}: temporary file of an interrupted writer (the generator removes it)")
    ds_file = root / fmt.DATASET_JSON
    ds = _try(r, fmt.read_json, ds_file)
    names: List[str] = []
    rig = None
    if ds is not None:
        if not isinstance(ds, dict):
            r.errors.append(f"{ds_file}: expected a JSON object")
            ds = {}
        if ds.get("format") != fmt.FORMAT_NAME:
            r.errors.append(f"{ds_file}: 'format' must be '{fmt.FORMAT_NAME}', got {ds.get('format')!r}")
        if ds.get("version") != fmt.FORMAT_VERSION:
            r.errors.append(f"{ds_file}: 'version' must be {fmt.FORMAT_VERSION}, got {ds.get('version')!r}")
        seqs = ds.get("sequences")
        if not isinstance(seqs, list) or not seqs or not all(isinstance(s, str) for s in seqs):
            r.errors.append(f"{ds_file}: 'sequences' must be a non-empty list of folder names, got {seqs!r}")
        else:
            if len(set(seqs)) != len(seqs):
                r.errors.append(f"{ds_file}: 'sequences' lists a folder twice: {seqs}")
            names = list(dict.fromkeys(seqs))
        rig_name = ds.get("rig", fmt.RIG_JSON)
    else:
        rig_name = fmt.RIG_JSON
        names = sorted(p.name for p in root.iterdir() if p.is_dir() and (p / fmt.SEQUENCE_JSON).is_file())
        if names:
            r.errors.append(f"{root}: the sequence folders {', '.join(names)} exist but no {fmt.DATASET_JSON} lists "
                            f"them (the generator writes it last: rerun it to finish the dataset)")
    rig_file = root / str(rig_name)
    if not rig_file.is_file():
        r.errors.append(f"{rig_file}: missing file (the rig of {ds_file})")
    else:
        try:
            rig = Rig.from_json(rig_file)
        except (RigError, ValueError, KeyError, TypeError) as e:
            r.errors.append(f"{rig_file}: not a valid rig ({e})")
    listed = set(names)
    for p in sorted(root.iterdir()):
        if p.is_dir() and (p / fmt.SEQUENCE_JSON).is_file() and p.name not in listed and ds is not None:
            r.warnings.append(f"{p}: sequence folder not listed in {ds_file} (not used)")
    if sequences is not None:
        names = [n for n in names if n in set(sequences)]
    sizes: Dict[tuple, str] = {}
    for name in names:
        _check_sequence(root / name, rig, r, sizes, LABEL_DYNAMIC)
    if len(sizes) > 1:
        r.errors.append(f"{root}: sequences have different image sizes ("
                        + ", ".join(f"{h}x{w} in {s}" for (h, w), s in sizes.items()) + "); the loader needs one")
    return r


def _check_sequence(seq_dir: Path, rig, r: Report, sizes: Dict[tuple, str], max_label: int) -> None:
    if not seq_dir.is_dir():
        r.errors.append(f"{seq_dir}: sequence folder listed in {fmt.DATASET_JSON} is missing")
        return
    for p in list(seq_dir.glob(".tmp-*")) + list(seq_dir.glob(".*.tmp-*")):
        r.warnings.append(f"{p}: temporary file of an interrupted writer (the generator removes it)")
    seq_file = seq_dir / fmt.SEQUENCE_JSON
    meta = _try(r, fmt.read_json, seq_file)
    if not isinstance(meta, dict):
        if meta is not None:
            r.errors.append(f"{seq_file}: expected a JSON object")
        return
    n = meta.get("n_frames")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        r.errors.append(f"{seq_file}: 'n_frames' must be an integer >= 1, got {n!r}")
        n = None
    fps = meta.get("fps")
    if not _finite(fps) or fps <= 0:
        r.errors.append(f"{seq_file}: 'fps' must be a finite number > 0, got {fps!r}")
    size = meta.get("image_size")
    H = W = None
    if (not isinstance(size, dict) or not all(isinstance(size.get(k), int) and size.get(k) >= 1
                                              for k in ("height", "width"))):
        r.errors.append(f"{seq_file}: 'image_size' must be {{\"height\": int >= 1, \"width\": int >= 1}}, got {size!r}")
    else:
        H, W = size["height"], size["width"]
        sizes.setdefault((H, W), seq_dir.name)
    scale = meta.get("depth_scale", fmt.DEPTH_SCALE)
    if not _finite(scale) or scale <= 0:
        r.errors.append(f"{seq_file}: 'depth_scale' must be a finite number > 0, got {scale!r}")
        scale = fmt.DEPTH_SCALE
    cams = list(rig.camera_names) if rig is not None else meta.get("cameras") or []
    bodies = [b.name for b in rig.bodies] if rig is not None else meta.get("bodies") or []
    if rig is not None:
        if meta.get("cameras") != cams:
            r.errors.append(f"{seq_file}: 'cameras' {meta.get('cameras')!r} differ from the rig's {cams}")
        if "bodies" in meta and meta.get("bodies") != bodies:
            r.errors.append(f"{seq_file}: 'bodies' {meta.get('bodies')!r} differ from the rig's {bodies}")
    lidars = meta.get("lidars")
    if lidars is not None and (not isinstance(lidars, dict) or set(lidars) != set(bodies)):
        r.errors.append(f"{seq_file}: 'lidars' must map each body {bodies} to a LiDAR name, got {lidars!r}")
    # The folder listing against n_frames.
    frame_dirs = {p.name: p for p in seq_dir.iterdir() if p.is_dir() and p.name.isdigit()}
    if n is not None:
        expected = [fmt.frame_name(k) for k in range(n)]
        missing = [f for f in expected if f not in frame_dirs]
        if missing:
            r.errors.append(f"{seq_dir}: {len(missing)} of {n} frame folder(s) missing: {', '.join(missing[:8])}"
                            f"{' ...' if len(missing) > 8 else ''}")
        extra = sorted(set(frame_dirs) - set(expected))
        if extra:
            r.errors.append(f"{seq_dir}: frame folder(s) {', '.join(extra[:8])}{' ...' if len(extra) > 8 else ''} "
                            f"beyond n_frames={n} of {seq_file}")
        todo = [frame_dirs[f] for f in expected if f in frame_dirs]
    else:
        todo = [frame_dirs[k] for k in sorted(frame_dirs)]
    n_joints = len(rig.joints) if rig is not None else None
    last_t = None
    for frame_dir in todo:
        if not fmt.frame_complete(frame_dir):
            r.errors.append(f"{frame_dir}: incomplete frame (no {fmt.FRAME_JSON}; an interrupted copy? the "
                            f"generator removes and rewrites it)")
            continue
        t = _check_frame(frame_dir, cams, bodies, n_joints, (H, W) if H else None, scale, max_label, r)
        r.frames += 1
        if t is not None:
            if last_t is not None and not t > last_t:
                r.errors.append(f"{frame_dir / fmt.FRAME_JSON}: 'timestamp' {t} is not after the previous frame's "
                                f"{last_t}")
            last_t = t


def _check_frame(frame_dir: Path, cams, bodies, n_joints, size, depth_scale, max_label, r: Report) -> Optional[float]:
    path = frame_dir / fmt.FRAME_JSON
    meta = _try(r, fmt.read_json, path)
    if not isinstance(meta, dict):
        if meta is not None:
            r.errors.append(f"{path}: expected a JSON object")
        return None
    if meta.get("index") != int(frame_dir.name):
        r.errors.append(f"{path}: 'index' {meta.get('index')!r} differs from the folder's {int(frame_dir.name)}")
    t = meta.get("timestamp")
    if not _finite(t):
        r.errors.append(f"{path}: 'timestamp' must be a finite number of seconds, got {t!r}")
        t = None
    poses = meta.get("world_T_body")
    if not isinstance(poses, dict):
        r.errors.append(f"{path}: missing field 'world_T_body' (body name -> 4x4 pose)")
    else:
        for b in bodies:
            if b not in poses:
                r.errors.append(f"{path}: 'world_T_body' has no pose for body '{b}'")
            else:
                _try(r, fmt.pose, poses[b], path, f"world_T_body.{b}")
    if "articulation" not in meta:
        r.errors.append(f"{path}: missing field 'articulation'")
    elif n_joints is not None:
        _try(r, fmt.angles, meta["articulation"], path, n_joints)
    entries = meta.get("cameras")
    if not isinstance(entries, dict):
        r.errors.append(f"{path}: missing field 'cameras' (camera name -> files)")
        entries = {}
    for c in cams:
        e = entries.get(c)
        if not isinstance(e, dict) or "image" not in e:
            r.errors.append(f"{path}: no 'image' file for camera '{c}' in 'cameras'")
            continue
        files = [("image", fmt.read_image, ())]
        if "depth" in e:
            files.append(("depth", fmt.read_depth, (depth_scale,)))
        if "label" in e:
            files.append(("label", fmt.read_label, ()))
        if "prior" in e:
            pmax = e.get("prior_max")
            if not _finite(pmax) or pmax <= 0:
                r.errors.append(f"{path}: cameras.{c}.prior_max must be a finite number > 0, got {pmax!r}")
            else:
                files.append(("prior", fmt.read_prior, (float(pmax),)))
        for kind, reader, extra in files:
            f = frame_dir / str(e[kind])
            x = _try(r, reader, f, *extra)
            if x is None:
                continue
            if size is not None and tuple(x.shape[-2:]) != tuple(size):
                r.errors.append(f"{f}: image is {x.shape[-2]}x{x.shape[-1]} (HxW), expected {size[0]}x{size[1]} "
                                f"(image_size of sequence.json)")
            if kind == "label" and int(x.max()) > max_label:
                r.errors.append(f"{f}: label values must be 0-{max_label}, found {int(x.max())}")
    lid = meta.get("lidar")
    if not isinstance(lid, dict):
        r.errors.append(f"{path}: missing field 'lidar' (body name -> .npy file)")
    else:
        for b in bodies:
            if b not in lid:
                r.errors.append(f"{path}: 'lidar' has no sweep for body '{b}'")
                continue
            _check_lidar(frame_dir / str(lid[b]), r)
    return t


def _check_lidar(path: Path, r: Report) -> None:
    if not path.is_file():
        r.errors.append(f"{path}: missing file")
        return
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as e:
        r.errors.append(f"{path}: corrupt .npy ({type(e).__name__}: {e})")
        return
    if a.ndim != 2 or a.shape[1] < 3 or a.dtype.kind not in "fiu":
        r.errors.append(f"{path}: LiDAR array must have shape (P, 3) (x, y, z), got {a.shape} of {a.dtype}")
        return
    bad = int((~np.isfinite(a[:, :3]).all(axis=1)).sum())
    if bad == len(a):
        r.errors.append(f"{path}: all {len(a)} LiDAR points are NaN/inf")
    elif bad:
        r.warnings.append(f"{path}: {bad} of {len(a)} LiDAR points NaN/inf (no return; the readers drop them)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.data.check", description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="dataset folder (dataset.json, rig.json, sequence folders)")
    p.add_argument("--sequences", nargs="+", help="check only these sequences (default: all listed)")
    p.add_argument("--quiet", action="store_true", help="print problems only, no warnings")
    a = p.parse_args(argv)
    rep = check_dataset(a.root, a.sequences)
    for e in rep.errors:
        print(f"error: {e}")
    if not a.quiet:
        for w in rep.warnings:
            print(f"warning: {w}")
    print(f"{a.root}: {rep.frames} frame(s) checked, {len(rep.errors)} problem(s), {len(rep.warnings)} warning(s)")
    return 1 if rep.errors else 0


if __name__ == "__main__":
    sys.exit(main())
