"""Depth, normals and point clouds of a trained model on new images: ``python -m train.predict``.

    python -m train.predict --checkpoint RUN/checkpoints/last.pt --input INPUT --out DIR [--video]

``INPUT`` is either a dataset in the project's on-disk format (``train/data/FORMAT.md``: a folder
with ``dataset.json``; its own ``rig.json`` and per-frame articulation are used), or a folder of
images per camera, ``INPUT/<camera>/<frame>.png`` (or ``.jpg``), one folder per camera of the
checkpoint's rig, the same frame names in each; their articulation (radians, one angle per joint)
comes from ``INPUT/articulation.json`` (``{"<frame>": [angle, ...]}``) or ``--articulation``, else 0.
Images are resized to the network resolution (the checkpoint's ``data.height`` x ``data.width``
unless ``--height`` / ``--width``); the intrinsics are the rig's rescaled to it.

Written per frame, under ``DIR/<sequence>/<frame>/`` (dataset) or ``DIR/<frame>/`` (folder):

* ``<camera>_depth.npy``: float32 ``(H, W)`` metric z-depth in metres;
* ``<camera>_depth.png``: 16-bit grey, millimetres (0: no depth or beyond 65.535 m);
* ``<camera>_depth_color.png``: inverse depth colourised (near = bright); ``<camera>_normals.png``:
  the normals of the depth (``articu_ops.depth_to_normals``) as ``(n + 1) / 2``;
* ``points.ply``: binary PLY (float x, y, z; uchar red, green, blue) of every camera's pixels with
  ``0 < depth <= --max-depth`` in the vehicle frame (body 0's LiDAR frame: x forward, y left,
  z up); the other bodies' cameras are placed through the articulation
  (``articu_ops.poses.body_poses``), as the training loader does.

and ``DIR/predict.json`` (settings and frame list; a folder of other settings is refused), ``DIR/mosaic.mp4`` with ``--video`` (per frame
the camera images above their colourised depth; OpenCV). Every file is written to a temporary
name and renamed into place; frames whose outputs all exist are skipped, so an interrupted run
resumes with the same command and ends with the same files. Bad input (a missing camera, images
of mixed sizes, an unreadable image, a checkpoint of another rig) is refused before anything of
that frame is written, with the file and what was expected.
"""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from articu_ops.rig import Rig, RigError
from train.data import format as fmt
from train.data.adapters.base import image_size
from train.data.format import DatasetError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MM_PER_M = 1000.0
PLY_NAME = "points.ply"
VIDEO_NAME = "mosaic.mp4"
SUMMARY_NAME = "predict.json"

PathLike = Union[str, Path]


@dataclass
class Frame:
    """One frame of the input: where its outputs go, its image per camera, its articulation."""
    key: str                          # output folder relative to the output root
    images: List[Path]                # one per camera, rig order
    angle: Tensor                     # (n_joints,) radians, float64
    meta: Dict[str, Any] = field(default_factory=dict)   # frame.json of a dataset frame
    folder: Optional[Path] = None     # the dataset frame's folder


@dataclass
class Source:
    rig: Rig
    frames: List[Frame]
    size: Tuple[int, int]             # stored image size (H, W)
    kind: str                         # "dataset" | "folder"


# ---------------------------------------------------------------- input

def _check_sizes(frames: Sequence[Frame], expected: Optional[Tuple[int, int]] = None) -> Tuple[int, int]:
    """Every image of every frame has one size (``expected`` if given, else the first image's)."""
    first = None
    for fr in frames:
        for p in fr.images:
            hw = image_size(p, "an 8-bit RGB PNG or JPEG")
            if expected is None:
                expected, first = hw, p
            if hw != expected:
                where = f"the size of {first}" if first is not None else "the sequence's image_size"
                raise DatasetError(f"{p}: image is {hw[1]}x{hw[0]} (WxH), expected {expected[1]}x{expected[0]} "
                                   f"({where}); all cameras' images must have one size")
    if expected is None:
        raise DatasetError("no frames in the input")
    return expected


