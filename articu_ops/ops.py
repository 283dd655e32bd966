"""Documented Python entry points of the articu ops.

Conventions (kornia's): images (B,C,H,W), depth (B,1,H,W) as z-depth in metres,
intrinsics K (B,3,3), rigid poses a_T_b (B,4,4) mapping points of frame b into
frame a (last row taken as [0,0,0,1]). Pixel (u, v) has its centre at integer
coordinates (``align_corners=True``); u runs along W, v along H.
"""
from typing import Tuple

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
