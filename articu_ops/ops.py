"""Documented Python entry points of the articu ops.

Conventions (kornia's): images (B,C,H,W), depth (B,1,H,W) as z-depth in metres,
intrinsics K (B,3,3), rigid poses a_T_b (B,4,4) mapping points of frame b into
frame a (last row taken as [0,0,0,1]). Pixel (u, v) has its centre at integer
coordinates (``align_corners=True``); u runs along W, v along H.
"""
import math
import warnings
from typing import NamedTuple, Optional, Sequence, Tuple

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
    plan: Optional[Tensor] = None,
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
        plan: optional :func:`context_plan` of ``contexts``, ``mvrc`` and ``groups``: the op then
            never reads the rows (no device-to-host copy, no synchronisation). Without it the
            plan is built in every call, forward and backward.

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
        target_mask, source_mask, eps, plan,
    )


def context_plan(
    contexts: Tensor,
    mvrc: Tensor,
    groups: Tensor,
    n_targets: int,
    n_sources: int,
    allow_automask: bool = True,
) -> Tensor:
    """The group plan of a set of context rows, to build once and pass as ``plan=`` to every call.

    The context ops flatten their ``(contexts, mvrc, groups)`` index rows into a plan of CSR
    lists on the inputs' device. Built per call, that reads the rows on the host: a
    device-to-host copy and synchronisation in every forward and backward on a GPU. The rows
    depend only on the rig, the objective's switches and the batch size, so the plan can be
    built once here (with every check the ops make) and reused: an op given ``plan=`` checks it
    against its arguments' sizes without reading it and never reads the rows.

    Args:
        contexts: ``(C, 3)`` int rows ``(target, source, group)``, as for :func:`photometric_loss`.
        mvrc: ``(R, 3)`` int rows ``(context_a, context_b, group)``; R may be 0.
        groups: ``(G, 3)`` int rows ``(reduce, automask, padding)``.
        n_targets: N, the number of target images (targets index ``[0, N)``).
        n_sources: M, the number of source images of the pool (sources index ``[0, M)``).
        allow_automask: True for :func:`photometric_loss`; False for :func:`depth_consistency`
            and :func:`normal_consistency`, which refuse auto-mask groups.

    Returns:
        A 1-D int32 tensor on ``contexts``' device: a header (layout version, C, R, G, N, M,
        ``allow_automask``, length) followed by the lists. Its length follows from C, R, G and
        N; an op refuses a plan whose length does not match its rows (an error naming
        ``plan``). On a GPU the header is not read (that would synchronise), so a plan of the
        same row counts but other rows or another M is the caller's to avoid; on the CPU the
        header is compared too.

    Example:
        >>> import torch, articu_ops
        >>> contexts = torch.tensor([[0, 1, 0], [0, 2, 0]])  # target 0 from sources 1 and 2
        >>> groups = torch.tensor([[0, 1, 0]])                 # one min group with the auto-mask
        >>> mvrc = torch.zeros((0, 3), dtype=torch.long)
        >>> plan = articu_ops.context_plan(contexts, mvrc, groups, n_targets=1, n_sources=3)
        >>> plan.dtype, plan.shape
        (torch.int32, torch.Size([23]))
        >>> images, depth = torch.rand(3, 3, 8, 8), torch.full((1, 1, 8, 8), 5.0)
        >>> T, K = torch.eye(4).expand(2, 4, 4), torch.eye(3).expand(2, 3, 3)
        >>> loss, valid, _ = articu_ops.photometric_loss(images[:1], depth, images, contexts, T, K, K, mvrc, groups,
        ...                                             plan=plan)
        >>> loss.shape
        torch.Size([1, 1, 8, 8])
    """
    return torch.ops.articu.context_plan(contexts, mvrc, groups, n_targets, n_sources, allow_automask)


