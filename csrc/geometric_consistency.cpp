// articu::depth_consistency, articu::normal_consistency and their one-pass pair
// articu::spatial_consistency: schemas, argument checks, C++ autograd and C++ API of the
// fused depth (SDC) and normal (SNC / PNC) consistency of context rows, one
// implementation for both.
#include "articu/checks.h"
#include "articu/geometric_consistency_host.h"
#include "articu/ops.h"

#include <ATen/Context.h>
#include <ATen/TensorOperators.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/arange.h>
#include <ATen/ops/linalg_inv_ex.h>
#include <ATen/ops/linalg_vector_norm.h>
#include <ATen/ops/ones.h>
#include <ATen/ops/stack.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <cmath>

namespace articu {
namespace {

using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor>;
using Grads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;
using OptTensor = std::optional<at::Tensor>;

Outputs call_forward(int64_t kind, const at::Tensor& target_depth, const OptTensor& target_normals,
                     const at::Tensor& source_field, const at::Tensor& contexts, const at::Tensor& src_T_tgt,
                     const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                     const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask, double eps,
                     bool deterministic, const OptTensor& plan, const detail::DepthOcclusion& occlusion) {
  if (kind == consistency::kDepth) {
    static auto op = c10::Dispatcher::singleton()
                         .findSchemaOrThrow("articu::depth_consistency", "")
                         .typed<Outputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                        const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                        const OptTensor&, const OptTensor&, double, bool, const OptTensor&,
                                        const OptTensor&, std::optional<double>, std::optional<double>)>();
    return op.call(target_depth, source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask,
                   source_mask, eps, deterministic, plan, occlusion.taps_mask, occlusion.occluded_rel,
                   occlusion.seen_through_rel);
  }
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::normal_consistency", "")
          .typed<Outputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                         const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const OptTensor&,
                         const OptTensor&, double, bool, const OptTensor&)>();
  return op.call(*target_normals, target_depth, source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                 target_mask, source_mask, eps, deterministic, plan);
}

// (grad_target_depth, grad_target_normals, grad_source_field, grad_src_T_tgt) of either kind.
Grads call_backward(int64_t kind, const at::Tensor& grad_loss, const at::Tensor& selection,
                    const at::Tensor& target_depth, const OptTensor& target_normals, const at::Tensor& source_field,
                    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                    const OptTensor& target_mask, const OptTensor& source_mask, double eps, bool deterministic,
                    bool normals_grad, bool source_grad, const OptTensor& plan,
                    const detail::DepthOcclusion& occlusion) {
  if (kind == consistency::kDepth) {
    static auto op = c10::Dispatcher::singleton()
                         .findSchemaOrThrow("articu::_depth_consistency_backward", "")
                         .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor>(
                             const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                             const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                             const at::Tensor&, const at::Tensor&, const OptTensor&, const OptTensor&, double, bool,
                             bool, const OptTensor&, const OptTensor&, std::optional<double>, std::optional<double>)>();
    auto [grad_depth, grad_source, grad_pose] =
        op.call(grad_loss, selection, target_depth, source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                target_mask, source_mask, eps, deterministic, source_grad, plan, occlusion.taps_mask,
                occlusion.occluded_rel, occlusion.seen_through_rel);
    return {grad_depth, at::Tensor(), grad_source, grad_pose};
  }
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::_normal_consistency_backward", "")
                       .typed<Grads(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                    const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                    const at::Tensor&, const at::Tensor&, const at::Tensor&, const OptTensor&,
                                    const OptTensor&, double, bool, bool, bool, const OptTensor&)>();
  auto [grad_normals, grad_depth, grad_source, grad_pose] =
      op.call(grad_loss, selection, *target_normals, target_depth, source_field, contexts, src_T_tgt, K_src, K_tgt_inv,
              mvrc, groups, target_mask, source_mask, eps, deterministic, normals_grad, source_grad, plan);
  return {grad_depth, grad_normals, grad_source, grad_pose};
}

// Intrinsics are data: a K that requires grad is refused rather than silently given none.
void check_intrinsics_are_data(const char* op, const at::Tensor& K_src, const at::Tensor& K_tgt_inv) {
  for (const auto& [name, t] : {std::pair<const char*, const at::Tensor*>{"K_src", &K_src}, {"K_tgt_inv", &K_tgt_inv}})
    TORCH_CHECK(!t->requires_grad(), op, ": argument '", name,
                "' requires grad, but intrinsics are data here; pass it detached");
}

