"""The objective's photometric terms written with kornia, for :mod:`train.experiments.benchmark`.

What a user would otherwise reach for: ``kornia.geometry.depth.warp_frame_depth`` warps each
context row's source image into its target view and ``kornia.losses.ssim_loss`` (3x3 window,
kornia's Gaussian weights rather than the paper's box) gives the SSIM part of
``pe = 0.85 * SSIM-loss + 0.15 * L1``; the per-group minimum, auto-mask and MVRC use the
reference's reduction. The other terms are the eager references (kornia has no counterpart).

kornia's warp takes one camera matrix for both the unprojection and the projection: exact for
rows whose source and target intrinsics are equal (the default rigs' cameras share theirs);
each row uses its target's. Validity: the warp of an all-ones channel (inside the source image)
and the reference's positive-depth test. For timing, not for training.
"""
from __future__ import annotations

import dataclasses

import torch

from articu_ops import reference
from train.objective import BACKENDS

try:
    import kornia
except ImportError as e:   # a benchmark-only dependency
    raise ImportError("the kornia objective needs kornia (pip install kornia)") from e


def kornia_photometric_loss(target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc,
                            groups, target_mask=None, source_mask=None, eps: float = 1e-3, plan=None):
    _, _, H, W = target_images.shape
    K_tgt = torch.linalg.inv(K_tgt_inv)
    rows, pairs, grps = contexts.tolist(), mvrc.tolist(), groups.tolist()
    warps = {}

    def warp(k):
        if k not in warps:
            t, s, _ = rows[k]
            src = source_images[s:s + 1]
            ones = torch.ones_like(src[:, :1]) if source_mask is None else (source_mask[s:s + 1] != 0).to(src.dtype)
            out = kornia.geometry.depth.warp_frame_depth(torch.cat([src, ones], 1), target_depth[t:t + 1],
                                                         src_T_tgt[k:k + 1], K_tgt[k:k + 1])
            _, z, ok = reference.reproject(target_depth[t:t + 1], K_tgt_inv[k:k + 1], src_T_tgt[k:k + 1],
                                           K_src[k:k + 1], eps)
            warps[k] = out[:, :-1], ok & (out[:, -1:] > 0.999)
        return warps[k]

    def pe(a, b):
        ssim = kornia.losses.ssim_loss(a, b, window_size=3, reduction="none").mean(1, keepdim=True)
        return 0.85 * ssim + 0.15 * (a - b).abs().mean(1, keepdim=True)

    candidates = []
    for g, (reduce, automask, _pad) in enumerate(grps):
        errors, masks, identity, target = [], [], [], None
        for k, (t, s, group) in enumerate(rows):
            if group != g:
                continue
            target = t
            warped, valid = warp(k)
            errors.append(pe(warped, target_images[t:t + 1]))
            masks.append(valid)
            if automask:
                identity.append(pe(source_images[s:s + 1], target_images[t:t + 1]) + reference.AUTOMASK_OFFSET)
        for a, b, group in pairs:
            if group != g:
                continue
            target = rows[a][0]
            (wa, va), (wb, vb) = warp(a), warp(b)
            errors.append(pe(wa, wb))
            masks.append(va & vb)
        candidates.append((reduce, target, errors, masks, identity))
    return reference.reduce_groups(candidates, target_mask, target_images.new_zeros((0, 1, H, W)))


BACKENDS["kornia"] = dataclasses.replace(BACKENDS["eager"], name="kornia", photometric_loss=kornia_photometric_loss)