def dataset_source(root: PathLike) -> Source:
    """Frames of every sequence of an on-disk rig dataset (train/data/FORMAT.md)."""
    root = Path(root)
    ds_file = root / fmt.DATASET_JSON
    ds = fmt.read_json(ds_file)
    if fmt.field(ds, "format", ds_file) != fmt.FORMAT_NAME:
        raise DatasetError(f"{ds_file}: 'format' must be '{fmt.FORMAT_NAME}', got {ds.get('format')!r}")
    rig_file = root / fmt.field(ds, "rig", ds_file)
    if not rig_file.is_file():
        raise DatasetError(f"{rig_file}: missing file (the rig of {ds_file})")
    try:
        rig = Rig.from_json(rig_file)
    except RigError as e:
        raise DatasetError(str(e)) from e
    frames: List[Frame] = []
    size = None
    for name in fmt.field(ds, "sequences", ds_file):
        seq_file = root / name / fmt.SEQUENCE_JSON
        meta = fmt.read_json(seq_file)
        cams = list(fmt.field(meta, "cameras", seq_file))
        if cams != list(rig.camera_names):
            raise DatasetError(f"{seq_file}: cameras {cams} differ from the rig's {list(rig.camera_names)} ({rig_file})")
        im = fmt.field(meta, "image_size", seq_file)
        seq_size = (int(im["height"]), int(im["width"]))
        if size is not None and seq_size != size:
            raise DatasetError(f"{seq_file}: image_size {seq_size[1]}x{seq_size[0]} (WxH), expected {size[1]}x{size[0]} "
                               f"as the other sequences")
        size = seq_size
        seq_frames = []
        for k in range(int(fmt.field(meta, "n_frames", seq_file))):
            fdir = root / name / fmt.frame_name(k)
            if not fmt.frame_complete(fdir):
                raise DatasetError(f"{fdir}: frame folder missing or incomplete (no {fmt.FRAME_JSON}); expected frames "
                                   f"0..{int(meta['n_frames']) - 1} of {seq_file}")
            fj = fdir / fmt.FRAME_JSON
            fm = fmt.read_json(fj)
            entries = fmt.field(fm, "cameras", fj)
            files = []
            for c in rig.camera_names:
                if c not in entries or "image" not in entries[c]:
                    raise DatasetError(f"{fj}: no image for camera '{c}' (expected one per camera: "
                                       f"{', '.join(rig.camera_names)})")
                files.append(fdir / entries[c]["image"])
            angle = torch.tensor(fmt.field(fm, "articulation", fj), dtype=torch.float64).reshape(-1)
            if angle.numel() != len(rig.joints):
                raise DatasetError(f"{fj}: 'articulation' must list {len(rig.joints)} angle(s), got {angle.numel()}")
            seq_frames.append(Frame(f"{name}/{fmt.frame_name(k)}", files, angle, fm, fdir))
        _check_sizes(seq_frames, seq_size)
        frames += seq_frames
    if not frames:
        raise DatasetError(f"{ds_file}: the dataset has no frames")
    return Source(rig, frames, size, "dataset")


