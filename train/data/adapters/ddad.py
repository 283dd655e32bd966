"""DDAD adapter (TRI's dgp format, read from its documented JSON structure; no dgp package):
the 6-camera ring of a passenger car with temporal neighbours, LiDAR ground truth in
``(min_depth, max_depth]`` (the standard 0-200 m; the paper's 100 m cap is the evaluation
protocol :data:`train.data.adapters.evaluation.DDAD_CAP100`), and self-occlusion masks from files.

Layout read::

    ROOT/ddad.json                      {"scene_splits": {"0": {"filenames": [<scene json>, ...]},
                                         "1": {...}}}   split 0 = train, 1 = val
    ROOT/000000/scene_<hash>.json       {"samples": [{"id": {"timestamp"}, "datum_keys": [...],
                                         "calibration_key": K}], "data": [{"id": {"name"},
                                         "key": ..., "datum": {"image": {"filename", "height",
                                         "width", "pose"}} | {"point_cloud": {"filename",
                                         "point_format", "pose"}}}]}
    ROOT/000000/calibration/K.json      {"names": [...], "intrinsics": [{"fx", "fy", "cx", "cy",
                                         "skew"}], "extrinsics": [{"translation": {"x", "y", "z"},
                                         "rotation": {"qx", "qy", "qz", "qw"}}]}  sensor -> vehicle
    ROOT/000000/rgb/CAMERA_01/<t>.png, point_cloud/LIDAR/<t>.npz ("data": (P, C) float, columns
                                         named by the datum's point_format, X Y Z first by default)

Geometry: the body frame is the LiDAR's; ``world_T_body`` is the LiDAR datum's pose, and the
cameras hang off it by the calibration: ``world_T_cam = world_T_lidar inv(V_T_lidar) V_T_cam``
(DDAD's sensors are synchronised), so ``E = inv(V_T_lidar) V_T_cam``. Camera heights are the
cameras' z in the vehicle frame plus ``vehicle_height`` (0: the vehicle frame on the ground).

Masks: ``mask_dir/<scene folder>/<camera>.png`` or ``mask_dir/<camera>.png`` (8-bit, non-zero
= visible), the hand-made self-occlusion masks peers bring (DDAD ships none).
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from articu_ops.poses import rigid_inverse
from train.data import format as fmt
from train.data.adapters.base import Frame, OneBodyDataset, quaternion_matrix, rigid
from train.data.format import DatasetError
from train.data.loader import ColourAugment

CAMERAS = ("CAMERA_01", "CAMERA_05", "CAMERA_06", "CAMERA_07", "CAMERA_08", "CAMERA_09")
RING = ("CAMERA_01", "CAMERA_05", "CAMERA_07", "CAMERA_09", "CAMERA_08", "CAMERA_06")  # around the car
LIDAR = "LIDAR"
SPLITS = {"train": "0", "val": "1", "test": "2"}


def read_pose(d, where: str) -> Tensor:
    """``(4, 4)`` from a dgp pose ``{"translation": {x, y, z}, "rotation": {qx, qy, qz, qw}}``."""
    try:
        t, q = d["translation"], d["rotation"]
        return rigid(quaternion_matrix(float(q.get("qw", 0.0)), float(q.get("qx", 0.0)), float(q.get("qy", 0.0)),
                                       float(q.get("qz", 0.0)), where),
                     [float(t.get("x", 0.0)), float(t.get("y", 0.0)), float(t.get("z", 0.0))])
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise DatasetError(f"{where}: malformed pose (needs 'translation' {{x, y, z}} and 'rotation' "
                           f"{{qx, qy, qz, qw}}): {e!r}") from None


def read_intrinsics(d, where: str) -> Tensor:
    try:
        return torch.tensor([[float(d["fx"]), float(d.get("skew", 0.0)), float(d["cx"])],
                             [0.0, float(d["fy"]), float(d["cy"])], [0.0, 0.0, 1.0]], dtype=torch.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(f"{where}: malformed intrinsics (needs fx, fy, cx, cy): {e!r}") from None


def read_calibration(path: Path) -> Tuple[Dict[str, Tensor], Dict[str, Tensor]]:
    """Per-sensor ``K`` (cameras) and ``vehicle_T_sensor`` of a dgp calibration file."""
    d = fmt.read_json(path)
    names = fmt.field(d, "names", path)
    ext, intr = fmt.field(d, "extrinsics", path), fmt.field(d, "intrinsics", path)
    if not (isinstance(names, list) and isinstance(ext, list) and len(ext) == len(names)):
        raise DatasetError(f"{path}: 'names' and 'extrinsics' must be lists of the same length")
    if not isinstance(intr, list) or len(intr) != len(names):
        raise DatasetError(f"{path}: 'intrinsics' must list one entry per name ({len(names)})")
    V_T_S = {n: read_pose(e, f"{path} extrinsics of {n}") for n, e in zip(names, ext)}
    K = {n: read_intrinsics(i, f"{path} intrinsics of {n}") for n, i in zip(names, intr) if n != LIDAR}
    return K, V_T_S


def read_npz_points(path: Path, columns: Sequence[int] = (0, 1, 2)) -> Tensor:
    """``(P, 3)`` float32 x, y, z of a dgp point cloud ``.npz`` (array ``data``); points with a
    NaN / inf coordinate are dropped and counted (:func:`train.data.format.finite_points`)."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "data" not in z.files:
                raise DatasetError(f"{path}: no array 'data' (has {z.files})")
            a = z["data"]
    except DatasetError:
        raise
    except Exception as e:
        raise DatasetError(f"{path}: corrupt .npz ({type(e).__name__}: {e})") from e
    if a.ndim != 2 or a.shape[1] <= max(columns):
        raise DatasetError(f"{path}: point cloud 'data' must have shape (P, C >= {max(columns) + 1}), got {a.shape}")
    return torch.from_numpy(np.ascontiguousarray(fmt.finite_points(a[:, list(columns)], path), dtype=np.float32))


