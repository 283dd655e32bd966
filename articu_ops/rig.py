"""Typed description of a multi-camera rig on one or more rigid bodies, loaded from JSON.

A rig is a vehicle made of ``n_bodies >= 1`` rigid bodies (an ordinary car is the
one-body case; the ArticuSurDepth platform has two, ``front`` and ``rear``, joined by a
ball joint). Each body carries one LiDAR whose frame *is* the body frame, and some
cameras. Files live in ``articu_ops/rigs/`` (its ``README.md`` documents every field);
:func:`load_rig` accepts a file path or the stem of a file there
(``"articulated_10cam"``, ``"car_6cam"``).

Frames and conventions (metres; angles in radians):

* Body / LiDAR frame: x forward, y left, z up.
* Camera frame: OpenCV / kornia, x right, y down, z along the optical axis.
* ``E`` of a camera is the paper's extrinsic, the transformation from the camera to its
  body's LiDAR frame: ``E = L_T_C`` maps camera-frame points into the LiDAR frame
  (so the camera centre in the LiDAR frame is ``E[:3, 3]``). This is the convention
  under which the paper's pose distribution ``T_C = E^-1 T_L E`` holds; in it the
  paper's spatial transform of eq. (2) reads ``E_j^-1 E_i`` (see
  :mod:`articu_ops.contexts`).
* ``K`` is the pinhole intrinsic matrix for the stated ``image_size``, pixel centres at
  integer coordinates. :meth:`Rig.intrinsics` rescales it for another resolution.
* A joint connects a ``parent`` and a ``child`` body; its centre is given in both body
  frames, and ``rest_rotation`` is ``parent_R_child`` at zero articulation. Body 0 is the
  reference body; the joints must form a tree rooted at it.
* ``perimeter`` lists every camera once, in order around the vehicle's outline (seen from
  above, either direction). Cross-vehicle context types count the cameras between two
  cameras of different bodies along it (type ``k``: ``k`` intermediate views).
* ``box`` of a body: its axis-aligned bounding box in its own LiDAR frame, used for the
  dynamic self-occlusion masks (:mod:`articu_ops.occlusion`).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from articu_ops._constants import constant

# Shipped inside the package (package data), so installed copies find them too.
RIG_DIR = Path(__file__).resolve().parent / "rigs"

# Rotations in a rig file are written with ~12 digits; this still catches typos.
ORTHONORMAL_TOL = 1e-6


class RigError(ValueError):
    """A rig description is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Camera:
    name: str
    index: int
    body: str
    height: int          # image rows
    width: int           # image columns
    K: Tuple[Tuple[float, ...], ...]          # 3x3
    E: Tuple[Tuple[float, ...], ...]          # 4x4, camera -> body LiDAR (L_T_C)
    height_above_ground: float                # metres, camera centre over the ground plane


@dataclass(frozen=True)
class Box:
    min: Tuple[float, float, float]
    max: Tuple[float, float, float]


@dataclass(frozen=True)
class Body:
    name: str
    index: int
    lidar: str
    ring: Tuple[str, ...]       # its cameras in order around the body
    ring_closed: bool           # last and first ring cameras are neighbours too
    box: Optional[Box]
    lidar_height: Optional[float]


@dataclass(frozen=True)
class Joint:
    parent: str
    child: str
    centre_in_parent: Tuple[float, float, float]
    centre_in_child: Tuple[float, float, float]
    rest_rotation: Tuple[Tuple[float, ...], ...]   # parent_R_child at zero articulation