def folder_source(root: PathLike, rig: Rig, articulation: Optional[Sequence[float]] = None) -> Source:
    """Frames of a folder of images per camera: ``root/<camera>/<frame>.<png|jpg>``."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such folder (expected a dataset with {fmt.DATASET_JSON} or one folder of "
                           f"images per camera: {', '.join(rig.camera_names)})")
    per_cam: Dict[str, Dict[str, Path]] = {}
    for c in rig.camera_names:
        d = root / c
        if not d.is_dir():
            raise DatasetError(f"{d}: missing camera folder (rig '{rig.name}' expects one folder per camera: "
                               f"{', '.join(rig.camera_names)})")
        per_cam[c] = {p.stem: p for p in sorted(d.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()}
    stems = sorted(set().union(*(set(v) for v in per_cam.values())))
    if not stems:
        raise DatasetError(f"{root}: no images ({', '.join(IMAGE_SUFFIXES)}) in the camera folders")
    for s in stems:
        have = [c for c in rig.camera_names if s in per_cam[c]]
        for c in rig.camera_names:
            if s not in per_cam[c]:
                raise DatasetError(f"{root / c / (s + '.png')}: missing image of frame '{s}' for camera '{c}' "
                                   f"(cameras {', '.join(have)} have it; every camera needs every frame)")
    n_j = len(rig.joints)
    angles: Dict[str, Tensor] = {}
    art_file = root / "articulation.json"
    if art_file.is_file():
        table = fmt.read_json(art_file)
        for s in stems:
            if s not in table:
                raise DatasetError(f"{art_file}: no articulation for frame '{s}' (expected {n_j} angle(s) in radians)")
            a = torch.tensor(table[s], dtype=torch.float64).reshape(-1)
            if a.numel() != n_j:
                raise DatasetError(f"{art_file}: frame '{s}' lists {a.numel()} angle(s), rig '{rig.name}' has {n_j} joint(s)")
            angles[s] = a
    else:
        a = torch.zeros(n_j, dtype=torch.float64) if articulation is None else \
            torch.tensor(list(articulation), dtype=torch.float64).reshape(-1)
        if a.numel() != n_j:
            raise ValueError(f"articulation: rig '{rig.name}' has {n_j} joint(s), got {a.numel()} angle(s)")
        angles = {s: a for s in stems}
    frames = [Frame(s, [per_cam[c][s] for c in rig.camera_names], angles[s]) for s in stems]
    size = _check_sizes(frames)
    if not art_file.is_file() and articulation is None and n_j:
        warnings.warn(f"{root}: no articulation.json and no --articulation: the other bodies' cameras are placed "
                      f"at zero articulation", stacklevel=3)
    return Source(rig, frames, size, "folder")


def open_source(path: PathLike, rig: Optional[Rig], articulation=None) -> Source:
    path = Path(path)
    if (path / fmt.DATASET_JSON).is_file():
        return dataset_source(path)
    if rig is None:
        raise ValueError(f"{path}: a folder of images per camera needs the rig (the checkpoint's)")
    return folder_source(path, rig, articulation)


# ---------------------------------------------------------------- model

class CheckpointDepth:
    """Depth of a trained :class:`train.nets.SurroundModel`'s depth network: ``(images (n, 3, H, W),
    K (n, 3, 3), frame) -> depth (n, 1, H, W)`` metres."""

    def __init__(self, model, device):
        self.model, self.device = model.eval(), torch.device(device)

    @torch.no_grad()
    def __call__(self, images: Tensor, K: Tensor, frame: Frame) -> Tensor:
        net = self.model.depth_net
        disp = net(images.to(self.device).float())[0]
        return net.depth(disp.float(), K.to(self.device).float(), images.shape[-1]).cpu()


def pick_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"--device {device}: no CUDA device is visible (use --device auto or cpu)")
    return torch.device(device)


# ---------------------------------------------------------------- writers (atomic)

def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}{path.suffix}")


def _atomic(path: Path, write: Callable[[Path], None]) -> None:
    tmp = _tmp(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def remove_temporaries(folder: Path) -> None:
    """Temporaries of a writer that was killed (``.<name>.tmp-<pid>...``)."""
    if folder.is_dir():
        for p in folder.glob(".*.tmp-*"):
            if p.is_file():
                p.unlink()


def write_npy(path: Path, array: np.ndarray) -> None:
    def w(tmp: Path):
        with open(tmp, "wb") as f:
            np.save(f, array)
    _atomic(path, w)


def write_png(path: Path, array: np.ndarray) -> None:
    """``(H, W)`` uint8 / uint16 or ``(H, W, 3)`` uint8 as PNG."""
    from PIL import Image
    _atomic(path, lambda tmp: Image.fromarray(array).save(tmp, format="PNG", compress_level=fmt.PNG_COMPRESS_LEVEL))


def rgb8(image: Tensor) -> np.ndarray:
    """``(3, H, W)`` floats in [0, 1] -> ``(H, W, 3)`` uint8."""
    return (image.detach().float().cpu().clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


def depth_mm(depth: Tensor) -> np.ndarray:
    """``(H, W)`` metres -> uint16 millimetres; 0 where not finite, <= 0 or beyond 65.535 m."""
    d = depth.detach().double().cpu() * MM_PER_M
    d = torch.where(torch.isfinite(d) & (d > 0) & (d < 65535.5), d.round(), torch.zeros_like(d))
    return d.to(torch.int32).numpy().astype(np.uint16)


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY: float32 x, y, z and uint8 red, green, blue per vertex."""
    n = int(points.shape[0])
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\ncomment articu_ops predict: vehicle frame (x forward, y left, "
              f"z up), metres\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")

    def w(tmp: Path):
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(rec.tobytes())
    _atomic(path, w)