// The non-tensor arguments both autograd functions keep for their backward (the backward
// takes the same plan: it never reads the rows either).
void save_options(torch::autograd::AutogradContext* ctx, const OptTensor& target_mask, const OptTensor& source_mask,
                  double eps, bool deterministic, const OptTensor& plan, const OptTensor& taps_mask,
                  std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
  ctx->saved_data["target_mask"] = target_mask;
  ctx->saved_data["source_mask"] = source_mask;
  ctx->saved_data["eps"] = eps;
  ctx->saved_data["deterministic"] = deterministic;
  ctx->saved_data["plan"] = plan;
  ctx->saved_data["taps_mask"] = taps_mask;
  ctx->saved_data["occluded_rel"] = occluded_rel;
  ctx->saved_data["seen_through_rel"] = seen_through_rel;
}

OptTensor saved_tensor(torch::autograd::AutogradContext* ctx, const char* key) {
  return ctx->saved_data[key].toOptional<at::Tensor>();
}

detail::DepthOcclusion saved_occlusion(torch::autograd::AutogradContext* ctx) {
  return {saved_tensor(ctx, "taps_mask"), ctx->saved_data["occluded_rel"].toOptional<double>(),
          ctx->saved_data["seen_through_rel"].toOptional<double>()};
}

// One autograd function for both kinds; `kind` is not an op argument but picks the schema.
class ConsistencyFunction : public torch::autograd::Function<ConsistencyFunction> {
 public:
  static torch::autograd::variable_list forward(
      torch::autograd::AutogradContext* ctx, int64_t kind, const at::Tensor& target_depth,
      const OptTensor& target_normals, const at::Tensor& source_field, const at::Tensor& contexts,
      const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
      const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask, double eps,
      bool deterministic, const OptTensor& plan, const OptTensor& taps_mask, std::optional<double> occluded_rel,
      std::optional<double> seen_through_rel) {
    check_intrinsics_are_data(detail::consistency_op_name(kind), K_src, K_tgt_inv);
    at::AutoDispatchBelowADInplaceOrView guard;
    const detail::DepthOcclusion occlusion{taps_mask, occluded_rel, seen_through_rel};
    auto [loss, valid, selection] =
        call_forward(kind, target_depth, target_normals, source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc,
                     groups, target_mask, source_mask, eps, deterministic, plan, occlusion);
    ctx->save_for_backward(
        {target_depth, source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, selection});
    ctx->saved_data["target_normals"] = target_normals;
    ctx->saved_data["kind"] = kind;
    save_options(ctx, target_mask, source_mask, eps, deterministic, plan, taps_mask, occluded_rel, seen_through_rel);
    ctx->mark_non_differentiable({valid, selection});
    return {loss, valid, selection};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    torch::autograd::variable_list out(18);  // one per argument of forward
    if (!grads[0].defined()) return out;
    const auto s = ctx->get_saved_variables();
    const auto normals = ctx->saved_data["target_normals"].toOptional<at::Tensor>();
    // needs_input_grad counts tensor inputs only (a None optional is none): the edges
    // are target_depth, [target_normals], source_field, contexts, src_T_tgt.
    const int shift = normals.has_value() && normals->defined() ? 1 : 0;
    const bool need_normals = shift && ctx->needs_input_grad(1), need_source = ctx->needs_input_grad(1 + shift);
    auto [grad_depth, grad_normals, grad_source, grad_pose] =
        call_backward(ctx->saved_data["kind"].toInt(), grads[0], s[8], s[0], normals, s[1], s[2], s[3], s[4], s[5],
                      s[6], s[7], saved_tensor(ctx, "target_mask"), saved_tensor(ctx, "source_mask"),
                      ctx->saved_data["eps"].toDouble(), ctx->saved_data["deterministic"].toBool(), need_normals,
                      need_source, saved_tensor(ctx, "plan"), saved_occlusion(ctx));
    if (ctx->needs_input_grad(0)) out[1] = grad_depth;
    if (need_normals) out[2] = grad_normals;
    if (need_source) out[3] = grad_source;
    if (ctx->needs_input_grad(3 + shift)) out[5] = grad_pose;
    return out;
  }
};

