"""Reductions of the per-pixel loss maps that the fused ops return."""
from typing import Optional, Tuple

import math

import torch
from torch import Tensor


def masked_mean(loss: Tensor, valid: Tensor, group_camera: Optional[Tensor] = None,
                num_cameras: Optional[int] = None, min_count: float = 0.0, num_rigs: Optional[int] = None) -> Tensor:
    """Masked mean of per-group loss maps: per camera, then over cameras.

    Normalising per camera first (the FSM_stable fix of CVCDepth's pooled mean)
    keeps cameras with few valid pixels from being drowned by the others.

    Args:
        loss, valid: ``(G, 1, H, W)`` as returned by the fused ops.
        group_camera: ``(G,)`` camera (target index) of each group; ``None`` pools all
            groups as one camera.
        num_cameras: number of cameras (default ``group_camera.max() + 1``; pass it
            under ``torch.compile`` to keep the graph free of data-dependent sizes).
        min_count: support a camera needs for full weight. With the default 0 every camera
            with a valid pixel weighs the same, so one stray valid pixel (a "ground" pixel on
            a wall) weighs as much as a camera of thousands. With ``min_count > 0`` a camera
            of ``c`` valid pixels has its mean scaled by ``min(1, c / min_count)`` before the
            mean over cameras: well-supported cameras keep the per-camera normalisation, a
            stray pixel cannot dominate.
        num_rigs: cameras are ``num_rigs`` rigs of ``num_cameras / num_rigs`` cameras each
            (the targets ordered by rig): the mean over cameras is taken per rig, then over the
            rigs, so a batch gives the mean of its rigs' values whatever cameras each rig sees
            (a data-parallel run then equals one process on the same global batch).

    Returns:
        A scalar: the (weighted) mean over cameras that have at least one valid pixel of
        ``sum(loss * valid) / sum(valid)`` over that camera's groups (0 if none).
    """
    if group_camera is None:
        mask = valid.to(loss.dtype)
        return (loss * mask).sum() / mask.sum().clamp_min(1)
    num, den = group_sums(loss, valid)
    return camera_mean(num, den, group_camera, num_cameras, min_count, num_rigs)


def group_sums(loss: Tensor, valid: Tensor) -> Tuple[Tensor, Tensor]:
    """Per group ``(sum(loss * valid), sum(valid))``, each ``(G,)``: what :func:`camera_mean` reduces.

    Several terms that share one op call reduce their groups from these two vectors, so the
    ``(G, 1, H, W)`` maps are read once, not once per term."""
    mask = valid.to(loss.dtype)
    return (loss * mask).flatten(1).sum(1), mask.flatten(1).sum(1)


def camera_mean(num: Tensor, den: Tensor, group_camera: Tensor, num_cameras: Optional[int] = None,
                min_count: float = 0.0, num_rigs: Optional[int] = None, num_terms: Optional[int] = None) -> Tensor:
    """:func:`masked_mean` from per-group sums ``num, den (G,)`` (:func:`group_sums`).

    With ``num_terms`` the groups belong to that many terms, ``group_camera`` being
    ``term * num_cameras + camera``: the terms reduce together and the result is ``(num_terms,)``,
    each the value a call on that term's groups alone would give."""
    group_camera = group_camera.to(num.device, torch.int64)
    if num_cameras is None:
        num_cameras = int(group_camera.max()) + 1 if group_camera.numel() else 0
    T = 1 if num_terms is None else num_terms
    num = num.new_zeros(T * num_cameras).index_add(0, group_camera, num).view(T, num_cameras)
    den = den.new_zeros(T * num_cameras).index_add(0, group_camera, den).view(T, num_cameras)
    seen = den > 0
    per_camera = torch.where(seen, num / den.clamp_min(1), torch.zeros_like(num))
    if min_count > 0:
        # Divided by the camera count, not by the weights' sum: a rig's value stays a sum over its
        # own cameras, so a data-parallel average over rigs equals the mean over the global batch.
        per_camera = per_camera * (den / min_count).clamp(max=1)
    if num_rigs is not None and num_rigs > 1:
        # Per rig, then over rigs: a rig's value does not depend on the other rigs of the batch.
        per_rig = per_camera.view(T, num_rigs, -1).sum(2) / seen.view(T, num_rigs, -1).sum(2).clamp_min(1)
        out = per_rig.mean(1)
    else:
        out = per_camera.sum(1) / seen.sum(1).clamp_min(1)
    return out if num_terms is not None else out[0]


def trimmed_valid(loss: Tensor, valid: Tensor, keep: float) -> Tensor:
    """``valid`` without each group's largest losses: the ``keep`` fraction of a group's valid
    pixels with the smallest loss stays valid (ties at the threshold stay too).

    A robust reduction for terms whose error at the true depth is concentrated on a few
    pixels the model cannot explain (occlusion boundaries, blended depth edges): their mean
    would be dominated by those pixels, and their gradient would push where the term is
    wrong. The trimmed mean still rises with a wrong depth scale, because then every
    pixel's error grows, not only the worst ones. No gradient flows through the selection.

    Args:
        loss, valid: ``(G, 1, H, W)`` per-group maps.
        keep: fraction in ``(0, 1]`` (1: ``valid`` unchanged).
    """
    if not (0 < keep <= 1):
        raise ValueError(f"trimmed_valid: 'keep' must lie in (0, 1], got {keep}")
    if keep == 1 or loss.numel() == 0:
        return valid
    with torch.no_grad():
        G = loss.shape[0]
        P = loss[0].numel()
        n = valid.reshape(G, -1).sum(1)
        k = (torch.ceil(keep * n.to(loss.dtype)).long() - 1).clamp(min=0, max=P - 1)   # ascending rank of the threshold
        # The threshold is the (n-1-k)-th largest valid loss, and n-1-k <= (1-keep) n: a top-k
        # of that static size (no host sync) reads far less than a sort of the whole map.
        top = torch.where(valid, loss, torch.full_like(loss, float("-inf"))).reshape(G, -1)
        top = top.topk(min(P, math.ceil((1 - keep) * P) + 1), dim=1, sorted=True).values
        thr = top.gather(1, (n - 1 - k).clamp(min=0)[:, None]).view(G, 1, 1, 1)
        return valid & (loss <= thr)