def read_ply(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """The points ``(N, 3)`` float32 and colours ``(N, 3)`` uint8 of a PLY written by :func:`write_ply`."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = next(int(l.split()[-1]) for l in data[:end].decode("ascii").splitlines() if l.startswith("element vertex"))
    rec = np.frombuffer(data[end:], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
                        count=n)
    return np.stack([rec["x"], rec["y"], rec["z"]], 1), np.stack([rec["r"], rec["g"], rec["b"]], 1)


# ---------------------------------------------------------------- geometry

def vehicle_T_cameras(rig: Rig, angle: Tensor) -> Tensor:
    """``(n_cams, 4, 4)`` float64 camera -> vehicle (body 0 LiDAR) poses at the articulation ``angle``."""
    from articu_ops.poses import body_poses
    ref_T_body = body_poses(rig, angle.to(torch.float64)[None])[0]            # (n_bodies, 4, 4)
    return ref_T_body[rig.cam_body()] @ rig.E(torch.float64)


def lift(depth: Tensor, K: Tensor, cam_T: Tensor, max_depth: float) -> Tuple[Tensor, Tensor]:
    """Points ``(P, 3)`` float64 in the vehicle frame of one camera's ``depth (H, W)`` and their
    flat pixel indices, for ``0 < depth <= max_depth``."""
    H, W = depth.shape
    d = depth.double().flatten()
    keep = (torch.isfinite(d) & (d > 0) & (d <= max_depth)).nonzero().flatten()
    v, u = keep // W, keep % W
    pix = torch.stack([u.double(), v.double(), torch.ones_like(u, dtype=torch.float64)], -1)
    P = (pix @ torch.linalg.inv(K.double()).T) * d[keep, None]
    return P @ cam_T[:3, :3].T + cam_T[:3, 3], keep


# ---------------------------------------------------------------- predict

def frame_outputs(rig: Rig) -> List[str]:
    names = []
    for c in rig.camera_names:
        names += [f"{c}_depth.npy", f"{c}_depth.png", f"{c}_depth_color.png", f"{c}_normals.png"]
    return names + [PLY_NAME]


def load_images(frame: Frame, height: int, width: int) -> Tensor:
    """``(n_cams, 3, height, width)`` of a frame, resized as the training loader resizes."""
    from train.data.loader import resize
    imgs = torch.stack([fmt.read_image(p) for p in frame.images])
    return resize(imgs, height, width, "bilinear").clamp(0, 1)


def predict(source: PathLike, out: PathLike, model: Optional[Callable] = None, checkpoint: Optional[PathLike] = None,
            rig: Optional[Rig] = None, height: Optional[int] = None, width: Optional[int] = None,
            device: str = "auto", articulation: Optional[Sequence[float]] = None, max_depth: float = 100.0,
            video: bool = False, fps: float = 10.0, progress: bool = True) -> Dict[str, Any]:
    """Predict every frame of ``source`` into ``out`` (see the module docstring); returns the summary.

    ``checkpoint``: a training checkpoint (its rig, model configuration and resolution), or
    ``model``: any callable ``(images (n, 3, H, W) in [0, 1], K (n, 3, 3), frame) -> depth (n, 1, H, W)``
    with ``rig`` (needed for a folder of images). The frames' outputs that all exist are kept."""
    from train.progress import Progress
    from train import vis as V
    import articu_ops

    if (model is None) == (checkpoint is None):
        raise ValueError("predict: pass exactly one of 'checkpoint' and 'model'")
    if max_depth <= 0:
        raise ValueError(f"predict: 'max_depth' must be positive, got {max_depth}")
    dev = pick_device(device)
    trained_rig = rig
    if checkpoint is not None:
        from train.checkpoint import load_model
        net, cfg = load_model(str(checkpoint), device=dev)
        trained_rig = net.rig
        model = CheckpointDepth(net, dev)
        height, width = height or cfg.data.height, width or cfg.data.width
    src = open_source(source, trained_rig, articulation)
    if trained_rig is not None and src.kind == "dataset":
        from train.checkpoint import check_same_rig
        check_same_rig(trained_rig, src.rig, checkpoint or "model")
    rig = src.rig
    H, W = int(height or src.size[0]), int(width or src.size[1])
    if H <= 0 or W <= 0:
        raise ValueError(f"predict: 'height' and 'width' must be positive, got {H} x {W}")
    K = rig.intrinsics(H, W, torch.float64)
    K_inv = torch.linalg.inv(K).float()
    names = rig.camera_names
    out = Path(out)
    expected = frame_outputs(rig)
    summary = {"source": str(Path(source).resolve()),
               "checkpoint": None if checkpoint is None else str(Path(checkpoint).resolve()),
               "rig": rig.name, "cameras": list(names), "height": H, "width": W, "max_depth": max_depth,
               "frames": [fr.key for fr in src.frames], "files_per_frame": expected,
               "vehicle_frame": f"body '{rig.bodies[0].name}' LiDAR frame (x forward, y left, z up)"}
    check_settings(out / SUMMARY_NAME, summary)
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)
    fmt.write_json_atomic(out / SUMMARY_NAME, summary)     # first: a resumed run checks its settings against it
    bar = Progress(len(src.frames), "frames", progress)
    computed = 0
    for fr in src.frames:
        fdir = out / fr.key
        remove_temporaries(fdir)
        if all((fdir / n).is_file() for n in expected):
            bar.update(note="kept")
            continue
        images = load_images(fr, H, W)
        depth = model(images, K.float(), fr)
        if not torch.is_tensor(depth) or tuple(depth.shape) != (len(names), 1, H, W):
            raise ValueError(f"predict: the model returned {tuple(getattr(depth, 'shape', ()))} for frame {fr.key}, "
                             f"expected ({len(names)}, 1, {H}, {W})")
        depth = depth.detach().float().cpu()
        normals = articu_ops.depth_to_normals(depth, K_inv)
        cam_T = vehicle_T_cameras(rig, fr.angle)
        pts, cols = [], []
        for c in range(len(names)):
            P, keep = lift(depth[c, 0], K[c], cam_T[c], max_depth)
            pts.append(P)
            cols.append(images[c].flatten(1)[:, keep].T)
        points = torch.cat(pts).float().numpy()
        colors = (torch.cat(cols).clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
        fdir.mkdir(parents=True, exist_ok=True)
        for c, name in enumerate(names):
            write_npy(fdir / f"{name}_depth.npy", depth[c, 0].numpy())
            write_png(fdir / f"{name}_depth.png", depth_mm(depth[c, 0]))
            write_png(fdir / f"{name}_depth_color.png", rgb8(V.disparity_colors(depth[c:c + 1])[0]))
            write_png(fdir / f"{name}_normals.png", rgb8(V.normal_colors(normals[c:c + 1])[0]))
        write_ply(fdir / PLY_NAME, points, colors)   # last: a frame with its cloud is complete
        computed += 1
        bar.update()
    bar.close()
    if video:
        if computed or not (out / VIDEO_NAME).is_file():
            write_video(out / VIDEO_NAME, src, out, H, W, fps)
    return summary


SETTINGS = ("source", "checkpoint", "rig", "cameras", "height", "width", "max_depth")


def check_settings(path: Path, summary: Dict[str, Any]) -> None:
    """An output folder holds one prediction: refuse to mix frames of other settings into it."""
    if not path.is_file():
        return
    old = fmt.read_json(path)
    diff = [k for k in SETTINGS if old.get(k) != summary[k]]
    if diff:
        raise ValueError(f"{path}: the output folder holds a prediction with other settings ("
                         + ", ".join(f"{k}: {old.get(k)!r} here, {summary[k]!r} now" for k in diff)
                         + "); use another --out or delete it")


def mosaic(images: Tensor, colors: Tensor) -> np.ndarray:
    """The cameras' images above their colourised depth, ``(H', W', 3)`` uint8 RGB."""
    from train import vis as V
    n = images.shape[0]
    ncol = n if n <= 5 else (n + 1) // 2
    top, bottom = V.grid(images, ncol), V.grid(colors, ncol)
    return rgb8(torch.cat([top, bottom], 1))


def write_video(path: Path, src: Source, out: Path, H: int, W: int, fps: float) -> None:
    """MP4 (``mp4v``) of every frame's mosaic, in input order."""
    try:
        import cv2
    except ImportError as e:
        raise RuntimeError("--video needs OpenCV (pip install opencv-python-headless)") from e
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.mp4")
    writer = None
    try:
        for fr in src.frames:
            images = load_images(fr, H, W)
            colors = torch.stack([fmt.read_image(out / fr.key / f"{c}_depth_color.png") for c in src.rig.camera_names])
            frame = mosaic(images, colors)
            if writer is None:
                writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps),
                                         (frame.shape[1], frame.shape[0]))
                if not writer.isOpened():
                    raise RuntimeError(f"{path}: OpenCV cannot open an mp4v video writer")
            writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        writer.release()
        writer = None
        os.replace(tmp, path)
    finally:
        if writer is not None:
            writer.release()
        if tmp.exists():
            tmp.unlink()


