"""The on-disk rig dataset format (``train/data/FORMAT.md``): writer and reader.

Every reader raises :class:`DatasetError` naming the file on a missing or corrupt file.
Frames are written into a temporary folder and renamed into place, so a frame folder
exists only when complete (``frame.json`` is written last, inside the temporary folder).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, Optional, Union

import numpy as np
import torch
from PIL import Image
from torch import Tensor

try:   # OpenCV's PNG decoder is faster than PIL's (train.experiments.data_bench); PIL stays the fallback
    import cv2
    cv2.setNumThreads(1)
except ImportError:   # pragma: no cover - opencv-python is in requirements.txt
    cv2 = None

FORMAT_NAME = "articu-rig-dataset"
FORMAT_VERSION = 1
DEPTH_SCALE = 256.0          # 16-bit depth PNG: value = round(depth_m * 256), 0 = no depth
PRIOR_LEVELS = 65535.0       # 16-bit prior PNG: value = round(prior / prior_max * 65535)
FRAME_JSON = "frame.json"
SEQUENCE_JSON = "sequence.json"
DATASET_JSON = "dataset.json"
RIG_JSON = "rig.json"
PNG_COMPRESS_LEVEL = 1       # fast zlib; PNG stays lossless
MAX_ARTICULATION = math.pi / 2   # |joint angle| in radians beyond which the two bodies would fold into each other
RIGID_TOL = 1e-4             # |R^T R - I|, |det R - 1| and the last row's deviation allowed in a stored pose

PathLike = Union[str, Path]


class DatasetError(ValueError):
    """A dataset file is missing or corrupt; the message names the file."""


def frame_name(index: int) -> str:
    return f"{index:06d}"


# ---------------------------------------------------------------- writing

def write_text_atomic(path: PathLike, text: str) -> None:
    """Written to a temporary file and renamed: a reader sees the old file or the new one."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json_atomic(path: PathLike, data: Dict[str, Any]) -> None:
    # allow_nan=False: a NaN or inf would write non-standard JSON that other readers reject
    write_text_atomic(path, json.dumps(data, indent=1, allow_nan=False))


def _png(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path, format="PNG", compress_level=PNG_COMPRESS_LEVEL)


