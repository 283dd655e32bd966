"""Pointwise geometric terms of the ArticuSurDepth objective.

Per-pixel (or per-image) terms that need no warp, written as compositions of torch ops
and :func:`articu_ops.depth_to_normals`; the two smoothness terms run the fused
:func:`articu_ops.smoothness` op, target NC and camera height :func:`articu_ops.normal_terms`:

* :func:`pseudo_depth_from_prior` turns the foundation model's relative inverse depth into
  a depth map that gives its surface normals ("pseudo normals"), after removing the prior's
  disparity shift fitted by :func:`fit_prior_affine` / :func:`pool_prior_affine` (the shift
  tilts every plane's normal; the fit against a metric depth does not depend on its scale);
* :func:`prior_far_mask` (sky by the fitted prior), :func:`source_occlusion` (occluded,
  seen-through and source-edge pixels) and :func:`source_depth_edges`: the pixels a metric
  depth comparison cannot judge;
* :func:`target_normal_consistency` ``NC = 1 - |a . b|`` between estimated and pseudo normals;
* :func:`edge_aware_smoothness` (monodepth2) and :func:`disparity_smoothness_consistency`
  (DSC, after GeoSurDepth, defined here from its aim);
* :func:`affine_invariant_disparity_loss`: the disparity against the prior, both with scale
  and shift removed (the prior's shape, distilled);
* :func:`ground_mask` and :func:`camera_height_loss`, the ground-plane-aware camera height
  regulariser (CH).

Conventions as in :mod:`articu_ops.ops`: OpenCV camera frame (x right, y down, z forward),
z-depth ``(N, 1, H, W)``, ``K_inv (N, 3, 3)``, pixel centres at integer coordinates. Normals
from :func:`articu_ops.depth_to_normals` face the camera (``N . P <= 0``) and are the zero
vector where undefined; every term here treats a zero or non-finite normal, and an unusable
depth (<= 0, NaN, inf), as invalid: those pixels get loss 0, ``valid = False`` and zero
gradient. Per-pixel maps reduce per camera with :func:`articu_ops.masked_mean`.

Typical use for a batch of ``B`` rigs with ``n`` cameras (targets ordered rig, camera)::

    pseudo = pseudo_depth_from_prior(da_disparity)                       # no grad
    n_prior = articu_ops.depth_to_normals(pseudo, K_inv)
    n_est = articu_ops.depth_to_normals(depth, K_inv)
    nc, nc_valid = target_normal_consistency(n_est, n_prior)
    ground = ground_mask(n_prior, pseudo, K_inv)                         # paper: M_g^DA
    ch, ch_valid = camera_height_loss(depth, K_inv, n_est, ground,
                                      rig.camera_heights(dtype=depth.dtype, device=depth.device).repeat(B))
    L_CH = articu_ops.masked_mean(ch, ch_valid, torch.arange(B * n) % n, num_cameras=n)
"""
import math
from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor

from articu_ops.ops import normal_terms, smoothness

# 15 deg: the rigs' cameras pitch 5 deg down (articu_ops/rigs/*.json), roads add a few degrees of grade
# and bank, and pseudo normals carry a few degrees of noise plus the tilt of the prior's
# unknown shift (see pseudo_depth_from_prior); 15 deg still rejects walls, kerb faces and
# vehicle sides (~90 deg) and any slope steeper than ~27%.
DEFAULT_GROUND_ANGLE_DEG = 15.0
# Smallest prior disparity kept, relative to the image's mean disparity: beyond ~100x the
# typical depth (sky, far background) the prior has no usable surface orientation.
DEFAULT_MIN_PRIOR_RATIO = 1e-2


# ---------------------------------------------------------------- argument checks

def _check(fn: str, name: str, t, dims: Sequence[Tuple[str, int]], like: Optional[Tensor] = None,
           floating: bool = True) -> None:
    """Raises naming the argument unless ``t`` is a tensor of shape ``dims`` (names, sizes;
    size -1 = any) with a floating dtype and, given ``like``, its dtype and device."""
    names = ", ".join(n for n, _ in dims)
    want = tuple(s for _, s in dims)
    if not isinstance(t, Tensor):
        raise TypeError(f"{fn}: argument '{name}' must be a tensor of shape ({names}), got {type(t).__name__}")
    if t.dim() != len(dims) or any(s >= 0 and t.shape[i] != s for i, s in enumerate(want)):
        shown = ", ".join(n if n.isdigit() or s < 0 else f"{n}={s}" for n, s in dims)
        raise ValueError(f"{fn}: argument '{name}' must have shape ({shown}), got {tuple(t.shape)}")
    if floating and not t.dtype.is_floating_point:
        raise TypeError(f"{fn}: argument '{name}' must be a floating-point tensor, got {t.dtype}")
    if like is not None and floating and t.dtype != like.dtype:
        raise TypeError(f"{fn}: argument '{name}' must have dtype {like.dtype} like the first argument, got {t.dtype}")
    if like is not None and t.device != like.device:
        raise ValueError(f"{fn}: argument '{name}' must be on device {like.device} like the first argument, "
                         f"got {t.device}")


def _check_map(fn: str, name: str, t, channels: int, like: Tensor, floating: bool = True) -> None:
    _check(fn, name, t, [("N", like.shape[0]), (str(channels), channels), ("H", like.shape[2]), ("W", like.shape[3])],
           like, floating)


def _check_first(fn: str, name: str, t, channels: int) -> None:
    _check(fn, name, t, [("N", -1), (str(channels), channels), ("H", -1), ("W", -1)])


# ---------------------------------------------------------------- shared pieces

def _usable(depth: Tensor) -> Tensor:
    return torch.isfinite(depth) & (depth > 0)


