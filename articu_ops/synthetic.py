"""Synthetic scenes with exact ground truth, for the registration tests and benchmarks.

A street (ground plane, building blocks, parked cars, yawed clutter boxes, poles) and a
ray-cast spinning LiDAR (32 beams by default, like the paper's sensors). Everything is
float64 torch, in metres, world frame z up with the ground at z = 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor


@dataclass
class Scene:
    boxes: Tensor       # (nb, 7): centre xyz, size xyz, yaw (radians)
    poles: Tensor       # (np, 4): x, y, radius, height (vertical cylinders standing on the ground)

    def with_boxes(self, extra: Tensor) -> "Scene":
        return Scene(torch.cat([self.boxes, extra.to(self.boxes)]), self.poles)


def street_scene(seed: int = 0, length: float = 120.0) -> Scene:
    """A straight street along x: building blocks both sides, cars, clutter and poles."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=torch.float64)  # noqa: E731
    boxes = []
    for side in (-1, 1):
        x = -length / 2
        while x < length / 2:
            L = 8 + 12 * float(rnd(1))
            gap = 1 + 4 * float(rnd(1))
            setback = 9 + 3 * float(rnd(1))
            h = 6 + 14 * float(rnd(1))
            boxes.append([x + L / 2, side * (setback + 5), h / 2, L, 10.0, h, 0.0])
            x += L + gap
        for _ in range(8):  # parked cars
            boxes.append([(rnd(1).item() - 0.5) * length * 0.8, side * 5.2, 0.75, 4.5, 1.8, 1.5, 0.05 * (rnd(1).item() - 0.5)])
    for _ in range(14):  # yawed clutter: kiosks, containers, bus shelters
        boxes.append([(rnd(1).item() - 0.5) * length * 0.7, (rnd(1).item() - 0.5) * 12, 1.0 + rnd(1).item(),
                      1 + 3 * rnd(1).item(), 1 + 2 * rnd(1).item(), 2 + 2 * rnd(1).item(), math.pi * rnd(1).item()])
    poles = []
    for side in (-1, 1):
        for x in torch.arange(-length / 2, length / 2, 9.0):
            poles.append([float(x) + 2 * rnd(1).item(), side * 6.8, 0.15 + 0.15 * rnd(1).item(), 4 + 4 * rnd(1).item()])
    return Scene(torch.tensor(boxes, dtype=torch.float64), torch.tensor(poles, dtype=torch.float64))


def body_boxes_in_world(box_min: Tensor, box_max: Tensor, W_T_body: Tensor) -> Tensor:
    """Scene boxes ``(n, 7)`` of vehicle bodies: their boxes (body frame) placed at ``W_T_body (n, 4, 4)``.

    Bodies must be level (yaw only), as scene boxes are yawed, not tilted."""
    centre = (W_T_body[:, :3, :3] @ ((box_min + box_max) / 2)[:, :, None])[..., 0] + W_T_body[:, :3, 3]
    yaw = torch.atan2(W_T_body[:, 1, 0], W_T_body[:, 0, 0])
    return torch.cat([centre, box_max - box_min, yaw[:, None]], 1)


def cast(scene: Scene, origin: Tensor, dirs: Tensor, max_range: float) -> Tensor:
    """Distance along unit rays ``dirs (n, 3)`` from ``origin (3,)`` to the first hit; inf on a miss."""
    o, d = origin, dirs
    t = torch.where(d[:, 2] < -1e-12, -o[2] / d[:, 2].clamp(max=-1e-12), torch.full_like(d[:, 2], math.inf))
    for chunk in torch.split(scene.boxes, 64):
        c, s, yaw = chunk[:, :3], chunk[:, 3:6], chunk[:, 6]
        cy, sy = torch.cos(yaw), torch.sin(yaw)
        # Rays in each box's frame (rotate by -yaw about z).
        def to_box(v):
            return torch.stack([cy * v[..., 0] + sy * v[..., 1], -sy * v[..., 0] + cy * v[..., 1], v[..., 2]], -1)
        ol = to_box((o - c)[None].expand(len(d), -1, -1))               # (n, nb, 3)
        dl = to_box(d[:, None, :].expand(-1, len(chunk), -1))
        inv = 1.0 / torch.where(dl.abs() > 1e-12, dl, torch.full_like(dl, 1e-12))
        t0, t1 = (-s / 2 - ol) * inv, (s / 2 - ol) * inv
        near, far = torch.minimum(t0, t1).amax(-1), torch.maximum(t0, t1).amin(-1)
        hit = (near <= far) & (near > 1e-6)
        t = torch.minimum(t, torch.where(hit, near, torch.full_like(near, math.inf)).amin(-1))
    if len(scene.poles):
        p = scene.poles
        ox, oy = o[0] - p[:, 0], o[1] - p[:, 1]                          # (np,)
        dx, dy = d[:, 0:1], d[:, 1:2]                                     # (n, 1)
        a = dx * dx + dy * dy
        b = 2 * (ox * dx + oy * dy)
        cc = ox * ox + oy * oy - p[:, 2] ** 2
        disc = b * b - 4 * a * cc
        tc = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a.clamp(min=1e-12))
        z = o[2] + tc * d[:, 2:3]
        hit = (disc > 0) & (tc > 1e-6) & (z >= 0) & (z <= p[:, 3])
        t = torch.minimum(t, torch.where(hit, tc, torch.full_like(tc, math.inf)).amin(-1))
    return torch.where(t <= max_range, t, torch.full_like(t, math.inf))


def lidar_sweep(scene: Scene, W_T_lidar: Tensor, beams: int = 32, azimuth_steps: int = 2048,
                elevation_deg=(-25.0, 15.0), max_range: float = 80.0, min_range: float = 1.0,
                range_noise: float = 0.0, seed: int = 0, crop_box: Optional[Tensor] = None) -> Tensor:
    """One revolution of a spinning LiDAR at ``W_T_lidar`` (4, 4): ``(N, 3)`` hits in the LiDAR frame.

    ``range_noise`` is the standard deviation (m) of Gaussian noise along each ray; hits
    closer than ``min_range`` and, with ``crop_box`` ``(2, 3)`` min/max in the LiDAR frame,
    hits inside that box (the sensor's own vehicle) are dropped, as a driver would.
    """
    g = torch.Generator().manual_seed(seed)
    el = torch.deg2rad(torch.linspace(elevation_deg[0], elevation_deg[1], beams, dtype=torch.float64))
    az = torch.arange(azimuth_steps, dtype=torch.float64) * (2 * math.pi / azimuth_steps)
    el, az = torch.meshgrid(el, az, indexing="ij")
    local = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1).reshape(-1, 3)
    R, o = W_T_lidar[:3, :3], W_T_lidar[:3, 3]
    parts = []
    for chunk in torch.split(local, 8192):
        r = cast(scene, o, chunk @ R.T, max_range)
        keep = torch.isfinite(r) & (r >= min_range)
        rr = r[keep]
        if range_noise > 0:
            rr = rr + range_noise * torch.randn(rr.shape, generator=g, dtype=torch.float64)
        parts.append(chunk[keep] * rr[:, None])
    pts = torch.cat(parts)
    if crop_box is not None:
        inside = ((pts >= crop_box[0]) & (pts <= crop_box[1])).all(1)
        pts = pts[~inside]
    return pts


def transform_points(T: Tensor, pts: Tensor) -> Tensor:
    """``T (4, 4)`` applied to ``pts (N, 3)``."""
    return pts @ T[:3, :3].T + T[:3, 3]