Outputs depth_consistency_autograd(const at::Tensor& target_depth, const at::Tensor& source_depth,
                                   const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                   const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                                   const OptTensor& target_mask, const OptTensor& source_mask, double eps,
                                   bool deterministic, const OptTensor& plan, const OptTensor& taps_mask,
                                   std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
  auto out = ConsistencyFunction::apply(int64_t(consistency::kDepth), target_depth, OptTensor(), source_depth, contexts,
                                        src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps,
                                        deterministic, plan, taps_mask, occluded_rel, seen_through_rel);
  return {out[0], out[1], out[2]};
}

Outputs normal_consistency_autograd(const at::Tensor& target_normals, const at::Tensor& target_depth,
                                    const at::Tensor& source_normals, const at::Tensor& contexts,
                                    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                    const at::Tensor& mvrc, const at::Tensor& groups, const OptTensor& target_mask,
                                    const OptTensor& source_mask, double eps, bool deterministic,
                                    const OptTensor& plan) {
  auto out =
      ConsistencyFunction::apply(int64_t(consistency::kNormal), target_depth, OptTensor(target_normals), source_normals,
                                 contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps,
                                 deterministic, plan, OptTensor(), std::optional<double>(), std::optional<double>());
  return {out[0], out[1], out[2]};
}

using SpatialOutputs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

SpatialOutputs call_spatial_forward(const at::Tensor& target_depth, const at::Tensor& source_depth,
                                    const at::Tensor& target_normals, const at::Tensor& source_normals,
                                    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                                    const OptTensor& target_mask, const OptTensor& source_mask, double eps,
                                    bool deterministic, const OptTensor& plan, const OptTensor& taps_mask,
                                    std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::spatial_consistency", "")
          .typed<SpatialOutputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                const at::Tensor&, const at::Tensor&, const OptTensor&, const OptTensor&, double, bool,
                                const OptTensor&, const OptTensor&, std::optional<double>, std::optional<double>)>();
  return op.call(target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src, K_tgt_inv,
                 mvrc, groups, target_mask, source_mask, eps, deterministic, plan, taps_mask, occluded_rel,
                 seen_through_rel);
}

// Autograd of articu::spatial_consistency: its forward's arguments in order, so that
// input i's gradient is out[i].
class SpatialConsistencyFunction : public torch::autograd::Function<SpatialConsistencyFunction> {
 public:
  static torch::autograd::variable_list forward(
      torch::autograd::AutogradContext* ctx, const at::Tensor& target_depth, const at::Tensor& source_depth,
      const at::Tensor& target_normals, const at::Tensor& source_normals, const at::Tensor& contexts,
      const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
      const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask, double eps,
      bool deterministic, const OptTensor& plan, const OptTensor& taps_mask, std::optional<double> occluded_rel,
      std::optional<double> seen_through_rel) {
    check_intrinsics_are_data(detail::kSpatialOp, K_src, K_tgt_inv);
    at::AutoDispatchBelowADInplaceOrView guard;
    auto [loss_d, valid_d, sel_d, loss_n, valid_n, sel_n] = call_spatial_forward(
        target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
        target_mask, source_mask, eps, deterministic, plan, taps_mask, occluded_rel, seen_through_rel);
    ctx->save_for_backward({target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                            K_tgt_inv, mvrc, groups, sel_d, sel_n});
    save_options(ctx, target_mask, source_mask, eps, deterministic, plan, taps_mask, occluded_rel, seen_through_rel);
    ctx->mark_non_differentiable({valid_d, sel_d, valid_n, sel_n});
    return {loss_d, valid_d, sel_d, loss_n, valid_n, sel_n};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    torch::autograd::variable_list out(18);
    if (!grads[0].defined() && !grads[3].defined()) return out;
    const auto s = ctx->get_saved_variables();
    // A loss nobody used has no gradient: zeros, which the kernels skip pixel by pixel.
    auto upstream = [&](const at::Tensor& g, const at::Tensor& sel) {
      return g.defined() ? g : at::zeros(sel.sizes(), s[0].options());
    };
    static auto op =
        c10::Dispatcher::singleton()
            .findSchemaOrThrow("articu::_spatial_consistency_backward", "")
            .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
                const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const OptTensor&,
                const OptTensor&, double, bool, bool, bool, bool, const OptTensor&, const OptTensor&,
                std::optional<double>, std::optional<double>)>();
    const auto occlusion = saved_occlusion(ctx);
    auto [grad_target_depth, grad_source_depth, grad_target_normals, grad_source_normals, grad_pose] =
        op.call(upstream(grads[0], s[10]), s[10], upstream(grads[3], s[11]), s[11], s[0], s[1], s[2], s[3], s[4], s[5],
                s[6], s[7], s[8], s[9], saved_tensor(ctx, "target_mask"), saved_tensor(ctx, "source_mask"),
                ctx->saved_data["eps"].toDouble(), ctx->saved_data["deterministic"].toBool(), ctx->needs_input_grad(2),
                ctx->needs_input_grad(1), ctx->needs_input_grad(3), saved_tensor(ctx, "plan"), occlusion.taps_mask,
                occlusion.occluded_rel, occlusion.seen_through_rel);
    if (ctx->needs_input_grad(0)) out[0] = grad_target_depth;
    if (ctx->needs_input_grad(1)) out[1] = grad_source_depth;
    if (ctx->needs_input_grad(2)) out[2] = grad_target_normals;
    if (ctx->needs_input_grad(3)) out[3] = grad_source_normals;
    if (ctx->needs_input_grad(5)) out[5] = grad_pose;
    return out;
  }
};