def encode_image(image: Tensor) -> np.ndarray:
    """``(3, H, W)`` float in [0, 1] -> ``(H, W, 3)`` uint8 (round to nearest)."""
    return (image.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


def encode_depth(depth: Tensor) -> np.ndarray:
    """``(1, H, W)`` metres -> uint16 ``round(depth * DEPTH_SCALE)``; beyond 255.99 m or <= 0 -> 0."""
    d = depth[0].to(torch.float64) * DEPTH_SCALE
    d = torch.where((d > 0) & (d < 65535.5), d.round(), torch.zeros_like(d))
    return d.to(torch.int32).numpy().astype(np.uint16)


def write_frame(frame_dir: PathLike, meta: Dict[str, Any], images: Tensor, depth: Optional[Tensor],
                labels: Optional[Tensor], priors: Optional[Tensor], lidar: Dict[str, Tensor],
                camera_names, lidar_names: Dict[str, str]) -> None:
    """Write one frame atomically into ``frame_dir`` (must not exist).

    ``images (n_cams, 3, H, W)`` in [0, 1]; ``depth`` / ``priors (n_cams, 1, H, W)``;
    ``labels (n_cams, 1, H, W)`` uint8; ``lidar``: body name -> ``(P, 3)`` points in that body's
    LiDAR frame, saved as ``<lidar name>.npy``; ``meta``: the frame's JSON fields (poses,
    angle, timestamp), completed here with the file names."""
    frame_dir = Path(frame_dir)
    if frame_dir.exists():
        raise FileExistsError(f"{frame_dir}: frame folder exists already (remove_incomplete_frames clears "
                              f"incomplete ones)")
    tmp = frame_dir.with_name(f".tmp-{frame_dir.name}-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    cams: Dict[str, Dict[str, Any]] = {}
    pngs = []  # (path, array): encoded on a few threads (zlib releases the GIL)
    for i, name in enumerate(camera_names):
        entry: Dict[str, Any] = {"image": f"{name}.png"}
        pngs.append((tmp / entry["image"], encode_image(images[i])))
        if depth is not None:
            entry["depth"] = f"{name}_depth.png"
            pngs.append((tmp / entry["depth"], encode_depth(depth[i])))
        if labels is not None:
            entry["label"] = f"{name}_label.png"
            pngs.append((tmp / entry["label"], labels[i, 0].to(torch.uint8).numpy()))
        if priors is not None:
            pmax = float(priors[i].max().clamp(min=1e-12))
            entry["prior"] = f"{name}_prior.png"
            entry["prior_max"] = pmax
            q = (priors[i, 0].to(torch.float64) / pmax * PRIOR_LEVELS).round().clamp(0, PRIOR_LEVELS)
            pngs.append((tmp / entry["prior"], q.to(torch.int32).numpy().astype(np.uint16)))
        cams[name] = entry
    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        list(pool.map(lambda job: _png(*job), pngs))
    lid: Dict[str, str] = {}
    for body, pts in lidar.items():
        fname = f"{lidar_names[body]}.npy"
        np.save(tmp / fname, pts.to(torch.float32).numpy())
        lid[body] = fname
    meta = dict(meta, cameras=cams, lidar=lid)
    (tmp / FRAME_JSON).write_text(json.dumps(meta, indent=1, allow_nan=False))
    os.rename(tmp, frame_dir)  # atomic: the frame appears complete or not at all


def frame_complete(frame_dir: PathLike) -> bool:
    return (Path(frame_dir) / FRAME_JSON).is_file()


def remove_stale_temporaries(seq_dir: PathLike) -> int:
    """Delete temporary frames and JSON files left by interrupted writers (one generator writes a
    folder at a time); returns how many."""
    n = 0
    for p in list(Path(seq_dir).glob(".tmp-*")) + list(Path(seq_dir).glob(".*.tmp-*")):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        n += 1
    return n


def incomplete_frames(seq_dir: PathLike):
    """Frame folders (6-digit names) without ``frame.json``: an interrupted copy or move."""
    return sorted(p for p in Path(seq_dir).iterdir()
                  if p.is_dir() and p.name.isdigit() and not frame_complete(p)) if Path(seq_dir).is_dir() else []


def remove_incomplete_frames(seq_dir: PathLike) -> int:
    """Delete incomplete frame folders (the generator writes them again); returns how many."""
    frames = incomplete_frames(seq_dir)
    for p in frames:
        shutil.rmtree(p)
    return len(frames)


# ---------------------------------------------------------------- reading

def read_json(path: PathLike) -> Dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: corrupt JSON ({e})") from e


def _read_png(path: Path, modes) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode not in modes:
                raise DatasetError(f"{path}: PNG mode {im.mode}, expected one of {', '.join(modes)}")
            return np.array(im)
    except DatasetError:
        raise
    except Exception as e:  # PIL raises several types (UnidentifiedImageError, OSError, SyntaxError...)
        raise DatasetError(f"{path}: corrupt or unreadable image ({type(e).__name__}: {e})") from e


def _read_cv2(path: Path, dtype, channels) -> Optional[np.ndarray]:
    """``path`` decoded by OpenCV if it is a ``dtype`` image with one of ``channels`` (RGB order);
    None for anything else (unreadable, other depth or layout): PIL then reads it or names the error."""
    if cv2 is None:
        return None
    a = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)   # UNCHANGED: no EXIF rotation, no conversion
    if a is None or a.dtype != dtype or (a.shape[2] if a.ndim == 3 else 1) not in channels:
        return None
    if a.ndim == 3:
        a = a[..., 2::-1] if a.shape[2] == 3 else a[..., [2, 1, 0]]   # BGR(A) -> RGB
    return a


def read_image_u8(path: PathLike) -> Tensor:
    """``(3, H, W)`` uint8 from an 8-bit RGB (or grey) PNG / JPEG."""
    path = Path(path)
    a = _read_cv2(path, np.uint8, (1, 3, 4)) if path.is_file() else None
    if a is None:
        a = _read_png(path, ("RGB", "L", "RGBA"))
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, -1)
    return torch.from_numpy(a[..., :3].copy()).permute(2, 0, 1)


def read_image(path: PathLike) -> Tensor:
    """``(3, H, W)`` float32 in [0, 1] from an 8-bit RGB (or grey) PNG / JPEG."""
    return read_image_u8(path).float() / 255.0


def _read_u16(path: PathLike) -> np.ndarray:
    path = Path(path)
    a = _read_cv2(path, np.uint16, (1,)) if path.is_file() else None
    return a if a is not None else _read_png(path, ("I;16", "I;16B", "I", "I;16L"))


def read_depth(path: PathLike, scale: float = DEPTH_SCALE) -> Tensor:
    """``(1, H, W)`` float32 metres from a 16-bit depth PNG (0 = no depth)."""
    a = _read_u16(path)
    return torch.from_numpy(a.astype(np.float32))[None] / float(scale)


def read_label(path: PathLike) -> Tensor:
    """``(1, H, W)`` uint8 labels."""
    path = Path(path)
    a = _read_cv2(path, np.uint8, (1,)) if path.is_file() else None   # a palette PNG goes to PIL
    return torch.from_numpy((a if a is not None else _read_png(path, ("L", "P"))).copy())[None]


def read_prior_levels(path: PathLike) -> np.ndarray:
    """``(H, W)`` the 16-bit prior PNG's integer levels, as stored."""
    return _read_u16(path)