def _rays(K_inv: Tensor, H: int, W: int) -> Tensor:
    """``K^-1 [u, v, 1]^T`` as ``(N, 3, H, W)``: the columns of K^-1 weighted by u, v and 1."""
    u = torch.arange(W, dtype=K_inv.dtype, device=K_inv.device).view(1, 1, 1, W)
    v = torch.arange(H, dtype=K_inv.dtype, device=K_inv.device).view(1, 1, H, 1)
    c = K_inv[:, :, :, None, None]
    return c[:, :, 0] * u + c[:, :, 1] * v + c[:, :, 2]


def _grid(coords: Tensor, H: int, W: int) -> Tensor:
    """Pixel coordinates ``(..., 2)`` as grid_sample's ``[-1, 1]`` (align_corners=True), from
    scalars: no host tensor to copy to the device."""
    return torch.stack((coords[..., 0] * (2.0 / (W - 1)), coords[..., 1] * (2.0 / (H - 1))), -1) - 1


def _finite_mean(x: Tensor, finite: Tensor) -> Tensor:
    """Per-image mean of ``x`` over the ``finite`` pixels, ``(N, 1, 1, 1)`` (0 where none)."""
    x = torch.where(finite, x, 0.0)
    return x.sum((2, 3), keepdim=True) / finite.sum((2, 3), keepdim=True).clamp_min(1)


# ---------------------------------------------------------------- the terms

def pseudo_depth_from_prior(prior: Tensor, min_ratio: float = DEFAULT_MIN_PRIOR_RATIO,
                            shift: Optional[Tensor] = None) -> Tensor:
    """Pseudo depth for normal computation from a relative inverse-depth prior.

    The prior (Depth Anything style) is an affine-invariant disparity: ``prior = a / z + b``
    with unknown ``a > 0`` and shift ``b`` per image. Normals are invariant to the scale of
    the depth, not to its shift, so the pseudo depth is the reciprocal of the prior with the
    shift taken as zero::

        pseudo = mean(prior) / prior        where prior > min_ratio * mean(prior), else 0

    with the mean over the image's finite, positive prior values (GeoSurDepth's DA pseudo
    normals; ``shift=None``). The shift cannot be recovered from one image without metric
    information, and a disparity shift is the least harmful error, but it is not harmless: A plane ``n . P = c`` has a disparity affine in ``(u, v)``, so a
    shifted disparity is still the disparity of a plane, with normal ``n + b c e_z``
    (normalised): planes stay planes and only tilt towards the optical axis, while a shift of
    the *depth* would bend them. The tilt grows with the plane's distance ``c``: for the
    ground (``c`` = camera height) a shift of 0.1 of a prior scaled to 1/m tilts the normal
    by ~8 deg, enough to make a height read through it 1.3-1.6x too large at 8-20 m, so a
    term that measures metric geometry through these normals (camera height) is biased
    towards too-near depth. Given ``shift`` (per image, e.g. from :func:`fit_prior_affine`
    against a metric depth), it is removed first: ``pseudo = mean(q) / q`` with
    ``q = prior - shift``, and the normals are those of the true surfaces up to the fit's
    error. The mean only fixes the unit (pseudo depth ~1 at the mean
    disparity) for well-conditioned arithmetic; normals do not depend on it. Pixels with a
    non-finite, non-positive or tiny prior (sky, far background) get depth 0, which
    :func:`articu_ops.depth_to_normals` and the terms here treat as undefined.

    Args:
        prior: ``(N, 1, H, W)`` floating relative inverse depth.
        min_ratio: smallest kept prior relative to the image's mean (default 1e-2: beyond
            ~100x the typical depth the prior's orientation is noise).
        shift: optional ``(N,)`` disparity shift of each prior, removed before the reciprocal.

    Returns:
        ``(N, 1, H, W)`` pseudo depth, for scale- and shift-free uses only (normals, ground
        mask): ``depth_to_normals`` of it gives the paper's ``N^DA`` (GeoSurDepth's DA pseudo
        normals). Differentiable, but the prior is data: detach it in training.
    """
    fn = "pseudo_depth_from_prior"
    _check_first(fn, "prior", prior, 1)
    if not (min_ratio >= 0):
        raise ValueError(f"{fn}: 'min_ratio' must be >= 0, got {min_ratio}")
    if shift is not None:
        _check(fn, "shift", shift, [("N", prior.shape[0])], prior)
        prior = prior - shift.view(-1, 1, 1, 1)
    positive = torch.isfinite(prior) & (prior > 0)
    scale = _finite_mean(prior, positive)
    ok = positive & (prior > min_ratio * scale)
    return torch.where(ok, scale / torch.where(ok, prior, 1.0), 0.0)


