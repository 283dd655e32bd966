"""Fake (meta) kernels: output shapes and dtypes, so torch.compile can trace the ops."""
import torch


def _check_depth(op: str, depth, reduced_ok: bool):
    torch._check(depth.dim() == 4 and depth.size(1) == 1, lambda: f"{op}: 'depth' must be (B, 1, H, W)")
    allowed = (torch.float32, torch.float64) + ((torch.float16, torch.bfloat16) if reduced_ok else ())
    torch._check(depth.dtype in allowed, lambda: f"{op}: 'depth' has unsupported dtype {depth.dtype}")


def _check_matrix(op: str, name: str, t, depth, rows: int, cols: int):
    torch._check(
        t.dim() == 3 and t.size(0) == depth.size(0) and t.size(1) == rows and t.size(2) == cols,
        lambda: f"{op}: '{name}' must be (B, {rows}, {cols})",
    )
    torch._check(t.dtype == depth.dtype, lambda: f"{op}: '{name}' must have the dtype of 'depth'")


@torch.library.register_fake("articu::depth_to_normals")
def _depth_to_normals_fake(depth, K_inv):
    _check_depth("articu::depth_to_normals", depth, reduced_ok=True)
    _check_matrix("articu::depth_to_normals", "K_inv", K_inv, depth, 3, 3)
    B, _, H, W = depth.shape
    return depth.new_empty((B, 3, H, W))


@torch.library.register_fake("articu::_depth_to_normals_backward")
def _depth_to_normals_backward_fake(grad_normals, depth, K_inv, need_K_inv_grad):
    return torch.empty_like(depth, memory_format=torch.contiguous_format), K_inv.new_empty(K_inv.shape)


@torch.library.register_fake("articu::reproject")
def _reproject_fake(depth, K_tgt_inv, src_T_tgt, K_src, eps=1e-3):
    op = "articu::reproject"
    _check_depth(op, depth, reduced_ok=False)
    _check_matrix(op, "K_tgt_inv", K_tgt_inv, depth, 3, 3)
    _check_matrix(op, "src_T_tgt", src_T_tgt, depth, 4, 4)
    _check_matrix(op, "K_src", K_src, depth, 3, 3)
    B, _, H, W = depth.shape
    return (
        depth.new_empty((B, H, W, 2)),
        depth.new_empty((B, 1, H, W)),
        depth.new_empty((B, 1, H, W), dtype=torch.bool),
    )


@torch.library.register_fake("articu::_reproject_backward")
def _reproject_backward_fake(grad_coords, grad_z_src, depth, K_tgt_inv, src_T_tgt, K_src, eps, need_param_grads):
    return (
        torch.empty_like(depth, memory_format=torch.contiguous_format),
        K_tgt_inv.new_empty(K_tgt_inv.shape),
        src_T_tgt.new_empty(src_T_tgt.shape),
        K_src.new_empty(K_src.shape),
    )


def _group_maps(op, like, groups):
    """(loss, valid, selection) of a context op: (G, 1, H, W) float / bool / int32."""
    torch._check(groups.dim() == 2 and groups.size(1) == 3, lambda: f"{op}: 'groups' must be (G, 3)")
    H, W = like.shape[-2:]
    G = groups.size(0)
    return (like.new_empty((G, 1, H, W)), like.new_empty((G, 1, H, W), dtype=torch.bool),
            like.new_empty((G, 1, H, W), dtype=torch.int32))


# The plan's length follows from the row counts (see csrc/include/articu/context_plan.h).
_PLAN_HEADER = 8


@torch.library.register_fake("articu::context_plan")
def _context_plan_fake(contexts, mvrc, groups, n_targets, n_sources, allow_automask=True):
    op = "articu::context_plan"
    for name, t in (("contexts", contexts), ("mvrc", mvrc), ("groups", groups)):
        torch._check(t.dim() == 2 and t.size(1) == 3, lambda: f"{op}: '{name}' must be (rows, 3)")
    C, R, G = contexts.size(0), mvrc.size(0), groups.size(0)
    return contexts.new_empty((_PLAN_HEADER + 6 * G + 3 * C + 3 * R + n_targets + 2,), dtype=torch.int32)