SpatialOutputs spatial_consistency_autograd(
    const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& target_normals,
    const at::Tensor& source_normals, const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups, const OptTensor& target_mask,
    const OptTensor& source_mask, double eps, bool deterministic, const OptTensor& plan, const OptTensor& taps_mask,
    std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
  auto out = SpatialConsistencyFunction::apply(target_depth, source_depth, target_normals, source_normals, contexts,
                                               src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps,
                                               deterministic, plan, taps_mask, occluded_rel, seen_through_rel);
  return {out[0], out[1], out[2], out[3], out[4], out[5]};
}

}  // namespace

namespace detail {

namespace {

// Checks the sampled field of one kind (source_field; the target normals too for the
// normal kind) against target_depth and stores it in `in`; M < 0 takes M from the field.
int64_t set_field(ConsistencyInputs& in, int64_t kind, const at::Tensor& target_depth, const OptTensor& target_normals,
                  const at::Tensor& source_field, int64_t M, const char* kOp) {
  const bool normal = kind == consistency::kNormal;
  const int64_t N = target_depth.size(0), H = target_depth.size(2), W = target_depth.size(3), ch = normal ? 3 : 1;
  TORCH_CHECK(source_field.defined() && source_field.dim() == 4, kOp, ": argument '",
              normal ? "source_normals" : "source_depth", "' must have shape (M, ", ch, ", H, W)");
  if (M < 0) M = source_field.size(0);
  check_arg(kOp, normal ? "source_normals" : "source_depth", source_field, {M, ch, H, W},
            normal ? "(M, 3, H, W) with H, W of 'target_depth'" : "(M, 1, H, W) with H, W of 'target_depth'",
            target_depth, "target_depth");
  in.target_normals = at::Tensor();
  if (normal) {
    TORCH_CHECK(target_normals.has_value() && target_normals->defined(), kOp,
                ": the normal kind needs 'target_normals' (N, 3, H, W)");
    check_arg(kOp, "target_normals", *target_normals, {N, 3, H, W}, "(N, 3, H, W) like 'target_depth'", target_depth,
              "target_depth");
    in.target_normals = target_normals->contiguous();
  }
  check_index_range(kOp, source_field);
  in.kind = static_cast<int>(kind);
  in.source_field = source_field.contiguous();
  return M;
}

}  // namespace

ConsistencyInputs consistency_inputs(int64_t kind, const at::Tensor& target_depth, const OptTensor& target_normals,
                                     const at::Tensor& source_field, const at::Tensor& contexts,
                                     const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                     const at::Tensor& mvrc, const at::Tensor& groups, const OptTensor& target_mask,
                                     const OptTensor& source_mask, double eps, const OptTensor& plan,
                                     const DepthOcclusion& occlusion, const char* op) {
  TORCH_CHECK(kind == consistency::kDepth || kind == consistency::kNormal,
              "articu consistency ops: argument 'kind' must be 0 (depth) or 1 (normal), got ", kind);
  const char* const kOp = op ? op : consistency_op_name(kind);
  const bool normal = kind == consistency::kNormal;
  TORCH_CHECK(target_depth.defined() && target_depth.dim() == 4 && target_depth.size(1) == 1, kOp,
              ": argument 'target_depth' must have shape (N, 1, H, W), got ",
              target_depth.defined() ? c10::str(target_depth.sizes()) : "undefined");
  check_floating(kOp, "target_depth", target_depth, /*allow_reduced_precision=*/false);
  const int64_t N = target_depth.size(0), H = target_depth.size(2), W = target_depth.size(3);
  ConsistencyInputs in;
  const int64_t M = set_field(in, kind, target_depth, target_normals, source_field, -1, kOp);
  in.plan = context_plan_of(kOp, plan, contexts, mvrc, groups, N, M, target_depth.device(), /*allow_automask=*/false);
  const int64_t C = in.plan.C;
  check_arg(kOp, "src_T_tgt", src_T_tgt, {C, 4, 4}, "(C, 4, 4), one per row of 'contexts'", target_depth,
            "target_depth");
  check_arg(kOp, "K_src", K_src, {C, 3, 3}, "(C, 3, 3), one per row of 'contexts'", target_depth, "target_depth");
  check_arg(kOp, "K_tgt_inv", K_tgt_inv, {C, 3, 3}, "(C, 3, 3), one per row of 'contexts'", target_depth,
            "target_depth");
  TORCH_CHECK(eps >= 0, kOp, ": argument 'eps' must be >= 0, got ", eps);
  check_index_range(kOp, target_depth);
  auto to_mask = [&](const OptTensor& m, const char* name, int64_t count, const char* count_name, const char* like) {
    if (!m.has_value() || !m->defined()) return at::Tensor();
    check_context_mask(kOp, name, *m, count, count_name, like, target_depth);
    return m->ne(0).to(at::kByte).contiguous();
  };
  in.target_depth = target_depth.contiguous();
  in.src_T_tgt = src_T_tgt.contiguous();
  in.K_src = K_src.contiguous();
  in.K_tgt_inv = K_tgt_inv.contiguous();
  in.target_mask = to_mask(target_mask, "target_mask", N, "N", "target_depth");
  in.source_mask = to_mask(source_mask, "source_mask", M, "M", normal ? "source_normals" : "source_depth");
  if (!normal) {
    in.taps_mask = to_mask(occlusion.taps_mask, "taps_mask", M, "M", "source_depth");
    for (const auto& [name, bound, field] : {std::tuple<const char*, std::optional<double>, double*>{
                                                 "occluded_rel", occlusion.occluded_rel, &in.occluded_rel},
                                             {"seen_through_rel", occlusion.seen_through_rel, &in.seen_through_rel}}) {
      if (!bound.has_value()) continue;
      TORCH_CHECK(*bound >= 0 && std::isfinite(*bound), kOp, ": argument '", name,
                  "' must be a finite number >= 0 (or None: off), got ", *bound);
      *field = *bound;
    }
  }
  in.N = N;
  in.M = M;
  in.H = H;
  in.W = W;
  in.eps = eps;
  return in;
}

ConsistencyInputs with_normal_field(const ConsistencyInputs& depth, const at::Tensor& target_normals,
                                    const at::Tensor& source_normals, const char* op) {
  ConsistencyInputs in = depth;  // rows, plan and masks are shared (tensor handles, no copy)
  in.taps_mask = at::Tensor();
  in.occluded_rel = in.seen_through_rel = -1;
  set_field(in, consistency::kNormal, depth.target_depth, target_normals, source_normals, depth.M, op);
  return in;
}

ConsistencyInputs consistency_backward_inputs(int64_t kind, const at::Tensor& grad_loss, const at::Tensor& selection,
                                              const at::Tensor& target_depth, const OptTensor& target_normals,
                                              const at::Tensor& source_field, const at::Tensor& contexts,
                                              const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                              const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                                              const at::Tensor& groups, const OptTensor& target_mask,
                                              const OptTensor& source_mask, double eps, const OptTensor& plan,
                                              const DepthOcclusion& occlusion, const char* op) {
  auto in = consistency_inputs(kind, target_depth, target_normals, source_field, contexts, src_T_tgt, K_src, K_tgt_inv,
                               mvrc, groups, target_mask, source_mask, eps, plan, occlusion, op);
  const int64_t G = in.plan.G;
  const char* const kOp = op ? op : consistency_op_name(kind);
  TORCH_CHECK(grad_loss.sizes() == at::IntArrayRef({G, 1, in.H, in.W}), kOp,
              "_backward: 'grad_loss' must have shape (G, 1, H, W), got ", grad_loss.sizes());
  TORCH_CHECK(selection.sizes() == at::IntArrayRef({G, 1, in.H, in.W}) && selection.scalar_type() == at::kInt, kOp,
              "_backward: 'selection' must be int32 of shape (G, 1, H, W) (the forward's third output)");
  in.grad_loss = grad_loss.to(target_depth.scalar_type()).contiguous();
  in.selection = selection.contiguous();
  return in;
}

at::Tensor consistency_scatter_bound(const ConsistencyInputs& in) {
  // Every candidate sends at most |G| * bound to the source field in all (bilinear
  // weights sum to 1), an MVRC row twice: bound = max |K_src^-1 [u v 1]| over the image
  // corners for depth (|dz~/dD_s| <= |r3| |K^-1 q|), 2 max(1, |N_t|) for normals
  // (|dL/dS| <= |N_t| / |S| with |S| > 1/2).
  const auto opts = in.target_depth.options().dtype(at::kDouble);
  at::Tensor bound;
  if (in.kind == consistency::kDepth) {
    const double w = static_cast<double>(in.W - 1), h = static_cast<double>(in.H - 1);
    // Columns (u, v, 1) of the corners {0, w} x {0, h}, made on the device: a host tensor
    // copied there would synchronise.
    const auto index = at::arange(4, opts);
    const auto corners = at::stack({index.remainder(2).mul(w), index.div(2, "floor").mul(h), at::ones({4}, opts)});
    // linalg_inv_ex: no error check, so no host sync (a singular K fails the op's checks elsewhere anyway).
    const auto K_inv = std::get<0>(at::linalg_inv_ex(in.K_src.to(at::kDouble)));
    bound = at::linalg_vector_norm(K_inv.matmul(corners), 2, at::IntArrayRef{1}, false, at::kDouble).max();
  } else {
    // max |N_t| as the root of the largest squared norm: linalg_vector_norm over dim 1
    // costs ~20x more on the CPU (28 ms at 10x3x96x160, a third of the SNC backward).
    bound = 2 * in.target_normals.to(at::kDouble).square().sum(1).amax().sqrt().clamp_min(1.0);
  }
  // The factor 2 covers the MVRC rows (two sampled sides); no copy of grad_loss is made.
  return 2 * bound * at::linalg_vector_norm(in.grad_loss, 1, std::nullopt, false, at::kDouble);
}

}  // namespace detail

