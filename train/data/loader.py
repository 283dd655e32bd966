"""``RigDataset``: training samples of a rig dataset folder (train/data/FORMAT.md), one dict
per target frame as specified in /work/coord/SAMPLE_SPEC.md (keys ``images``, ``images_aug``,
``K``, ``E``, ``ref_T_body``, ``articulation``, ``gt_body_motion``, ``mask``, ``prior``,
``depth_gt``, ``depth_lidar``, ``dynamic``, ``camera_height``, ``index``).

Resizing to the training resolution maps pixel centres as ``u' = (u + 0.5) s - 0.5`` (the
convention of :meth:`articu_ops.rig.Rig.intrinsics`): images and priors are resampled
bilinearly with ``align_corners=False`` (antialiased when shrinking), labels by ``nearest-exact``,
dense depth in disparity at the new pixel centres (:func:`resize_depth`: exact on planes, the
nearest tap across discontinuities); LiDAR depth is projected straight at the training resolution.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import Dataset

from articu_ops._constants import constant
from articu_ops.occlusion import self_occlusion_masks
from articu_ops import icp_multiscale
from articu_ops.poses import articulation_angles, body_poses, rigid_inverse
from articu_ops.rig import Rig, RigError
from train.data import format as fmt
from train.data.format import DatasetError
from train.data.render import LABEL_DYNAMIC, LABEL_OWN_VEHICLE, points_to_camera_depth


def resize(x: Tensor, height: int, width: int, mode: str) -> Tensor:
    """``(N, C, h, w)`` -> ``(N, C, height, width)``: ``"bilinear"`` (images, priors; antialiased
    when shrinking) or ``"nearest"`` (labels, dense depth: ``nearest-exact``)."""
    if tuple(x.shape[-2:]) == (height, width):
        return x
    if mode == "bilinear":
        return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False,
                             antialias=x.shape[-1] > width)
    return F.interpolate(x, size=(height, width), mode="nearest-exact")


def resize_depth(depth: Tensor, height: int, width: int, step_ratio: float = 2.0, tol: float = 0.01) -> Tensor:
    """Dense z-depth ``(N, 1, h, w)`` (0 = none) -> ``(N, 1, height, width)`` at the new pixel centres.

    Nearest-neighbour resizing takes each new pixel's depth from an old pixel up to half an
    old pixel away, with an offset that changes from pixel to pixel at a non-integer ratio:
    planes become staircases, their normals jitter by tens of degrees and a camera height
    read through them is off by decimetres. Here the depth is interpolated bilinearly *in
    disparity* at the exact position of the new pixel centre (``u = (u' + 0.5) w / width -
    0.5``, the convention of :meth:`articu_ops.rig.Rig.intrinsics`): the disparity of a plane
    is affine in the pixel coordinates, so planes stay exact. Where the 2 x 2 taps straddle a
    depth discontinuity (their step exceeds ``step_ratio`` x the neighbouring steps in that
    direction plus ``tol`` of the disparity) or touch a pixel without depth, blending would
    invent a floating point: the nearest tap is taken there instead."""
    N, _, h, w = depth.shape
    if (h, w) == (height, width):
        return depth
    d = depth.to(torch.float64)
    has = torch.isfinite(d) & (d > 0)
    disp = torch.where(has, 1.0 / torch.where(has, d, 1.0), 0.0)
    u = ((torch.arange(width, dtype=torch.float64) + 0.5) * w / width - 0.5).clamp(0, w - 1)
    v = ((torch.arange(height, dtype=torch.float64) + 0.5) * h / height - 0.5).clamp(0, h - 1)
    u0 = u.floor().long().clamp(max=max(w - 2, 0))
    v0 = v.floor().long().clamp(max=max(h - 2, 0))
    u1, v1 = (u0 + 1).clamp(max=w - 1), (v0 + 1).clamp(max=h - 1)
    fu, fv = (u - u0).clamp(0, 1), (v - v0).clamp(0, 1)
    tap = lambda x, vi, ui: x[:, :, vi][:, :, :, ui]  # noqa: E731
    q00, q01, q10, q11 = tap(disp, v0, u0), tap(disp, v0, u1), tap(disp, v1, u0), tap(disp, v1, u1)
    fu, fv = fu.view(1, 1, 1, -1), fv.view(1, 1, -1, 1)
    blend = (q00 * (1 - fu) + q01 * fu) * (1 - fv) + (q10 * (1 - fu) + q11 * fu) * fv
    # Steps across the cell and beside it, per direction (an affine disparity has equal steps).
    def cell_steps(x, dim, i0, n):
        prev, nxt = (i0 - 1).clamp(min=0), (i0 + 2).clamp(max=n - 1)
        pick = (lambda idx: x.index_select(dim, idx))  # noqa: E731
        mid = (pick(i0 + 1 if n > 1 else i0) - pick(i0)).abs()
        side = torch.maximum((pick(i0) - pick(prev)).abs(), (pick(nxt) - pick(torch.minimum(i0 + 1, nxt))).abs())
        return mid, side
    disc = torch.zeros_like(blend, dtype=torch.bool)
    rows_sel = disp[:, :, torch.cat([v0, v1])]           # the two tap rows, for steps along u
    m, sd = cell_steps(rows_sel, 3, u0, w)
    m, sd = m.view(N, 1, 2, height, width), sd.view(N, 1, 2, height, width)
    disc |= (m > step_ratio * sd + tol * blend.unsqueeze(2)).any(2)
    cols_sel = disp[:, :, :, torch.cat([u0, u1])]        # the two tap columns, for steps along v
    m, sd = cell_steps(cols_sel, 2, v0, h)
    m, sd = m.view(N, 1, height, 2, width), sd.view(N, 1, height, 2, width)
    disc |= (m > step_ratio * sd + tol * blend.unsqueeze(3)).any(3)
    disc |= (q00 <= 0) | (q01 <= 0) | (q10 <= 0) | (q11 <= 0)
    nearest = F.interpolate(d, size=(height, width), mode="nearest-exact")
    out = torch.where(disc | (blend <= 0), nearest, 1.0 / torch.where(blend > 0, blend, 1.0))
    return out.to(depth.dtype)


_GREY = (0.299, 0.587, 0.114)
_YIQ = ((0.299, 0.587, 0.114), (0.596, -0.274, -0.322), (0.211, -0.523, 0.312))
_YIQ_INV = torch.linalg.inv(torch.tensor(_YIQ, dtype=torch.float64)).tolist()


@dataclass(frozen=True)
class ColourAugment:
    """Colour jitter of the network input (``images_aug`` only), one draw per sample shared by
    all its slots and cameras (so a pair stays photometrically consistent): brightness,
    contrast and saturation factors ``U(1 - x, 1 + x)``, hue rotation ``U(-hue, hue)`` turns,
    applied with probability ``p``.

    The whole jitter is one affine colour map per image: brightness ``b x``, contrast about the
    image's mean grey ``m``, saturation about the pixel's grey and the hue rotation in YIQ give
    ``clamp(A x + (1 - c) m A' 1)`` with ``A = M S c b``, so :meth:`apply` reads each image twice
    (mean, map) and runs on the device for a whole batch (:func:`expand_compact`)."""
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    p: float = 0.5

    def draw(self, g: torch.Generator) -> Tensor:
        """``(5,)`` float64 jitter of one sample: (applied 0/1, brightness, contrast, saturation,
        hue angle in radians)."""
        r = torch.rand(5, generator=g, dtype=torch.float64).tolist()
        if r[0] >= self.p:
            return torch.tensor([0.0, 1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
        return torch.tensor([1.0, 1 + self.brightness * (2 * r[1] - 1), 1 + self.contrast * (2 * r[2] - 1),
                             1 + self.saturation * (2 * r[3] - 1), self.hue * (2 * r[4] - 1) * 2 * math.pi],
                            dtype=torch.float64)

    @staticmethod
    def apply(images: Tensor, params: Tensor) -> Tensor:
        """``images (B, ..., 3, H, W)`` in [0, 1] jittered by ``params (B, 5)`` (:meth:`draw`);
        a sample whose ``params[:, 0]`` is 0 is returned unchanged."""
        B, H, W = images.shape[0], images.shape[-2], images.shape[-1]
        x = images.reshape(B, -1, 3, H * W)
        p = params.to(device=images.device, dtype=torch.float64)
        on, b, c, s, h = p.unbind(-1)
        # Constants made once per device: building them from host lists each step would wait for the device.
        w = constant(ColourAugment, "grey", _GREY, torch.float64, images.device)
        yiq = constant(ColourAugment, "yiq", _YIQ, torch.float64, images.device)
        yiq_inv = constant(ColourAugment, "yiq_inv", _YIQ_INV, torch.float64, images.device)
        eye = torch.eye(3, dtype=torch.float64, device=images.device)
        cos, sin, zero, one = torch.cos(h), torch.sin(h), torch.zeros_like(h), torch.ones_like(h)
        rot = torch.stack([one, zero, zero, zero, cos, -sin, zero, sin, cos], -1).view(B, 3, 3)
        M = yiq_inv @ rot @ yiq                                                        # hue
        S = s.view(B, 1, 1) * eye + (1 - s).view(B, 1, 1) * w.view(1, 1, 3)           # saturation: s x + (1-s) grey
        MS = M @ S
        A = MS * (c * b).view(B, 1, 1)
        mean_grey = b.view(B, 1) * (x.mean(-1).to(torch.float64) @ w)                # (B, images), after brightness
        offset = (1 - c).view(B, 1, 1) * mean_grey[..., None] * MS.sum(-1)[:, None]   # (B, images, 3)
        n = x.shape[1]
        out = torch.baddbmm(offset.to(x.dtype).reshape(B * n, 3, 1), A.to(x.dtype).repeat_interleave(n, 0),
                            x.reshape(B * n, 3, H * W)).clamp_(0, 1).view(x.shape)
        keep = (on == 0).view(B, 1, 1, 1)
        return torch.where(keep, x, out).view(images.shape)

    def __call__(self, images: Tensor, g: torch.Generator) -> Tensor:
        params = self.draw(g)
        if params[0] == 0:
            return images.clone()
        return self.apply(images[None], params[None])[0]


#: The key of a compact sample's colour jitter (:meth:`ColourAugment.draw`), replaced by ``images_aug``.
COLOUR_KEY = "colour_jitter"


def expand_compact(batch: Dict[str, Tensor]) -> Dict[str, Tensor]:
    """A batch of compact samples (``RigDataset(compact=True)``: 8-bit images and masks, the
    colour jitter's parameters instead of ``images_aug``), best already on its device, as the
    float32 SAMPLE_SPEC batch the networks and the objective read. Other batches pass unchanged."""
    if COLOUR_KEY not in batch:
        return batch
    out = {k: v for k, v in batch.items() if k != COLOUR_KEY}
    images = batch["images"]
    out["images"] = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
    out["images_aug"] = ColourAugment.apply(out["images"], batch[COLOUR_KEY])
    out["mask"] = batch["mask"].float()
    return out


def _files_key(paths: Sequence[Path]) -> str:
    """What a cached frame was decoded from: each file's name, size and modification time."""
    parts = []
    for p in paths:
        st = os.stat(p)
        parts.append(f"{p.name}:{st.st_size}:{st.st_mtime_ns}")
    return "|".join(parts)


_CACHE_MAGIC = b"articu-frame-1\n"


def _read_cached_frame(path: Path, key: str, size: Tuple[int, int], with_labels: bool):
    """The decoded frame at ``path`` if it was made from the files of ``key``; None otherwise
    (missing, stale or unreadable: the caller decodes again and rewrites it). The file: a magic
    line, a JSON header line (key, arrays' dtypes and shapes), then the arrays' raw bytes."""
    try:
        with open(path, "rb") as f:
            if f.readline() != _CACHE_MAGIC:
                return None
            head = json.loads(f.readline())
            if head.get("key") != key or ("labels" in head["arrays"]) != with_labels:
                return None
            out = {}
            for name, (dtype, shape) in head["arrays"].items():
                a = np.empty(shape, dtype=np.dtype(dtype))
                if f.readinto(memoryview(a).cast("B")) != a.nbytes:
                    return None
                out[name] = a
    except (OSError, ValueError, KeyError, TypeError):
        return None
    images, levels = out["images"], out["levels"]
    if tuple(images.shape[-2:]) != tuple(size) or tuple(levels.shape[-2:]) != tuple(size):
        return None
    return torch.from_numpy(images), levels, (torch.from_numpy(out["labels"]) if with_labels else None)


def _write_cached_frame(path: Path, key: str, images: Tensor, levels: np.ndarray, labels: Optional[Tensor]) -> None:
    """Atomically (a temporary file renamed over ``path``): workers may write the same frame."""
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"images": np.ascontiguousarray(images.numpy()), "levels": np.ascontiguousarray(levels)}
    if labels is not None:
        arrays["labels"] = np.ascontiguousarray(labels.numpy())
    head = {"key": key, "arrays": {k: [a.dtype.str, list(a.shape)] for k, a in arrays.items()}}
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(_CACHE_MAGIC + json.dumps(head).encode() + b"\n")
        for a in arrays.values():
            f.write(memoryview(a).cast("B"))
    os.replace(tmp, path)


class RigDataset(Dataset):
    """Samples of a rig dataset (``generate.py`` output or a converted real recording).

    Args:
        root: dataset folder (``dataset.json``, ``rig.json``, sequence folders).
        height, width: training resolution (default: the stored one).
        taus: source time offsets in frames (default ``(-1, 1)``); slots are ``sorted(taus + (0,))``.
        pose_source: ``"angle"``: ``ref_T_body`` from the stored articulation angle through the
            ball-joint model; ``"icp"``: the rear body's pose from point-to-plane ICP of the two
            LiDAR sweeps (:func:`articu_ops.icp_multiscale`, started from the angle's pose, as
            a real rig starts from its angle sensor); the articulation reported is then the
            ICP's yaw. Results are cached per worker.
        mask_source: ``"label"``: self-occlusion from the stored per-pixel labels (exact);
            ``"boxes"``: :func:`articu_ops.occlusion.self_occlusion_masks` of the rig's body boxes
            at ``ref_T_body`` (what a real rig without labels uses). Missing labels fall back to
            boxes.
        augment: a :class:`ColourAugment` (or None: ``images_aug`` equals ``images``).
        sequences: names of the sequences to use (default: all listed in ``dataset.json``).
        seed: augmentation seed; sample ``i`` draws from ``seed * 1000003 + i`` (reproducible
            with any number of workers).
        targets: also read the evaluation targets ``depth_gt``, ``depth_lidar`` and ``dynamic``
            (default). Training does not use them: without them a sample reads 10 fewer PNGs
            and projects no LiDAR sweep (``train.experiments.data_bench``).
        compact: samples as a training loop moves them best: ``images`` and ``mask`` as uint8
            and the colour jitter's parameters (``colour_jitter``, :meth:`ColourAugment.draw`)
            instead of ``images_aug``: a quarter of the bytes through worker processes, pinned
            memory and the bus, and no jitter on the CPU. :func:`expand_compact` (on the device)
            turns a batch of them into the float32 batch of the other samples (equal images
            and masks, ``images_aug`` within float rounding).
        decode_cache: a folder for each frame's decoded images, prior levels and labels (one
            raw file per frame, 1.7 MB a frame of 10 cameras at 128x224, 14.7 MB
            at 384x640): the first read of a frame decodes its PNGs and writes it, later reads
            (later epochs, the neighbouring samples that share the frame) copy it back. A frame
            is decoded again when its files' sizes or times change. Samples are identical with
            and without it.
    """

    def __init__(self, root: Union[str, Path], height: Optional[int] = None, width: Optional[int] = None,
                 taus: Sequence[int] = (-1, 1), pose_source: str = "angle", mask_source: str = "label",
                 augment: Optional[ColourAugment] = None, sequences: Optional[Sequence[str]] = None,
                 seed: int = 0, targets: bool = True, compact: bool = False,
                 decode_cache: Optional[Union[str, Path]] = None):
        self.root = Path(root)
        self.decode_cache = Path(decode_cache) if decode_cache else None
        self.targets, self.compact = bool(targets), bool(compact)
        if pose_source not in ("angle", "icp"):
            raise ValueError(f"RigDataset: argument 'pose_source' must be 'angle' or 'icp', got {pose_source!r}")
        if mask_source not in ("label", "boxes"):
            raise ValueError(f"RigDataset: argument 'mask_source' must be 'label' or 'boxes', got {mask_source!r}")
        taus = tuple(int(t) for t in taus)
        if not taus or 0 in taus or len(set(taus)) != len(taus):
            raise ValueError(f"RigDataset: argument 'taus' must be distinct non-zero frame offsets, got {taus}")
        self.taus = taus
        self.slot_offsets = tuple(sorted(taus + (0,)))
        self.pose_source, self.mask_source, self.augment, self.seed = pose_source, mask_source, augment, seed
        ds_file = self.root / fmt.DATASET_JSON
        ds = fmt.read_json(ds_file)
        if fmt.field(ds, "format", ds_file) != fmt.FORMAT_NAME:
            raise DatasetError(f"{ds_file}: 'format' must be '{fmt.FORMAT_NAME}', got {ds.get('format')!r}")
        rig_file = self.root / fmt.field(ds, "rig", ds_file)
        if not rig_file.is_file():
            raise DatasetError(f"{rig_file}: missing file (the rig of {ds_file})")
        try:
            self.rig = Rig.from_json(rig_file)
        except RigError as e:
            raise DatasetError(str(e)) from e
        if pose_source == "icp" and self.rig.n_bodies != 2:
            raise ValueError(f"RigDataset: pose_source='icp' registers two bodies' sweeps; rig '{self.rig.name}' "
                             f"has {self.rig.n_bodies}")
        names = list(sequences) if sequences is not None else list(fmt.field(ds, "sequences", ds_file))
        self.sequences: List[Dict] = []
        self.samples: List[Tuple[int, int]] = []
        sizes = set()
        for name in names:
            seq_file = self.root / name / fmt.SEQUENCE_JSON
            meta = fmt.read_json(seq_file)
            n = int(fmt.field(meta, "n_frames", seq_file))
            size = fmt.field(meta, "image_size", seq_file)
            sizes.add((int(size["height"]), int(size["width"])))
            if list(fmt.field(meta, "cameras", seq_file)) != list(self.rig.camera_names):
                raise DatasetError(f"{seq_file}: cameras {meta['cameras']} differ from the rig's "
                                   f"{list(self.rig.camera_names)}")
            missing = [fmt.frame_name(k) for k in range(n) if not fmt.frame_complete(self.root / name / fmt.frame_name(k))]
            if missing:
                raise DatasetError(f"{self.root / name}: frame folder(s) {', '.join(missing[:5])}"
                                   f"{' ...' if len(missing) > 5 else ''} missing or incomplete (no {fmt.FRAME_JSON}); "
                                   f"rerun the generator to finish the sequence")
            si = len(self.sequences)
            self.sequences.append({"name": name, "n_frames": n, "depth_scale": float(meta.get("depth_scale",
                                                                                                fmt.DEPTH_SCALE)),
                                   "lidars": meta.get("lidars", {b.name: b.lidar for b in self.rig.bodies})})
            lo, hi = -min(self.slot_offsets), n - 1 - max(self.slot_offsets)
            self.samples += [(si, t) for t in range(lo, hi + 1)]
        if len(sizes) > 1:
            raise DatasetError(f"{self.root}: sequences have different image sizes {sorted(sizes)}")
        self.stored_size = sizes.pop() if sizes else (self.rig.cameras[0].height, self.rig.cameras[0].width)
        self.height = int(height or self.stored_size[0])
        self.width = int(width or self.stored_size[1])
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"RigDataset: 'height' and 'width' must be positive, got {self.height} x {self.width}")
        self.K = self.rig.intrinsics(self.height, self.width, torch.float32)
        self._icp_cache: Dict[Tuple[int, int], Tensor] = {}

    def __len__(self) -> int:
        return len(self.samples)

    # ------------------------------------------------------------ per frame
    def _frame_dir(self, si: int, k: int) -> Path:
        return self.root / self.sequences[si]["name"] / fmt.frame_name(k)

    def _frame_meta(self, si: int, k: int) -> Dict:
        path = self._frame_dir(si, k) / fmt.FRAME_JSON
        meta = fmt.read_json(path)
        for key in ("world_T_body", "articulation", "cameras"):
            fmt.field(meta, key, path)
        meta["_path"] = path
        return meta

    def _world_T_body(self, meta: Dict) -> Tensor:
        path, w = meta["_path"], meta["world_T_body"]
        return torch.stack([fmt.pose(fmt.field(w, b.name, path), path, f"world_T_body.{b.name}")
                            for b in self.rig.bodies])

    def _angle(self, meta: Dict) -> Tensor:
        return fmt.angles(meta["articulation"], meta["_path"], len(self.rig.joints))

    def _sized(self, x: Tensor, path: Path) -> Tensor:
        """``x`` if it has the sequence's stored image size, else an error naming the file."""
        if tuple(x.shape[-2:]) != tuple(self.stored_size):
            raise DatasetError(f"{path}: image is {x.shape[-2]}x{x.shape[-1]} (HxW), expected "
                               f"{self.stored_size[0]}x{self.stored_size[1]} (image_size of sequence.json)")
        return x

    def _read(self, reader, path: Path, *args) -> Tensor:
        return self._sized(reader(path, *args), path)

    def _cam_file(self, si: int, k: int, meta: Dict, cam: str, kind: str) -> Optional[Path]:
        entry = meta["cameras"].get(cam)
        if entry is None:
            raise DatasetError(f"{meta['_path']}: no entry for camera '{cam}' in 'cameras'")
        name = entry.get(kind)
        return None if name is None else self._frame_dir(si, k) / name

    @staticmethod
    def _prior_max(meta: Dict, cam: str) -> float:
        pmax = fmt.field(meta["cameras"][cam], "prior_max", meta["_path"])
        if not isinstance(pmax, (int, float)) or not math.isfinite(pmax) or pmax <= 0:
            raise DatasetError(f"{meta['_path']}: cameras.{cam}.prior_max must be a finite number > 0, got {pmax!r}")
        return float(pmax)

    def _frame_pixels(self, si: int, k: int, meta: Dict) -> Tuple[Tensor, np.ndarray, Optional[Tensor]]:
        """Frame ``k``'s pixels at the stored size: images ``(n, 3, h, w)`` uint8, the priors'
        16-bit levels ``(n, h, w)`` and labels ``(n, 1, h, w)`` uint8 (None unless every camera
        has a label file and they are used). With ``decode_cache`` they are decoded once and read
        back raw."""
        names = self.rig.camera_names
        files = {kind: [self._cam_file(si, k, meta, c, kind) for c in names] for kind in ("image", "prior", "label")}
        for c, p in zip(names, files["prior"]):
            if p is None:
                raise DatasetError(f"{meta['_path']}: camera '{c}' has no 'prior' file")
        # Labels feed the masks with mask_source "label"; a cached frame keeps them whatever the source.
        with_labels = all(p is not None for p in files["label"]) and (
            self.mask_source == "label" or self.decode_cache is not None)
        cached = key = None
        if self.decode_cache is not None:
            used = files["image"] + files["prior"] + (files["label"] if with_labels else [])
            cached = self.decode_cache / self.sequences[si]["name"] / f"{fmt.frame_name(k)}.frame"
            key = _files_key(used)
            hit = _read_cached_frame(cached, key, self.stored_size, with_labels)
            if hit is not None:
                return hit
        images = torch.stack([self._read(fmt.read_image_u8, p) for p in files["image"]])
        levels = np.stack([self._sized(fmt.read_prior_levels(p), p) for p in files["prior"]])
        labels = torch.stack([self._read(fmt.read_label, p) for p in files["label"]]) if with_labels else None
        if cached is not None:
            _write_cached_frame(cached, key, images, levels, labels)
        return images, levels, labels

    def _resize(self, x: Tensor, mode: str) -> Tensor:
        return resize(x, self.height, self.width, mode)

    def _lidar(self, si: int, k: int, meta: Dict) -> Dict[str, Tensor]:
        lid = fmt.field(meta, "lidar", meta["_path"])
        return {b.name: fmt.read_lidar(self._frame_dir(si, k) / fmt.field(lid, b.name, meta["_path"]))
                for b in self.rig.bodies}

    def _ref_T_body(self, si: int, k: int, meta: Dict) -> Tuple[Tensor, Tensor]:
        """``(n_bodies, 4, 4)`` poses in body 0 and the ``(n_joints,)`` angles."""
        angle = self._angle(meta)
        poses = body_poses(self.rig, angle[None])[0]
        if self.pose_source == "angle":
            return poses, angle
        key = (si, k)
        if key not in self._icp_cache:
            lid = self._lidar(si, k, meta)
            front, rear = (lid[b.name].to(torch.float64) for b in self.rig.bodies)
            res = icp_multiscale(rear, front, poses[1].contiguous())
            self._icp_cache[key] = res.target_T_source
        T = self._icp_cache[key]
        ypr, _ = articulation_angles(T, self.rig.joints[0])
        return torch.stack([poses[0], T]), ypr[:1]

    def _targets(self, si: int, t: int, meta_t: Dict, labels_t: Dict[str, Tensor], W_T_b: Tensor) -> Dict[str, Tensor]:
        """The evaluation targets at ``t``: dense depth, dynamic flags and the LiDAR sweeps' depth."""
        rig, H, W = self.rig, self.height, self.width
        scale = self.sequences[si]["depth_scale"]
        depth, dynamic = [], []
        for c in rig.camera_names:
            p = self._cam_file(si, t, meta_t, c, "depth")
            depth.append(self._read(fmt.read_depth, p, scale) if p is not None else torch.zeros(1, *self.stored_size))
            lp = self._cam_file(si, t, meta_t, c, "label")
            lab = labels_t.get(c) if c in labels_t else (self._read(fmt.read_label, lp) if lp is not None else None)
            dynamic.append((lab == LABEL_DYNAMIC).float() if lab is not None else torch.zeros(1, *self.stored_size))
        depth_gt = resize_depth(torch.stack(depth), H, W)   # exact on planes (nearest breaks normals)
        # Sparse LiDAR depth: both bodies' sweeps in every camera (ground-truth body poses at t).
        lid = self._lidar(si, t, meta_t)
        E, cam_body, K64 = rig.E(), rig.cam_body(), self.K.to(torch.float64)
        depth_lidar = []
        for ci in range(rig.n_cams):
            cam_W = rigid_inverse(W_T_b[cam_body[ci]] @ E[ci])
            d = torch.zeros(1, H, W)
            for bi, b in enumerate(rig.bodies):
                di = points_to_camera_depth(lid[b.name], cam_W @ W_T_b[bi], K64[ci], H, W)
                d = torch.where((di > 0) & ((d == 0) | (di < d)), di, d)
            depth_lidar.append(d)
        return {"depth_gt": depth_gt.float(), "depth_lidar": torch.stack(depth_lidar).float(),
                "dynamic": self._resize(torch.stack(dynamic), "nearest").float()}

    # ------------------------------------------------------------ sample
    def __getitem__(self, index: int) -> Dict[str, Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(f"RigDataset: index {index} out of range [0, {len(self)})")
        si, t = self.samples[index]
        rig, H, W = self.rig, self.height, self.width
        names = rig.camera_names
        metas = [self._frame_meta(si, t + o) for o in self.slot_offsets]
        images, priors, masks, ref, angles, world = [], [], [], [], [], []
        labels_t: Dict[str, Tensor] = {}  # stored-size labels at t, reused for 'dynamic'
        for o, meta in zip(self.slot_offsets, metas):
            k = t + o
            img, levels, raw = self._frame_pixels(si, k, meta)
            images.append(img)
            priors.append(fmt.prior_from_levels(levels, [self._prior_max(meta, c) for c in names]))
            T, a = self._ref_T_body(si, k, meta)
            ref.append(T)
            angles.append(a)
            world.append(self._world_T_body(meta))
            if raw is not None and o == 0:
                labels_t = dict(zip(names, raw))
            if self.mask_source == "label" and raw is not None:
                lab = raw if tuple(raw.shape[-2:]) == (H, W) else self._resize(raw.float(), "nearest")
                masks.append(lab != LABEL_OWN_VEHICLE)   # bool: made float or uint8 once, below
            else:
                masks.append(self_occlusion_masks(rig, T[None], H, W, self.K.to(torch.float64))[0])
        slot_t = self.slot_offsets.index(0)
        meta_t = metas[slot_t]
        images = torch.stack(images)                      # uint8 as stored
        if tuple(images.shape[-2:]) != (H, W):
            images = self._resize(images.flatten(0, 1).float() / 255.0, "bilinear").reshape(len(metas), rig.n_cams, 3, H, W)
            if self.compact:   # re-quantised at the training resolution
                images = images.mul(255).round_().clamp_(0, 255).to(torch.uint8)
        elif not self.compact:
            images = images.float() / 255.0
        priors = self._resize(torch.stack(priors).flatten(0, 1), "bilinear").reshape(len(metas), rig.n_cams, 1, H, W)
        W_T_b = world[slot_t]
        targets = self._targets(si, t, meta_t, labels_t, W_T_b) if self.targets else {}
        # Ground-truth motion of each body's LiDAR frame, t -> t + tau.
        gt_motion = torch.stack([rigid_inverse(world[self.slot_offsets.index(tau)]) @ W_T_b for tau in self.taus])
        g = torch.Generator().manual_seed(self.seed * 1000003 + index)
        if self.compact:
            jitter = self.augment.draw(g) if self.augment is not None else ColourAugment(p=0).draw(g)
            pixels = {"images": images.contiguous(), COLOUR_KEY: jitter, "mask": torch.stack(masks).to(torch.uint8)}
        else:
            images_aug = self.augment(images, g) if self.augment is not None else images.clone()
            pixels = {"images": images.float().contiguous(), "images_aug": images_aug.float().contiguous(),
                      "mask": torch.stack(masks).float()}
        return {
            **pixels,
            "K": self.K.clone(),
            "E": rig.E(torch.float32),
            "ref_T_body": torch.stack(ref).float(),
            "articulation": torch.stack(angles).float(),
            "gt_body_motion": gt_motion.float(),
            "prior": priors.float().contiguous(),
            "camera_height": rig.camera_heights(torch.float32),
            "index": torch.tensor(index, dtype=torch.int64),
            **targets,
        }
