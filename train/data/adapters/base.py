"""Shared part of the public-dataset adapters (KITTI raw, DDAD, nuScenes): a recording of a
one-body vehicle (a passenger car: no joints, no cross-vehicle contexts) turned into exactly the
:class:`train.data.loader.RigDataset` sample (/work/coord/SAMPLE_SPEC.md).

An adapter only parses its format into :class:`Frame` records (image files, intrinsics at the
stored size, world poses of the cameras, the body and the LiDAR sweep) grouped per sample by
time slot; :class:`OneBodyDataset` does the rest with the rig loader's code paths (resizing,
LiDAR projection, colour augmentation). Conventions:

* The body frame is the vehicle's LiDAR frame (rig convention), so ``E = body_T_cam`` of a camera
  is ``inv(world_T_body) @ world_T_cam`` at the target time.
* ``depth_lidar`` projects the target sweep with each camera's own pose
  (``inv(world_T_cam) @ world_T_lidar``): exact also when cameras and LiDAR are not simultaneous
  (nuScenes). ``depth_gt`` is the same LiDAR depth (real data has no dense depth); both keep
  ``min_depth < z <= max_depth``.
* ``mask`` comes from per-camera self-occlusion mask files (8-bit, non-zero = visible) where the
  adapter has them, else all ones; ``dynamic`` is all zeros (no labels).
* ``prior`` is read from the prior cache (``python -m train.data.prior_tool``) with
  ``prior="cache"``, zeros with ``prior="none"`` (the default: a trainer without the prior term).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from articu_ops.poses import rigid_inverse
from articu_ops.rig import Rig
from train.data import format as fmt
from train.data.format import DatasetError
from train.data.loader import ColourAugment, resize
from train.data.render import points_to_camera_depth

PRIOR_DIR = "priors"  # the prior cache folder inside a dataset root


@dataclass
class Frame:
    """One time instant of a one-body recording.

    ``images``: per-camera image files; ``image_sizes``: their stored ``(height, width)``;
    ``K (n_cams, 3, 3)`` at those sizes; ``world_T_cam (n_cams, 4, 4)`` (OpenCV camera frame),
    ``world_T_body (4, 4)`` (the vehicle's LiDAR frame); ``lidar``: the sweep file (points in
    the LiDAR frame, read by the adapter) taken at ``world_T_lidar``; ``masks``: per-camera
    self-occlusion mask files; ``where``: what to name in errors (file, token)."""
    images: Tuple[Path, ...]
    image_sizes: Tuple[Tuple[int, int], ...]
    K: Tensor
    world_T_cam: Tensor
    world_T_body: Tensor
    lidar: Optional[Path] = None
    world_T_lidar: Optional[Tensor] = None
    masks: Optional[Tuple[Optional[Path], ...]] = None
    where: str = ""


def scale_intrinsics(K: Tensor, sizes: Sequence[Tuple[int, int]], height: int, width: int) -> Tensor:
    """``K (N, 3, 3)`` of images of ``sizes[i] = (h, w)`` for images resized to ``height x width``
    (pixel centres map ``u' = (u + 0.5) s - 0.5``, as :meth:`articu_ops.rig.Rig.intrinsics`)."""
    K = K.to(torch.float64)
    s = torch.tensor([[width / w, height / h] for h, w in sizes], dtype=torch.float64)
    out = K.clone()
    out[:, 0, :] = K[:, 0, :] * s[:, :1]
    out[:, 1, :] = K[:, 1, :] * s[:, 1:]
    out[:, 0, 2] = (K[:, 0, 2] + 0.5) * s[:, 0] - 0.5
    out[:, 1, 2] = (K[:, 1, 2] + 0.5) * s[:, 1] - 0.5
    return out


def quaternion_matrix(w: float, x: float, y: float, z: float, where: str = "") -> Tensor:
    """``(3, 3)`` rotation of a unit quaternion ``w + xi + yj + zk`` (normalised here)."""
    q = torch.tensor([w, x, y, z], dtype=torch.float64)
    n = q.norm()
    if not torch.isfinite(q).all() or n < 1e-9:
        raise DatasetError(f"{where}: rotation quaternion {q.tolist()} is not a finite non-zero quaternion")
    w, x, y, z = (q / n).tolist()
    return torch.tensor([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]], dtype=torch.float64)


