"""Pure-PyTorch reference of every articu op: the test oracle and the benchmark baseline.

Written from the maths, vectorised over whole images with ordinary torch ops
(einsum, slicing, ``torch.linalg.cross``), independently of the per-pixel C++
kernels. Autograd through these functions gives the reference gradients.
The same conventions as :mod:`articu_ops.ops` apply.
"""
import math
from typing import Tuple

import torch
from torch import Tensor

# Smallest |n|^2 that counts as a normal (see csrc/include/articu/geometry.h).
_MIN_SQ_NORM = {torch.float64: 1e-200, torch.float32: 1e-30}


def pixel_grid(H: int, W: int, dtype: torch.dtype, device) -> Tensor:
    """Homogeneous pixel centres ``[u, v, 1]`` as a ``(3, H, W)`` tensor (align_corners=True)."""
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device), torch.arange(W, dtype=dtype, device=device), indexing="ij"
    )
    return torch.stack([u, v, torch.ones_like(u)])


def usable_depth(depth: Tensor) -> Tensor:
    """Depths that can be back-projected: finite and positive."""
    return torch.isfinite(depth) & (depth > 0)


def backproject(depth: Tensor, K_inv: Tensor) -> Tensor:
    """``P = D K^-1 [u, v, 1]^T`` for every pixel: ``(B, 3, H, W)`` camera-frame points."""
    _, _, H, W = depth.shape
    rays = torch.einsum("bij,jhw->bihw", K_inv, pixel_grid(H, W, depth.dtype, depth.device))
    return depth * rays


def depth_to_normals(depth: Tensor, K_inv: Tensor) -> Tensor:
    """Reference of :func:`articu_ops.depth_to_normals`."""
    out_dtype = depth.dtype
    if depth.dtype in (torch.float16, torch.bfloat16):
        depth, K_inv = depth.float(), K_inv.float()
    B, _, H, W = depth.shape
    if H < 2 or W < 2:  # no neighbour: all normals undefined (kept in the autograd graph)
        return torch.where(torch.zeros_like(depth, dtype=torch.bool), depth, 0.0).expand(B, 3, H, W).to(out_dtype)
    ok = usable_depth(depth)
    # Unusable depths are replaced before any arithmetic so that no NaN reaches autograd.
    points = backproject(torch.where(ok, depth, torch.ones_like(depth)), K_inv)
    right = torch.cat([torch.arange(1, W), torch.tensor([W - 2])]).to(depth.device)
    below = torch.cat([torch.arange(1, H), torch.tensor([H - 2])]).to(depth.device)
    offset_x = points[:, :, :, right] - points
    offset_y = points[:, :, below, :] - points
    n = torch.linalg.cross(offset_x, offset_y, dim=1)
    sq = (n * n).sum(1, keepdim=True)
    ok = ok & ok[:, :, :, right] & ok[:, :, below, :] & (sq > _MIN_SQ_NORM[depth.dtype]) & torch.isfinite(sq)
    facing = torch.where((n * points).sum(1, keepdim=True) > 0, -1.0, 1.0).to(depth.dtype)
    unit = facing * n / torch.sqrt(torch.where(ok, sq, torch.ones_like(sq)))
    return torch.where(ok, unit, torch.zeros_like(unit)).to(out_dtype)