@torch.library.register_fake("articu::photometric_loss")
def _photometric_loss_fake(target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc,
                           groups, target_mask=None, source_mask=None, eps=1e-3, plan=None):
    op = "articu::photometric_loss"
    torch._check(target_images.dim() == 4 and target_images.size(1) == 3, lambda: f"{op}: 'target_images' must be (N, 3, H, W)")
    return _group_maps(op, target_images, groups)


@torch.library.register_fake("articu::_photometric_loss_backward")
def _photometric_loss_backward_fake(grad_loss, selection, target_images, target_depth, source_images, contexts,
                                    src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask=None, source_mask=None,
                                    eps=1e-3, plan=None):
    return (
        torch.empty_like(target_depth, memory_format=torch.contiguous_format),
        torch.empty_like(src_T_tgt, memory_format=torch.contiguous_format),
    )


@torch.library.register_fake("articu::depth_consistency")
def _depth_consistency_fake(target_depth, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                            target_mask=None, source_mask=None, eps=1e-3, deterministic=False, plan=None,
                            taps_mask=None, occluded_rel=None, seen_through_rel=None):
    op = "articu::depth_consistency"
    torch._check(target_depth.dim() == 4 and target_depth.size(1) == 1, lambda: f"{op}: 'target_depth' must be (N, 1, H, W)")
    return _group_maps(op, target_depth, groups)


@torch.library.register_fake("articu::_depth_consistency_backward")
def _depth_consistency_backward_fake(grad_loss, selection, target_depth, source_depth, contexts, src_T_tgt, K_src,
                                     K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic,
                                     source_grad, plan=None, taps_mask=None, occluded_rel=None, seen_through_rel=None):
    return (
        torch.empty_like(target_depth, memory_format=torch.contiguous_format),
        (torch.empty_like(source_depth, memory_format=torch.contiguous_format) if source_grad
         else target_depth.new_empty((0,))),
        torch.empty_like(src_T_tgt, memory_format=torch.contiguous_format),
    )


@torch.library.register_fake("articu::normal_consistency")
def _normal_consistency_fake(target_normals, target_depth, source_normals, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc,
                             groups, target_mask=None, source_mask=None, eps=1e-3, deterministic=False, plan=None):
    op = "articu::normal_consistency"
    torch._check(target_depth.dim() == 4 and target_depth.size(1) == 1, lambda: f"{op}: 'target_depth' must be (N, 1, H, W)")
    return _group_maps(op, target_depth, groups)


@torch.library.register_fake("articu::_normal_consistency_backward")
def _normal_consistency_backward_fake(grad_loss, selection, target_normals, target_depth, source_normals, contexts,
                                      src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps,
                                      deterministic, normals_grad, source_grad, plan=None):
    empty = target_depth.new_empty((0,))
    return (
        torch.empty_like(target_normals, memory_format=torch.contiguous_format) if normals_grad else empty,
        torch.empty_like(target_depth, memory_format=torch.contiguous_format),
        torch.empty_like(source_normals, memory_format=torch.contiguous_format) if source_grad else empty,
        torch.empty_like(src_T_tgt, memory_format=torch.contiguous_format),
    )


@torch.library.register_fake("articu::spatial_consistency")
def _spatial_consistency_fake(target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                              K_tgt_inv, mvrc, groups, target_mask=None, source_mask=None, eps=1e-3,
                              deterministic=False, plan=None, taps_mask=None, occluded_rel=None,
                              seen_through_rel=None):
    op = "articu::spatial_consistency"
    torch._check(target_depth.dim() == 4 and target_depth.size(1) == 1, lambda: f"{op}: 'target_depth' must be (N, 1, H, W)")
    return _group_maps(op, target_depth, groups) + _group_maps(op, target_depth, groups)