def rigid(R: Tensor, t) -> Tensor:
    """``(4, 4)`` from a rotation ``(3, 3)`` and a translation (3 numbers)."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R.to(torch.float64)
    T[:3, 3] = torch.as_tensor(t, dtype=torch.float64).reshape(3)
    return T


def image_size(path: Path, expected: str = "") -> Tuple[int, int]:
    """``(height, width)`` of an image file without decoding it; ``expected`` (what the file
    should be) is added to the error of an unreadable one."""
    from PIL import Image
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        with Image.open(path) as im:
            return im.height, im.width
    except Exception as e:
        raise DatasetError(f"{path}: corrupt or unreadable image ({type(e).__name__}: {e})"
                           + (f"; expected {expected}" if expected else "")) from e


def read_float32_points(path: Path, fields: Sequence[str], what: str) -> Tensor:
    """``(P, 3)`` float32 x, y, z of a raw LiDAR file of float32 records ``fields`` (x, y, z first);
    points with a NaN / inf coordinate are dropped and counted (:func:`train.data.format.finite_points`)."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    a = np.fromfile(path, dtype=np.float32)
    n = len(fields)
    if a.size % n:
        raise DatasetError(f"{path}: {what} must hold float32 ({', '.join(fields)}) records, "
                           f"got {a.size} floats (not a multiple of {n})")
    return torch.from_numpy(np.ascontiguousarray(fmt.finite_points(a.reshape(-1, n)[:, :3], path)))


def read_mask(path: Path) -> Tensor:
    """``(1, H, W)`` float {0, 1} from an 8-bit mask (non-zero = visible)."""
    return (fmt.read_label(path) > 0).float()


def prior_file(root: Path, image: Path) -> Path:
    """Cache file of an image's prior: ``ROOT/priors/<image path under ROOT>.npy``."""
    try:
        rel = Path(image).resolve().relative_to(Path(root).resolve())
    except ValueError:
        raise DatasetError(f"{image}: image outside the dataset root {root}; the prior cache cannot place it") from None
    return Path(root) / PRIOR_DIR / rel.with_suffix(rel.suffix + ".npy")


