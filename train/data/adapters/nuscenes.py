"""nuScenes adapter with its own table reader (the devkit's JSON tables; no devkit needed):
keyframes (``sample``) are the targets, the cameras' sweeps (``sample_data`` ``prev`` / ``next``,
12 Hz) the temporal context, static frames (body translation to a context frame below
``min_translation``, 0.1 m) are dropped, LiDAR ground truth 0-80 m
(:data:`train.data.adapters.evaluation.NUSCENES`).

Tables read from ``ROOT/<version>/``: ``scene``, ``sample``, ``sample_data``,
``calibrated_sensor``, ``ego_pose``, ``sensor`` (JSON lists of records with ``token``).
Rotations are quaternions ``[w, x, y, z]``; ``calibrated_sensor`` gives ``ego_T_sensor``,
``ego_pose`` ``world_T_ego`` at each datum's own timestamp. Files: ``ROOT/<filename>``;
LiDAR ``.pcd.bin`` is float32 ``(P, 5)`` x, y, z, intensity, ring in the sensor frame.

Geometry: the body frame is the LIDAR_TOP frame. nuScenes sensors are not simultaneous, so
every datum keeps its own ego pose: ``world_T_cam = world_T_ego(t_cam) ego_T_cam``; the body
pose of a slot is the LIDAR_TOP mounting at the ego pose of the slot's first camera
(``CAM_FRONT``), so ``E`` of the other cameras absorbs their small time offset; the LiDAR
ground truth projects the keyframe sweep at its own pose (as the devkit's point-to-image map).

Splits: ``split`` is a text file (or list) of sample tokens or scene names, one per line:
the sample-token lists of SurroundDepth / VFDepth, or scene-name lists such as the devkit's
``create_splits_scenes``. Default: every scene.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from train.data import format as fmt
from train.data.adapters.base import Frame, OneBodyDataset, quaternion_matrix, read_float32_points, rigid
from train.data.format import DatasetError
from train.data.loader import ColourAugment

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_FRONT_LEFT")  # ring
LIDAR = "LIDAR_TOP"
TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor")


class Tables:
    """The devkit tables as ``name -> {token: record}``; errors name the table file."""

    def __init__(self, root: Path, version: str):
        self.dir = Path(root) / version
        self.t: Dict[str, Dict[str, dict]] = {}
        for name in TABLES:
            path = self.dir / f"{name}.json"
            rows = fmt.read_json(path)
            if not isinstance(rows, list):
                raise DatasetError(f"{path}: a table must be a JSON list of records")
            try:
                self.t[name] = {r["token"]: r for r in rows}
            except (KeyError, TypeError):
                raise DatasetError(f"{path}: every record needs a 'token'") from None

    def get(self, table: str, token: str) -> dict:
        try:
            return self.t[table][token]
        except KeyError:
            raise DatasetError(f"{self.dir / (table + '.json')}: no record with token {token!r}") from None

    def field(self, table: str, record: dict, key: str):
        try:
            return record[key]
        except KeyError:
            raise DatasetError(f"{self.dir / (table + '.json')}: record {record.get('token')!r} has no '{key}'") from None

    def pose(self, table: str, record: dict) -> Tensor:
        q = self.field(table, record, "rotation")
        t = self.field(table, record, "translation")
        where = f"{self.dir / (table + '.json')} record {record.get('token')!r}"
        if not (isinstance(q, list) and len(q) == 4 and isinstance(t, list) and len(t) == 3):
            raise DatasetError(f"{where}: 'rotation' must be [w, x, y, z] and 'translation' [x, y, z]")
        return rigid(quaternion_matrix(*[float(v) for v in q], where=where), [float(v) for v in t])


def read_pcd_bin(path: Path) -> Tensor:
    """``(P, 3)`` float32 x, y, z of a nuScenes LiDAR ``.pcd.bin`` (float32 records of 5)."""
    return read_float32_points(path, ("x", "y", "z", "intensity", "ring"), "LiDAR sweep")


class NuScenes(OneBodyDataset):
    """Keyframe samples of nuScenes with sweep context.

    Args: ``root`` (the folder holding ``samples/``, ``sweeps/`` and ``<version>/``);
    ``version`` (``"v1.0-trainval"``, ``"v1.0-mini"`` ...); ``split`` (see the module);
    ``cameras``: channels in rig order (default the ring); ``min_translation``: static filter,
    metres; ``max_depth`` 80 m. Other arguments: :class:`OneBodyDataset`.
    """

    def __init__(self, root, version: str = "v1.0-trainval", split: Union[None, str, Path, Sequence[str]] = None,
                 height: Optional[int] = None, width: Optional[int] = None, taus: Sequence[int] = (-1, 1),
                 cameras: Sequence[str] = CAMERAS, min_translation: float = 0.1, min_depth: float = 1e-3,
                 max_depth: float = 80.0, augment: Optional[ColourAugment] = None, prior: str = "none", seed: int = 0):
        root = Path(root)
        tb = self.tables = Tables(root, version)
        self.cameras = tuple(cameras)
        channel = {}
        for tok, cs in tb.t["calibrated_sensor"].items():
            channel[tok] = tb.field("sensor", tb.get("sensor", tb.field("calibrated_sensor", cs, "sensor_token")),
                                    "channel")
        keyframes: Dict[str, Dict[str, dict]] = {}
        for sd in tb.t["sample_data"].values():
            if tb.field("sample_data", sd, "is_key_frame"):
                ch = channel.get(tb.field("sample_data", sd, "calibrated_sensor_token"))
                if ch is None:
                    raise DatasetError(f"{tb.dir / 'sample_data.json'}: record {sd['token']!r} refers to an unknown "
                                       f"calibrated_sensor")
                keyframes.setdefault(sd["sample_token"], {})[ch] = sd
        tokens = self._split_tokens(split)
        offsets = sorted(tuple(taus) + (0,))
        samples, self.sample_tokens, self.n_static = [], [], 0
        for tok in tokens:
            have = keyframes.get(tok, {})
            missing = [c for c in self.cameras + (LIDAR,) if c not in have]
            if missing:
                raise DatasetError(f"{tb.dir / 'sample_data.json'}: sample {tok!r} has no keyframe of {missing}")
            ego_T_lidar = self._sensor_pose(have[LIDAR])[1]
            frames = []
            for o in offsets:
                sds = [self._walk(have[c], o) for c in self.cameras]
                if any(s is None for s in sds):
                    break
                frames.append(self._frame(root, sds, ego_T_lidar, have[LIDAR] if o == 0 else None))
            if len(frames) != len(offsets):
                continue  # a context frame beyond the scene's ends
            ft = frames[offsets.index(0)]
            if any(float((f.world_T_body[:3, 3] - ft.world_T_body[:3, 3]).norm()) < min_translation
                   for f in frames if f is not ft):
                self.n_static += 1
                continue
            samples.append(tuple(frames))
            self.sample_tokens.append(tok)
        heights = None
        if samples:
            cs = [tb.get("calibrated_sensor", have_sd["calibrated_sensor_token"])
                  for have_sd in (keyframes[self.sample_tokens[0]][c] for c in self.cameras)]
            heights = torch.tensor([float(tb.field("calibrated_sensor", c, "translation")[2]) for c in cs])
        self._setup(root, samples, self.cameras, list(self.cameras),
                    heights if heights is not None else torch.zeros(len(self.cameras)), "nuscenes", height, width,
                    taus, min_depth, max_depth, augment, prior, seed)

    def _split_tokens(self, split) -> List[str]:
        tb = self.tables
        scenes = sorted(tb.t["scene"].values(), key=lambda s: s.get("name", ""))

        def scene_samples(scene):
            out, tok = [], tb.field("scene", scene, "first_sample_token")
            while tok:
                out.append(tok)
                tok = tb.field("sample", tb.get("sample", tok), "next")
            return out

        if split is None:
            return [t for s in scenes for t in scene_samples(s)]
        if isinstance(split, (str, Path)):
            path = Path(split)
            if not path.is_file():
                raise DatasetError(f"{path}: missing file (split: sample tokens or scene names, one per line)")
            names = [l.strip() for l in path.read_text().splitlines() if l.strip()]
        else:
            names = list(split)
        by_name = {s.get("name"): s for s in scenes}
        out = []
        for n in names:
            if n in tb.t["sample"]:
                out.append(n)
            elif n in by_name:
                out += scene_samples(by_name[n])
            else:
                raise DatasetError(f"{split if isinstance(split, (str, Path)) else 'split'}: {n!r} is neither a "
                                   f"sample token nor a scene name of {tb.dir}")
        return out

    def _walk(self, sd: dict, steps: int) -> Optional[dict]:
        """The sample_data ``steps`` sweeps after (before, if negative) ``sd`` of the same sensor."""
        key = "next" if steps > 0 else "prev"
        for _ in range(abs(steps)):
            tok = self.tables.field("sample_data", sd, key)
            if not tok:
                return None
            sd = self.tables.get("sample_data", tok)
        return sd

    def _sensor_pose(self, sd: dict) -> Tuple[Tensor, Tensor, dict]:
        """``world_T_sensor``, ``ego_T_sensor`` and the calibrated_sensor record of a datum."""
        tb = self.tables
        cs = tb.get("calibrated_sensor", tb.field("sample_data", sd, "calibrated_sensor_token"))
        ego = tb.get("ego_pose", tb.field("sample_data", sd, "ego_pose_token"))
        e_T_s = tb.pose("calibrated_sensor", cs)
        return tb.pose("ego_pose", ego) @ e_T_s, e_T_s, cs

    def _frame(self, root: Path, sds: List[dict], ego_T_lidar: Tensor, lidar_sd: Optional[dict]) -> Frame:
        tb = self.tables
        imgs, sizes, Ks, W_T_C = [], [], [], []
        for sd in sds:
            W_T_c, _, cs = self._sensor_pose(sd)
            K = torch.tensor(tb.field("calibrated_sensor", cs, "camera_intrinsic"), dtype=torch.float64)
            if K.shape != (3, 3):
                raise DatasetError(f"{tb.dir / 'calibrated_sensor.json'}: record {cs['token']!r}: "
                                   f"'camera_intrinsic' must be 3x3, got shape {tuple(K.shape)}")
            imgs.append(root / tb.field("sample_data", sd, "filename"))
            sizes.append((int(tb.field("sample_data", sd, "height")), int(tb.field("sample_data", sd, "width"))))
            Ks.append(K)
            W_T_C.append(W_T_c)
        # Body: the LiDAR mounting at the first camera's ego pose.
        ego0 = tb.get("ego_pose", tb.field("sample_data", sds[0], "ego_pose_token"))
        W_T_body = tb.pose("ego_pose", ego0) @ ego_T_lidar
        lidar, W_T_L = None, None
        if lidar_sd is not None:
            W_T_L = self._sensor_pose(lidar_sd)[0]
            lidar = root / tb.field("sample_data", lidar_sd, "filename")
        return Frame(images=tuple(imgs), image_sizes=tuple(sizes), K=torch.stack(Ks), world_T_cam=torch.stack(W_T_C),
                     world_T_body=W_T_body, lidar=lidar, world_T_lidar=W_T_L, where=sds[0]["token"])

    def read_points(self, path: Path) -> Tensor:
        return read_pcd_bin(path)


__all__ = ["NuScenes", "Tables", "read_pcd_bin", "CAMERAS", "LIDAR", "TABLES"]