def prior_from_levels(levels: np.ndarray, prior_max) -> Tensor:
    """Float32 prior from its stored levels (:func:`read_prior_levels`): ``(H, W)`` levels and
    one ``prior_max`` give ``(1, H, W)``; ``(N, H, W)`` levels and N of them ``(N, 1, H, W)``."""
    scale = torch.tensor(prior_max, dtype=torch.float64) / PRIOR_LEVELS
    x = torch.from_numpy(levels.astype(np.float32))
    if levels.ndim == 2:
        return x[None] * scale.to(torch.float32)
    return (x * scale.to(torch.float32).view(-1, 1, 1))[:, None]


def read_prior(path: PathLike, prior_max: float) -> Tensor:
    return prior_from_levels(read_prior_levels(path), prior_max)


# Points dropped by the LiDAR readers (NaN / inf coordinates: "no return" in many exports), per file.
DROPPED_POINTS: Dict[str, int] = {}
_warned_drop = False


def finite_points(xyz: np.ndarray, path: PathLike) -> np.ndarray:
    """``xyz (P, 3)`` without the rows holding a NaN or inf (real exports mark "no return" so);
    the count goes to :data:`DROPPED_POINTS` and a warning (once per process)."""
    global _warned_drop
    ok = np.isfinite(xyz).all(axis=1)
    n = int(ok.size - ok.sum())
    if n == 0:
        return xyz
    DROPPED_POINTS[str(path)] = n
    if not _warned_drop:
        _warned_drop = True
        warnings.warn(f"{path}: dropped {n} of {ok.size} LiDAR points with NaN/inf coordinates (no return); "
                      f"later files are counted in train.data.format.DROPPED_POINTS without a warning",
                      RuntimeWarning, stacklevel=3)
    return xyz[ok]


def read_lidar(path: PathLike) -> Tensor:
    """``(P, 3)`` float32 points (``.npy`` of shape (P, >=3); extra columns are ignored). Rows with a
    NaN or inf coordinate (no return) are dropped: :func:`finite_points`."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as e:
        raise DatasetError(f"{path}: corrupt .npy ({type(e).__name__}: {e})") from e
    if a.ndim != 2 or a.shape[1] < 3 or a.dtype.kind not in "fiu":
        raise DatasetError(f"{path}: LiDAR array must have shape (P, 3) (x, y, z in the body's LiDAR frame), "
                           f"got {a.shape} of {a.dtype}")
    return torch.from_numpy(np.ascontiguousarray(finite_points(a[:, :3], path), dtype=np.float32))


def field(meta: Dict[str, Any], key: str, path: PathLike):
    """``meta[key]`` or a :class:`DatasetError` naming the file and the field."""
    try:
        return meta[key]
    except (KeyError, TypeError):
        raise DatasetError(f"{path}: missing field '{key}'") from None


def pose(meta_value, path: PathLike, what: str) -> Tensor:
    try:
        T = torch.tensor(meta_value, dtype=torch.float64)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: '{what}' is not a 4x4 matrix ({e})") from e
    if T.shape != (4, 4) or not torch.isfinite(T).all():
        raise DatasetError(f"{path}: '{what}' must be a finite 4x4 matrix, got shape {tuple(T.shape)}"
                           f"{'' if T.shape != (4, 4) else ' with NaN/inf entries'}")
    err = rigid_error(T)
    if err > RIGID_TOL:
        raise DatasetError(f"{path}: '{what}' must be a rigid transform (orthonormal rotation with det +1, last row "
                           f"0 0 0 1); it is off by {err:.3g} (tolerance {RIGID_TOL})")
    return T


def rigid_error(T: Tensor) -> float:
    """The largest of ``|R^T R - I|``, ``|det R - 1|`` and the last row's deviation from ``0 0 0 1``."""
    T = T.to(torch.float64)
    R = T[:3, :3]
    e1 = float((R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max())
    e2 = abs(float(torch.linalg.det(R)) - 1.0)
    e3 = float((T[3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)).abs().max())
    return max(e1, e2, e3)


def angles(meta_value, path: PathLike, n_joints: int) -> Tensor:
    """``(n_joints,)`` float64 articulation angles of a frame file, checked: a list of that many
    finite numbers within +-:data:`MAX_ARTICULATION` radians."""
    try:
        a = torch.tensor(meta_value, dtype=torch.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: 'articulation' must be a list of {n_joints} angle(s) in radians ({e})") from e
    if a.numel() != n_joints:
        raise DatasetError(f"{path}: 'articulation' must list {n_joints} angle(s), got {a.numel()}")
    if not torch.isfinite(a).all():
        raise DatasetError(f"{path}: 'articulation' must be finite, got {a.tolist()}")
    if (a.abs() > MAX_ARTICULATION).any():
        raise DatasetError(f"{path}: 'articulation' {a.tolist()} is beyond +-{MAX_ARTICULATION:.4f} rad (90 deg); "
                           f"the angles are in radians (degrees given?)")
    return a