def read_prior_cache(path: Path) -> Tensor:
    """``(1, h, w)`` float32 prior from the cache (``.npy`` float16 / float32 ``(h, w)``)."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing prior cache file; run `python -m train.data.prior_tool` on the dataset "
                           f"(or use prior='none')")
    try:
        a = np.load(path, allow_pickle=False)
    except Exception as e:
        raise DatasetError(f"{path}: corrupt prior cache ({type(e).__name__}: {e})") from e
    if a.ndim != 2:
        raise DatasetError(f"{path}: prior cache must be a 2-D array, got shape {a.shape}")
    return torch.from_numpy(a.astype(np.float32))[None]


class OneBodyDataset(Dataset):
    """RigDataset-compatible samples of a one-body recording.

    Subclasses parse their format and call :meth:`_setup` with ``samples``: one tuple of
    :class:`Frame` per sample, in slot order ``sorted(taus + (0,))``.

    Args (shared by the adapters): ``height, width``: training resolution (default: the first
    frame's first camera); ``taus``: source offsets (empty: target only, for evaluation);
    ``min_depth, max_depth``: LiDAR depth kept (metres); ``augment``: :class:`ColourAugment`;
    ``prior``: ``"none"`` or ``"cache"``; ``seed``: augmentation seed (as RigDataset).
    """

    root: Path
    rig: Rig

    def _setup(self, root, samples: List[Tuple[Frame, ...]], camera_names: Sequence[str], ring: Sequence[str],
               camera_heights: Tensor, rig_name: str, height: Optional[int], width: Optional[int],
               taus: Sequence[int], min_depth: float, max_depth: float, augment: Optional[ColourAugment],
               prior: str, seed: int) -> None:
        self.root = Path(root)
        cls = type(self).__name__
        taus = tuple(int(t) for t in taus)
        if 0 in taus or len(set(taus)) != len(taus):
            raise ValueError(f"{cls}: argument 'taus' must be distinct non-zero frame offsets, got {taus}")
        if prior not in ("none", "cache"):
            raise ValueError(f"{cls}: argument 'prior' must be 'none' or 'cache', got {prior!r}")
        if not 0 <= min_depth < max_depth:
            raise ValueError(f"{cls}: need 0 <= min_depth < max_depth, got {min_depth}, {max_depth}")
        if not samples:
            raise DatasetError(f"{self.root}: no samples (empty split, or no frame has all its temporal neighbours)")
        self.taus, self.slot_offsets = taus, tuple(sorted(taus + (0,)))
        self.samples, self.augment, self.prior, self.seed = samples, augment, prior, seed
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        first = samples[0][self.slot_offsets.index(0)]
        self.stored_size = first.image_sizes[0]
        self.height = int(height or self.stored_size[0])
        self.width = int(width or self.stored_size[1])
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"{cls}: 'height' and 'width' must be positive, got {self.height} x {self.width}")
        self.rig = self._make_rig(first, camera_names, ring, camera_heights, rig_name)

    @staticmethod
    def _make_rig(frame: Frame, names, ring, heights: Tensor, rig_name: str) -> Rig:
        """The rig of the first sample's calibration (per-sample ``K`` / ``E`` are in the samples)."""
        E = rigid_inverse(frame.world_T_body.to(torch.float64))[None] @ frame.world_T_cam.to(torch.float64)
        cams = [{"name": n, "body": "car", "image_size": {"height": int(h), "width": int(w)},
                 "K": frame.K[i].tolist(), "E": E[i].tolist(), "height": float(heights[i])}
                for i, (n, (h, w)) in enumerate(zip(names, frame.image_sizes))]
        return Rig.from_dict({"name": rig_name, "description": f"{rig_name} (from the dataset's calibration)",
                              "bodies": [{"name": "car", "lidar": "L", "ring": list(ring),
                                          "ring_closed": len(ring) > 2}],
                              "cameras": cams, "perimeter": list(ring)}, source=rig_name)

    def __len__(self) -> int:
        return len(self.samples)

    # ------------------------------------------------------------ hooks
    def read_points(self, path: Path) -> Tensor:
        """``(P, 3)`` float points of a sweep file in its LiDAR frame (format specific)."""
        raise NotImplementedError

    def image_files(self) -> List[Path]:
        """Every image a sample reads (each once): what the prior tool runs on."""
        seen: Dict[Path, None] = {}
        for frames in self.samples:
            for f in frames:
                for p in f.images:
                    seen.setdefault(Path(p), None)
        return list(seen)

    # ------------------------------------------------------------ sample
    def lidar_depth(self, frame: Frame, K: Tensor, height: int, width: int) -> Tensor:
        """``(n_cams, 1, height, width)`` z-depth of the frame's sweep in each camera (0 = none)."""
        n = len(frame.images)
        if frame.lidar is None:
            return torch.zeros(n, 1, height, width)
        pts = self.read_points(frame.lidar)
        out = []
        for c in range(n):
            cam_T_lidar = rigid_inverse(frame.world_T_cam[c].to(torch.float64)) @ frame.world_T_lidar.to(torch.float64)
            d = points_to_camera_depth(pts, cam_T_lidar, K[c], height, width)
            out.append(torch.where((d > self.min_depth) & (d <= self.max_depth), d, torch.zeros_like(d)))
        return torch.stack(out)

    def __getitem__(self, index: int) -> Dict[str, Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"{type(self).__name__}: index {index} out of range [0, {len(self)})")
        frames = self.samples[index]
        H, W = self.height, self.width
        ft = frames[self.slot_offsets.index(0)]
        n = len(ft.images)
        images, priors = [], []
        for f in frames:
            images.append(torch.cat([resize(fmt.read_image(p)[None], H, W, "bilinear") for p in f.images]))
            if self.prior == "cache":
                priors.append(torch.cat([resize(read_prior_cache(prior_file(self.root, p))[None], H, W, "bilinear")
                                         for p in f.images]))
            else:
                priors.append(torch.zeros(n, 1, H, W))
        K = scale_intrinsics(ft.K, ft.image_sizes, H, W)
        W_T_b = ft.world_T_body.to(torch.float64)
        E = rigid_inverse(W_T_b)[None] @ ft.world_T_cam.to(torch.float64)
        if ft.masks is not None:
            mask = torch.cat([resize(read_mask(p)[None], H, W, "nearest") if p is not None else torch.ones(1, 1, H, W)
                              for p in ft.masks])
        else:
            mask = torch.ones(n, 1, H, W)
        depth = self.lidar_depth(ft, K, H, W)
        motion = torch.stack([rigid_inverse(frames[self.slot_offsets.index(tau)].world_T_body.to(torch.float64))
                              @ W_T_b for tau in self.taus]) if self.taus else torch.zeros(0, 4, 4)
        images = torch.stack(images)
        g = torch.Generator().manual_seed(self.seed * 1000003 + index)
        images_aug = self.augment(images, g) if self.augment is not None else images.clone()
        S = len(frames)
        return {
            "images": images.float().contiguous(),
            "images_aug": images_aug.float().contiguous(),
            "K": K.float(),
            "E": E.float(),
            "ref_T_body": torch.eye(4).expand(S, 1, 4, 4).clone(),
            "articulation": torch.zeros(S, 0),
            "gt_body_motion": motion[:, None].float(),
            "mask": mask[None].expand(S, n, 1, H, W).clone(),
            "prior": torch.stack(priors).float().contiguous(),
            "depth_gt": depth.clone(),
            "depth_lidar": depth,
            "dynamic": torch.zeros(n, 1, H, W),
            "camera_height": self.rig.camera_heights(torch.float32),
            "index": torch.tensor(index, dtype=torch.int64),
        }


__all__ = ["Frame", "OneBodyDataset", "scale_intrinsics", "quaternion_matrix", "rigid", "image_size", "read_mask",
           "prior_file", "read_prior_cache", "PRIOR_DIR"]
