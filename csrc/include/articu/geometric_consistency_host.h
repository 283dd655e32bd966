// Host side of the depth and normal consistency ops and of their one-pass pair
// (articu::spatial_consistency): the checked inputs, their device views and the output /
// gradient buffers, shared by both backends.
#pragma once

#include "articu/context_plan_host.h"
#include "articu/geometric_consistency.h"

#include <ATen/TensorOperators.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/exp2.h>
#include <ATen/ops/ones_like.h>
#include <ATen/ops/where.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>

#include <optional>
#include <tuple>
#include <vector>

namespace articu {
namespace detail {

// The op whose errors name the kind: articu::depth_consistency or articu::normal_consistency.
inline const char* consistency_op_name(int64_t kind) {
  return kind == consistency::kNormal ? "articu::normal_consistency" : "articu::depth_consistency";
}

// The depth kind's source-visibility options (articu_ops.depth_consistency): a taps mask
// over the source pool and the occluded / seen-through bounds (unset: off).
struct DepthOcclusion {
  std::optional<at::Tensor> taps_mask;
  std::optional<double> occluded_rel, seen_through_rel;
};

struct ConsistencyInputs {
  int kind;
  at::Tensor target_depth, target_normals, source_field, src_T_tgt, K_src, K_tgt_inv;
  at::Tensor target_mask, source_mask, taps_mask;   // uint8 (N|M, 1, H, W) or undefined
  double occluded_rel = -1, seen_through_rel = -1;  // depth kind only; < 0: off
  ContextPlan plan;
  at::Tensor grad_loss, selection;  // backward only
  int64_t N, M, H, W;
  double eps;
};
ConsistencyInputs consistency_inputs(int64_t kind, const at::Tensor& target_depth,
                                     const std::optional<at::Tensor>& target_normals, const at::Tensor& source_field,
                                     const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                     const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                                     const std::optional<at::Tensor>& target_mask,
                                     const std::optional<at::Tensor>& source_mask, double eps,
                                     const std::optional<at::Tensor>& plan, const DepthOcclusion& occlusion = {},
                                     const char* op = nullptr);
ConsistencyInputs consistency_backward_inputs(
    int64_t kind, const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_depth,
    const std::optional<at::Tensor>& target_normals, const at::Tensor& source_field, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, const std::optional<at::Tensor>& plan,
    const DepthOcclusion& occlusion = {}, const char* op = nullptr);
// The normal field of articu::spatial_consistency from its checked depth field: the same
// rows, plan and masks, only the normals checked.
ConsistencyInputs with_normal_field(const ConsistencyInputs& depth, const at::Tensor& target_normals,
                                    const at::Tensor& source_normals, const char* op);
// Upper bound of sum |dL/d source_field| over all contributions (0-dim, on the device):
// the scale of the fixed-point accumulation of the deterministic scatter.
at::Tensor consistency_scatter_bound(const ConsistencyInputs& in);

template <typename scalar_t>
consistency::Data<scalar_t> consistency_data(const ConsistencyInputs& in) {
  return {in.target_depth.data_ptr<scalar_t>(),
          in.target_normals.defined() ? in.target_normals.data_ptr<scalar_t>() : nullptr,
          in.source_field.data_ptr<scalar_t>(),
          in.src_T_tgt.data_ptr<scalar_t>(),
          in.K_src.data_ptr<scalar_t>(),
          in.K_tgt_inv.data_ptr<scalar_t>(),
          in.target_mask.defined() ? in.target_mask.data_ptr<unsigned char>() : nullptr,
          in.source_mask.defined() ? in.source_mask.data_ptr<unsigned char>() : nullptr,
          static_cast<int>(in.H),
          static_cast<int>(in.W),
          in.kind,
          static_cast<scalar_t>(in.eps),
          in.taps_mask.defined() ? in.taps_mask.data_ptr<unsigned char>() : nullptr,
          static_cast<scalar_t>(in.occluded_rel),
          static_cast<scalar_t>(in.seen_through_rel)};
}

// The forward's outputs, allocated.
inline std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_consistency_outputs(const ConsistencyInputs& in) {
  const auto opts = in.target_depth.options();
  return {at::empty({in.plan.G, 1, in.H, in.W}, opts), at::empty({in.plan.G, 1, in.H, in.W}, opts.dtype(at::kBool)),
          at::empty({in.plan.G, 1, in.H, in.W}, opts.dtype(at::kInt))};
}

// 2^k with k the largest integer such that bound * 2^k <= 2^61: every partial sum of
// the fixed-point scatter fits in int64 (0-dim double on the bound's device).
inline at::Tensor fixed_point_scale(const at::Tensor& bound) {
  const auto k = (61 - bound.log2()).floor().clamp(-1000, 1000);
  return at::where(bound.gt(0) & bound.isfinite(), at::exp2(k), at::ones_like(bound));
}

// Gradient buffers of the backward; a gradient nobody needs is an empty (0,) tensor.
// The source field accumulates in fixed point (int64, see consistency_scatter_bound)
// on the deterministic path, in the output dtype with float atomics otherwise.
struct ConsistencyGrads {
  at::Tensor depth, normals, source, source_fixed, partials;
  // with_depth_and_pose false: the second field of articu::spatial_consistency, whose
  // depth and pose gradients go to the first field's buffers.
  ConsistencyGrads(const ConsistencyInputs& in, int64_t tiles, bool normals_grad, bool source_grad, bool fixed_point,
                   bool with_depth_and_pose = true) {
    const auto opts = in.target_depth.options();
    depth = with_depth_and_pose ? at::zeros_like(in.target_depth) : at::empty({0}, opts);
    normals =
        normals_grad && in.kind == consistency::kNormal ? at::zeros_like(in.target_normals) : at::empty({0}, opts);
    source = source_grad && !fixed_point ? at::zeros_like(in.source_field) : at::empty({0}, opts);
    if (source_grad && fixed_point) source_fixed = at::zeros(in.source_field.sizes(), opts.dtype(at::kLong));
    partials = at::zeros({with_depth_and_pose ? in.plan.C : 0, tiles, photometric::kPoseGrads}, opts);
  }
  // grad = fixed / scale (scale is a power of two: the multiply is exact).
  at::Tensor finish_source(const at::Tensor& scale) {
    if (source_fixed.defined()) source = source_fixed.to(source.scalar_type()).mul_(scale.reciprocal());
    return source;
  }
  // The pose partials summed in tile order.
  std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> finish(const at::Tensor& scale) {
    finish_source(scale);
    return {depth, normals, source, pose_grad_from_partials(partials, partials.size(0))};
  }
};

// articu::spatial_consistency: the checked inputs of both fields (one rows, masks and eps).
struct SpatialInputs {
  ConsistencyInputs depth, normal;
};
constexpr const char* kSpatialOp = "articu::spatial_consistency";

inline SpatialInputs spatial_inputs(const at::Tensor& target_depth, const at::Tensor& source_depth,
                                    const at::Tensor& target_normals, const at::Tensor& source_normals,
                                    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                                    const std::optional<at::Tensor>& target_mask,
                                    const std::optional<at::Tensor>& source_mask, double eps,
                                    const std::optional<at::Tensor>& plan, const DepthOcclusion& occlusion) {
  SpatialInputs in;
  in.depth =
      consistency_inputs(consistency::kDepth, target_depth, std::nullopt, source_depth, contexts, src_T_tgt, K_src,
                         K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, plan, occlusion, kSpatialOp);
  in.normal = with_normal_field(in.depth, target_normals, source_normals, kSpatialOp);
  return in;
}

// The backward's inputs: the forward's, with each field's upstream gradient and selection.
inline SpatialInputs spatial_backward_inputs(const at::Tensor& grad_depth_loss, const at::Tensor& depth_selection,
                                             const at::Tensor& grad_normal_loss, const at::Tensor& normal_selection,
                                             const at::Tensor& target_depth, const at::Tensor& source_depth,
                                             const at::Tensor& target_normals, const at::Tensor& source_normals,
                                             const at::Tensor& contexts, const at::Tensor& src_T_tgt,
                                             const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                             const at::Tensor& mvrc, const at::Tensor& groups,
                                             const std::optional<at::Tensor>& target_mask,
                                             const std::optional<at::Tensor>& source_mask, double eps,
                                             const std::optional<at::Tensor>& plan, const DepthOcclusion& occlusion) {
  auto in = spatial_inputs(target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                           K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, plan, occlusion);
  const std::vector<int64_t> shape{in.depth.plan.G, 1, in.depth.H, in.depth.W};
  for (auto [field, grad, grad_name, sel, sel_name] :
       {std::tuple<ConsistencyInputs*, const at::Tensor*, const char*, const at::Tensor*, const char*>{
            &in.depth, &grad_depth_loss, "grad_depth_loss", &depth_selection, "depth_selection"},
        {&in.normal, &grad_normal_loss, "grad_normal_loss", &normal_selection, "normal_selection"}}) {
    TORCH_CHECK(grad->sizes() == at::IntArrayRef(shape), kSpatialOp, "_backward: argument '", grad_name,
                "' must have shape (G, 1, H, W), got ", grad->sizes());
    TORCH_CHECK(sel->sizes() == at::IntArrayRef(shape) && sel->scalar_type() == at::kInt, kSpatialOp,
                "_backward: argument '", sel_name, "' must be int32 of shape (G, 1, H, W) (an output of the forward)");
    field->grad_loss = grad->to(target_depth.scalar_type()).contiguous();
    field->selection = sel->contiguous();
  }
  return in;
}

template <typename scalar_t>
consistency::PairData<scalar_t> pair_data(const SpatialInputs& in) {
  return {consistency_data<scalar_t>(in.depth), consistency_data<scalar_t>(in.normal)};
}

// The dispatcher entry points of one backend (depth_consistency, normal_consistency
// and their backwards) over its kernels of either kind:
//   Forward(kind, target_depth, target_normals, source_field, contexts, src_T_tgt, K_src,
//           K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, plan, occlusion)
//   Backward(kind, grad_loss, selection, <the forward's arguments but plan>, normals_grad,
//            source_grad, plan, occlusion)
//     -> (grad_target_depth, grad_target_normals, grad_source_field, grad_src_T_tgt)
template <auto Forward, auto Backward>
struct ConsistencySchemas {
  using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor>;
  using OptTensor = std::optional<at::Tensor>;