def fit_prior_affine(prior: Tensor, disp: Tensor, valid: Optional[Tensor] = None, group: Optional[Tensor] = None,
                     num_groups: Optional[int] = None, iterations: int = 3) -> Tuple[Tensor, Tensor]:
    """Per-image robust least-squares fit ``prior ~ scale * disp + shift``.

    The foundation-model prior is affine in disparity with unknown per-image ``scale`` and
    ``shift``; against a metric disparity (the detached predicted one, or LiDAR) the fit
    recovers both. The shift it finds does not depend on the metric scale of ``disp``
    (``disp / s`` only changes ``scale``), so normals of the shift-corrected prior are the
    same for any predicted scale: a term that reads metric geometry through them is not
    pulled towards a scale. Robust: iteratively reweighted with Huber weights (threshold
    1.5 x the weighted mean absolute residual), so blurred depth edges and a mispredicted
    region move the fit little.

    Args:
        prior: ``(R, 1, H, W)`` prior samples (maps, or any ``(R, ...)``).
        disp: same shape, metric disparity (1/m); no gradient is taken.
        valid: optional bool, same shape; besides it a sample needs a finite prior and a
            finite, positive ``disp``.
        group: optional ``(R,)`` int64: the image each row's samples belong to (several rows
            may fit one image, ``num_groups`` images); default: each row is an image.
        iterations: reweighting steps after the plain least-squares fit.

    Returns:
        ``scale (G,)``, ``shift (G,)``; an image with fewer than 3 samples or a degenerate
        spread of ``disp`` gets ``scale = 1``, ``shift = 0`` (the zero-shift convention).
    """
    fn = "fit_prior_affine"
    if not isinstance(prior, Tensor) or not isinstance(disp, Tensor) or prior.shape != disp.shape or prior.dim() < 1:
        raise ValueError(f"{fn}: arguments 'prior' and 'disp' must be tensors of one shape (R, ...), got "
                         f"{getattr(prior, 'shape', type(prior))} and {getattr(disp, 'shape', type(disp))}")
    R = prior.shape[0]
    if group is None:
        group = torch.arange(R, device=prior.device)
        num_groups = R
    elif group.shape != (R,):
        raise ValueError(f"{fn}: argument 'group' must have shape ({R},) (one image index per row), "
                         f"got {tuple(group.shape)}")
    elif num_groups is None:
        num_groups = int(group.max()) + 1 if group.numel() else 0
    with torch.no_grad():
        y, x = prior.reshape(R, -1).to(torch.float64), disp.reshape(R, -1).to(torch.float64)
        ok = torch.isfinite(y) & torch.isfinite(x) & (x > 0)
        if valid is not None:
            ok &= valid.reshape(R, -1).bool()
        y, x = torch.where(ok, y, 0.0), torch.where(ok, x, 0.0)
        g = group.to(prior.device, torch.int64)
        w = ok.to(torch.float64)
        # The five weighted sums of an iteration are one product: the per-sample terms (1, x, y, x^2, xy) stacked
        # once, times the weights, so an iteration costs a few kernels (this fit runs in every training step).
        terms = torch.stack([w, x, y, x * x, x * y], -1)                      # (R, P, 5): P the inner GEMM axis
        zeros = torch.zeros(num_groups, 5, dtype=torch.float64, device=prior.device)

        for it in range(iterations + 1):
            S = zeros.index_add(0, g, torch.bmm(w.unsqueeze(1), terms).squeeze(1))   # rows into their images
            Sw, Sx, Sy, Sxx, Sxy = S.unbind(1)
            det = Sw * Sxx - Sx * Sx
            good = (Sw >= 3) & (det > 1e-12 * Sxx.clamp_min(1e-300) * Sw)
            scale = torch.where(good, (Sw * Sxy - Sx * Sy) / torch.where(good, det, 1.0), 1.0)
            shift = torch.where(good, (Sy - scale * Sx) / Sw.clamp_min(1), 0.0)
            if it == iterations:
                break
            fit = torch.stack([scale, shift], 1)[g]                             # (R, 2)
            r = (y - torch.addcmul(fit[:, 1:], fit[:, :1], x)).abs()
            k = (1.5 * zeros[:, 0].index_add(0, g, (w * r).sum(1)) / Sw.clamp_min(1))[g, None]
            w = torch.where(r > k, k / r.clamp_min(1e-30), 1.0) * ok
        return scale.to(prior.dtype), shift.to(prior.dtype)


