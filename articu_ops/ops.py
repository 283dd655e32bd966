"""Documented Python entry points of the articu ops.

Conventions (kornia's): images (B,C,H,W), depth (B,1,H,W) as z-depth in metres,
intrinsics K (B,3,3), rigid poses a_T_b (B,4,4) mapping points of frame b into
frame a (last row taken as [0,0,0,1]). Pixel (u, v) has its centre at integer
coordinates (``align_corners=True``); u runs along W, v along H.
"""
from typing import Optional, Tuple

import torch
from torch import Tensor


def depth_to_normals(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Unit surface normals of a depth map, from neighbour offsets.

    Each pixel p is lifted to ``P = D(p) K^-1 [u, v, 1]^T``. The normal is
    ``(P_a - P_p) x (P_b - P_p)`` normalised, where ``a`` is the pixel to the right
    and ``b`` the pixel below; on the last column (row) the left (upper) neighbour
    is used instead. The normal is oriented towards the camera (``N . P <= 0``),
    which also makes the choice of side irrelevant to its sign.

    A normal is the zero vector where it is undefined: any of the three depths is
    zero, negative, NaN or inf, the three points are collinear, or the image has a
    single row or column. Those pixels get zero gradient.

    Args:
        depth: ``(B, 1, H, W)`` float32/float64/float16/bfloat16, CPU or CUDA.
        K_inv: ``(B, 3, 3)`` inverse intrinsics, same dtype and device.

    Returns:
        ``(B, 3, H, W)`` normals, dtype of ``depth``. Differentiable w.r.t. ``depth``
        and ``K_inv`` (gather-form backward, deterministic).
    """
    return torch.ops.articu.depth_to_normals(depth, K_inv)


def reproject(
    depth: Tensor, K_tgt_inv: Tensor, src_T_tgt: Tensor, K_src: Tensor, eps: float = 1e-3
) -> Tuple[Tensor, Tensor, Tensor]:
    """Where each target pixel lands in a source camera: ``p' = K_src src_T_tgt D(p) K_tgt^-1 p``.

    Args:
        depth: ``(B, 1, H, W)`` target z-depth, float32 or float64 (pixel coordinates
            need more than half precision).
        K_tgt_inv: ``(B, 3, 3)`` inverse intrinsics of the target camera.
        src_T_tgt: ``(B, 4, 4)`` pose mapping target-frame points into the source frame.
        K_src: ``(B, 3, 3)`` source intrinsics. The source image has the target's H, W.
        eps: smallest source z-depth that counts as in front of the camera.

    Returns:
        coords: ``(B, H, W, 2)`` source pixel coordinates (u, v), for ``grid_sample``
            normalise as ``2 u / (W - 1) - 1`` with ``align_corners=True``.
            ``(-1, -1)`` (outside the image) where there is no projection.
        z_src: ``(B, 1, H, W)`` depth of the point in the source camera; 0 where the
            target depth is unusable (<= 0, NaN, inf).
        valid: ``(B, 1, H, W)`` bool: target depth usable, ``z_src > eps`` and the
            projection inside ``[0, W-1] x [0, H-1]``.

    ``coords`` and ``z_src`` are differentiable w.r.t. depth, both intrinsics and the
    pose wherever they are defined; the gradient of the last row of ``src_T_tgt``
    is zero. The backward is deterministic (fixed-order row sums, no atomics).
    """
    return torch.ops.articu.reproject(depth, K_tgt_inv, src_T_tgt, K_src, eps)


def photometric_loss(
    target_images: Tensor,
    target_depth: Tensor,
    source_images: Tensor,
    contexts: Tensor,
    src_T_tgt: Tensor,
    K_src: Tensor,
    K_tgt_inv: Tensor,
    mvrc: Tensor,
    groups: Tensor,
    target_mask: Optional[Tensor] = None,
    source_mask: Optional[Tensor] = None,
    eps: float = 1e-3,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Every photometric context of a batch of rigs in one fused call.

    A *context* row warps one source image into one target view:
    ``p' = K_src src_T_tgt D(p) K_tgt^-1 p``, bilinear, ``align_corners=True``. Its
    per-pixel error is monodepth2's ``pe = 0.85 * mean_c clamp((1-SSIM)/2, 0, 1) +
    0.15 * mean_c |warp - target|`` (3x3 box SSIM on reflection-padded images,
    ``C1 = 0.01^2``, ``C2 = 0.03^2``), exactly as if the whole source were warped
    first and monodepth2's SSIM module applied to the pair. An *MVRC* row compares
    two warps of the same target, ``pe(warp_a, warp_b)``. A candidate is invalid where
    the point has ``z <= eps`` in the source camera, projects outside the source
    image, or lands on a masked source pixel (nearest pixel, half to even).

    *Groups* reduce their candidates (context rows in row order, then MVRC rows in
    row order) per pixel: ``min`` (invalid candidates count as +inf) or ``mean`` over
    the valid ones. A min group may enable the monodepth2 auto-mask: the error of
    each unwarped source plus a fixed 1e-5 competes, and pixels it wins are masked.
    A pixel with no valid candidate, or masked in the target, is invalid (loss 0).

    Args:
        target_images: ``(N, 3, H, W)``, N = rigs x cameras at time t; float32/float64; H, W >= 2.
        target_depth: ``(N, 1, H, W)`` z-depth of the targets (differentiable).
        source_images: ``(M, 3, H, W)`` pool of source images (e.g. every camera at t-1, t, t+1).
        contexts: ``(C, 3)`` int rows ``(target, source, group)``.
        src_T_tgt: ``(C, 4, 4)`` target-to-source camera transforms (differentiable).
        K_src: ``(C, 3, 3)`` source intrinsics. K_tgt_inv: ``(C, 3, 3)`` inverse target intrinsics.
        mvrc: ``(R, 3)`` int rows ``(context_a, context_b, group)``; R may be 0.
        groups: ``(G, 3)`` int rows ``(reduce: 0 min / 1 mean, automask: 0/1, padding: 0 zeros / 1 border)``.
        target_mask: optional ``(N, 1, H, W)``, nonzero = visible (self-occlusion).
        source_mask: optional ``(M, 1, H, W)``, nonzero = visible.
        eps: smallest source z-depth in front of the camera.

    Returns:
        loss: ``(G, 1, H, W)`` per-pixel loss of each group (0 where invalid).
        valid: ``(G, 1, H, W)`` bool.
        selection: ``(G, 1, H, W)`` int32: for min groups the winning candidate's index
        in the group (-1 where invalid), for mean groups the number of valid candidates.

    Gradients flow to ``target_depth`` and ``src_T_tgt`` (images and intrinsics are
    data: passing them with ``requires_grad`` raises). The backward recomputes the
    warps from the saved selection (no warped image is kept) and is deterministic:
    gather form for the depth, fixed-order per-tile sums for the transforms.
    """
    return torch.ops.articu.photometric_loss(
        target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
        target_mask, source_mask, eps,
    )
