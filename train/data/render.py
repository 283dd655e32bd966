"""Python side of the synthetic renderer: wrappers of ``articu::render_cameras`` /
``articu::render_lidar`` (C++, CPU, ``csrc/cpu/render.cpp``) and one whole rig frame.

Camera rays have camera-frame direction ``K^-1 [u, v, 1]`` (pixel centres at integer
coordinates), so the ray parameter of the first hit is the z-depth. LiDAR rays are unit
vectors at ``(elevation, azimuth)`` in the sensor frame (x forward, y left, z up, azimuth
counter-clockwise from x), so the parameter is the range.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import torch
from torch import Tensor

import articu_ops  # noqa: F401  (loads the extension: torch.ops.articu.*)
from articu_ops.rig import Rig
from train.data.scene import TAG_BODY, TAG_DYNAMIC, Scene, ego_scene

# Per-pixel labels written with every camera image (train/data/FORMAT.md).
LABEL_SCENE, LABEL_SKY, LABEL_OWN_VEHICLE, LABEL_DYNAMIC = 0, 1, 2, 3


@dataclass(frozen=True)
class LidarConfig:
    """A spinning LiDAR: ``beams`` rings evenly spread over ``elevation_deg``, ``azimuth_steps``
    rays per ring, returns in ``[min_range, max_range]`` metres."""
    beams: int = 32
    azimuth_steps: int = 2048
    elevation_deg: Tuple[float, float] = (-25.0, 15.0)
    min_range: float = 1.0
    max_range: float = 80.0

    def elevation(self) -> Tensor:
        return torch.deg2rad(torch.linspace(*self.elevation_deg, self.beams, dtype=torch.float64))


def render_cameras(scene: Scene, world_T_cam: Tensor, K: Tensor, height: int, width: int,
                   skip_tag: Optional[Tensor] = None, supersample: int = 1,
                   max_depth: float = 250.0) -> Tuple[Tensor, Tensor, Tensor]:
    """Render ``N`` pinhole cameras.

    Args:
        world_T_cam: ``(N, 4, 4)`` camera poses (camera frame x right, y down, z forward).
        K: ``(N, 3, 3)`` intrinsics at ``height x width``.
        skip_tag: ``(N,)`` int64: primitives with this tag are invisible to that camera (its own
            body); default -1 (skip nothing).
        supersample: ``s x s`` colour samples per pixel (anti-aliasing); depth and tags come
            from the pixel-centre ray.

    Returns:
        ``image (N, 3, H, W)`` float32 in [0, 1], ``depth (N, 1, H, W)`` float32 z-depth in metres
        (0 = sky / beyond ``max_depth``), ``tag (N, 1, H, W)`` int32 (-1 sky, 0 ground, else the
        primitive's tag).
    """
    N = world_T_cam.shape[0]
    if skip_tag is None:
        skip_tag = torch.full((N,), -1, dtype=torch.int64)
    return torch.ops.articu.render_cameras(
        world_T_cam.to(torch.float64), K.to(torch.float64), int(height), int(width), skip_tag.to(torch.int64),
        scene.boxes, scene.cylinders, scene.spheres, scene.info(), scene.road, scene.road_half_width,
        scene.sidewalk_width, int(scene.texture_seed), int(supersample), float(max_depth))


def render_lidar(scene: Scene, world_T_lidar: Tensor, config: LidarConfig = LidarConfig(),
                 skip_tag: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """``ranges (S, beams, azimuth_steps)`` float64 (0 = no return) and ``tag`` int32 of ``S``
    sweeps at ``world_T_lidar (S, 4, 4)``."""
    S = world_T_lidar.shape[0]
    if skip_tag is None:
        skip_tag = torch.full((S,), -1, dtype=torch.int64)
    return torch.ops.articu.render_lidar(
        world_T_lidar.to(torch.float64), config.elevation(), int(config.azimuth_steps), skip_tag.to(torch.int64),
        scene.boxes, scene.cylinders, scene.spheres, scene.info(), float(config.max_range))


@functools.lru_cache(maxsize=8)
def lidar_directions(config: LidarConfig) -> Tensor:
    """``(beams, azimuth_steps, 3)`` unit ray directions in the sensor frame (the renderer's);
    cached, do not modify."""
    el = config.elevation()
    az = torch.arange(config.azimuth_steps, dtype=torch.float64) * (2 * math.pi / config.azimuth_steps)
    el, az = torch.meshgrid(el, az, indexing="ij")
    return torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], -1)


def lidar_points(ranges: Tensor, tags: Tensor, config: LidarConfig, keep_own_vehicle: bool = False) -> Tensor:
    """``(P, 3)`` float32 points of one sweep in its sensor frame: returns within the range
    limits; the ego vehicle's own bodies are cropped (as a driver does) unless asked."""
    keep = (ranges >= config.min_range) & (ranges <= config.max_range)
    if not keep_own_vehicle:
        keep &= tags < TAG_BODY
    return (lidar_directions(config) * ranges[..., None])[keep].to(torch.float32)


def labels_from_tags(tag: Tensor) -> Tensor:
    """Per-pixel labels (uint8) from the renderer's tags."""
    out = torch.full_like(tag, LABEL_SCENE, dtype=torch.uint8)
    out[tag < 0] = LABEL_SKY
    out[tag == TAG_DYNAMIC] = LABEL_DYNAMIC
    out[tag >= TAG_BODY] = LABEL_OWN_VEHICLE
    return out


def render_frame(rig: Rig, scene: Scene, world_T_body: Tensor, height: int, width: int,
                 lidar: Optional[LidarConfig] = LidarConfig(), supersample: int = 1,
                 gain: Optional[Tensor] = None, noise_std: float = 0.0,
                 generator: Optional[torch.Generator] = None) -> Dict[str, Tensor]:
    """One rig frame: every camera and every body's LiDAR at ``world_T_body (n_bodies, 4, 4)``.

    ``scene`` is the world without the ego vehicle; its bodies are added here (each camera
    and LiDAR skips its own body). ``gain (n_cams,)`` multiplies each camera's image (exposure
    differences), ``noise_std`` adds Gaussian sensor noise (both off by default: exact images).

    Returns ``image (n_cams, 3, H, W)``, ``depth (n_cams, 1, H, W)``, ``label (n_cams, 1, H, W)``
    uint8 (:data:`LABEL_SCENE` ...), ``tag`` (raw), and ``lidar``: a list of ``(P_b, 3)`` float32
    point clouds, one per body, in that body's LiDAR frame.
    """
    full = scene + ego_scene(rig, world_T_body)
    cam_body = rig.cam_body()
    world_T_cam = world_T_body.to(torch.float64)[cam_body] @ rig.E()
    K = rig.intrinsics(height, width)
    image, depth, tag = render_cameras(full, world_T_cam, K, height, width, TAG_BODY + cam_body, supersample)
    if gain is not None:
        image = image * gain.to(image)[:, None, None, None]
    if noise_std > 0:
        image = image + noise_std * torch.randn(image.shape, generator=generator, dtype=image.dtype)
    if gain is not None or noise_std > 0:
        image = image.clamp(0, 1)
    out = {"image": image, "depth": depth, "tag": tag, "label": labels_from_tags(tag)}
    if lidar is not None:
        ranges, tags = render_lidar(full, world_T_body, lidar, TAG_BODY + torch.arange(rig.n_bodies))
        out["lidar"] = [lidar_points(ranges[b], tags[b], lidar) for b in range(rig.n_bodies)]
    return out


def points_to_camera_depth(points: Tensor, cam_T_points: Tensor, K: Tensor, height: int, width: int) -> Tensor:
    """Sparse z-depth ``(1, H, W)`` of ``points (P, 3)`` projected into a camera (nearest pixel,
    the closest point wins; 0 = no point)."""
    p = points.to(torch.float64) @ cam_T_points[:3, :3].T.to(torch.float64) + cam_T_points[:3, 3].to(torch.float64)
    z = p[:, 2]
    front = z > 1e-3
    p, z = p[front], z[front]
    uv = p @ K.to(torch.float64).T
    u = torch.round(uv[:, 0] / uv[:, 2]).long()
    v = torch.round(uv[:, 1] / uv[:, 2]).long()
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    idx = v[inside] * width + u[inside]
    out = torch.full((height * width,), math.inf, dtype=torch.float64)
    out.scatter_reduce_(0, idx, z[inside], reduce="amin")
    out[torch.isinf(out)] = 0
    return out.reshape(1, height, width).to(torch.float32)


def camera_poses(rig: Rig, world_T_body: Tensor) -> Tensor:
    """``(..., n_cams, 4, 4)`` world poses of the cameras from body poses ``(..., n_bodies, 4, 4)``."""
    return world_T_body.to(torch.float64).index_select(-3, rig.cam_body()) @ rig.E()


__all__ = ["LidarConfig", "render_cameras", "render_lidar", "lidar_points", "lidar_directions", "render_frame",
           "labels_from_tags", "points_to_camera_depth", "camera_poses",
           "LABEL_SCENE", "LABEL_SKY", "LABEL_OWN_VEHICLE", "LABEL_DYNAMIC"]