def warped_prior_samples(prior_src: Tensor, depth_tgt: Tensor, K_tgt_inv: Tensor, src_T_tgt: Tensor, K_src: Tensor,
                         valid_tgt: Optional[Tensor] = None, eps: float = 1e-3) -> Tuple[Tensor, Tensor, Tensor]:
    """Samples of source priors against the metric disparity of warped target points.

    Each row's target depth is moved into its source camera (:func:`articu_ops.reproject`);
    the source prior sampled bilinearly at ``p'`` is paired with ``1 / z_src``. This gives
    :func:`fit_prior_affine` metric disparities for priors of frames without a predicted
    depth (the temporal sources). No gradient.

    Args:
        prior_src: ``(C, 1, H, W)`` source prior of each row.
        depth_tgt: ``(C, 1, h, w)`` target depth of each row (``h, w`` may differ from ``H, W``:
            a subsampled target grid, with ``K_tgt_inv`` of that grid).
        K_tgt_inv, src_T_tgt, K_src: ``(C, 3, 3)``, ``(C, 4, 4)``, ``(C, 3, 3)`` as for reproject.
        valid_tgt: optional ``(C, 1, H, W)`` bool of target pixels to use.

    Returns:
        ``prior (C, 1, H, W)``, ``disp (C, 1, H, W)`` and ``valid`` bool (warp valid, prior taps
        finite).
    """
    fn = "warped_prior_samples"
    _check_first(fn, "prior_src", prior_src, 1)
    _check(fn, "depth_tgt", depth_tgt, [("C", prior_src.shape[0]), ("1", 1), ("h", -1), ("w", -1)], prior_src)
    with torch.no_grad():
        H, W = prior_src.shape[-2:]   # the target may be a subsampled grid (K_tgt_inv of that grid)
        coords, z, valid = torch.ops.articu.reproject(depth_tgt, K_tgt_inv, src_T_tgt, K_src, eps)
        if depth_tgt.shape[-2:] != prior_src.shape[-2:]:   # reproject bounds p' by the target's size
            u, v = coords[..., 0].unsqueeze(1), coords[..., 1].unsqueeze(1)   # -1 where p' is undefined
            valid = (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
        grid = _grid(coords, H, W)
        finite = torch.isfinite(prior_src)
        p = torch.nn.functional.grid_sample(torch.where(finite, prior_src, 0.0), grid, mode="bilinear",
                                            padding_mode="zeros", align_corners=True)
        bad = torch.nn.functional.grid_sample((~finite).to(prior_src.dtype), grid, mode="bilinear",
                                              padding_mode="zeros", align_corners=True) > 0
        valid = valid & ~bad
        if valid_tgt is not None:
            valid = valid & valid_tgt.bool()
        disp = torch.where(valid, 1.0 / torch.where(valid, z, 1.0), 0.0)
        return p, disp, valid


def pool_prior_affine(prior: Tensor, depth: Tensor, target_pool: Tensor, contexts: Optional[Tensor] = None,
                      src_T_tgt: Optional[Tensor] = None, K_src: Optional[Tensor] = None,
                      K_tgt_inv: Optional[Tensor] = None, source_rows: Optional[Tensor] = None,
                      stride: int = 1) -> Tuple[Tensor, Tensor]:
    """The affine map (scale, shift) of every prior of a pool, fitted against a metric depth.

    Priors of the target images (``target_pool[i]`` is the pool index of target ``i``) are
    fitted against ``1 / depth`` pixel by pixel; any other pool prior (a frame at t +- tau,
    which has no depth of its own) against the target depths of the context rows whose
    source it is, moved into it (:func:`warped_prior_samples`). :func:`fit_prior_affine` does
    the robust fit; a pool prior without samples keeps shift 0 (the zero-shift convention).

    Why a fit and to what: the prior is affine in disparity with an unknown shift per
    image, and the shift tilts every plane's pseudo normal (:func:`pseudo_depth_from_prior`).
    The shift found against ``depth / s`` is the same for every ``s``, so the detached
    predicted depth serves during training (its errors enter only through the residual of
    the fit, not through its scale); LiDAR depth serves as well where it is available.

    Args:
        prior: ``(M, 1, H, W)`` pool of priors.
        depth: ``(N, 1, H, W)`` metric depth of the targets (no gradient is taken).
        target_pool: ``(N,)`` int64 pool index of each target.
        contexts: optional ``(C, >=2)`` rows ``(target, source pool index, ...)``;
            src_T_tgt ``(C, 4, 4)``, K_src ``(C, 3, 3)``, K_tgt_inv ``(C, 3, 3)`` as for
            :func:`articu_ops.reproject`.
        source_rows: optional int64 indices of the rows whose source is not a target, as
            :func:`prior_source_rows` gives them; they depend only on ``contexts`` and
            ``target_pool``, so a caller that reuses those computes them once.
        stride: fit on every ``stride``-th target pixel in both directions (1: all). Two
            parameters per image need far fewer samples than a full map holds; the
            subsampled targets are still warped into full-resolution source priors.

    Returns:
        ``scale (M,)``, ``shift (M,)``: ``prior ~ scale / depth + shift``. Host sync only without
        ``source_rows`` (they are then selected by a data-dependent index).
    """
    fn = "pool_prior_affine"
    _check_first(fn, "prior", prior, 1)
    _check(fn, "depth", depth, [("N", -1), ("1", 1), ("H", prior.shape[2]), ("W", prior.shape[3])], prior)
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"{fn}: 'stride' must be an int >= 1, got {stride!r}")
    M = prior.shape[0]
    with torch.no_grad():
        target_pool = target_pool.to(prior.device, torch.int64)
        d = depth.detach()[..., ::stride, ::stride]
        ok = _usable(d)
        ys = [prior[..., ::stride, ::stride][target_pool]]   # the gather copies only the samples
        xs = [torch.where(ok, 1.0 / torch.where(ok, d, 1.0), 0.0)]
        vs = [ok]
        gs = [target_pool]
        if contexts is not None and contexts.numel():
            rows = prior_source_rows(contexts, target_pool, M) if source_rows is None else source_rows
            if rows.numel():
                c = contexts[rows]
                K_inv = K_tgt_inv[rows]
                if stride > 1:   # pixel (i, j) of the subsampled grid is (stride i, stride j) of the full one
                    K_inv = torch.cat([K_inv[..., :2] * stride, K_inv[..., 2:]], -1)   # no host tensor: no copy to wait for
                p, x, v = warped_prior_samples(prior[c[:, 1]], d[c[:, 0]], K_inv, src_T_tgt[rows], K_src[rows])
                ys.append(p)
                xs.append(x)
                vs.append(v)
                gs.append(c[:, 1])
        return fit_prior_affine(torch.cat(ys), torch.cat(xs), torch.cat(vs), torch.cat(gs), M)


def prior_source_rows(contexts: Tensor, target_pool: Tensor, pool_size: int) -> Tensor:
    """Indices of the context rows whose source (``contexts[:, 1]``) is not one of the targets
    ``target_pool`` in a pool of ``pool_size`` priors: the rows :func:`pool_prior_affine` warps.
    One host sync (a data-dependent count)."""
    is_target = torch.zeros(pool_size, dtype=torch.bool, device=contexts.device)
    is_target[target_pool.to(contexts.device, torch.int64)] = True
    return (~is_target[contexts[:, 1]]).nonzero().flatten()


def prior_far_mask(prior: Tensor, scale: Tensor, shift: Tensor, far: float) -> Tensor:
    """Pixels the fitted prior puts beyond ``far`` metres (sky, far background), bool ``(N, 1, H, W)``.

    ``(prior - shift) / scale < 1 / far`` with the affine map of :func:`pool_prior_affine`:
    independent of any predicted depth scale. Metric terms in metres skip these pixels: a
    depth there carries no information a metre-scale baseline could check, and a
    network's saturated sky depth is made up (tens of metres of "error" at the truth)."""
    fn = "prior_far_mask"
    _check_first(fn, "prior", prior, 1)
    _check(fn, "scale", scale, [("N", prior.shape[0])], prior)
    _check(fn, "shift", shift, [("N", prior.shape[0])], prior)
    if not far > 0:
        raise ValueError(f"{fn}: 'far' must be > 0 metres, got {far}")
    with torch.no_grad():
        q = prior - shift.view(-1, 1, 1, 1)
        return ~(q >= scale.view(-1, 1, 1, 1) / far)