def reproject(
    depth: Tensor, K_tgt_inv: Tensor, src_T_tgt: Tensor, K_src: Tensor, eps: float = 1e-3
) -> Tuple[Tensor, Tensor, Tensor]:
    """Reference of :func:`articu_ops.reproject`."""
    _, _, H, W = depth.shape
    has_z = usable_depth(depth)
    X = backproject(torch.where(has_z, depth, torch.zeros_like(depth)), K_tgt_inv)
    R, t = src_T_tgt[:, :3, :3], src_T_tgt[:, :3, 3]
    Y = torch.einsum("bij,bjhw->bihw", R, X) + t[:, :, None, None]
    proj = torch.einsum("bij,bjhw->bihw", K_src, Y)
    z, c = Y[:, 2:3], proj[:, 2:3]
    has_coords = has_z & (z > eps) & (c > eps)
    uv = proj[:, :2] / torch.where(has_coords, c, torch.ones_like(c))
    has_coords = has_coords & torch.isfinite(uv).all(1, keepdim=True)
    u, v = uv[:, 0:1], uv[:, 1:2]
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    coords = torch.where(has_coords, uv, torch.full_like(uv, -1.0)).permute(0, 2, 3, 1)
    z_src = torch.where(has_z & torch.isfinite(z), z, torch.zeros_like(z))
    return coords, z_src, has_coords & inside


# ---- photometric loss ------------------------------------------------------------

SSIM_C1, SSIM_C2 = 0.01**2, 0.03**2
AUTOMASK_OFFSET = 1e-5