@torch.library.register_fake("articu::_spatial_consistency_backward")
def _spatial_consistency_backward_fake(grad_depth_loss, depth_selection, grad_normal_loss, normal_selection,
                                       target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt,
                                       K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic,
                                       normals_grad, source_depth_grad, source_normals_grad, plan=None, taps_mask=None,
                                       occluded_rel=None, seen_through_rel=None):
    def like(t, wanted):
        return torch.empty_like(t, memory_format=torch.contiguous_format) if wanted else target_depth.new_empty((0,))
    return (like(target_depth, True), like(source_depth, source_depth_grad), like(target_normals, normals_grad),
            like(source_normals, source_normals_grad), like(src_T_tgt, True))


@torch.library.register_fake("articu::smoothness")
def _smoothness_fake(disp, image, prior_disp=None, edge_scale=1.0):
    op = "articu::smoothness"
    torch._check(disp.dim() == 4 and disp.size(1) == 1, lambda: f"{op}: 'disp' must be (N, 1, H, W)")
    torch._check(disp.dtype in (torch.float32, torch.float64), lambda: f"{op}: 'disp' must be float32 or float64")
    torch._check(image is not None or prior_disp is not None, lambda: f"{op}: give 'image', 'prior_disp' or both")
    for name, t in (("image", image), ("prior_disp", prior_disp)):
        if t is not None:
            torch._check(t.dim() == 4 and t.size(0) == disp.size(0) and t.shape[2:] == disp.shape[2:],
                         lambda: f"{op}: '{name}' must be (N, C, H, W) like 'disp'")
            torch._check(t.dtype == disp.dtype, lambda: f"{op}: '{name}' must have the dtype of 'disp'")
    N = disp.size(0)
    return (disp.new_empty((N if image is not None else 0,)), disp.new_empty((N if prior_disp is not None else 0,)),
            disp.new_empty((N, 10)))


@torch.library.register_fake("articu::_smoothness_backward")
def _smoothness_backward_fake(grad_smoothness, grad_dsc, disp, image, prior_disp, stats, edge_scale):
    return torch.empty_like(disp, memory_format=torch.contiguous_format)


@torch.library.register_fake("articu::normal_terms")
def _normal_terms_fake(normals_est, normals_prior=None, nc_mask=None, depth=None, K_inv=None, ground=None, h_gt=None):
    op = "articu::normal_terms"
    torch._check(normals_est.dim() == 4 and normals_est.size(1) == 3, lambda: f"{op}: 'normals_est' must be (N, 3, H, W)")
    ch = depth is not None and K_inv is not None and ground is not None and h_gt is not None
    torch._check(normals_prior is not None or ch, lambda: f"{op}: give 'normals_prior', the camera height inputs or both")
    N, _, H, W = normals_est.shape

    def maps(on):
        if not on:
            return normals_est.new_empty((0,)), normals_est.new_empty((0,), dtype=torch.bool)
        return normals_est.new_empty((N, 1, H, W)), normals_est.new_empty((N, 1, H, W), dtype=torch.bool)

    return (*maps(normals_prior is not None), *maps(ch))


@torch.library.register_fake("articu::_normal_terms_backward")
def _normal_terms_backward_fake(grad_nc, grad_ch, normals_est, normals_prior, nc_mask, depth, K_inv, ground, h_gt,
                                need_prior_grad, need_param_grads):
    ch = depth is not None
    empty = normals_est.new_empty((0,))
    return (
        torch.empty_like(normals_est, memory_format=torch.contiguous_format),
        (torch.empty_like(normals_est, memory_format=torch.contiguous_format)
         if normals_prior is not None and need_prior_grad else empty),
        torch.empty_like(depth, memory_format=torch.contiguous_format) if ch else empty,
        K_inv.new_empty((normals_est.size(0), 3, 3)) if ch else normals_est.new_empty((0,)),
        h_gt.new_empty((normals_est.size(0),)) if ch else normals_est.new_empty((0,)),
    )