@dataclass(frozen=True, eq=False)
class Rig:
    name: str
    description: str
    bodies: Tuple[Body, ...]
    cameras: Tuple[Camera, ...]
    joints: Tuple[Joint, ...]
    perimeter: Tuple[str, ...]
    source: str = "<dict>"

    # ------------------------------------------------------------ look-ups
    @property
    def n_cams(self) -> int:
        return len(self.cameras)

    @property
    def n_bodies(self) -> int:
        return len(self.bodies)

    @property
    def camera_names(self) -> Tuple[str, ...]:
        return tuple(c.name for c in self.cameras)

    def camera_index(self, name: str) -> int:
        for c in self.cameras:
            if c.name == name:
                return c.index
        raise KeyError(f"rig '{self.name}' has no camera '{name}' (cameras: {', '.join(self.camera_names)})")

    def body_index(self, name: str) -> int:
        for b in self.bodies:
            if b.name == name:
                return b.index
        raise KeyError(f"rig '{self.name}' has no body '{name}' (bodies: {', '.join(b.name for b in self.bodies)})")

    def cameras_of(self, body: str) -> Tuple[int, ...]:
        return tuple(c.index for c in self.cameras if c.body == body)

    def joint_order(self) -> Tuple[Joint, ...]:
        """Joints ordered so that every parent's pose is known before its child's."""
        done, order, pending = {self.bodies[0].name}, [], list(self.joints)
        while pending:
            j = next(j for j in pending if j.parent in done)  # validated: always exists
            pending.remove(j)
            order.append(j)
            done.add(j.child)
        return tuple(order)

    # ------------------------------------------------------------ tensors
    def cam_body(self, device=None) -> Tensor:
        """``(n_cams,)`` int64 body index of every camera."""
        return constant(self, "cam_body", [self.body_index(c.body) for c in self.cameras], torch.int64, device)

    def K(self, dtype=torch.float64, device=None) -> Tensor:
        """``(n_cams, 3, 3)`` intrinsics at the rig file's image sizes."""
        return constant(self, "K", [c.K for c in self.cameras], dtype, device)

    def E(self, dtype=torch.float64, device=None) -> Tensor:
        """``(n_cams, 4, 4)`` extrinsics ``L_T_C`` (camera -> its body's LiDAR)."""
        return constant(self, "E", [c.E for c in self.cameras], dtype, device)

    def camera_heights(self, dtype=torch.float64, device=None) -> Tensor:
        """``(n_cams,)`` camera heights above the ground, metres (``h_GT`` of the height loss)."""
        return constant(self, "heights", [c.height_above_ground for c in self.cameras], dtype, device)

    def intrinsics(self, height: int, width: int, dtype=torch.float64, device=None) -> Tensor:
        """``(n_cams, 3, 3)`` intrinsics for images resized to ``height x width``.

        Resizing maps pixel-centre coordinates as ``u' = (u + 0.5) * s - 0.5``
        (``s = width / original width``), so ``f' = f s`` and ``c' = (c + 0.5) s - 0.5``.
        """
        if height <= 0 or width <= 0:
            raise ValueError(f"intrinsics: height and width must be positive, got {height} x {width}")
        K = self.K(torch.float64)
        s = torch.tensor([[width / c.width, height / c.height] for c in self.cameras], dtype=torch.float64)
        out = K.clone()
        out[:, 0, 0] = K[:, 0, 0] * s[:, 0]
        out[:, 0, 1] = K[:, 0, 1] * s[:, 0]
        out[:, 1, 1] = K[:, 1, 1] * s[:, 1]
        out[:, 0, 2] = (K[:, 0, 2] + 0.5) * s[:, 0] - 0.5
        out[:, 1, 2] = (K[:, 1, 2] + 0.5) * s[:, 1] - 0.5
        return out.to(dtype=dtype, device=device)

    def body_boxes(self, dtype=torch.float64, device=None) -> Tensor:
        """``(n_bodies, 2, 3)`` box min / max corners in each body's frame; NaN where a body has no box."""
        rows = [[b.box.min, b.box.max] if b.box else [[math.nan] * 3] * 2 for b in self.bodies]
        return torch.tensor(rows, dtype=dtype, device=device)

    # ------------------------------------------------------------ I/O
    @staticmethod
    def from_dict(d: Dict[str, Any], source: str = "<dict>") -> "Rig":
        return _parse(d, source)

    @staticmethod
    def from_json(path: Union[str, Path]) -> "Rig":
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise RigError(f"{path}: not valid JSON ({e})") from e
        return _parse(d, str(path))

    def to_dict(self) -> Dict[str, Any]:
        """The rig as a dict in the file format (``from_dict(to_dict())`` round-trips)."""
        d: Dict[str, Any] = {"name": self.name, "description": self.description, "bodies": [], "cameras": []}
        for b in self.bodies:
            bd: Dict[str, Any] = {"name": b.name, "lidar": b.lidar, "ring": list(b.ring), "ring_closed": b.ring_closed}
            if b.box:
                bd["box"] = {"min": list(b.box.min), "max": list(b.box.max)}
            if b.lidar_height is not None:
                bd["lidar_height"] = b.lidar_height
            d["bodies"].append(bd)
        if self.joints:
            d["joints"] = [
                {"parent": j.parent, "child": j.child, "centre_in_parent": list(j.centre_in_parent),
                 "centre_in_child": list(j.centre_in_child), "rest_rotation": [list(r) for r in j.rest_rotation]}
                for j in self.joints
            ]
        d["perimeter"] = list(self.perimeter)
        for c in self.cameras:
            d["cameras"].append({
                "name": c.name, "body": c.body, "image_size": {"height": c.height, "width": c.width},
                "K": [list(r) for r in c.K], "E": [list(r) for r in c.E], "height": c.height_above_ground,
            })
        return d