def source_depth_edges(depth: Tensor, edge: float = 0.1) -> Tensor:
    """Pixels of each depth map whose 3 x 3 neighbourhood spans more than a factor ``1 + edge``
    or holds an unusable depth, bool ``(M, 1, H, W)``: a bilinear sample with a tap there
    blends two surfaces into a point on neither. A property of each image, the same for any
    ``s * D``. Pass ``~edges`` as ``taps_mask`` of :func:`articu_ops.depth_consistency`."""
    _check_first("source_depth_edges", "depth", depth, 1)
    if not (edge > 0):
        raise ValueError(f"source_depth_edges: 'edge' must be > 0, got {edge}")
    with torch.no_grad():
        ok = _usable(depth)
        hi = torch.nn.functional.max_pool2d(torch.where(ok, depth, torch.inf), 3, 1, 1)
        lo = -torch.nn.functional.max_pool2d(torch.where(ok, -depth, -torch.inf), 3, 1, 1)
        return ~(hi <= (1 + edge) * lo)


def source_occlusion(target_depth: Tensor, source_depth: Tensor, contexts: Tensor, src_T_tgt: Tensor, K_src: Tensor,
                     K_tgt_inv: Tensor, rel: float = 0.05, far_rel: Optional[float] = 1.0, edge: Optional[float] = 0.1,
                     eps: float = 1e-3) -> Tensor:
    """Target pixels a depth comparison with the source cannot judge, per row ``(C, 1, H, W)`` bool.

    * occluded: the source's own depth at ``p'`` (re-expressed in the target camera,
      :func:`reprojected_depth`) is closer than the target depth by more than ``rel`` of
      it: the source sees another surface in front of the target point;
    * seen through (``far_rel`` not None): the source's depth there is farther than
      ``1 + far_rel`` times the target depth (default: twice as far): the source sees past the
      target point, which only happens where a thin or grazing surface falls between the
      source's pixel centres (aliasing) or at a silhouette; a wrong depth scale gives
      errors of ``(s - 1)`` baselines, far below that for all but the nearest points;
    * at a source depth edge (``edge`` not None): the depth of the source's 3 x 3
      neighbourhood of ``p'`` spans more than a factor ``1 + edge``: the bilinear sample
      there blends two surfaces into a point on neither.

    Both are properties of the scene, not of the depth scale: the source edges are the same
    for any ``s * D``, and at a wrong scale the errors of all other pixels still grow (an
    error of ``(s - 1)`` times the baseline, the metric signal). False where the warp is
    invalid. No gradient (a mask). :func:`articu_ops.depth_consistency` applies the same
    tests in its own sampling (``occluded_rel``, ``seen_through_rel`` and ``taps_mask`` =
    ``~source_depth_edges``), without a second warp."""
    if not (rel >= 0):
        raise ValueError(f"source_occlusion: 'rel' must be >= 0, got {rel}")
    if edge is not None and not (edge > 0):
        raise ValueError(f"source_occlusion: 'edge' must be > 0 or None, got {edge}")
    with torch.no_grad():
        at_edge = None
        if edge is not None:   # a property of each source image: once per image, not per row
            at_edge = source_depth_edges(source_depth, edge)[contexts[:, 1]]
        z, valid, hit = _sample_reprojected_depth(target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv,
                                                  eps, at_edge)
        d = target_depth[contexts[:, 0]]
        out = valid & (z < (1 - rel) * d)
        if far_rel is not None:
            out = out | (valid & (z > (1 + far_rel) * d))
        if hit is not None:
            out = out | (valid & (hit > 0))
        return out


