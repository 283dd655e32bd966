"""KITTI raw adapter: monocular temporal samples (``n_cams = 1``) of the raw recordings, and
the standard scale-ambiguous evaluation (:data:`train.data.adapters.evaluation.KITTI_EIGEN`:
median scaling, 80 m cap, Garg crop).

Layout read (the raw data's own)::

    ROOT/2011_09_26/calib_cam_to_cam.txt     P_rect_02 / P_rect_03 (3x4), R_rect_00 (3x3)
    ROOT/2011_09_26/calib_velo_to_cam.txt    R (3x3), T (3): Velodyne -> unrectified camera 0
    ROOT/2011_09_26/calib_imu_to_velo.txt    R, T: IMU -> Velodyne (for the OXTS poses)
    ROOT/2011_09_26/2011_09_26_drive_0001_sync/
        image_02/data/0000000000.png        left colour camera ("l"), image_03 right ("r")
        velodyne_points/data/0000000000.bin float32 (P, 4) x, y, z, reflectance
        oxts/data/0000000000.txt            lat lon alt roll pitch yaw ... (GPS / IMU)

Split files (Eigen et al.'s, as distributed with monocular depth code) list
``<date>/<drive> <frame> <l|r>`` per line. Geometry: the rectified camera sees a Velodyne point
``x`` at ``P_rect (R_rect_00 velo_to_cam x)``, so ``K = P_rect[:, :3]`` and
``cam_T_velo = [I | K^-1 P_rect[:, 3]] R_rect_00 velo_to_cam``. Poses: the OXTS pose of the
devkit (Mercator projection with the scale of the drive's first frame, ``R = Rz(yaw) Ry(pitch)
Rx(roll)``) of the IMU, moved to the Velodyne frame (the body frame) by ``calib_imu_to_velo``.
"""
from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from articu_ops.poses import rigid_inverse
from train.data.adapters.base import Frame, OneBodyDataset, image_size, read_float32_points, rigid
from train.data.format import DatasetError
from train.data.loader import ColourAugment

EARTH_RADIUS = 6378137.0      # metres (the devkit's Mercator sphere)
CAMERA_HEIGHT = 1.65          # metres, KITTI's colour cameras over the ground (sensor setup)
SIDES = {"l": ("image_02", "P_rect_02"), "r": ("image_03", "P_rect_03")}


def read_calib(path: Path) -> Dict[str, np.ndarray]:
    """``key: numbers`` lines of a KITTI calibration file (non-numeric lines, e.g. calib_time, skipped)."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    out: Dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            continue
    return out


def _entry(calib: Dict[str, np.ndarray], key: str, n: int, path: Path) -> np.ndarray:
    if key not in calib:
        raise DatasetError(f"{path}: missing entry '{key}'")
    if calib[key].size != n:
        raise DatasetError(f"{path}: entry '{key}' must have {n} numbers, got {calib[key].size}")
    return calib[key]


def _rt(path: Path) -> Tensor:
    c = read_calib(path)
    return rigid(torch.from_numpy(_entry(c, "R", 9, path).reshape(3, 3)), _entry(c, "T", 3, path))


@lru_cache(maxsize=64)
def camera_calibration(date_dir: Path, side: str = "l") -> Tuple[Tensor, Tensor]:
    """``K (3, 3)`` and ``cam_T_velo (4, 4)`` of the rectified colour camera ``side``."""
    path = date_dir / "calib_cam_to_cam.txt"
    c = read_calib(path)
    P = torch.from_numpy(_entry(c, SIDES[side][1], 12, path).reshape(3, 4))
    R_rect = rigid(torch.from_numpy(_entry(c, "R_rect_00", 9, path).reshape(3, 3)), [0, 0, 0])
    K = P[:, :3].clone()
    offset = rigid(torch.eye(3, dtype=torch.float64), torch.linalg.solve(K, P[:, 3]))
    return K, offset @ R_rect @ _rt(date_dir / "calib_velo_to_cam.txt")


def read_oxts(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        v = np.array([float(x) for x in path.read_text().split()], dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"{path}: OXTS record is not numbers ({e})") from e
    if v.size < 6 or not np.isfinite(v[:6]).all():
        raise DatasetError(f"{path}: OXTS record needs at least 6 finite numbers (lat lon alt roll pitch yaw), "
                           f"got {v.size}")
    return v


def oxts_pose(record: np.ndarray, scale: float) -> Tensor:
    """``world_T_imu (4, 4)`` of one OXTS record (devkit convention)."""
    lat, lon, alt, roll, pitch, yaw = record[:6]
    t = [scale * EARTH_RADIUS * math.radians(lon),
         scale * EARTH_RADIUS * math.log(math.tan(math.radians(90 + lat) / 2)), alt]
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    Rx = torch.tensor([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=torch.float64)
    Ry = torch.tensor([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=torch.float64)
    Rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=torch.float64)
    return rigid(Rz @ Ry @ Rx, t)


def read_velodyne(path: Path) -> Tensor:
    """``(P, 3)`` float32 points of a Velodyne ``.bin`` (float32 x, y, z, reflectance)."""
    return read_float32_points(path, ("x", "y", "z", "reflectance"), "Velodyne scan")


def read_split(path: Path) -> List[Tuple[str, int, str]]:
    """``(drive folder, frame, side)`` of each line ``<date>/<drive> <frame> [l|r]``."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    out = []
    for i, line in enumerate(path.read_text().splitlines()):
        parts = line.split()
        if not parts:
            continue
        side = parts[2] if len(parts) > 2 else "l"
        if len(parts) < 2 or not parts[1].isdigit() or side not in SIDES:
            raise DatasetError(f"{path}: line {i + 1} must read '<date>/<drive> <frame> [l|r]', got {line!r}")
        out.append((parts[0], int(parts[1]), side))
    return out


