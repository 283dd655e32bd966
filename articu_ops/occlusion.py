"""Dynamic self-occlusion masks: where a camera sees another body of its own vehicle.

On an articulated vehicle the other body moves in every camera's view as the
articulation changes (the paper's Fig. 7: C2, C3, C7, C8), so a fixed per-camera mask
cannot cover it. Each body's box (``box`` in the rig file, in its LiDAR frame) is placed
at the current body poses and ray-cast from every pixel centre of every camera: a pixel
is occluded when its ray hits another body's box in front of the camera. Static masks
(the camera's own body, mounts, lens housing; e.g. the peers' hand-drawn PNGs) combine
by logical and / product.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from articu_ops.poses import rigid_inverse
from articu_ops.rig import Rig


def self_occlusion_masks(rig: Rig, ref_T_body: Tensor, height: int, width: int, K: Optional[Tensor] = None,
                         margin: float = 0.0, static_masks: Optional[Tensor] = None) -> Tensor:
    """Valid-pixel masks ``(B, n_cams, 1, H, W)``: False where a pixel shows another body.

    Args:
        ref_T_body: ``(B, n_bodies, 4, 4)`` body poses in the reference body at the images'
            time (:func:`articu_ops.poses.body_poses` at the articulation, or ICP).
        height, width: image size of the masks.
        K: ``(n_cams, 3, 3)`` or ``(B, n_cams, 3, 3)`` intrinsics at that size; default
            ``rig.intrinsics(height, width)``.
        margin: metres added to every side of each box (a safety band at the silhouette).
        static_masks: optional ``(n_cams, H, W)``, ``(n_cams, 1, H, W)`` or ``(B, n_cams, 1, H, W)``
            per-camera masks, True / 1 = valid. Bool masks are and-ed (bool result); float
            masks multiply (float result, keeping soft edges).

    Returns:
        ``(B, n_cams, 1, H, W)`` bool (or float with float ``static_masks``). A camera's own
        body is never tested (it is static in that camera: the static mask's job); bodies
        without a box occlude nothing.
    """
    nb, n = rig.n_bodies, rig.n_cams
    if not isinstance(ref_T_body, Tensor) or ref_T_body.dim() != 4 or ref_T_body.shape[1:] != (nb, 4, 4):
        raise ValueError(f"argument 'ref_T_body' must have shape (B, n_bodies={nb}, 4, 4), got "
                         f"{tuple(ref_T_body.shape) if isinstance(ref_T_body, Tensor) else type(ref_T_body).__name__}")
    if height <= 0 or width <= 0:
        raise ValueError(f"arguments 'height' and 'width' must be positive, got {height} x {width}")
    if margin < 0:
        raise ValueError(f"argument 'margin' must be >= 0 metres, got {margin}")
    B, dtype, device = ref_T_body.shape[0], ref_T_body.dtype, ref_T_body.device
    if K is None:
        K = rig.intrinsics(height, width, dtype, device)
    if K.dim() == 3:
        K = K.expand(B, *K.shape)
    if K.shape != (B, n, 3, 3):
        raise ValueError(f"argument 'K' must have shape (n_cams={n}, 3, 3) or (B, {n}, 3, 3), got {tuple(K.shape)}")

    valid = torch.ones(B, n, height, width, dtype=torch.bool, device=device)
    boxes = rig.body_boxes(dtype, device)
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)                                   # (H, W, 3)
    rays = torch.einsum("bcij,hwj->bchwi", torch.linalg.inv(K), pix)                    # camera frame
    E = rig.E(dtype, device)
    cam_body = rig.cam_body(device)
    ref_T_cam = ref_T_body[:, cam_body] @ E                                              # (B, n, 4, 4)
    for k in range(nb):
        if torch.isnan(boxes[k]).any():
            continue
        lo, hi = boxes[k, 0] - margin, boxes[k, 1] + margin
        # Rays in body k's frame: origin o, direction d (per pixel).
        k_T_cam = rigid_inverse(ref_T_body[:, k:k + 1]) @ ref_T_cam                      # (B, n, 4, 4)
        o = k_T_cam[:, :, None, None, :3, 3]                                             # (B, n, 1, 1, 3)
        d = torch.einsum("bcij,bchwj->bchwi", k_T_cam[:, :, :3, :3], rays)
        safe = torch.where(d.abs() > 1e-12, d, torch.full_like(d, 1e-12))
        t0, t1 = (lo - o) / safe, (hi - o) / safe
        near = torch.minimum(t0, t1).amax(-1)
        far = torch.maximum(t0, t1).amin(-1)
        hit = (near <= far) & (far > 0)
        other = (cam_body != k)[None, :, None, None]
        valid &= ~(hit & other)
    valid = valid[:, :, None]
    if static_masks is None:
        return valid
    s = static_masks
    if s.dim() == 3:
        s = s[:, None]
    if s.dim() == 4:
        s = s[None]
    if s.shape[1:] != (n, 1, height, width) or s.shape[0] not in (1, B):
        raise ValueError(f"argument 'static_masks' must have shape (n_cams={n}, H, W), (n_cams, 1, H, W) or "
                         f"(B, n_cams, 1, H, W) with H, W = {height}, {width}, got {tuple(static_masks.shape)}")
    return valid & s.to(device) if s.dtype == torch.bool else valid.to(s.dtype) * s.to(device)