# ---------------------------------------------------------------- CLI

def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.predict", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--checkpoint", required=True, help="training checkpoint (RUN/checkpoints/last.pt)")
    p.add_argument("--input", required=True, help="dataset folder (dataset.json) or folder of images per camera")
    p.add_argument("--out", required=True, help="output folder (created; resumed if it exists)")
    p.add_argument("--device", default="auto", help="auto (GPU if visible) | cpu | cuda | cuda:N")
    p.add_argument("--height", type=int, help="network input height (default: the checkpoint's data.height)")
    p.add_argument("--width", type=int, help="network input width (default: the checkpoint's data.width)")
    p.add_argument("--articulation", type=float, nargs="+", metavar="RAD",
                   help="articulation angle(s) of an image folder without articulation.json (radians)")
    p.add_argument("--max-depth", type=float, default=100.0, help="farthest depth kept in the point clouds (m)")
    p.add_argument("--video", action="store_true", help="also write mosaic.mp4 (OpenCV)")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of the video")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        s = predict(args.input, args.out, checkpoint=args.checkpoint, height=args.height, width=args.width,
                    device=args.device, articulation=args.articulation, max_depth=args.max_depth, video=args.video,
                    fps=args.fps, progress=not args.quiet)
    except (DatasetError, FileNotFoundError, ValueError, RigError) as e:
        print(f"predict: error: {e}", file=sys.stderr)
        return 2
    print(f"predict: {len(s['frames'])} frame(s) of {s['rig']} at {s['height']}x{s['width']} in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