def load_rig(name_or_path: Union[str, Path]) -> Rig:
    """Load a rig file: a path, or the stem of a file in ``articu_ops/rigs/`` (e.g. ``"articulated_10cam"``)."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = RIG_DIR / f"{name_or_path}.json"
        if not p.exists():
            known = ", ".join(sorted(f.stem for f in RIG_DIR.glob("*.json")))
            raise RigError(f"no rig file '{name_or_path}' (known rigs in {RIG_DIR}: {known})")
    return Rig.from_json(p)


# ---------------------------------------------------------------- parsing and validation

def _fail(source: str, where: str, msg: str):
    raise RigError(f"{source}: {where}: {msg}")


def _keys(source, where, d, required: Sequence[str], optional: Sequence[str] = ()):
    if not isinstance(d, dict):
        _fail(source, where, f"must be an object, got {type(d).__name__}")
    missing = [k for k in required if k not in d]
    if missing:
        _fail(source, where, f"missing field(s) {', '.join(repr(k) for k in missing)}")
    unknown = [k for k in d if k not in required and k not in optional and not k.startswith("_")]
    if unknown:  # typos would otherwise be silently ignored
        _fail(source, where, f"unknown field(s) {', '.join(repr(k) for k in unknown)} "
                             f"(allowed: {', '.join(list(required) + list(optional))})")


def _number(source, where, x) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
        _fail(source, where, f"must be a finite number, got {x!r}")
    return float(x)


def _vector(source, where, x, n) -> Tuple[float, ...]:
    if not isinstance(x, (list, tuple)) or len(x) != n:
        _fail(source, where, f"must be a list of {n} numbers, got {x!r}")
    return tuple(_number(source, f"{where}[{i}]", v) for i, v in enumerate(x))


def _matrix(source, where, x, rows, cols) -> Tuple[Tuple[float, ...], ...]:
    if not isinstance(x, (list, tuple)) or len(x) != rows:
        _fail(source, where, f"must be a {rows}x{cols} matrix (list of {rows} rows), got {x!r}")
    return tuple(_vector(source, f"{where}[{i}]", r, cols) for i, r in enumerate(x))


def _check_rotation(source, where, R):
    R = torch.tensor(R, dtype=torch.float64)
    err = (R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max().item()
    if err > ORTHONORMAL_TOL:
        _fail(source, where, f"rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {ORTHONORMAL_TOL:g})")
    if torch.linalg.det(R).item() < 0:
        _fail(source, where, "rotation has determinant -1 (a reflection, not a rotation)")


def _name(source, where, x) -> str:
    if not isinstance(x, str) or not x:
        _fail(source, where, f"must be a non-empty string, got {x!r}")
    return x


def _parse(d: Dict[str, Any], source: str) -> Rig:
    _keys(source, "rig", d, ["name", "bodies", "cameras"], ["description", "joints", "perimeter"])
    name = _name(source, "name", d["name"])
    if not isinstance(d["bodies"], list) or not d["bodies"]:
        _fail(source, "bodies", "must be a non-empty list (one entry per rigid body)")
    if not isinstance(d["cameras"], list) or not d["cameras"]:
        _fail(source, "cameras", "must be a non-empty list")

    # cameras first: bodies' rings refer to them
    cameras: List[Camera] = []
    cam_names: List[str] = []
    body_names = [b.get("name") if isinstance(b, dict) else None for b in d["bodies"]]
    for i, c in enumerate(d["cameras"]):
        w = f"cameras[{i}]"
        _keys(source, w, c, ["name", "body", "image_size", "K", "E", "height"])
        cname = _name(source, f"{w}.name", c["name"])
        w = f"cameras[{i}] ('{cname}')"
        if cname in cam_names:
            _fail(source, w, f"duplicate camera name '{cname}'")
        body = _name(source, f"{w}.body", c["body"])
        if body not in body_names:
            _fail(source, f"{w}.body", f"unknown body '{body}' (bodies: {', '.join(map(str, body_names))})")
        _keys(source, f"{w}.image_size", c["image_size"], ["height", "width"])
        H, W = c["image_size"]["height"], c["image_size"]["width"]
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (H, W)):
            _fail(source, f"{w}.image_size", f"height and width must be positive integers, got {H!r} x {W!r}")
        K = _matrix(source, f"{w}.K", c["K"], 3, 3)
        if K[2] != (0.0, 0.0, 1.0) or K[1][0] != 0.0:
            _fail(source, f"{w}.K", f"must be upper triangular with last row [0, 0, 1], got {[list(r) for r in K]}")
        if K[0][0] <= 0 or K[1][1] <= 0:
            _fail(source, f"{w}.K", f"focal lengths fx, fy must be positive, got {K[0][0]}, {K[1][1]}")
        if not (-0.5 <= K[0][2] <= W - 0.5 and -0.5 <= K[1][2] <= H - 0.5):
            _fail(source, f"{w}.K", f"principal point ({K[0][2]}, {K[1][2]}) lies outside the {W}x{H} image")
        E = _matrix(source, f"{w}.E", c["E"], 4, 4)
        if E[3] != (0.0, 0.0, 0.0, 1.0):
            _fail(source, f"{w}.E", f"last row must be [0, 0, 0, 1], got {list(E[3])}")
        _check_rotation(source, f"{w}.E", [r[:3] for r in E[:3]])
        h = _number(source, f"{w}.height", c["height"])
        if h <= 0:
            _fail(source, f"{w}.height", f"camera height above the ground must be positive, got {h}")
        cameras.append(Camera(cname, i, body, H, W, K, E, h))
        cam_names.append(cname)

    bodies: List[Body] = []
    for i, b in enumerate(d["bodies"]):
        w = f"bodies[{i}]"
        _keys(source, w, b, ["name", "lidar", "ring"], ["ring_closed", "box", "lidar_height"])
        bname = _name(source, f"{w}.name", b["name"])
        w = f"bodies[{i}] ('{bname}')"
        if bname in body_names[:i]:
            _fail(source, w, f"duplicate body name '{bname}'")
        lidar = _name(source, f"{w}.lidar", b["lidar"])
        ring = b["ring"]
        own = [c.name for c in cameras if c.body == bname]
        if not isinstance(ring, list) or sorted(ring) != sorted(own) or len(set(ring)) != len(ring):
            _fail(source, f"{w}.ring", f"must list each camera of body '{bname}' exactly once "
                                       f"(its cameras: {own}), got {ring!r}")
        closed = b.get("ring_closed", True)
        if not isinstance(closed, bool):
            _fail(source, f"{w}.ring_closed", f"must be true or false, got {closed!r}")
        box = None
        if "box" in b:
            _keys(source, f"{w}.box", b["box"], ["min", "max"])
            lo = _vector(source, f"{w}.box.min", b["box"]["min"], 3)
            hi = _vector(source, f"{w}.box.max", b["box"]["max"], 3)
            if not all(l < h for l, h in zip(lo, hi)):
                _fail(source, f"{w}.box", f"min {list(lo)} must be below max {list(hi)} on every axis")
            box = Box(lo, hi)
        lh = None
        if "lidar_height" in b:
            lh = _number(source, f"{w}.lidar_height", b["lidar_height"])
            # With a level LiDAR over flat ground a camera's height is the LiDAR's plus its z offset.
            for c in cameras:
                if c.body == bname and abs(lh + c.E[2][3] - c.height_above_ground) > 0.05:
                    _fail(source, f"camera '{c.name}'.height",
                          f"{c.height_above_ground} m disagrees with body '{bname}' lidar_height {lh} m + "
                          f"camera z offset {c.E[2][3]} m (tolerance 0.05 m; LiDAR frames are z-up over the ground)")
        bodies.append(Body(bname, i, lidar, tuple(ring), closed, box, lh))

    joints: List[Joint] = []
    raw_joints = d.get("joints", [])
    if not isinstance(raw_joints, list):
        _fail(source, "joints", "must be a list")
    for i, j in enumerate(raw_joints):
        w = f"joints[{i}]"
        _keys(source, w, j, ["parent", "child", "centre_in_parent", "centre_in_child"], ["rest_rotation"])
        for key in ("parent", "child"):
            if j[key] not in body_names:
                _fail(source, f"{w}.{key}", f"unknown body '{j[key]}' (bodies: {', '.join(map(str, body_names))})")
        if j["parent"] == j["child"]:
            _fail(source, w, "parent and child must be different bodies")
        rest = _matrix(source, f"{w}.rest_rotation", j.get("rest_rotation", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), 3, 3)
        _check_rotation(source, f"{w}.rest_rotation", rest)
        joints.append(Joint(j["parent"], j["child"], _vector(source, f"{w}.centre_in_parent", j["centre_in_parent"], 3),
                            _vector(source, f"{w}.centre_in_child", j["centre_in_child"], 3), rest))
    # The joints must form a tree rooted at body 0: one parent per other body, all reachable.
    root = bodies[0].name
    children = [j.child for j in joints]
    if len(joints) != len(bodies) - 1:
        _fail(source, "joints", f"{len(bodies)} bodies need exactly {len(bodies) - 1} joint(s), got {len(joints)}")
    if root in children:
        _fail(source, "joints", f"the reference body '{root}' (bodies[0]) cannot be a joint's child")
    if len(set(children)) != len(children):
        _fail(source, "joints", "a body is the child of more than one joint")
    reach, grew = {root}, True
    while grew:
        grew = False
        for j in joints:
            if j.parent in reach and j.child not in reach:
                reach.add(j.child)
                grew = True
    if len(reach) != len(bodies):
        _fail(source, "joints", f"bodies {sorted(set(body_names) - reach)} are not connected to '{root}'")

    perimeter = d.get("perimeter")
    if perimeter is None:
        if len(bodies) > 1:
            _fail(source, "perimeter", "a rig with several bodies needs 'perimeter' (all cameras in order around "
                                       "the vehicle outline) to type its cross-vehicle contexts")
        perimeter = list(bodies[0].ring)
    if not isinstance(perimeter, list) or sorted(perimeter) != sorted(cam_names) or len(set(perimeter)) != len(perimeter):
        _fail(source, "perimeter", f"must list every camera exactly once (cameras: {cam_names}), got {perimeter!r}")

    desc = d.get("description", "")
    if not isinstance(desc, str):
        _fail(source, "description", "must be a string")
    return Rig(name, desc, tuple(bodies), tuple(cameras), tuple(joints), tuple(perimeter), source)