Outputs depth_consistency(const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& contexts,
                          const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                          const at::Tensor& mvrc, const at::Tensor& groups, const OptTensor& target_mask,
                          const OptTensor& source_mask, double eps, bool deterministic, const OptTensor& plan,
                          const OptTensor& taps_mask, std::optional<double> occluded_rel,
                          std::optional<double> seen_through_rel) {
  return call_forward(consistency::kDepth, target_depth, std::nullopt, source_depth, contexts, src_T_tgt, K_src,
                      K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, plan,
                      detail::DepthOcclusion{taps_mask, occluded_rel, seen_through_rel});
}

Outputs normal_consistency(const at::Tensor& target_normals, const at::Tensor& target_depth,
                           const at::Tensor& source_normals, const at::Tensor& contexts, const at::Tensor& src_T_tgt,
                           const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                           const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask,
                           double eps, bool deterministic, const OptTensor& plan) {
  return call_forward(consistency::kNormal, target_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                      K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, plan,
                      detail::DepthOcclusion{});
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> spatial_consistency(
    const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& target_normals,
    const at::Tensor& source_normals, const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups, const OptTensor& target_mask,
    const OptTensor& source_mask, double eps, bool deterministic, const OptTensor& plan, const OptTensor& taps_mask,
    std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
  return call_spatial_forward(target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                              K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, plan, taps_mask,
                              occluded_rel, seen_through_rel);
}

}  // namespace articu