def ssim_loss_map(a: Tensor, b: Tensor) -> Tensor:
    """monodepth2's SSIM module: ``clamp((1 - SSIM)/2, 0, 1)`` per channel, 3x3 box window,
    reflection padding, ``C1 = 0.01^2``, ``C2 = 0.03^2``."""
    a = torch.nn.functional.pad(a, (1, 1, 1, 1), mode="reflect")
    b = torch.nn.functional.pad(b, (1, 1, 1, 1), mode="reflect")
    pool = lambda t: torch.nn.functional.avg_pool2d(t, 3, 1)  # noqa: E731
    mu_a, mu_b = pool(a), pool(b)
    sigma_a = pool(a * a) - mu_a**2
    sigma_b = pool(b * b) - mu_b**2
    sigma_ab = pool(a * b) - mu_a * mu_b
    n = (2 * mu_a * mu_b + SSIM_C1) * (2 * sigma_ab + SSIM_C2)
    d = (mu_a**2 + mu_b**2 + SSIM_C1) * (sigma_a + sigma_b + SSIM_C2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photometric_error(a: Tensor, b: Tensor) -> Tensor:
    """``0.85 * mean_c SSIM-loss + 0.15 * mean_c |a - b|``: (B,3,H,W) pairs -> (B,1,H,W)."""
    return 0.85 * ssim_loss_map(a, b).mean(1, keepdim=True) + 0.15 * (a - b).abs().mean(1, keepdim=True)


def warp_image(source: Tensor, depth: Tensor, K_tgt_inv: Tensor, src_T_tgt: Tensor, K_src: Tensor, padding: str,
               eps: float = 1e-3, source_mask: Tensor = None) -> Tuple[Tensor, Tensor]:
    """Warps whole source images into the target view with ``grid_sample`` (align_corners=True).

    Returns the warped images and the validity (reprojection valid and, with a
    source mask, the source pixel nearest to the projection visible)."""
    _, _, H, W = depth.shape
    coords, _, valid = reproject(depth, K_tgt_inv, src_T_tgt, K_src, eps)
    scale = torch.tensor([2.0 / (W - 1), 2.0 / (H - 1)], dtype=coords.dtype, device=coords.device)
    grid = coords * scale - 1
    warped = torch.nn.functional.grid_sample(source, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    if source_mask is not None:
        seen = torch.nn.functional.grid_sample(
            (source_mask != 0).to(coords.dtype), grid, mode="nearest", padding_mode="zeros", align_corners=True
        )
        valid = valid & (seen > 0.5)
    return warped, valid


def photometric_loss(target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                     target_mask=None, source_mask=None, eps: float = 1e-3):
    """Reference of :func:`articu_ops.photometric_loss`: whole-image warps, then the
    monodepth2 SSIM module, then the per-group reductions, one group at a time."""
    _, _, H, W = target_images.shape
    contexts, mvrc, groups = contexts.tolist(), mvrc.tolist(), groups.tolist()
    warps = {}

    def warp(k, padding):
        if (k, padding) not in warps:
            t, s, _ = contexts[k]
            warps[(k, padding)] = warp_image(
                source_images[s:s + 1], target_depth[t:t + 1], K_tgt_inv[k:k + 1], src_T_tgt[k:k + 1],
                K_src[k:k + 1], padding, eps, None if source_mask is None else source_mask[s:s + 1],
            )
        return warps[(k, padding)]

    candidates = []
    for g, (reduce, automask, pad) in enumerate(groups):
        padding = "border" if pad == 1 else "zeros"
        errors, masks, identity = [], [], []
        target = None
        for k, (t, s, group) in enumerate(contexts):
            if group != g:
                continue
            target = t
            warped, valid = warp(k, padding)
            errors.append(photometric_error(warped, target_images[t:t + 1]))
            masks.append(valid)
            if automask:
                identity.append(photometric_error(source_images[s:s + 1], target_images[t:t + 1]) + AUTOMASK_OFFSET)
        for a, b, group in mvrc:
            if group != g:
                continue
            target = contexts[a][0]
            (wa, va), (wb, vb) = warp(a, padding), warp(b, padding)
            errors.append(photometric_error(wa, wb))
            masks.append(va & vb)
        candidates.append((reduce, target, errors, masks, identity))
    return reduce_groups(candidates, target_mask, target_images.new_zeros((0, 1, H, W)))


def reduce_groups(candidates, target_mask, empty):
    """Per-group reduction shared by the context references. ``candidates`` lists per group
    ``(reduce, target, errors, masks, identity)``: the candidates' (1,1,H,W) error maps and
    validity in group order, and the auto-mask competitors (empty: none)."""
    losses, valids, selections = [], [], []
    for reduce, target, errors, masks, identity in candidates:
        pe, ok = torch.cat(errors, 1), torch.cat(masks, 1)
        if reduce == 0:
            masked = torch.where(ok, pe, torch.full_like(pe, float("inf")))
            loss, selection = masked.min(1, keepdim=True)
            valid = ok.any(1, keepdim=True)
            if identity:
                valid = valid & ~(torch.cat(identity, 1).min(1, keepdim=True).values < loss)
        else:
            count = ok.sum(1, keepdim=True)
            loss = torch.where(ok, pe, torch.zeros_like(pe)).sum(1, keepdim=True) / count.clamp_min(1)
            valid, selection = count > 0, count
        if target_mask is not None:
            valid = valid & (target_mask[target:target + 1] != 0)
        losses.append(torch.where(valid, loss, torch.zeros_like(loss)))
        valids.append(valid)
        selections.append(torch.where(valid, selection, -1 if reduce == 0 else 0).to(torch.int32))
    if not losses:
        return empty, empty.bool(), empty.int()
    return torch.cat(losses), torch.cat(valids), torch.cat(selections)


# ---- geometric consistency (SDC, SNC / PNC) -------------------------------------------

# A normal counts as defined where |n|^2 exceeds this (undefined normals are exactly zero).
DEFINED_NORMAL_SQ = 0.25


def _grid(coords: Tensor, H: int, W: int) -> Tensor:
    scale = torch.tensor([2.0 / (W - 1), 2.0 / (H - 1)], dtype=coords.dtype, device=coords.device)
    return coords * scale - 1


def _bilinear(field: Tensor, grid: Tensor) -> Tensor:
    return torch.nn.functional.grid_sample(field, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def _context_lookup(target_depth, K_tgt_inv, src_T_tgt, K_src, eps, source_mask):
    """Grid of one context's projections and its validity (reprojection, source mask);
    every argument is the row's own (1, ...) slice."""
    H, W = target_depth.shape[-2:]
    coords, _, valid = reproject(target_depth, K_tgt_inv, src_T_tgt, K_src, eps)
    grid = _grid(coords, H, W)
    if source_mask is not None:
        seen = torch.nn.functional.grid_sample((source_mask != 0).to(coords.dtype), grid, mode="nearest",
                                               padding_mode="zeros", align_corners=True)
        valid = valid & (seen > 0.5)
    return grid, valid


def sample_depth(target_depth, source_depth, K_tgt_inv, src_T_tgt, K_src, eps, source_mask=None, taps_mask=None):
    """One SDC context (all (1, ...) slices): the lifted source depth's target-frame z
    sampled at the projections, and its validity (no tap of positive weight unusable or
    cleared in ``taps_mask``)."""
    grid, valid = _context_lookup(target_depth, K_tgt_inv, src_T_tgt, K_src, eps, source_mask)
    usable = usable_depth(source_depth)
    Y = backproject(torch.where(usable, source_depth, torch.zeros_like(source_depth)), torch.linalg.inv(K_src))
    R, tr = src_T_tgt[0, :3, :3], src_T_tgt[0, :3, 3]
    z_map = torch.einsum("i,bihw->bhw", R[:, 2], Y - tr[None, :, None, None])[:, None]
    bad = ~usable if taps_mask is None else ~usable | (taps_mask == 0)
    valid = valid & ~(_bilinear(bad.to(z_map.dtype), grid) > 0)
    return _bilinear(z_map, grid), valid


def sample_normals(target_depth, source_normals, K_tgt_inv, src_T_tgt, K_src, eps, source_mask=None):
    """One normal-consistency context (all (1, ...) slices): the sampled, renormalised
    source normals rotated into the target camera (zero where invalid), and the validity."""
    grid, valid = _context_lookup(target_depth, K_tgt_inv, src_T_tgt, K_src, eps, source_mask)
    defined = (source_normals * source_normals).sum(1, keepdim=True) > DEFINED_NORMAL_SQ
    S = _bilinear(torch.where(defined, source_normals, torch.zeros_like(source_normals)), grid)
    valid = valid & ~(_bilinear((~defined).to(S.dtype), grid) > 0)
    sq = (S * S).sum(1, keepdim=True)
    valid = valid & (sq > DEFINED_NORMAL_SQ)
    unit = S / torch.sqrt(torch.where(valid, sq, torch.ones_like(sq)))
    rotated = torch.einsum("ji,bjhw->bihw", src_T_tgt[0, :3, :3], unit)   # R^T n
    return torch.where(valid, rotated, torch.zeros_like(rotated)), valid


def _row_slices(k, t, s, target_depth, source, K_tgt_inv, src_T_tgt, K_src, eps, source_mask):
    """Arguments of sample_depth / sample_normals for context row k = (t, s)."""
    return (target_depth[t:t + 1], source[s:s + 1], K_tgt_inv[k:k + 1], src_T_tgt[k:k + 1], K_src[k:k + 1], eps,
            None if source_mask is None else source_mask[s:s + 1])


def _check_no_automask(groups, op):
    if groups.numel() and bool((groups[:, 1] != 0).any()):
        raise ValueError(f"{op}: the auto-mask is photometric only; groups[:, 1] must be 0")


def depth_consistency(target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv, groups, target_mask=None,
                      source_mask=None, eps: float = 1e-3, mvrc=None, taps_mask=None, occluded_rel=None,
                      seen_through_rel=None):
    """Reference of :func:`articu_ops.depth_consistency` (SDC, CVCDepth's 'pre' form).

    The source depth is lifted with ``K_src^-1``, moved into the target camera by
    ``tgt_T_src = src_T_tgt^-1`` and its z kept as a map over source pixels; that map is
    sampled bilinearly at the target pixel's projection and compared with the target depth,
    ``|D_tgt - D~|`` (an MVRC row: ``|D~_a - D~_b|``). A candidate is also invalid where a tap
    of positive weight has an unusable source depth or is cleared in ``taps_mask``, and a
    context row where ``D~ < (1 - occluded_rel) D_tgt`` or ``D~ > (1 + seen_through_rel) D_tgt``."""
    _check_no_automask(groups, "depth_consistency")

    def sample(k, t, s):
        return sample_depth(*_row_slices(k, t, s, target_depth, source_depth, K_tgt_inv, src_T_tgt, K_src, eps,
                                         source_mask), None if taps_mask is None else taps_mask[s:s + 1])

    def visible(z, d):
        ok = torch.ones_like(z, dtype=torch.bool)
        if occluded_rel is not None:
            ok = ok & ~(z < (1 - occluded_rel) * d)
        if seen_through_rel is not None:
            ok = ok & ~(z > (1 + seen_through_rel) * d)
        return ok

    def target_value(t):
        d = target_depth[t:t + 1]
        ok = usable_depth(d)
        return torch.where(ok, d, torch.zeros_like(d)), ok

    return _consistency_groups(sample, target_value, lambda a, b: (b - a).abs(), contexts, mvrc, groups,
                               target_mask, target_depth, visible)


def normal_consistency(target_normals, target_depth, source_normals, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc,
                       groups, target_mask=None, source_mask=None, eps: float = 1e-3):
    """Reference of :func:`articu_ops.normal_consistency` (SNC, PNC and their MVRC form).

    The source normal map is sampled bilinearly at the projection, renormalised and rotated
    into the target camera, ``N~ = R^T S / |S|``; the error is ``1 - |N_tgt . N~|`` (an MVRC
    row: ``1 - |N~_a . N~_b|``). A candidate is invalid where the target normal or a tap of
    positive weight is undefined (|n|^2 <= 0.25), or where |S|^2 <= 0.25. Target normals of any
    length are normalised first (zero stays zero)."""
    _check_no_automask(groups, "normal_consistency")
    length = target_normals.norm(dim=1, keepdim=True)
    defined = torch.isfinite(length) & (length > 0) & ((length - 1).abs() > 1e-4)
    target_normals = torch.where(defined, target_normals / torch.where(defined, length, 1.0), target_normals)

    def sample(k, t, s):
        return sample_normals(*_row_slices(k, t, s, target_depth, source_normals, K_tgt_inv, src_T_tgt, K_src, eps,
                                           source_mask))

    def target_value(t):
        n = target_normals[t:t + 1]
        ok = (n * n).sum(1, keepdim=True) > DEFINED_NORMAL_SQ   # False for NaN too
        return torch.where(ok, n, torch.zeros_like(n)), ok

    return _consistency_groups(sample, target_value, lambda a, b: 1 - (a * b).sum(1, keepdim=True).abs(), contexts,
                               mvrc, groups, target_mask, target_depth)


def spatial_consistency(target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                        K_tgt_inv, groups, mvrc=None, target_mask=None, source_mask=None, eps: float = 1e-3,
                        taps_mask=None, occluded_rel=None, seen_through_rel=None):
    """Reference of :func:`articu_ops.spatial_consistency`: the two references, each on its own."""
    depth = depth_consistency(target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv, groups, target_mask,
                              source_mask, eps, mvrc, taps_mask, occluded_rel, seen_through_rel)
    normal = normal_consistency(target_normals, target_depth, source_normals, contexts, src_T_tgt, K_src, K_tgt_inv,
                                mvrc, groups, target_mask, source_mask, eps)
    return (*depth, *normal)


def _consistency_groups(sample, target_value, error, contexts, mvrc, groups, target_mask, like, visible=None):
    """The group loop of the consistency references: candidates are (sampled, target)
    pairs for context rows and (sampled a, sampled b) pairs for MVRC rows; ``sample(k, t, s)``
    and ``target_value(t)`` return ``(value, valid)``; ``visible(sampled, target)`` (optional)
    further masks the context rows' pairs."""
    contexts = contexts.tolist()
    mvrc = [] if mvrc is None else mvrc.tolist()
    cache = {}

    def sampled(k):
        if k not in cache:
            cache[k] = sample(k, *contexts[k][:2])
        return cache[k]

    def candidate(a, va, b, vb, against_target=False):
        valid = va & vb
        if against_target and visible is not None:
            valid = valid & visible(a, b)
        err = error(a, b)
        return torch.where(valid, err, torch.zeros_like(err)), valid

    candidates = []
    for g, (reduce, _, _) in enumerate(groups.tolist()):
        errors, masks, target = [], [], None
        for k, (t, _, group) in enumerate(contexts):
            if group == g:
                target = t
                err, valid = candidate(*sampled(k), *target_value(t), against_target=True)
                errors.append(err)
                masks.append(valid)
        for a, b, group in mvrc:
            if group == g:
                target = contexts[a][0]
                err, valid = candidate(*sampled(a), *sampled(b))
                errors.append(err)
                masks.append(valid)
        candidates.append((reduce, target, errors, masks, []))
    H, W = like.shape[-2:]
    return reduce_groups(candidates, target_mask, like.new_zeros((0, 1, H, W)))


# ---- pointwise geometric terms ----------------------------------------------------
# References of articu_ops.pointwise from the formulas: NaN-masked nansum means, torch.diff,
# float-mask products and the paper's acos angle, independently of the
# boolean-select broadcasts there. No host syncs, so they also serve as the eager baseline.

def _nan_mean(x: Tensor, keep: Tensor) -> Tensor:
    """Per-image mean over the kept pixels of (N,1,H,W), (N,1,1,1); 0 where none is kept."""
    total = torch.where(keep, x, torch.full_like(x, float("nan"))).nansum((2, 3), keepdim=True)
    return total / keep.sum((2, 3), keepdim=True).clamp_min(1)


def pseudo_depth_from_prior(prior: Tensor, min_ratio: float = 1e-2, shift: Tensor = None) -> Tensor:
    """Reference of :func:`articu_ops.pointwise.pseudo_depth_from_prior`."""
    if shift is not None:
        prior = prior - shift[:, None, None, None]
    positive = torch.isfinite(prior) & (prior > 0)
    scale = _nan_mean(prior, positive)
    keep = positive & (prior > min_ratio * scale)
    safe = torch.where(keep, prior, torch.ones_like(prior))
    return (scale / safe) * keep.to(prior.dtype)


def _unit_normals(n: Tensor) -> Tuple[Tensor, Tensor]:
    """Unit vectors of the finite, non-zero normals of (N,3,H,W); zero elsewhere."""
    # |n| by vecdot: linalg.vector_norm / F.normalize over dim 1 are ~200x slower on CPU here.
    ok = torch.isfinite(n).all(1, keepdim=True)
    safe = torch.where(ok, n, torch.zeros_like(n))
    sq = torch.linalg.vecdot(safe, safe, dim=1).unsqueeze(1)
    ok = ok & (sq > torch.finfo(n.dtype).tiny) & torch.isfinite(sq)
    return safe / torch.where(ok, sq, torch.ones_like(sq)).sqrt(), ok


def target_normal_consistency(normals_est: Tensor, normals_prior: Tensor, mask: Tensor = None):
    """Reference of :func:`articu_ops.pointwise.target_normal_consistency`."""
    a, ok_a = _unit_normals(normals_est)
    b, ok_b = _unit_normals(normals_prior)
    valid = ok_a & ok_b if mask is None else ok_a & ok_b & (mask != 0)
    cos = torch.linalg.vecdot(a, b, dim=1).unsqueeze(1)
    return torch.where(valid, 1 - cos.abs(), torch.zeros_like(cos)), valid


def _gated_smoothness(disp: Tensor, edge_x: Tensor, edge_y: Tensor, keep: Tensor) -> Tensor:
    """Mean-normalised disparity (mean over its finite pixels, whatever ``keep`` drops: DSC
    uses the ``d`` of the smoothness term), forward differences by torch.diff, weights
    exp(-edge) (0 where not finite), per-image means over the pairs whose pixels are both kept."""
    finite = torch.isfinite(disp)
    d = torch.where(finite, disp, torch.zeros_like(disp))
    d = d / (_nan_mean(d, finite) + 1e-7)
    total = disp.new_zeros(disp.shape[0])
    for axis, edge in ((-1, edge_x), (-2, edge_y)):
        if disp.shape[axis] < 2:
            continue
        n = disp.shape[axis] - 1
        pairs = (keep.narrow(axis, 1, n) & keep.narrow(axis, 0, n)).to(disp.dtype)
        w = torch.exp(-edge)
        w = torch.where(torch.isfinite(w), w, torch.zeros_like(w))
        g = torch.diff(d, dim=axis).abs() * w * pairs
        total = total + g.sum((1, 2, 3)) / pairs.sum((1, 2, 3)).clamp_min(1)
    return total


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """Reference of :func:`articu_ops.pointwise.edge_aware_smoothness` (monodepth2's formula)."""
    edge_x = torch.diff(image, dim=-1).abs().mean(1, keepdim=True)
    edge_y = torch.diff(image, dim=-2).abs().mean(1, keepdim=True)
    return _gated_smoothness(disp, edge_x, edge_y, torch.isfinite(disp))


def disparity_smoothness_consistency(disp: Tensor, prior_disp: Tensor, edge_scale: float = 1.0) -> Tensor:
    """Reference of :func:`articu_ops.pointwise.disparity_smoothness_consistency`."""
    prior = prior_disp.detach()
    finite = torch.isfinite(prior)
    centred = prior - _nan_mean(prior, finite)
    spread = _nan_mean(centred.abs(), finite).clamp_min(torch.finfo(prior.dtype).tiny)
    standard = torch.where(finite, centred / spread, torch.zeros_like(prior))
    edge_x = edge_scale * torch.diff(standard, dim=-1).abs()
    edge_y = edge_scale * torch.diff(standard, dim=-2).abs()
    return _gated_smoothness(disp, edge_x, edge_y, torch.isfinite(disp) & finite)


def affine_invariant_disparity_loss(disp: Tensor, prior_disp: Tensor, mask=None, min_pixels: int = 16):
    """Reference of :func:`articu_ops.pointwise.affine_invariant_disparity_loss`: one image at a
    time, the median by sorting."""
    losses, valid = [], []
    for i in range(disp.shape[0]):
        d, p = disp[i].reshape(-1), prior_disp[i].detach().reshape(-1)
        keep = torch.isfinite(d) & (d > 0) & torch.isfinite(p)
        if mask is not None:
            keep = keep & (mask[i].reshape(-1) != 0)
        d, p = d[keep], p[keep]
        ok = d.numel() >= max(min_pixels, 1)

        def standard(x):
            if x.numel() == 0:
                return x, False
            m = x.sort().values[(x.numel() - 1) // 2]   # the lower median, as torch.median
            c = x - m
            s = c.abs().mean()
            return c / s, bool(s > torch.finfo(x.dtype).tiny)

        a, ok_a = standard(d)
        b, ok_b = standard(p)
        ok = ok and ok_a and ok_b
        losses.append((a - b).abs().mean() if ok else disp[i].sum() * 0)
        valid.append(ok)
    return torch.stack(losses), torch.tensor(valid, device=disp.device)


def ground_mask(normals: Tensor, depth: Tensor, K_inv: Tensor, s_thr_deg: float = 15.0) -> Tensor:
    """Reference of :func:`articu_ops.pointwise.ground_mask`: the paper's angle by acos."""
    unit, ok = _unit_normals(normals)
    angle = torch.rad2deg(torch.acos(unit[:, 1:2].abs().clamp(max=1)))
    ok_depth = usable_depth(depth)
    points = backproject(torch.where(ok_depth, depth, torch.ones_like(depth)), K_inv)
    return ok & ok_depth & (angle < s_thr_deg) & (points[:, 1:2] > 0)


def camera_height_loss(depth: Tensor, K_inv: Tensor, normals_est: Tensor, ground: Tensor, h_gt: Tensor):
    """Reference of :func:`articu_ops.pointwise.camera_height_loss`."""
    unit, ok = _unit_normals(normals_est)
    ok_depth = usable_depth(depth)
    points = backproject(torch.where(ok_depth, depth, torch.zeros_like(depth)), K_inv)
    height = torch.linalg.vecdot(unit, points, dim=1).unsqueeze(1).abs()
    valid = ok & ok_depth & (ground != 0)
    return torch.where(valid, (height - h_gt[:, None, None, None]).abs(), torch.zeros_like(height)), valid


# ---- robust fits and reductions (per image / per group loops, numpy-free formulas)

def fit_prior_affine(prior: Tensor, disp: Tensor, valid: Tensor = None, iterations: int = 3):
    """Reference of :func:`articu_ops.pointwise.fit_prior_affine` for maps: per image, a loop of
    weighted least squares by ``torch.linalg.lstsq`` with Huber weights (1.5 x the weighted
    mean absolute residual)."""
    scales, shifts = [], []
    for i in range(prior.shape[0]):
        y, x = prior[i].reshape(-1).double(), disp[i].reshape(-1).double()
        ok = torch.isfinite(y) & torch.isfinite(x) & (x > 0)
        if valid is not None:
            ok &= valid[i].reshape(-1).bool()
        y, x = y[ok], x[ok]
        if y.numel() < 3 or float(x.std()) == 0:
            scales.append(1.0)
            shifts.append(0.0)
            continue
        w = torch.ones_like(x)
        A = torch.stack([x, torch.ones_like(x)], 1)
        for it in range(iterations + 1):
            sw = w.sqrt()
            sol = torch.linalg.lstsq(A * sw[:, None], (y * sw)[:, None]).solution[:, 0]
            if it == iterations:
                break
            r = (y - A @ sol).abs()
            k = 1.5 * (w * r).sum() / w.sum()
            w = torch.where(r > k, k / r.clamp_min(1e-30), torch.ones_like(r))
        scales.append(float(sol[0]))
        shifts.append(float(sol[1]))
    return (torch.tensor(scales, dtype=prior.dtype), torch.tensor(shifts, dtype=prior.dtype))


def trimmed_valid(loss: Tensor, valid: Tensor, keep: float) -> Tensor:
    """Reference of :func:`articu_ops.losses.trimmed_valid`: per group, the threshold is the
    ``ceil(keep * n)``-th smallest valid loss."""
    out = valid.clone()
    for g in range(loss.shape[0]):
        vals = loss[g][valid[g]]
        if vals.numel() == 0:
            continue
        k = max(int(math.ceil(keep * vals.numel())), 1)
        thr = torch.kthvalue(vals, k).values
        out[g] = valid[g] & (loss[g] <= thr)
    return out


def masked_mean(loss: Tensor, valid: Tensor, group_camera: Tensor, num_cameras: int, min_count: float = 0.0,
                num_rigs: int = 1):
    """Reference of :func:`articu_ops.masked_mean` with per-camera support weights."""
    if num_rigs > 1:
        per = num_cameras // num_rigs
        return torch.stack([masked_mean(loss, valid, group_camera - r * per, per, min_count)
                            for r in range(num_rigs)]).mean()
    means, weights = [], []
    for c in range(num_cameras):
        sel = group_camera == c
        v = valid[sel]
        n = int(v.sum())
        if n == 0:
            continue
        means.append(loss[sel][v].sum() / n)
        weights.append(min(1.0, n / min_count) if min_count > 0 else 1.0)
    if not means:
        return loss.new_zeros(())
    w = torch.tensor(weights, dtype=loss.dtype)
    return (torch.stack(means) * w).sum() / len(means)