def depth_consistency(
    target_depth: Tensor,
    source_depth: Tensor,
    contexts: Tensor,
    src_T_tgt: Tensor,
    K_src: Tensor,
    K_tgt_inv: Tensor,
    groups: Tensor,
    target_mask: Optional[Tensor] = None,
    source_mask: Optional[Tensor] = None,
    eps: float = 1e-3,
    deterministic: bool = False,
    mvrc: Optional[Tensor] = None,
    plan: Optional[Tensor] = None,
    taps_mask: Optional[Tensor] = None,
    occluded_rel: Optional[float] = None,
    seen_through_rel: Optional[float] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Spatial depth consistency (SDC, CVCDepth's "pre" form) of every context row in one call.

    For each row the *source* depth is lifted to 3D with ``K_src^-1``, moved into the target
    camera by ``tgt_T_src = src_T_tgt^-1`` and its z kept as a map over source pixels; that
    map is sampled bilinearly at ``p' = K_src src_T_tgt D(p) K_tgt^-1 p`` and compared with the
    target depth: ``|D_tgt(p) - D~(p')|`` in metres. Validity as for
    :func:`photometric_loss` (z > eps, inside the source image, source mask), and a tap of
    positive weight must have a usable source depth. Groups reduce by ``min`` or ``mean``
    exactly like the photometric op (auto-mask not allowed); an optional MVRC row compares
    the two sampled depth maps, ``|D~_a - D~_b|``.

    Args:
        target_depth: ``(N, 1, H, W)`` float32/float64 (differentiable).
        source_depth: ``(M, 1, H, W)`` pool indexed by ``contexts[:, 1]`` (differentiable,
            scattered gradient); for spatial rows at time t the targets' own depths.
        contexts, src_T_tgt, K_src, K_tgt_inv, groups, target_mask, source_mask, eps: as for
            :func:`photometric_loss`; ``groups[:, 1]`` (auto-mask) must be 0, padding is unused.
        deterministic: CUDA only: accumulate the scattered source gradient in int64 fixed
            point (bitwise reproducible; also taken under ``torch.use_deterministic_algorithms``)
            instead of float atomics. Off by default: it costs 31-60% more fwd+bwd time on an
            H100 (two runs, benchmarks/results). The CPU is always deterministic. The depth and pose
            gradients are deterministic either way (gather form, fixed-order sums).
        mvrc: optional ``(R, 3)`` rows ``(context_a, context_b, group)``.
        plan: optional :func:`context_plan` of the rows (``allow_automask=False``), as for
            :func:`photometric_loss`.
        taps_mask: optional ``(M, 1, H, W)`` over the source pool, nonzero = usable: a
            candidate whose bilinear sample has a tap of positive weight cleared here is
            invalid (e.g. :func:`articu_ops.pointwise.source_depth_edges`: a sample there
            blends two surfaces). ``source_mask`` only reads the nearest pixel.
        occluded_rel, seen_through_rel: optional bounds ``>= 0`` of the source's visibility of
            the target point, for the context rows (not the MVRC rows): a candidate is invalid
            where ``D~ < (1 - occluded_rel) D_tgt`` (the source sees a surface in front of it)
            or ``D~ > (1 + seen_through_rel) D_tgt`` (it sees past it); None: off. The same
            test as :func:`articu_ops.pointwise.source_occlusion`, in the op's one sampling.

    Returns:
        ``loss (G, 1, H, W)``, ``valid`` bool, ``selection`` int32 (as :func:`photometric_loss`).
        Gradients reach both depths and ``src_T_tgt``; intrinsics are data.
    """
    if mvrc is None:
        mvrc = contexts.new_zeros((0, 3))
    return torch.ops.articu.depth_consistency(
        target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps,
        deterministic, plan, taps_mask, occluded_rel, seen_through_rel)


def _unit_where_defined(n: Tensor) -> Tensor:
    """``n / |n|`` along dim 1 where ``n`` is finite, non-zero and not already unit; ``n`` itself
    elsewhere (unit normals pass bit for bit; the op masks undefined ones), finite gradients everywhere."""
    finite = torch.isfinite(n).all(dim=1, keepdim=True)
    safe = torch.where(finite, n, torch.zeros_like(n))
    sq = torch.linalg.vecdot(safe, safe, dim=1).unsqueeze(1)   # vector_norm over dim 1 is slow on CPU
    norm = torch.where(sq > 0, sq, torch.ones_like(sq)).sqrt()   # no sqrt'(0) in the gradient
    ok = (sq > 0) & ((norm - 1).abs() > 1e-4)
    return torch.where(ok, safe / norm, n)


def normal_consistency(
    target_normals: Tensor,
    target_depth: Tensor,
    source_normals: Tensor,
    contexts: Tensor,
    src_T_tgt: Tensor,
    K_src: Tensor,
    K_tgt_inv: Tensor,
    mvrc: Tensor,
    groups: Tensor,
    target_mask: Optional[Tensor] = None,
    source_mask: Optional[Tensor] = None,
    eps: float = 1e-3,
    deterministic: bool = False,
    plan: Optional[Tensor] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Rotation-compensated normal consistency of every context row in one call (SNC, PNC).

    For each row the source normal map is sampled bilinearly at
    ``p' = K_src src_T_tgt D(p) K_tgt^-1 p`` (the paper's direct interpolation), renormalised
    and rotated into the target camera, ``N~ = R^T S / |S|`` (``R`` of ``src_T_tgt``: for the
    rows of :mod:`articu_ops.contexts` these are the paper's ``R^T``, ``R_ij^T`` and
    ``(R_j,t tau R_ij)^T``); the error is ``NC = 1 - |N_tgt . N~|``. An MVRC row gives
    ``1 - |N~_a . N~_b|`` between two sampled maps (the PNC MVRC form). Groups reduce by
    ``min`` (e.g. over tau) or ``mean`` exactly like :func:`photometric_loss`.

    A candidate is invalid where the warp is (z > eps, inside, source mask), where the target
    normal or a tap of positive weight is undefined (``|n|^2 <= 1/4``; undefined normals of
    :func:`depth_to_normals` are zero) or where ``|S|^2 <= 1/4`` (taps disagreeing wildly).

    SNC: both maps from the estimated depths (:func:`depth_to_normals`); gradients flow to
    both normal maps (the source one scattered), to ``target_depth`` through ``p'`` and to
    ``src_T_tgt`` through ``p'`` and ``R``. PNC: both maps are prior (pseudo) normals without
    grad; only the depth and the pose receive gradients.

    Args:
        target_normals: ``(N, 3, H, W)`` normals of the targets; any length: they are normalised
            here (zero stays zero: undefined), so the loss stays in ``[0, 1]``.
        target_depth: ``(N, 1, H, W)`` depth that projects the target pixels.
        source_normals: ``(M, 3, H, W)`` pool indexed by ``contexts[:, 1]`` (renormalised after sampling).
        Others: as for :func:`photometric_loss` (auto-mask must be 0, padding unused);
        ``deterministic`` and ``plan`` as for :func:`depth_consistency`.

    Returns:
        ``loss (G, 1, H, W)``, ``valid`` bool, ``selection`` int32.
    """
    # 1 - |a . b| is a loss in [0, 1] only for a unit a: a longer target normal would give a negative one.
    target_normals = _unit_where_defined(target_normals)
    return torch.ops.articu.normal_consistency(
        target_normals, target_depth, source_normals, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask,
        source_mask, eps, deterministic, plan)


class SpatialConsistency(NamedTuple):
    """The outputs of :func:`spatial_consistency`: those of :func:`depth_consistency` and
    :func:`normal_consistency` of the same rows."""
    depth_loss: Tensor
    depth_valid: Tensor
    depth_selection: Tensor
    normal_loss: Tensor
    normal_valid: Tensor
    normal_selection: Tensor


def spatial_consistency(
    target_depth: Tensor,
    source_depth: Tensor,
    target_normals: Tensor,
    source_normals: Tensor,
    contexts: Tensor,
    src_T_tgt: Tensor,
    K_src: Tensor,
    K_tgt_inv: Tensor,
    groups: Tensor,
    mvrc: Optional[Tensor] = None,
    target_mask: Optional[Tensor] = None,
    source_mask: Optional[Tensor] = None,
    eps: float = 1e-3,
    deterministic: bool = False,
    plan: Optional[Tensor] = None,
    taps_mask: Optional[Tensor] = None,
    occluded_rel: Optional[float] = None,
    seen_through_rel: Optional[float] = None,
) -> SpatialConsistency:
    """SDC and SNC of the same context rows in one pass: :func:`depth_consistency` and
    :func:`normal_consistency`, each candidate projected once for both fields.

    The objective's SDC and SNC share their rows (the spatial contexts, sources at t) and the
    depth that projects the target pixels; computed apart, every pixel is projected through
    every row twice and each backward reduces its own pose gradients. Here one forward and one
    backward kernel serve both. Each field's outputs are those of its own op (the same
    validity rules, visibility options for the depth field only, reduction and selection:
    bitwise the same forward); the gradients are the sum of both ops' (pose and depth
    gradients summed in another order).

    Args:
        target_depth: ``(N, 1, H, W)``: projects the target pixels and is the depth compared.
        source_depth: ``(M, 1, H, W)`` depth pool (for spatial rows the targets' own depths).
        target_normals: ``(N, 3, H, W)``, normalised here as in :func:`normal_consistency`.
        source_normals: ``(M, 3, H, W)`` normal pool.
        contexts, src_T_tgt, K_src, K_tgt_inv, groups, mvrc, target_mask, source_mask, eps,
            deterministic, plan: as for :func:`depth_consistency` (one ``mvrc``, both fields).
        taps_mask, occluded_rel, seen_through_rel: the depth field's visibility options, as
            for :func:`depth_consistency`.

    Returns:
        :class:`SpatialConsistency`: ``depth_loss, depth_valid, depth_selection`` as
        :func:`depth_consistency`, ``normal_loss, normal_valid, normal_selection`` as
        :func:`normal_consistency`, each ``(G, 1, H, W)``.

    Example:
        >>> import torch, articu_ops
        >>> contexts = torch.tensor([[0, 1, 0], [1, 0, 1]])   # two cameras seeing each other
        >>> groups = torch.tensor([[1, 0, 0], [1, 0, 0]])     # one mean group per target
        >>> depth = torch.full((2, 1, 8, 8), 4.0)
        >>> normals = articu_ops.depth_to_normals(depth, torch.eye(3).expand(2, 3, 3))
        >>> T, K = torch.eye(4).expand(2, 4, 4), torch.eye(3).expand(2, 3, 3)
        >>> out = articu_ops.spatial_consistency(depth, depth, normals, normals, contexts, T, K, K, groups)
        >>> out.depth_loss.shape, float(out.depth_loss.abs().max()), float(out.normal_loss.abs().max())
        (torch.Size([2, 1, 8, 8]), 0.0, 0.0)
    """
    if mvrc is None:
        mvrc = contexts.new_zeros((0, 3))
    return SpatialConsistency(*torch.ops.articu.spatial_consistency(
        target_depth, source_depth, _unit_where_defined(target_normals), source_normals, contexts, src_T_tgt, K_src,
        K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, plan, taps_mask, occluded_rel,
        seen_through_rel))


class IcpResult(NamedTuple):
    target_T_source: Tensor   # (4, 4) float64
    fitness: float            # fraction of source points with a target point within the gate
    inlier_rmse: float        # RMS point-to-point distance of those correspondences, metres
    iterations: int           # pose updates made


def icp_point_to_plane(
    source: Tensor,
    target: Tensor,
    init_target_T_source: Optional[Tensor] = None,
    max_correspondence_distance: float = 0.5,
    max_iterations: int = 30,
    relative_fitness: float = 1e-6,
    relative_rmse: float = 1e-6,
    robust_kernel: str = "tukey",
    kernel_scale: float = 0.0,
    trim_fraction: float = 0.0,
    normal_knn: int = 30,
    target_normals: Optional[Tensor] = None,
    max_plane_rms: float = 0.002,
    plane_rms_factor: float = 2.0,
) -> IcpResult:
    """Rigid registration of two point clouds by point-to-plane ICP (CPU only).

    Finds ``target_T_source`` minimising ``sum_k w_k (n_k . (T s_k - q_k))^2`` over the source
    points ``s_k`` whose nearest target point ``q_k`` (KD-tree, nanoflann) lies within
    ``max_correspondence_distance``; ``n_k`` is the target normal at ``q_k`` (a zero normal,
    where no plane is defined, makes the match count for fitness but constrain nothing). Each iteration
    re-matches, solves the linearised 6-DoF normal equations (rotation vector + translation,
    applied on the left) and stops after ``max_iterations`` or once fitness and inlier RMSE
    change by less than ``relative_fitness`` / ``relative_rmse`` (Open3D's criteria).

    Robustness to partial overlap and outliers: the distance gate, an IRLS robust kernel on
    the point-to-plane residual (``"tukey"`` default, ``"huber"``, ``"cauchy"``, ``"none"``;
    the same definitions as Open3D's) with scale ``kernel_scale`` (0: the gate distance), and
    optional trimming, dropping the ``trim_fraction`` largest residuals every iteration.
    For large initial errors call it coarse to fine (:func:`icp_multiscale`).

    The registration of the two bodies' LiDAR sweeps gives the cross-vehicle extrinsic
    ``T_{Lr Lf} = Lf_T_Lr`` with the rear sweep as ``source`` and the front as ``target``.

    Points with a NaN / inf coordinate (LiDAR exports mark "no return" so), and target points
    whose given normal is NaN / inf, are dropped first with a ``RuntimeWarning`` giving the
    counts: one such point would poison the KD-tree and its neighbours' normals.

    Args:
        source: ``(N, 3)`` float32/float64 CPU points to move.
        target: ``(M, 3)`` points to align to (``M >= 3``).
        init_target_T_source: ``(4, 4)`` rigid initial guess (default identity), e.g. the
            ball-joint model at the measured articulation angle.
        target_normals: ``(M, 3)`` normals of ``target``; estimated from the ``normal_knn``
            nearest neighbours' covariance when omitted (30 by default: on sparse 32-beam
            rings 20 neighbours often lie along one ring and give noisy normals).
        max_plane_rms, plane_rms_factor: the plane test of the estimated normals (only
            used when ``target_normals`` is omitted; see :func:`estimate_normals`): a target
            point whose neighbourhood lies farther from its fitted plane (RMS) than
            ``max(max_plane_rms, plane_rms_factor * median over the cloud)`` gets no normal.
            Default on (2 mm, 2x): see "Edges and corners" below. ``0, 0`` turns it off.

    Edges and corners: two LiDARs sample the same surfaces at different points, so a source
    point near an edge often matches a target point whose neighbourhood straddles two faces
    (or a pole's curve, or the foot of a wall), and that blended normal belongs to neither
    face: its residual is not zero at the true pose. On 32-beam street sweeps under 1% of
    the matches within a 0.1 m gate sit on the ground (54 of 9110 in tests/test_icp.py draw
    45: its rings are farther apart than the gate), so these few biased edge terms set the
    tilt and height: noise-free, the objective's own minimum was 0.046 deg / 1.1 cm off
    there (ICP started at the true transform walks away to it). Dropping neighbourhoods that
    fail the plane test (flat faces are ~0 mm thick noise-free and ~13 mm median with 2 cm
    range noise; edges and corners several cm) puts it within 0.012 deg / 1.2 mm of the
    truth; with noise the relative threshold (2x the median) keeps the noisy flat faces and
    still drops the edges.
    Accuracy on ray-cast 32-beam street sweeps (tests/test_icp.py,
    benchmarks/results/ops/icp-cpu-intel-xeon-processor-2threads-accuracy.md): from the
    identity with up to 15 deg / 1 m error, ~50% overlap and 10% outliers,
    :func:`icp_multiscale` with yaw seeds (0, +-7.5 deg) and a 22.5 deg / 1.5 m deviation bound
    recovers the transform in every one of 50 random draws, noise-free within 0.012 deg /
    0.12 cm (max; median 0.004 deg / 0.04 cm) and with 2 cm range noise within
    0.31 deg / 2.9 cm (median 0.037 deg / 0.46 cm); a single start fails once, with noise.

    Returns:
        :class:`IcpResult` ``(target_T_source (4, 4) float64, fitness, inlier_rmse, iterations)``,
        fitness and RMSE evaluated at the returned transform. Not differentiable; results do
        not depend on the thread count (fixed-order block sums). Threads: ``torch.set_num_threads``.
    """
    if init_target_T_source is None:
        init_target_T_source = torch.eye(4, dtype=torch.float64)
    source, target, target_normals = _drop_nonfinite_points("icp_point_to_plane", source, target, target_normals)
    for name, t in (("source", source), ("target", target), ("init_target_T_source", init_target_T_source),
                    ("target_normals", target_normals)):
        if t is not None and t.device.type != "cpu":
            raise ValueError(f"icp_point_to_plane runs on the CPU only: argument '{name}' is on {t.device}; pass {name}.cpu()")
    T, fitness, rmse, iterations = torch.ops.articu.icp_point_to_plane(
        source, target, init_target_T_source, max_correspondence_distance, max_iterations, relative_fitness,
        relative_rmse, robust_kernel, kernel_scale, trim_fraction, normal_knn, target_normals, max_plane_rms,
        plane_rms_factor)
    return IcpResult(T, fitness, rmse, iterations)


def icp_multiscale(
    source: Tensor,
    target: Tensor,
    init_target_T_source: Optional[Tensor] = None,
    distances: Sequence[float] = (2.0, 1.0, 0.5, 0.2, 0.1),
    max_iterations: int = 30,
    normal_knn: int = 30,
    target_normals: Optional[Tensor] = None,
    yaw_seeds_deg: Sequence[float] = (0.0,),
    max_deviation: Optional[Tuple[float, float]] = None,
    max_plane_rms: float = 0.002,
    plane_rms_factor: float = 2.0,
    **kwargs,
) -> IcpResult:
    """:func:`icp_point_to_plane` coarse to fine: one run per gate distance, each starting
    from the previous result; the target normals are estimated once (when not given), with
    the plane test ``max_plane_rms`` / ``plane_rms_factor`` of :func:`icp_point_to_plane`
    (default on; it drops edge and corner normals that bias the answer). Returns the last run's
    result with ``iterations`` summed over the runs. Extra keyword arguments go to every run
    (the robust-kernel scale defaults to each run's gate distance). NaN / inf points are dropped
    once, before the normals are estimated, with a warning (as in :func:`icp_point_to_plane`).

    Multi-hypothesis start, for initial errors near the edge of ICP's basin: the schedule runs
    once from each seed ``Rz(yaw) @ init`` (``yaw_seeds_deg``, about the target frame's z axis,
    the vehicle's up axis; the joint yaw is what a wrong articulation angle gets wrong) and the
    hypothesis with the highest fitness at the last gate wins (the same gate for all, so their
    fitness is comparable; ties: lower inlier RMSE). ``max_deviation = (degrees, metres)``, the
    most the answer may differ from ``init_target_T_source`` (the init's uncertainty, with a
    margin), discards hypotheses beyond it first: on a street of evenly spaced poles, a start
    past the basin can slide a whole spacing along the street and still overlap *more* (higher
    fitness) than the right answer. If every hypothesis is discarded, the best of all is returned.
    ``iterations`` then sums over every hypothesis.
    """
    if not distances:
        raise ValueError("icp_multiscale: 'distances' must list at least one gate distance")
    if not yaw_seeds_deg:
        raise ValueError("icp_multiscale: 'yaw_seeds_deg' must list at least one yaw (0.0: the initial guess itself)")
    if max_deviation is not None and (len(max_deviation) != 2 or min(max_deviation) <= 0):
        raise ValueError(f"icp_multiscale: 'max_deviation' must be (degrees, metres), both positive, got {max_deviation}")
    source, target, target_normals = _drop_nonfinite_points("icp_multiscale", source, target, target_normals)
    if target_normals is None:
        target_normals = estimate_normals(target, normal_knn, max_plane_rms=max_plane_rms,
                                          plane_rms_factor=plane_rms_factor)
    init = torch.eye(4, dtype=torch.float64) if init_target_T_source is None else init_target_T_source.double()
    results, total = [], 0
    for yaw in yaw_seeds_deg:
        T = _yaw_matrix(yaw) @ init
        for d in distances:
            res = icp_point_to_plane(source, target, T, d, max_iterations, target_normals=target_normals, **kwargs)
            T, total = res.target_T_source, total + res.iterations
        results.append(res)
    if len(results) == 1:
        return IcpResult(res.target_T_source, res.fitness, res.inlier_rmse, total)
    keep = results
    if max_deviation is not None:
        keep = [r for r in results if _within(init, r.target_T_source, *max_deviation)] or results
    best = max(keep, key=lambda r: (r.fitness, -r.inlier_rmse))
    return IcpResult(best.target_T_source, best.fitness, best.inlier_rmse, total)


def _drop_nonfinite_points(fn: str, source: Tensor, target: Tensor, target_normals: Optional[Tensor]):
    """``source``, ``target`` (and the matching ``target_normals`` rows) without the points that
    hold a NaN / inf coordinate (LiDAR exports mark "no return" so; one such point corrupts the
    KD-tree and its neighbours' normals); a warning gives the counts. Inputs of the wrong kind
    pass through to the op's own argument checks."""
    def rows_ok(x):
        if not (torch.is_tensor(x) and x.dim() == 2 and x.shape[-1] == 3 and x.is_floating_point()):
            return None
        ok = torch.isfinite(x).all(dim=1)
        return None if bool(ok.all()) else ok

    ok_s = rows_ok(source)
    ok_t = rows_ok(target)
    if target_normals is not None and torch.is_tensor(target) and torch.is_tensor(target_normals) \
            and target_normals.shape == target.shape and target.dim() == 2:
        ok_n = rows_ok(target_normals)
        if ok_n is not None:
            ok_t = ok_n if ok_t is None else ok_t & ok_n
    if ok_s is None and ok_t is None:
        return source, target, target_normals
    n_s = 0 if ok_s is None else int((~ok_s).sum())
    n_t = 0 if ok_t is None else int((~ok_t).sum())
    warnings.warn(f"{fn}: dropped {n_s} of {source.shape[0]} source and {n_t} of {target.shape[0]} target points "
                  f"with NaN/inf coordinates{' or normals' if target_normals is not None else ''}",
                  RuntimeWarning, stacklevel=3)
    if ok_s is not None:
        source = source[ok_s]
    if ok_t is not None:
        target = target[ok_t]
        if target_normals is not None:
            target_normals = target_normals[ok_t]
    return source, target, target_normals


def _yaw_matrix(deg: float) -> Tensor:
    a = torch.tensor(math.radians(deg), dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = a.cos(), -a.sin(), a.sin(), a.cos()
    return T


def _within(A: Tensor, B: Tensor, max_deg: float, max_m: float) -> bool:
    """Whether B differs from A by at most max_deg (rotation angle) and max_m (translation)."""
    E = torch.linalg.solve(A, B)
    c = float(((torch.trace(E[:3, :3]) - 1) / 2).clamp(-1, 1))
    return math.degrees(math.acos(c)) <= max_deg and float(E[:3, 3].norm()) <= max_m


def estimate_normals(points: Tensor, knn: int = 30, min_eigen_ratio: float = 0.0, max_plane_rms: float = 0.0,
                     plane_rms_factor: float = 0.0) -> Tensor:
    """Unit normals ``(N, 3)`` float64 of a CPU point cloud ``(N, 3)``: the smallest-eigenvalue
    eigenvector of each point's ``knn`` nearest neighbours' covariance (the point included).
    The sign is arbitrary; zero where the neighbourhood is degenerate: rank < 2, or a line
    by ``min_eigen_ratio`` (middle over largest covariance eigenvalue at most that).

    Plane test, off by default (then the normals equal Open3D's ``estimate_normals``), on
    when ``max_plane_rms`` (metres) or ``plane_rms_factor`` is positive: zero also where the
    neighbourhood's RMS distance from its fitted plane, ``sqrt(lambda_min / knn)``, exceeds
    ``max(max_plane_rms, plane_rms_factor * m)``, ``m`` its median over the points that have a
    normal. Such neighbourhoods straddle an edge or a corner or curve too much for one plane.
    The median follows the sensor's noise (most points of a street lie on planes), so
    ``plane_rms_factor`` keeps noisy flat faces; ``max_plane_rms`` is the floor that applies
    when the data are (nearly) noise-free and the median is ~0. :func:`icp_point_to_plane`
    uses ``(0.002, 2.0)`` by default."""
    if points.device.type != "cpu":
        raise ValueError(f"estimate_normals runs on the CPU only: argument 'points' is on {points.device}")
    return torch.ops.articu.estimate_normals(points, knn, min_eigen_ratio, max_plane_rms, plane_rms_factor)


def smoothness(disp: Tensor, image: Optional[Tensor] = None, prior_disp: Optional[Tensor] = None,
               edge_scale: float = 1.0) -> Tuple[Tensor, Tensor]:
    """Edge-aware smoothness and disparity smoothness consistency (DSC) per image, fused.

    On the mean-normalised disparity ``d = disp / (mean(disp) + 1e-7)`` (mean over the
    finite pixels, non-finite ones count as 0 and are left out of every pair)::

        smoothness = mean |d_x| exp(-mean_c |I_x|)        + mean |d_y| exp(-mean_c |I_y|)
        dsc        = mean |d_x| exp(-edge_scale |p_x|)    + mean |d_y| exp(-edge_scale |p_y|)

    with forward differences to the right / lower neighbour, means over the pairs whose
    pixels are valid (finite disparity, and for DSC finite prior), a non-finite weight
    counted as an edge (0), and ``p`` the prior standardised by its mean and mean absolute
    deviation (0 where not finite). These are exactly
    :func:`articu_ops.pointwise.edge_aware_smoothness` (monodepth2) and
    :func:`articu_ops.pointwise.disparity_smoothness_consistency`, whose docstrings give the
    reasons; one call computes both for the same disparity (one read of it).

    Args:
        disp: ``(N, 1, H, W)`` disparity, float32 or float64 (float16 / bfloat16 run in
            float32 and are cast back); the only input that receives a gradient.
        image: ``(N, C, H, W)`` image of the smoothness term, or None to skip it.
        prior_disp: ``(N, 1, H, W)`` prior disparity of DSC, or None to skip it.
        edge_scale: sharpness of the prior-edge gate, ``>= 0``.

    Returns:
        ``(smoothness, dsc)``, each ``(N,)``, or ``(0,)`` for a skipped term. Deterministic
        (fixed-order reductions on both backends).
    """
    if isinstance(disp, Tensor) and disp.dtype in (torch.float16, torch.bfloat16):
        up = lambda t: None if t is None else t.float()  # noqa: E731
        s, d = smoothness(disp.float(), up(image), up(prior_disp), edge_scale)
        return s.to(disp.dtype), d.to(disp.dtype)
    image = image.detach() if isinstance(image, Tensor) and image.requires_grad else image
    prior_disp = prior_disp.detach() if isinstance(prior_disp, Tensor) and prior_disp.requires_grad else prior_disp
    s, d, _ = torch.ops.articu.smoothness(disp, image, prior_disp, float(edge_scale))
    return s, d


def normal_terms(normals_est: Tensor, normals_prior: Optional[Tensor] = None, nc_mask: Optional[Tensor] = None,
                 depth: Optional[Tensor] = None, K_inv: Optional[Tensor] = None, ground: Optional[Tensor] = None,
                 h_gt: Optional[Tensor] = None) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Target-view normal consistency and camera height loss per pixel, fused.

    * ``nc = 1 - |a . b|`` with ``a, b`` the unit estimated / prior normals, valid where both
      are finite and non-zero and ``nc_mask`` (optional, nonzero = use) is set: exactly
      :func:`articu_ops.pointwise.target_normal_consistency`; on when ``normals_prior`` is given.
    * ``ch = |h - h_gt|`` with ``h = |D (a . K^-1 p)|``, valid on the ``ground`` pixels with a
      usable depth and a defined normal: exactly :func:`articu_ops.pointwise.camera_height_loss`;
      on when ``depth (N,1,H,W)``, ``K_inv (N,3,3)``, ``ground (N,1,H,W)`` and ``h_gt (N,)`` are given.

    Returns ``(nc, nc_valid, ch, ch_valid)``, each ``(N, 1, H, W)`` (loss 0 where invalid),
    or ``(0,)`` for a term that is off. Gradients reach both normal maps, the depth, ``K_inv``
    and ``h_gt`` (per-image sums in fixed row order: deterministic).
    """
    return torch.ops.articu.normal_terms(normals_est, normals_prior, nc_mask, depth, K_inv, ground, h_gt)