// Two schemas over one implementation (the kind picks the compared field), and their
// one-pass pair.
TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "depth_consistency(Tensor target_depth, Tensor source_depth, Tensor contexts, Tensor src_T_tgt, Tensor K_src, "
      "Tensor K_tgt_inv, Tensor mvrc, Tensor groups, Tensor? target_mask=None, Tensor? source_mask=None, "
      "float eps=1e-3, bool deterministic=False, Tensor? plan=None, Tensor? taps_mask=None, float? occluded_rel=None, "
      "float? seen_through_rel=None) -> (Tensor loss, Tensor valid, Tensor selection)");
  m.def(
      "_depth_consistency_backward(Tensor grad_loss, Tensor selection, Tensor target_depth, Tensor source_depth, "
      "Tensor contexts, Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, Tensor groups, "
      "Tensor? target_mask, Tensor? source_mask, float eps, bool deterministic, bool source_grad, Tensor? plan=None, "
      "Tensor? taps_mask=None, float? occluded_rel=None, float? seen_through_rel=None) "
      "-> (Tensor grad_target_depth, Tensor grad_source_depth, Tensor grad_src_T_tgt)");
  m.def(
      "normal_consistency(Tensor target_normals, Tensor target_depth, Tensor source_normals, Tensor contexts, "
      "Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, Tensor groups, Tensor? target_mask=None, "
      "Tensor? source_mask=None, float eps=1e-3, bool deterministic=False, Tensor? plan=None) "
      "-> (Tensor loss, Tensor valid, Tensor selection)");
  m.def(
      "_normal_consistency_backward(Tensor grad_loss, Tensor selection, Tensor target_normals, Tensor target_depth, "
      "Tensor source_normals, Tensor contexts, Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, "
      "Tensor groups, Tensor? target_mask, Tensor? source_mask, float eps, bool deterministic, bool normals_grad, "
      "bool source_grad, Tensor? plan=None) "
      "-> (Tensor grad_target_normals, Tensor grad_target_depth, Tensor grad_source_normals, Tensor grad_src_T_tgt)");
  m.def(
      "spatial_consistency(Tensor target_depth, Tensor source_depth, Tensor target_normals, Tensor source_normals, "
      "Tensor contexts, Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, Tensor groups, "
      "Tensor? target_mask=None, Tensor? source_mask=None, float eps=1e-3, bool deterministic=False, "
      "Tensor? plan=None, Tensor? taps_mask=None, float? occluded_rel=None, float? seen_through_rel=None) "
      "-> (Tensor depth_loss, Tensor depth_valid, Tensor depth_selection, Tensor normal_loss, Tensor normal_valid, "
      "Tensor normal_selection)");
  m.def(
      "_spatial_consistency_backward(Tensor grad_depth_loss, Tensor depth_selection, Tensor grad_normal_loss, "
      "Tensor normal_selection, Tensor target_depth, Tensor source_depth, Tensor target_normals, "
      "Tensor source_normals, Tensor contexts, Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, "
      "Tensor groups, Tensor? target_mask, Tensor? source_mask, float eps, bool deterministic, bool normals_grad, "
      "bool source_depth_grad, bool source_normals_grad, Tensor? plan=None, Tensor? taps_mask=None, "
      "float? occluded_rel=None, float? seen_through_rel=None) "
      "-> (Tensor grad_target_depth, Tensor grad_source_depth, Tensor grad_target_normals, "
      "Tensor grad_source_normals, Tensor grad_src_T_tgt)");
}

TORCH_LIBRARY_IMPL(articu, Autograd, m) {
  m.impl("depth_consistency", &articu::depth_consistency_autograd);
  m.impl("normal_consistency", &articu::normal_consistency_autograd);
  m.impl("spatial_consistency", &articu::spatial_consistency_autograd);
}