  static Outputs depth(const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& contexts,
                       const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                       const at::Tensor& mvrc, const at::Tensor& groups, const OptTensor& target_mask,
                       const OptTensor& source_mask, double eps, bool deterministic, const OptTensor& plan,
                       const OptTensor& taps_mask, std::optional<double> occluded_rel,
                       std::optional<double> seen_through_rel) {
    return Forward(consistency::kDepth, target_depth, std::nullopt, source_depth, contexts, src_T_tgt, K_src, K_tgt_inv,
                   mvrc, groups, target_mask, source_mask, eps, deterministic, plan,
                   DepthOcclusion{taps_mask, occluded_rel, seen_through_rel});
  }

  static Outputs normal(const at::Tensor& target_normals, const at::Tensor& target_depth,
                        const at::Tensor& source_normals, const at::Tensor& contexts, const at::Tensor& src_T_tgt,
                        const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                        const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask,
                        double eps, bool deterministic, const OptTensor& plan) {
    return Forward(consistency::kNormal, target_depth, target_normals, source_normals, contexts, src_T_tgt, K_src,
                   K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, plan, DepthOcclusion{});
  }

  static Outputs depth_backward(const at::Tensor& grad_loss, const at::Tensor& selection,
                                const at::Tensor& target_depth, const at::Tensor& source_depth,
                                const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                                const OptTensor& target_mask, const OptTensor& source_mask, double eps,
                                bool deterministic, bool source_grad, const OptTensor& plan, const OptTensor& taps_mask,
                                std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
    auto [grad_depth, grad_normals, grad_source, grad_pose] =
        Backward(consistency::kDepth, grad_loss, selection, target_depth, std::nullopt, source_depth, contexts,
                 src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic,
                 /*normals_grad=*/false, source_grad, plan, DepthOcclusion{taps_mask, occluded_rel, seen_through_rel});
    return {grad_depth, grad_source, grad_pose};
  }

  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normal_backward(
      const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_normals,
      const at::Tensor& target_depth, const at::Tensor& source_normals, const at::Tensor& contexts,
      const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
      const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask, double eps,
      bool deterministic, bool normals_grad, bool source_grad, const OptTensor& plan) {
    auto [grad_depth, grad_normals, grad_source, grad_pose] =
        Backward(consistency::kNormal, grad_loss, selection, target_depth, target_normals, source_normals, contexts,
                 src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, deterministic, normals_grad,
                 source_grad, plan, DepthOcclusion{});
    return {grad_normals, grad_depth, grad_source, grad_pose};
  }
};

// The dispatcher entry points of articu::spatial_consistency on one backend:
//   Forward(SpatialInputs) -> (depth loss, valid, selection, normal loss, valid, selection)
//   Backward(SpatialInputs with grads, deterministic, normals_grad, source_depth_grad,
//            source_normals_grad)
//     -> (grad_target_depth, grad_source_depth, grad_target_normals, grad_source_normals, grad_src_T_tgt)
template <auto Forward, auto Backward>
struct SpatialSchemas {
  using OptTensor = std::optional<at::Tensor>;
  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> forward(
      const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& target_normals,
      const at::Tensor& source_normals, const at::Tensor& contexts, const at::Tensor& src_T_tgt,
      const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
      const OptTensor& target_mask, const OptTensor& source_mask, double eps, bool /*deterministic: the forward is*/,
      const OptTensor& plan, const OptTensor& taps_mask, std::optional<double> occluded_rel,
      std::optional<double> seen_through_rel) {
    return Forward(spatial_inputs(target_depth, source_depth, target_normals, source_normals, contexts, src_T_tgt,
                                  K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, plan,
                                  DepthOcclusion{taps_mask, occluded_rel, seen_through_rel}));
  }
  static std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> backward(
      const at::Tensor& grad_depth_loss, const at::Tensor& depth_selection, const at::Tensor& grad_normal_loss,
      const at::Tensor& normal_selection, const at::Tensor& target_depth, const at::Tensor& source_depth,
      const at::Tensor& target_normals, const at::Tensor& source_normals, const at::Tensor& contexts,
      const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
      const at::Tensor& groups, const OptTensor& target_mask, const OptTensor& source_mask, double eps,
      bool deterministic, bool normals_grad, bool source_depth_grad, bool source_normals_grad, const OptTensor& plan,
      const OptTensor& taps_mask, std::optional<double> occluded_rel, std::optional<double> seen_through_rel) {
    return Backward(spatial_backward_inputs(grad_depth_loss, depth_selection, grad_normal_loss, normal_selection,
                                            target_depth, source_depth, target_normals, source_normals, contexts,
                                            src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask, source_mask, eps,
                                            plan, DepthOcclusion{taps_mask, occluded_rel, seen_through_rel}),
                    deterministic, normals_grad, source_depth_grad, source_normals_grad);
  }
};

}  // namespace detail
}  // namespace articu
