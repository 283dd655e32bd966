"""The procedural town of the synthetic dataset, as stacked primitive tensors for the C++
renderer (``articu::render_cameras`` / ``articu::render_lidar``, ``csrc/include/articu/render.h``).

World frame: metres, z up, the ground is the plane z = 0 (implicit, textured: asphalt road
with centre and edge markings along the road polyline, paving beside it, grass beyond).
Primitives (float64 rows):

* ``boxes (nb, 7)``: centre x, y, z, size x, y, z, yaw: buildings, parked and moving cars,
  clutter (containers, kiosks), the vehicle's own bodies;
* ``cylinders (nc, 5)``: x, y, base z, radius, height: poles, tree trunks;
* ``spheres (ns, 4)``: x, y, z, radius: tree crowns;
* ``info (nb + nc + ns, 3)`` int64 ``(material, tag, texture_id)``, boxes then cylinders then
  spheres. Materials: :data:`MATERIALS`. Tags are reported per pixel / LiDAR return:
  :data:`TAG_STATIC`, :data:`TAG_DYNAMIC` (other moving vehicles), ``TAG_BODY + b`` (body b
  of the ego vehicle); the renderer gives ``-1`` for sky and ``0`` for the ground.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from train.data.motion import Path

MATERIALS = {"building": 1, "vehicle": 2, "pole": 3, "trunk": 4, "foliage": 5, "clutter": 6, "own_body": 7}
TAG_STATIC, TAG_DYNAMIC, TAG_BODY = 0, 1, 2

ROAD_HALF_WIDTH = 3.5   # two 3.5 m lanes, the ego vehicle in the right one
SIDEWALK_WIDTH = 3.0
EGO_LANE_OFFSET = 1.75  # road centre line this far left of the ego path


def _empty(cols: int, dtype=torch.float64) -> Tensor:
    return torch.zeros(0, cols, dtype=dtype)


@dataclass
class Scene:
    """A set of primitives plus the road; ``+`` concatenates (keeps this scene's road)."""
    boxes: Tensor = field(default_factory=lambda: _empty(7))
    box_info: Tensor = field(default_factory=lambda: _empty(3, torch.int64))
    cylinders: Tensor = field(default_factory=lambda: _empty(5))
    cylinder_info: Tensor = field(default_factory=lambda: _empty(3, torch.int64))
    spheres: Tensor = field(default_factory=lambda: _empty(4))
    sphere_info: Tensor = field(default_factory=lambda: _empty(3, torch.int64))
    road: Tensor = field(default_factory=lambda: _empty(5))
    road_half_width: float = ROAD_HALF_WIDTH
    sidewalk_width: float = SIDEWALK_WIDTH
    texture_seed: int = 0

    def __add__(self, other: "Scene") -> "Scene":
        cat = torch.cat
        return Scene(cat([self.boxes, other.boxes]), cat([self.box_info, other.box_info]),
                     cat([self.cylinders, other.cylinders]), cat([self.cylinder_info, other.cylinder_info]),
                     cat([self.spheres, other.spheres]), cat([self.sphere_info, other.sphere_info]),
                     self.road, self.road_half_width, self.sidewalk_width, self.texture_seed)

    def info(self) -> Tensor:
        """``(nb + nc + ns, 3)`` info rows in the renderer's order."""
        return torch.cat([self.box_info, self.cylinder_info, self.sphere_info]).contiguous()

    @property
    def n_primitives(self) -> int:
        return len(self.boxes) + len(self.cylinders) + len(self.spheres)


def boxes_scene(boxes: Tensor, material: str, tag: int, texture_start: int = 0) -> Scene:
    """Boxes ``(n, 7)`` of one material and tag, texture ids ``texture_start + i``."""
    n = len(boxes)
    info = torch.stack([torch.full((n,), MATERIALS[material]), torch.full((n,), tag),
                        torch.arange(texture_start, texture_start + n)], -1).to(torch.int64)
    return Scene(boxes=boxes.to(torch.float64).reshape(n, 7), box_info=info)


def body_boxes(rig, world_T_body: Tensor) -> Tensor:
    """Scene boxes ``(n_bodies, 7)`` of the rig's body boxes at ``world_T_body (n_bodies, 4, 4)``
    (level bodies: yaw only). Bodies without a box are dropped."""
    lo, hi = rig.body_boxes()[:, 0], rig.body_boxes()[:, 1]
    keep = ~torch.isnan(lo).any(1)
    T = world_T_body.to(torch.float64)
    centre = (T[:, :3, :3] @ ((lo + hi) / 2)[:, :, None])[..., 0] + T[:, :3, 3]
    yaw = torch.atan2(T[:, 1, 0], T[:, 0, 0])
    return torch.cat([centre, hi - lo, yaw[:, None]], 1)[keep]


def ego_scene(rig, world_T_body: Tensor) -> Scene:
    """The ego vehicle's bodies, tagged ``TAG_BODY + b`` (cameras skip their own body)."""
    lo = rig.body_boxes()[:, 0]
    idx = [b for b in range(rig.n_bodies) if not torch.isnan(lo[b]).any()]
    boxes = body_boxes(rig, world_T_body)
    info = torch.tensor([[MATERIALS["own_body"], TAG_BODY + b, 9000 + b] for b in idx], dtype=torch.int64)
    return Scene(boxes=boxes, box_info=info.reshape(-1, 3))


def movers_scene(poses: Tensor, texture_start: int = 5000) -> Scene:
    """Cars ``(n, 3)`` ``(x, y, yaw)``, tagged :data:`TAG_DYNAMIC`."""
    n = len(poses)
    size = torch.tensor([4.4, 1.8, 1.5], dtype=torch.float64).expand(n, 3)
    boxes = torch.cat([poses[:, :2], torch.full((n, 1), 0.75, dtype=torch.float64), size, poses[:, 2:3]], 1)
    return boxes_scene(boxes, "vehicle", TAG_DYNAMIC, texture_start)


def _box_distance(points: Tensor, boxes: Tensor) -> Tensor:
    """``(n_boxes,)`` smallest xy distance from ``points (m, 2)`` to each yawed box footprint."""
    c, s = boxes[:, 6].cos(), boxes[:, 6].sin()
    d = points[None] - boxes[:, None, :2]                                   # (n, m, 2)
    lx = c[:, None] * d[..., 0] + s[:, None] * d[..., 1]
    ly = -s[:, None] * d[..., 0] + c[:, None] * d[..., 1]
    ex = (lx.abs() - boxes[:, None, 3] / 2).clamp(min=0)
    ey = (ly.abs() - boxes[:, None, 4] / 2).clamp(min=0)
    return (ex * ex + ey * ey).sqrt().amin(1)


def _merge_collinear(points: Tensor, tol: float = 1e-6) -> Tensor:
    """Segments ``(n, 4)`` of a polyline, consecutive collinear pieces merged (the straights
    become one segment each: the renderer's ground lookup tests fewer segments)."""
    d = points[1:] - points[:-1]
    heading = torch.atan2(d[:, 1], d[:, 0])
    turn = torch.remainder(heading[1:] - heading[:-1] + math.pi, 2 * math.pi) - math.pi
    keep = torch.cat([torch.tensor([0]), torch.nonzero(turn.abs() > tol).flatten() + 1, torch.tensor([len(points) - 1])])
    p = points[keep]
    return torch.cat([p[:-1], p[1:]], 1)


def town(path: Path, keep_clear: Tensor, seed: int = 0, building_density: float = 1.0) -> Scene:
    """A town along ``path`` (the ego vehicle's path): road, buildings, parked cars, clutter,
    poles and trees on both sides. Nothing is placed within 0.3 m of ``keep_clear`` (``(m, 2)``
    world xy points, :func:`train.data.motion.swept_points`) nor, for buildings, on the road
    or sidewalk. Deterministic in ``seed``."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    hw, sw = ROAD_HALF_WIDTH, SIDEWALK_WIDTH
    centre = path.offset(EGO_LANE_OFFSET, step=20)                             # road centre line, every metre
    seg = _merge_collinear(centre)
    arc = torch.cat([torch.zeros(1, dtype=torch.float64), (seg[:, 2:] - seg[:, :2]).norm(dim=1).cumsum(0)[:-1]])
    road = torch.cat([seg, arc[:, None]], 1)
    clear = keep_clear if len(keep_clear) else torch.zeros(0, 2, dtype=torch.float64)
    centre_sparse = centre

    def place(s_along: Tensor, offset: Tensor, along_size, across_size, z_size, yaw_jitter, min_road: float):
        """Candidate boxes at arc lengths / left offsets of the road centre, kept if clear."""
        xy, th = path.at(s_along)
        left = torch.stack([-th.sin(), th.cos()], -1)
        pos = xy + (EGO_LANE_OFFSET + offset)[:, None] * left
        boxes = torch.stack([pos[:, 0], pos[:, 1], z_size / 2, along_size, across_size, z_size,
                             th + yaw_jitter], -1)
        ok = _box_distance(centre_sparse, boxes) > min_road
        if len(clear):
            ok &= _box_distance(clear, boxes) > 0.3
        return boxes[ok]

    s0, s1 = float(path.s[0]), float(path.s[-1])
    parts = []
    # Buildings: a row per side, setback behind the sidewalk.
    for side in (-1.0, 1.0):
        s, rows = s0, []
        while s < s1:
            L = 7 + 13 * float(rnd(()))
            rows.append((s + L / 2, L))
            s += (L + 1 + 4 * float(rnd(()))) / building_density
        s_b = torch.tensor([r[0] for r in rows], dtype=torch.float64)
        L_b = torch.tensor([r[1] for r in rows], dtype=torch.float64)
        n = len(rows)
        depth = 8 + 6 * rnd(n)
        off = side * (hw + sw + 1.0 + 3 * rnd(n) + depth / 2)
        bld = place(s_b, off, L_b, depth, 5 + 17 * rnd(n), 0.08 * (rnd(n) - 0.5), hw + sw + 0.5)
        parts.append(boxes_scene(bld, "building", TAG_STATIC, 100 * len(parts)))
    # Parked cars in a parking strip just off the road, both sides.
    n = int((s1 - s0) / 9)
    side = torch.where(rnd(n) < 0.5, -1.0, 1.0)
    cars = place(s0 + (s1 - s0) * rnd(n), side * (hw + 1.0), torch.full((n,), 4.4, dtype=torch.float64),
                 torch.full((n,), 1.8, dtype=torch.float64), 1.4 + 0.3 * rnd(n), 0.1 * (rnd(n) - 0.5), hw - 0.2)
    parts.append(boxes_scene(cars, "vehicle", TAG_STATIC, 1000))
    # Clutter on the sidewalk: containers, kiosks, bins.
    n = int((s1 - s0) / 12)
    side = torch.where(rnd(n) < 0.5, -1.0, 1.0)
    clutter = place(s0 + (s1 - s0) * rnd(n), side * (hw + 1.0 + (sw - 1.6) * rnd(n)), 0.8 + 2.2 * rnd(n),
                    0.8 + 1.2 * rnd(n), 0.8 + 1.8 * rnd(n), math.pi * rnd(n), hw + 0.2)
    parts.append(boxes_scene(clutter, "clutter", TAG_STATIC, 2000))
    scene = Scene(road=road, texture_seed=seed)
    for p in parts:
        scene = scene + p
    # Poles and trees on the sidewalk's outer edge (thin footprint boxes for the clearance test).
    cyl, cyl_info, sph, sph_info = [], [], [], []
    for side in (-1.0, 1.0):
        s_p = torch.arange(s0 + 4 * float(rnd(())), s1, 8.0, dtype=torch.float64)
        n = len(s_p)
        off = side * (hw + sw - 0.6 + 0.3 * rnd(n))
        xy, th = path.at(s_p)
        left = torch.stack([-th.sin(), th.cos()], -1)
        pos = xy + (EGO_LANE_OFFSET + off)[:, None] * left
        tree = rnd(n) < 0.45
        r = torch.where(tree, 0.15 + 0.1 * rnd(n), 0.08 + 0.08 * rnd(n))
        h = torch.where(tree, 2.2 + 1.5 * rnd(n), 4 + 4 * rnd(n))
        crown = 1.2 + 1.0 * rnd(n)
        foot = torch.stack([pos[:, 0], pos[:, 1], h / 2, 2 * r, 2 * r, h, th], -1)
        reach = torch.where(tree, crown, r)  # crowns overhang: keep them off the vehicle too
        ok = _box_distance(centre_sparse, foot) > hw + 0.3
        if len(clear):
            ok &= _box_distance(clear, foot) > 0.3 + reach
        for i in torch.nonzero(ok).flatten().tolist():
            cyl.append([pos[i, 0], pos[i, 1], 0.0, r[i], h[i]])
            mat = MATERIALS["trunk"] if tree[i] else MATERIALS["pole"]
            cyl_info.append([mat, TAG_STATIC, 3000 + len(cyl)])
            if tree[i]:
                sph.append([pos[i, 0], pos[i, 1], h[i] + 0.7 * crown[i], crown[i]])
                sph_info.append([MATERIALS["foliage"], TAG_STATIC, 4000 + len(sph)])
    veg = Scene(cylinders=torch.tensor(cyl, dtype=torch.float64).reshape(-1, 5),
                cylinder_info=torch.tensor(cyl_info, dtype=torch.int64).reshape(-1, 3),
                spheres=torch.tensor(sph, dtype=torch.float64).reshape(-1, 4),
                sphere_info=torch.tensor(sph_info, dtype=torch.int64).reshape(-1, 3))
    return scene + veg
