"""Reductions of the per-pixel loss maps that the fused ops return."""
from typing import Optional

import torch
from torch import Tensor


def masked_mean(loss: Tensor, valid: Tensor, group_camera: Optional[Tensor] = None,
                num_cameras: Optional[int] = None) -> Tensor:
    """Masked mean of per-group loss maps: per camera, then over cameras.

    Normalising per camera first (the FSM_stable fix of CVCDepth's pooled mean)
    keeps cameras with few valid pixels from being drowned by the others.

    Args:
        loss, valid: ``(G, 1, H, W)`` as returned by the fused ops.
        group_camera: ``(G,)`` camera (target index) of each group; ``None`` pools all
            groups as one camera.
        num_cameras: number of cameras (default ``group_camera.max() + 1``; pass it
            under ``torch.compile`` to keep the graph free of data-dependent sizes).

    Returns:
        A scalar: the mean over cameras that have at least one valid pixel of
        ``sum(loss * valid) / sum(valid)`` over that camera's groups (0 if none).
    """
    mask = valid.to(loss.dtype)
    if group_camera is None:
        return (loss * mask).sum() / mask.sum().clamp_min(1)
    group_camera = group_camera.to(loss.device, torch.int64)
    if num_cameras is None:
        num_cameras = int(group_camera.max()) + 1 if group_camera.numel() else 0
    num = loss.new_zeros(num_cameras).index_add(0, group_camera, (loss * mask).flatten(1).sum(1))
    den = loss.new_zeros(num_cameras).index_add(0, group_camera, mask.flatten(1).sum(1))
    seen = den > 0
    per_camera = torch.where(seen, num / den.clamp_min(1), torch.zeros_like(num))
    return per_camera.sum() / seen.sum().clamp_min(1)