class DDAD(OneBodyDataset):
    """Samples of DDAD scenes.

    Args: ``root``: the folder of ``ddad.json``; ``split``: ``"train"`` / ``"val"`` (the dataset
    json's scene splits) or a list of scene JSON paths relative to ``root``; ``cameras``:
    sensor names in rig order (default: the six, by name; the ring order comes from ``RING``); ``mask_dir``: self-occlusion masks (see the
    module); ``max_depth`` 200 m. Other arguments: :class:`OneBodyDataset`.
    """

    def __init__(self, root, split: Union[str, Sequence[str]] = "train", height: Optional[int] = None,
                 width: Optional[int] = None, taus: Sequence[int] = (-1, 1), cameras: Sequence[str] = CAMERAS,
                 mask_dir: Optional[Union[str, Path]] = None, min_depth: float = 1e-3, max_depth: float = 200.0,
                 augment: Optional[ColourAugment] = None, prior: str = "none", seed: int = 0,
                 vehicle_height: float = 0.0):
        root = Path(root)
        if isinstance(split, str):
            if split not in SPLITS:
                raise ValueError(f"DDAD: argument 'split' must be one of {sorted(SPLITS)} or a list of scene "
                                 f"JSON paths, got {split!r}")
            ds_file = root / "ddad.json"
            splits = fmt.field(fmt.read_json(ds_file), "scene_splits", ds_file)
            if SPLITS[split] not in splits:
                raise DatasetError(f"{ds_file}: no scene split '{SPLITS[split]}' ({split})")
            scenes = list(fmt.field(splits[SPLITS[split]], "filenames", ds_file))
        else:
            scenes = list(split)
        self.cameras, self.mask_dir = tuple(cameras), Path(mask_dir) if mask_dir is not None else None
        self._columns: Dict[Path, Tuple[int, ...]] = {}  # LiDAR file -> X, Y, Z columns (its point_format)
        offsets = sorted(tuple(taus) + (0,))
        samples: List[Tuple[Frame, ...]] = []
        heights = None
        for scene in scenes:
            frames, h = self._scene_frames(root / scene, vehicle_height)
            heights = h if heights is None else heights
            lo, hi = -offsets[0], len(frames) - 1 - offsets[-1]
            samples += [tuple(frames[k + o] for o in offsets) for k in range(lo, hi + 1)]
        ring = [c for c in RING if c in self.cameras] + [c for c in self.cameras if c not in RING]
        self._setup(root, samples, self.cameras, ring,
                    heights if heights is not None else torch.zeros(len(self.cameras)),
                    "ddad", height, width, taus, min_depth, max_depth, augment, prior, seed)

    def _masks(self, scene_dir: Path) -> Optional[Tuple[Path, ...]]:
        if self.mask_dir is None:
            return None
        out = []
        for c in self.cameras:
            p = self.mask_dir / scene_dir.name / f"{c}.png"
            if not p.is_file():
                p = self.mask_dir / f"{c}.png"
            if not p.is_file():
                raise DatasetError(f"{self.mask_dir / scene_dir.name / (c + '.png')}: missing mask file "
                                   f"(nor {self.mask_dir / (c + '.png')})")
            out.append(p)
        return tuple(out)

    def _scene_frames(self, scene_file: Path, vehicle_height: float) -> Tuple[List[Frame], Tensor]:
        scene = fmt.read_json(scene_file)
        scene_dir = scene_file.parent
        data = {}
        for i, d in enumerate(fmt.field(scene, "data", scene_file)):
            try:
                data[d["key"]] = d
            except (KeyError, TypeError):
                raise DatasetError(f"{scene_file}: data[{i}] has no 'key'") from None
        samples = fmt.field(scene, "samples", scene_file)
        try:
            samples = sorted(samples, key=lambda s: int(s["id"]["timestamp"]))
        except (KeyError, TypeError, ValueError):
            raise DatasetError(f"{scene_file}: every sample needs an integer 'id.timestamp'") from None
        masks = self._masks(scene_dir)
        calib_cache: Dict[str, Tuple] = {}
        frames, heights = [], None
        for si, s in enumerate(samples):
            where = f"{scene_file} sample {si}"
            key = fmt.field(s, "calibration_key", where)
            if key not in calib_cache:
                calib_cache[key] = read_calibration(scene_dir / "calibration" / f"{key}.json")
            K_all, V_T_S = calib_cache[key]
            by_name = {}
            for dk in fmt.field(s, "datum_keys", where):
                if dk not in data:
                    raise DatasetError(f"{scene_file}: sample {si} lists datum key {dk!r} absent from 'data'")
                by_name[data[dk]["id"]["name"]] = data[dk]
            missing = [n for n in self.cameras + (LIDAR,) if n not in by_name or n not in V_T_S]
            if missing:
                raise DatasetError(f"{where}: no datum or calibration for sensor(s) {missing}")
            lid = fmt.field(by_name[LIDAR]["datum"], "point_cloud", where)
            world_T_lidar = read_pose(fmt.field(lid, "pose", where), f"{where} {LIDAR} pose")
            L_T_V = rigid_inverse(V_T_S[LIDAR])
            imgs, sizes, Ks, W_T_C = [], [], [], []
            for c in self.cameras:
                im = fmt.field(by_name[c]["datum"], "image", where)
                imgs.append(scene_dir / fmt.field(im, "filename", where))
                sizes.append((int(fmt.field(im, "height", where)), int(fmt.field(im, "width", where))))
                if c not in K_all:
                    raise DatasetError(f"{scene_dir / 'calibration' / (key + '.json')}: no intrinsics for {c}")
                Ks.append(K_all[c])
                W_T_C.append(world_T_lidar @ L_T_V @ V_T_S[c])
            if heights is None:
                heights = torch.tensor([float(V_T_S[c][2, 3]) + vehicle_height for c in self.cameras])
            fmt_names = lid.get("point_format", ["X", "Y", "Z"])
            try:
                columns = tuple(list(fmt_names).index(a) for a in ("X", "Y", "Z"))
            except ValueError:
                raise DatasetError(f"{where}: LiDAR point_format {fmt_names} lacks X, Y or Z") from None
            lidar_file = scene_dir / fmt.field(lid, "filename", where)
            self._columns[lidar_file] = columns
            frames.append(Frame(images=tuple(imgs), image_sizes=tuple(sizes), K=torch.stack(Ks),
                                world_T_cam=torch.stack(W_T_C), world_T_body=world_T_lidar,
                                lidar=lidar_file, world_T_lidar=world_T_lidar, masks=masks, where=where))
        return frames, heights

    def read_points(self, path: Path) -> Tensor:
        return read_npz_points(path, self._columns.get(path, (0, 1, 2)))


__all__ = ["DDAD", "CAMERAS", "RING", "LIDAR", "read_pose", "read_intrinsics", "read_calibration", "read_npz_points"]
