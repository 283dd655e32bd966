"""Vehicle motion of the synthetic dataset: a path of straights and turns, the front body
driving along it, the rear body following by trailer kinematics.

* The path is a curvature profile (straights, circular arcs) integrated into a dense
  polyline of ``(x, y, heading)``; the front body's LiDAR frame drives along it at a
  constant speed, level, ``lidar_height`` over the ground (z up, x forward).
* The rear body hangs on the rig's ball joint (the hitch: ``centre_in_parent`` of the
  joint, behind the front body) and rolls without side slip about its own LiDAR origin
  (its "axle"), the standard trailer model: ``d theta_r / ds = (dh/ds . n_r) / L`` with
  ``h`` the hitch, ``n_r`` the rear body's left axis and ``L`` the joint's distance to the
  rear origin. The articulation angle is ``theta_r - theta_f`` (positive: the rear body
  turned counter-clockwise, :func:`articu_ops.poses.ball_joint_transform`), and the rear
  pose is composed from it with :func:`articu_ops.poses.body_poses`, so ``world_T_body``
  and the angle agree exactly.

In steady turning of radius ``R`` with hitch offset ``a`` and rear arm ``L`` the angle is
``atan(a / R) + atan(L / sqrt(R^2 + a^2 - L^2))`` (``2 atan(2.5 / R)`` for the default rig):
the default path's 7.5-10 m city turns give 28-37 deg.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import torch
from torch import Tensor

from articu_ops.poses import body_poses, make_pose, rotation_from_ypr
from articu_ops.rig import Rig

PATH_STEP = 0.05  # metres between polyline samples


@dataclass
class Path:
    """Dense polyline: ``xy (n, 2)``, ``heading (n,)`` radians, arc length ``s (n,)`` (float64)."""
    xy: Tensor
    heading: Tensor
    s: Tensor

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: Tensor) -> Tuple[Tensor, Tensor]:
        """Position ``(..., 2)`` and heading ``(...)`` at arc lengths ``s`` (clamped to the path)."""
        s = torch.as_tensor(s, dtype=torch.float64).clamp(float(self.s[0]), float(self.s[-1]))
        f = (s - self.s[0]) / PATH_STEP
        i = f.floor().long().clamp(0, len(self.s) - 2)
        w = (f - i)[..., None]
        xy = self.xy[i] * (1 - w) + self.xy[i + 1] * w
        dh = torch.remainder(self.heading[i + 1] - self.heading[i] + math.pi, 2 * math.pi) - math.pi
        return xy, self.heading[i] + dh * w[..., 0]

    def offset(self, lateral: float, step: int = 20) -> Tensor:
        """``(m, 2)`` points ``lateral`` metres to the left of every ``step``-th sample."""
        n = torch.stack([-self.heading.sin(), self.heading.cos()], -1)
        return (self.xy + lateral * n)[::step]


def path_from_segments(segments: Sequence[Tuple[float, float]], start_xy=(0.0, 0.0), start_heading: float = 0.0,
                       lead_in: float = 0.0) -> Path:
    """Integrate ``segments`` of ``(length m, curvature 1/m)``; ``lead_in`` metres of straight
    before ``s = 0`` (scenery behind the start)."""
    kappa, total = [], 0.0
    for length, k in [(lead_in, 0.0)] + list(segments):
        n = int(round(length / PATH_STEP))
        kappa.append(torch.full((n,), float(k), dtype=torch.float64))
        total += n * PATH_STEP
    kappa = torch.cat(kappa)
    # Exact integration per step (arcs and straights), heading at the step's start.
    heading = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(kappa * PATH_STEP, 0)]) + start_heading
    h0, dth = heading[:-1], kappa * PATH_STEP
    small = dth.abs() < 1e-12
    safe = torch.where(small, torch.ones_like(dth), dth)
    # Chord of an arc step: length ds * sinc(dth/2), direction h0 + dth/2.
    chord = torch.where(small, torch.full_like(dth, PATH_STEP), 2 * PATH_STEP / safe * torch.sin(safe / 2))
    step = torch.stack([chord * torch.cos(h0 + dth / 2), chord * torch.sin(h0 + dth / 2)], -1)
    xy = torch.cat([torch.zeros(1, 2, dtype=torch.float64), torch.cumsum(step, 0)]) + torch.tensor(start_xy,
                                                                                                 dtype=torch.float64)
    s = torch.arange(len(heading), dtype=torch.float64) * PATH_STEP - lead_in
    # Start the lead-in so that s = 0 sits at start_xy.
    i0 = int(round(lead_in / PATH_STEP))
    xy = xy - xy[i0] + torch.tensor(start_xy, dtype=torch.float64)
    return Path(xy, heading, s)


def town_path(length: float, seed: int = 0, radius=(7.5, 10.0), straight=(15.0, 40.0), lead_in: float = 80.0) -> Path:
    """Straights and 60-90 deg city turns of ``radius`` metres, alternating left and right
    (so the articulation swings both ways), at least ``length`` metres after ``s = 0``."""
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: lo + (hi - lo) * float(torch.rand((), generator=g, dtype=torch.float64))  # noqa: E731
    segs: List[Tuple[float, float]] = [(u(*straight), 0.0)]
    side = 1.0 if float(torch.rand((), generator=g)) < 0.5 else -1.0
    total = segs[0][0]
    while total < length:
        R = u(*radius)
        angle = math.radians(u(60.0, 90.0))
        segs.append((R * angle, side / R))
        segs.append((u(*straight), 0.0))
        total += R * angle + segs[-1][0]
        side = -side
    segs.append((100.0, 0.0))  # scenery past the last frame
    return path_from_segments(segs, lead_in=lead_in)


@dataclass
class Motion:
    """Per-frame ground truth: ``world_T_body (n_frames, n_bodies, 4, 4)``, ``articulation
    (n_frames, n_joints)`` radians, ``timestamp (n_frames,)`` seconds, ``s (n_frames,)`` arc
    length of the front body (float64)."""
    world_T_body: Tensor
    articulation: Tensor
    timestamp: Tensor
    s: Tensor


def _pose_2d(xy: Tensor, heading: Tensor, z: float) -> Tensor:
    zeros = torch.zeros_like(heading)
    R = rotation_from_ypr(torch.stack([heading, zeros, zeros], -1))
    t = torch.cat([xy, torch.full_like(heading[..., None], z)], -1)
    return make_pose(R, t)


def simulate(rig: Rig, path: Path, n_frames: int, fps: float = 10.0, speed: float = 5.0,
             start_s: float = 0.0) -> Motion:
    """Drive the rig along ``path``: frame k at ``s = start_s + speed k / fps``.

    Two-body rigs (one joint, yaw about z) get trailer kinematics; a one-body rig just
    follows the path. The rear body starts aligned with the front (the path's lead-in is
    straight) and is integrated over the whole lead-in, so it has settled at s = 0.
    """
    if n_frames < 1:
        raise ValueError(f"simulate: 'n_frames' must be >= 1, got {n_frames}")
    if len(rig.joints) > 1:
        raise ValueError(f"simulate: rig '{rig.name}' has {len(rig.joints)} joints; trailer kinematics handle one")
    lidar_h = [b.lidar_height for b in rig.bodies]
    if any(h is None for h in lidar_h):
        raise ValueError(f"simulate: every body of rig '{rig.name}' needs 'lidar_height' (its LiDAR over the ground)")
    s_frames = start_s + torch.arange(n_frames, dtype=torch.float64) * (speed / fps)
    if float(s_frames[-1]) > path.length:
        raise ValueError(f"simulate: {n_frames} frames at {speed} m/s, {fps} Hz need {float(s_frames[-1]):.1f} m "
                         f"of path, it has {path.length:.1f} m")
    xy_f, th_f = path.at(s_frames)
    W_T_front = _pose_2d(xy_f, th_f, lidar_h[0])
    if not rig.joints:
        return Motion(W_T_front[:, None], torch.zeros(n_frames, 0, dtype=torch.float64),
                      torch.arange(n_frames, dtype=torch.float64) / fps, s_frames)
    joint = rig.joints[0]
    a = torch.tensor(joint.centre_in_parent[:2], dtype=torch.float64)
    L = math.hypot(*joint.centre_in_child[:2])
    if L < 1e-6:
        raise ValueError("simulate: the joint centre sits on the child's origin; the trailer model needs a rear arm")
    # Integrate the rear heading along the whole polyline (midpoint rule on the hitch path).
    c, s_ = path.heading.cos(), path.heading.sin()
    hitch = path.xy + torch.stack([c * a[0] - s_ * a[1], s_ * a[0] + c * a[1]], -1)
    dh = hitch[1:] - hitch[:-1]
    th = float(path.heading[0])
    out = [th]
    for dx, dy in dh.tolist():
        mid = th + 0.5 * (-dx * math.sin(th) + dy * math.cos(th)) / L
        th = th + (-dx * math.sin(mid) + dy * math.cos(mid)) / L
        out.append(th)
    th_r = torch.tensor(out, dtype=torch.float64)
    # Sample at the frames (linear in the dense polyline).
    f = (s_frames - path.s[0]) / PATH_STEP
    i = f.floor().long().clamp(0, len(path.s) - 2)
    w = f - i
    th_rear = th_r[i] * (1 - w) + th_r[i + 1] * w
    angle = torch.remainder(th_rear - th_f + math.pi, 2 * math.pi) - math.pi
    ref = body_poses(rig, angle[:, None])                                 # (n, 2, 4, 4)
    world = W_T_front[:, None] @ ref
    return Motion(world, angle[:, None], torch.arange(n_frames, dtype=torch.float64) / fps, s_frames)


def swept_points(rig: Rig, motion: Motion, spacing: float = 0.5, margin: float = 0.4) -> Tensor:
    """``(m, 2)`` world xy points on the outlines of every body box at every frame, boxes grown
    by ``margin``: the ground the vehicle covers (scenery must keep clear of it)."""
    boxes = rig.body_boxes()
    pts = []
    for b in range(rig.n_bodies):
        lo, hi = boxes[b, 0, :2] - margin, boxes[b, 1, :2] + margin
        if torch.isnan(lo).any():
            continue
        nx = max(2, int(math.ceil(float(hi[0] - lo[0]) / spacing)) + 1)
        ny = max(2, int(math.ceil(float(hi[1] - lo[1]) / spacing)) + 1)
        gx = torch.linspace(float(lo[0]), float(hi[0]), nx, dtype=torch.float64)
        gy = torch.linspace(float(lo[1]), float(hi[1]), ny, dtype=torch.float64)
        X, Y = torch.meshgrid(gx, gy, indexing="ij")
        local = torch.stack([X.flatten(), Y.flatten()], -1)
        T = motion.world_T_body[:, b]
        pts.append((local[None] @ T[:, :2, :2].transpose(1, 2) + T[:, None, :2, 3]).reshape(-1, 2))
    return torch.cat(pts) if pts else torch.zeros(0, 2, dtype=torch.float64)


def movers_along(path: Path, n: int, n_frames: int, fps: float, seed: int, lateral: float = 3.5,
                 speed: Tuple[float, float] = (3.0, 7.0), ego_s: Optional[Tensor] = None) -> Tensor:
    """Poses ``(n_frames, n, 3)`` ``(x, y, yaw)`` of ``n`` cars driving against the ego vehicle,
    ``lateral`` metres left of the path (the oncoming lane), starting ahead of it."""
    g = torch.Generator().manual_seed(seed)
    s0 = 0.0 if ego_s is None else float(ego_s[0])
    span = max(30.0, (0.0 if ego_s is None else float(ego_s[-1] - ego_s[0])) + 60.0)
    start = s0 + 15.0 + span * torch.rand(n, generator=g, dtype=torch.float64)
    v = speed[0] + (speed[1] - speed[0]) * torch.rand(n, generator=g, dtype=torch.float64)
    t = torch.arange(n_frames, dtype=torch.float64)[:, None] / fps
    s = start[None] - v[None] * t                                       # (n_frames, n)
    xy, th = path.at(s)
    left = torch.stack([-th.sin(), th.cos()], -1)
    return torch.cat([xy + lateral * left, (th + math.pi)[..., None]], -1)