class KittiRaw(OneBodyDataset):
    """Monocular temporal samples of KITTI raw.

    Args: ``root``: the raw data folder (date folders); ``split``: a split file (or a list of
    its lines' tuples, :func:`read_split`); default: every frame of every ``*_sync`` drive with
    its neighbours, left camera. A listed frame whose neighbours or files are missing raises a
    :class:`DatasetError` naming the file. Other arguments: :class:`OneBodyDataset`
    (``max_depth`` defaults to the 80 m of the Eigen protocol).
    """

    def __init__(self, root, split: Union[None, str, Path, Sequence[Tuple[str, int, str]]] = None,
                 height: Optional[int] = None, width: Optional[int] = None, taus: Sequence[int] = (-1, 1),
                 min_depth: float = 1e-3, max_depth: float = 80.0, augment: Optional[ColourAugment] = None,
                 prior: str = "none", seed: int = 0, camera_height: float = CAMERA_HEIGHT):
        root = Path(root)
        offsets = sorted(tuple(taus) + (0,))
        if split is None:
            entries = []
            for img_dir in sorted(root.glob(f"*/*_sync/{SIDES['l'][0]}/data")):
                ks = sorted(int(p.stem) for p in img_dir.glob("*.png"))
                have = set(ks)
                drive = img_dir.parent.parent
                entries += [(f"{drive.parent.name}/{drive.name}", k, "l") for k in ks
                            if all(k + o in have for o in offsets)]
        elif isinstance(split, (str, Path)):
            entries = read_split(Path(split))
        else:
            entries = list(split)
        self._scale: Dict[Path, float] = {}
        self._sizes: Dict[Tuple[Path, str], Tuple[int, int]] = {}
        samples = [tuple(self._frame(root, drive, k + o, side) for o in offsets) for drive, k, side in entries]
        self._setup(root, samples, ["image_02"], ["image_02"], torch.tensor([camera_height]), "kitti_raw",
                    height, width, taus, min_depth, max_depth, augment, prior, seed)
        self.entries = entries

    def _frame(self, root: Path, drive: str, k: int, side: str) -> Frame:
        drive_dir = root / drive
        date_dir = drive_dir.parent
        K, cam_T_velo = camera_calibration(date_dir, side)
        image = drive_dir / SIDES[side][0] / "data" / f"{k:010d}.png"
        if drive_dir not in self._scale:
            lat0 = read_oxts(drive_dir / "oxts" / "data" / f"{0:010d}.txt")[0]
            self._scale[drive_dir] = math.cos(math.radians(lat0))
        world_T_imu = oxts_pose(read_oxts(drive_dir / "oxts" / "data" / f"{k:010d}.txt"), self._scale[drive_dir])
        world_T_velo = world_T_imu @ rigid_inverse(_rt(date_dir / "calib_imu_to_velo.txt"))
        key = (drive_dir, side)  # one image size per drive: read one header, not every frame's
        if key not in self._sizes:
            self._sizes[key] = image_size(image)
        return Frame(images=(image,), image_sizes=(self._sizes[key],), K=K[None],
                     world_T_cam=(world_T_velo @ rigid_inverse(cam_T_velo))[None], world_T_body=world_T_velo,
                     lidar=drive_dir / "velodyne_points" / "data" / f"{k:010d}.bin", world_T_lidar=world_T_velo,
                     where=f"{drive} {k}")

    def read_points(self, path: Path) -> Tensor:
        return read_velodyne(path)

    def gt_depth(self, index: int) -> Tensor:
        """``(1, 1, h, w)`` LiDAR z-depth of sample ``index``'s target at the stored image size
        (the Eigen protocol's ground truth; evaluate with ``KITTI_EIGEN``)."""
        f = self.samples[index][self.slot_offsets.index(0)]
        h, w = f.image_sizes[0]
        return self.lidar_depth(f, f.K, h, w)


__all__ = ["KittiRaw", "read_calib", "camera_calibration", "read_oxts", "oxts_pose", "read_velodyne", "read_split",
           "CAMERA_HEIGHT", "EARTH_RADIUS"]