def target_normal_consistency(normals_est: Tensor, normals_prior: Tensor,
                              mask: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    """Target-view normal consistency ``NC(a, b) = 1 - |a . b| / (|a| |b|)`` per pixel.

    The absolute value makes the loss independent of the normals' orientation (ours face
    the camera); the normalisation makes it exact for any non-zero input (a no-op for the
    unit normals of :func:`articu_ops.depth_to_normals`).

    Scale-invariant by nature: the normals of ``s * D`` are those of ``D``, so this term
    cannot pin the metric scale (it is exempt from the scale checks of tests/test_physics.py;
    it does rise under depth noise that bends surfaces).

    Args:
        normals_est: ``(N, 3, H, W)`` normals of the estimated depth (differentiable).
        normals_prior: ``(N, 3, H, W)`` pseudo normals of the prior.
        mask: optional ``(N, 1, H, W)``, nonzero = use the pixel (e.g. self-occlusion).

    Returns:
        loss ``(N, 1, H, W)`` in ``[0, 1]`` (0 where invalid) and valid ``(N, 1, H, W)`` bool:
        both normals finite and non-zero, and the mask set.
    """
    fn = "target_normal_consistency"
    _check_first(fn, "normals_est", normals_est, 3)
    _check_map(fn, "normals_prior", normals_prior, 3, normals_est)
    if mask is not None:
        _check_map(fn, "mask", mask, 1, normals_est, floating=False)
    loss, valid, _, _ = normal_terms(normals_est, normals_prior, mask)
    return loss, valid


def edge_aware_smoothness(disp: Tensor, image: Tensor) -> Tensor:
    """monodepth2's edge-aware smoothness (``get_smooth_loss``) per image.

    On the mean-normalised disparity ``d = disp / (mean(disp) + 1e-7)``::

        L = mean |d_x| exp(-mean_c |I_x|) + mean |d_y| exp(-mean_c |I_y|)

    with forward differences to the right / lower neighbour. Exempt from the physics checks
    by nature: scale-invariant (mean-normalised) and minimised by a constant disparity, not by
    the true depth (a regulariser). The mean of the returned
    values over the batch is monodepth2's scalar (which averages over the whole batch); the
    ``1 / 2^scale`` factor of multi-scale training is the caller's. Non-finite disparities
    are left out of the mean and of every difference that touches them; a non-finite image
    difference counts as an edge (weight 0).

    Args:
        disp: ``(N, 1, H, W)`` disparity (differentiable).
        image: ``(N, C, H, W)`` target image, same dtype and device (data).

    Returns:
        ``(N,)`` loss per image. Runs :func:`articu_ops.smoothness` (the image is data: no
        gradient reaches it).
    """
    fn = "edge_aware_smoothness"
    _check_first(fn, "disp", disp, 1)
    _check(fn, "image", image, [("N", disp.shape[0]), ("C", -1), ("H", disp.shape[2]), ("W", disp.shape[3])], disp)
    return smoothness(disp, image=image)[0]


def disparity_smoothness_consistency(disp: Tensor, prior_disp: Tensor, edge_scale: float = 1.0) -> Tensor:
    """Disparity smoothness consistency (DSC) per image: smoothness gated by the prior's edges.

    GeoSurDepth's aim for DSC is that depth edges follow the prior's object edges rather
    than image texture; its formula is not available, so it is defined here as the
    edge-aware smoothness with the edge detector moved from the image to the prior::

        p = (prior - mean(prior)) / mean|prior - mean(prior)|        (affine-normalised)
        L = mean |d_x| exp(-edge_scale |p_x|) + mean |d_y| exp(-edge_scale |p_y|)

    with ``d`` the mean-normalised disparity of :func:`edge_aware_smoothness`. Why: texture
    without depth change (road markings, shadows, posters) has no edge in the prior, so the
    disparity is kept smooth there, while a depth discontinuity of the prior releases the
    penalty. The prior is an affine-invariant disparity (unknown scale and shift), and
    standardising by its mean absolute deviation removes both, so the weights depend only on
    the prior's relative structure. On that scale (a 384x640 street: ground, a wall at 30 m,
    a box at 6 m) smooth surfaces change by at most ~0.02 per pixel (weight ~1) and the
    box's boundary by ~1 (weight ~e^-1), hence ``edge_scale = 1``. Same magnitude as :func:`edge_aware_smoothness` (same ``d``), so
    their loss weights are comparable. Pairs with a non-finite disparity or prior are left
    out. Like the smoothness, scale-invariant and minimised by a constant disparity (a
    regulariser, exempt from the physics checks).

    Args:
        disp: ``(N, 1, H, W)`` disparity (differentiable).
        prior_disp: ``(N, 1, H, W)`` the prior's relative inverse depth (data, no gradient).
        edge_scale: sharpness of the prior-edge gate.

    Returns:
        ``(N,)`` loss per image. Runs :func:`articu_ops.smoothness`; to get both terms of
        one disparity in one pass, call that directly.
    """
    fn = "disparity_smoothness_consistency"
    _check_first(fn, "disp", disp, 1)
    _check_map(fn, "prior_disp", prior_disp, 1, disp)
    return smoothness(disp, prior_disp=prior_disp, edge_scale=edge_scale)[1]


def standardised_disparity(x: Tensor, ok: Tensor, count: Optional[Tensor] = None,
                           tiny: Optional[float] = None) -> Tuple[Tensor, Tensor]:
    """Per image ``(x - median(x)) / mean|x - median(x)|`` over the pixels ``ok``: the affine-free
    shape :func:`affine_invariant_disparity_loss` compares.

    Args:
        x: ``(N, ...)`` disparity (or prior) per image.
        ok: ``(N, P)`` bool, the pixels of each image (``P`` = the pixels of one ``x[i]``).
        count: ``ok.sum(1)`` if the caller has it; tiny: the smallest usable spread
            (default: the smallest normal number of ``x``'s dtype).

    Returns:
        ``(N, P)`` standardised values (0 at the pixels left out) and ``(N,)`` bool: the image
        has a spread.
    """
    count = ok.sum(1) if count is None else count
    tiny = torch.finfo(x.dtype).tiny if tiny is None else tiny
    flat = x.flatten(1)
    med = torch.where(ok, flat, float("nan")).nanmedian(1).values
    med = torch.where(count > 0, med, 0.0)
    # Left-out pixels take the median's value: finite, and they add nothing to the spread.
    centred = torch.where(ok, flat - med[:, None], 0.0)
    spread = centred.abs().sum(1) / count.clamp_min(1)
    return centred / spread.clamp_min(tiny)[:, None], spread > tiny


def affine_invariant_disparity_loss(disp: Tensor, prior_disp: Tensor, mask: Optional[Tensor] = None,
                                    min_pixels: int = 16) -> Tuple[Tensor, Tensor]:
    """Distillation of the prior's structure: L1 between the disparity and the prior after
    removing each one's scale and shift, per image (MiDaS's scale-and-shift-invariant loss)::

        t(x) = (x - median(x)) / mean|x - median(x)|     over the valid pixels of one image
        L = mean |t(disp) - t(prior)|

    Why: the foundation model's output is disparity up to an unknown affine map per image, so
    only its affine-free shape carries information; the normal and smoothness terms read that
    shape through derivatives (local, noisy), this term reads it directly, which gives a
    from-scratch depth network its structure in a few hundred steps instead of copying image
    texture into depth. The median and spread are taken with gradient, so ``L(c * disp) =
    L(disp)``: scale-invariant by nature (it cannot pin the metric scale, the photometric and
    camera-height terms do); it is exempt from the scale checks of tests/test_physics.py and
    rises under depth noise. A constant prior (no structure) gives a zero spread: such images
    are invalid.

    Args:
        disp: ``(N, 1, H, W)`` disparity, e.g. ``1 / depth`` (differentiable).
        prior_disp: ``(N, 1, H, W)`` the prior's relative inverse depth (data, no gradient).
        mask: optional ``(N, 1, H, W)``, nonzero = use the pixel (e.g. self-occlusion).
        min_pixels: an image with fewer valid pixels is invalid (loss 0).

    Returns:
        loss ``(N,)`` (0 where invalid) and valid ``(N,)`` bool. Pixels with a non-finite or
        non-positive disparity or a non-finite prior are left out.

    Example:
        >>> d = torch.rand(2, 1, 8, 8) + 0.5
        >>> loss, ok = affine_invariant_disparity_loss(d, 3 * d + 1)
        >>> bool(loss.abs().max() < 1e-5), ok.tolist()
        (True, [True, True])
    """
    fn = "affine_invariant_disparity_loss"
    _check_first(fn, "disp", disp, 1)
    _check_map(fn, "prior_disp", prior_disp, 1, disp)
    if mask is not None:
        _check_map(fn, "mask", mask, 1, disp, floating=False)
    prior = prior_disp.detach()
    ok = torch.isfinite(disp) & (disp > 0) & torch.isfinite(prior)
    if mask is not None:
        ok = ok & (mask != 0)
    ok = ok.flatten(1)
    count = ok.sum(1)
    tiny = torch.finfo(disp.dtype).tiny
    a, ok_a = standardised_disparity(disp, ok, count, tiny)
    b, ok_b = standardised_disparity(prior, ok, count, tiny)
    valid = (count >= min_pixels) & ok_a & ok_b
    loss = torch.where(ok, (a - b).abs(), 0.0).sum(1) / count.clamp_min(1)
    return torch.where(valid, loss, 0.0), valid


def ground_mask(normals: Tensor, depth: Tensor, K_inv: Tensor,
                s_thr_deg: float = DEFAULT_GROUND_ANGLE_DEG) -> Tensor:
    """Ground pixels: normal within ``s_thr_deg`` of the camera's y-axis and point below the camera.

    The paper's ``M_g = {p : angle(n_y, N(p)) < s_thr, P_y > 0}`` with ``n_y = [0, 1, 0]``
    (y down). The angle is taken between the *lines* (``|n_y . N| / |N|``): our normals face
    the camera, so a ground normal is about ``[0, -1, 0]``, and the sign carries no
    information once the point is required to lie below the camera. ``P_y > 0`` is
    ``(K^-1 p)_y > 0`` for any usable depth, so the pseudo depth of the prior serves as well
    as the estimated one.

    Args:
        normals: ``(N, 3, H, W)``: pseudo normals of the prior (the paper's ``M_g^DA``) or of
            the estimated depth (its ablation ``M^_g``).
        depth: ``(N, 1, H, W)`` the depth those normals come from (only its validity and sign
            matter).
        K_inv: ``(N, 3, 3)`` inverse intrinsics.
        s_thr_deg: angle threshold in degrees, ``0 < s_thr_deg <= 90``.

    Returns:
        ``(N, 1, H, W)`` bool; False where the normal is zero / non-finite or the depth unusable.
    """
    fn = "ground_mask"
    _check_first(fn, "normals", normals, 3)
    _check_map(fn, "depth", depth, 1, normals)
    _check(fn, "K_inv", K_inv, [("N", normals.shape[0]), ("3", 3), ("3", 3)], normals)
    if not (0 < s_thr_deg <= 90):
        raise ValueError(f"{fn}: 's_thr_deg' must lie in (0, 90] degrees, got {s_thr_deg}")
    cos_thr = math.cos(math.radians(s_thr_deg))
    with torch.no_grad():
        sq = (normals * normals).sum(1, keepdim=True)  # non-finite normals give a non-finite |n|^2
        upright = torch.isfinite(sq) & (sq > torch.finfo(sq.dtype).tiny) & (normals[:, 1:2] ** 2 > cos_thr**2 * sq)
        H, W = depth.shape[2:]
        v = torch.arange(H, dtype=K_inv.dtype, device=K_inv.device).view(1, 1, H, 1)
        u = torch.arange(W, dtype=K_inv.dtype, device=K_inv.device).view(1, 1, 1, W)
        k = K_inv[:, 1, :, None, None, None]
        below = k[:, 0] * u + k[:, 1] * v + k[:, 2] > 0
        return upright & _usable(depth) & below


def camera_height_loss(depth: Tensor, K_inv: Tensor, normals_est: Tensor, ground: Tensor,
                       h_gt: Tensor) -> Tuple[Tensor, Tensor]:
    """Camera height regularisation ``|h - h_gt|`` on the ground pixels.

    ``h = |N . P| / |N|`` with ``P = D K^-1 p`` from the estimated depth: the distance from
    the camera centre to the tangent plane at ``P`` (the paper's ``N^T OP``, with the sign
    of our camera-facing normals, ``N . P <= 0``, removed so that ground gives +height).

    Args:
        depth: ``(N, 1, H, W)`` estimated z-depth in metres (differentiable).
        K_inv: ``(N, 3, 3)`` inverse intrinsics.
        normals_est: ``(N, 3, H, W)`` ``depth_to_normals(depth, K_inv)`` (differentiable).
        ground: ``(N, 1, H, W)`` ground mask (:func:`ground_mask`), nonzero = ground; AND a
            self-occlusion mask into it where the vehicle's own body is in view.
        h_gt: ``(N,)`` camera height above the ground per image, metres:
            ``rig.camera_heights().repeat(B)`` for targets ordered (rig, camera).

    Returns:
        loss ``(N, 1, H, W)`` (0 where invalid), valid ``(N, 1, H, W)`` bool: ground, usable
        depth and a defined normal.
    """
    fn = "camera_height_loss"
    _check_first(fn, "depth", depth, 1)
    _check(fn, "K_inv", K_inv, [("N", depth.shape[0]), ("3", 3), ("3", 3)], depth)
    _check_map(fn, "normals_est", normals_est, 3, depth)
    _check_map(fn, "ground", ground, 1, depth, floating=False)
    _check(fn, "h_gt", h_gt, [("N", depth.shape[0])], depth)
    _, _, loss, valid = normal_terms(normals_est, depth=depth, K_inv=K_inv, ground=ground, h_gt=h_gt)
    return loss, valid


# ---- depth-interpolation normal reprojection (GeoSurDepth's spatial NC; the paper's comparison row)

def reprojected_depth(target_depth: Tensor, source_depth: Tensor, contexts: Tensor, src_T_tgt: Tensor, K_src: Tensor,
                      K_tgt_inv: Tensor, eps: float = 1e-3) -> Tuple[Tensor, Tensor]:
    """The source depth re-expressed in each context's target camera, ``(C, 1, H, W)``.

    The SDC construction as a map: lift the source depth with ``K_src^-1``, move it into the
    target camera (``src_T_tgt^-1``), keep its z over source pixels and sample that map
    bilinearly at ``p'`` (:func:`articu_ops.reproject` of the target depth). Zero where invalid
    (the warp is, or a tap of positive weight has an unusable source depth). Differentiable
    w.r.t. both depths and the poses.
    """
    fn = "reprojected_depth"
    _check_first(fn, "target_depth", target_depth, 1)
    H, W = target_depth.shape[-2:]
    _check(fn, "source_depth", source_depth, [("M", -1), ("1", 1), ("H", H), ("W", W)], target_depth)
    z, valid, _ = _sample_reprojected_depth(target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv, eps)
    return z, valid


def _sample_reprojected_depth(target_depth: Tensor, source_depth: Tensor, contexts: Tensor, src_T_tgt: Tensor,
                              K_src: Tensor, K_tgt_inv: Tensor, eps: float, extra: Optional[Tensor] = None
                              ) -> Tuple[Tensor, Tensor, Optional[Tensor]]:
    """:func:`reprojected_depth`, and the per-row source maps ``extra (C, k, H, W)`` sampled at
    the same ``p'``: one warp and one bilinear sampling of all the channels."""
    H, W = target_depth.shape[-2:]
    t, s = contexts[:, 0], contexts[:, 1]
    coords, _, valid = torch.ops.articu.reproject(target_depth[t], K_tgt_inv, src_T_tgt, K_src, eps)
    grid = _grid(coords, H, W)
    d_src = source_depth[s]
    usable = _usable(d_src)
    Y = torch.where(usable, d_src, torch.zeros_like(d_src)) * _rays(torch.linalg.inv_ex(K_src).inverse, H, W)
    R, tr = src_T_tgt[:, :3, :3], src_T_tgt[:, :3, 3]
    z_map = torch.einsum("ci,cihw->chw", R[:, :, 2], Y - tr[:, :, None, None])[:, None]
    maps = [z_map, (~usable).to(z_map.dtype)] + ([extra.to(z_map.dtype)] if extra is not None else [])
    sampled = torch.nn.functional.grid_sample(torch.cat(maps, 1), grid, mode="bilinear", padding_mode="zeros",
                                              align_corners=True)
    valid = valid & ~(sampled[:, 1:2] > 0)
    z = sampled[:, :1]
    return torch.where(valid, z, torch.zeros_like(z)), valid, (sampled[:, 2:] if extra is not None else None)


def depth_interpolation_normal_consistency(target_depth: Tensor, source_depth: Tensor, prior_target_depth: Tensor,
                                           prior_source_depth: Tensor, contexts: Tensor, src_T_tgt: Tensor,
                                           K_src: Tensor, K_tgt_inv: Tensor, eps: float = 1e-3
                                           ) -> Tuple[Tensor, Tensor]:
    """GeoSurDepth's depth-interpolation normal reprojection, per context row ``(C, 1, H, W)``.

    Both the estimated and the prior (pseudo) depth of the source are reprojected into the
    target (:func:`reprojected_depth`), normals are computed from each reprojected map
    (:func:`articu_ops.depth_to_normals`) and compared, ``1 - |N_est . N_prior|``. The prior's
    unknown scale is removed first: each prior map is scaled by the median ratio of the
    estimated to the prior depth over the pixels both define (no gradient through the
    scale), so that the prior uses the same metric warp as the estimate. The paper keeps
    the direct interpolation (:func:`articu_ops.normal_consistency`); this is its ablation row.

    Returns ``(loss, valid)``; reduce with :func:`articu_ops.masked_mean` and
    ``group_camera = contexts[:, 0]``.
    """
    def scaled(prior, est):
        ok = _usable(prior) & _usable(est)
        ratio = torch.where(ok, est.detach() / torch.where(ok, prior, torch.ones_like(prior)), torch.nan)
        k = torch.nanmedian(ratio.flatten(1), dim=1).values.nan_to_num(1.0)
        return prior * k[:, None, None, None]

    prior_t, prior_s = scaled(prior_target_depth, target_depth), scaled(prior_source_depth, source_depth)
    z_est, v_est = reprojected_depth(target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv, eps)
    z_pri, v_pri = reprojected_depth(prior_t.detach(), prior_s.detach(), contexts, src_T_tgt.detach(), K_src,
                                     K_tgt_inv, eps)
    n_est = torch.ops.articu.depth_to_normals(z_est, K_tgt_inv)
    n_pri = torch.ops.articu.depth_to_normals(z_pri, K_tgt_inv)
    return target_normal_consistency(n_est, n_pri, v_est & v_pri)
