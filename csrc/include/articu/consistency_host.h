// Host-side views of the consistency op's checked inputs, shared by both backends.
#pragma once

#include "articu/geometric_consistency.h"
#include "articu/ops.h"

#include <ATen/TensorOperators.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/exp2.h>
#include <ATen/ops/ones_like.h>
#include <ATen/ops/where.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>

namespace articu {
namespace detail {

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
          static_cast<scalar_t>(in.eps)};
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
  ConsistencyGrads(const ConsistencyInputs& in, int64_t tiles, bool normals_grad, bool source_grad, bool fixed_point) {
    const auto opts = in.target_depth.options();
    depth = at::zeros_like(in.target_depth);
    normals = normals_grad && in.kind == consistency::kNormal ? at::zeros_like(in.target_normals) : at::empty({0}, opts);
    source = source_grad && !fixed_point ? at::zeros_like(in.source_field) : at::empty({0}, opts);
    if (source_grad && fixed_point) source_fixed = at::zeros(in.source_field.sizes(), opts.dtype(at::kLong));
    partials = at::zeros({in.plan.C, tiles, photometric::kPoseGrads}, opts);
  }
  // grad = fixed / scale (scale is a power of two: the multiply is exact), pose partials summed in tile order.
  std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> finish(const at::Tensor& scale) {
    if (source_fixed.defined()) source = source_fixed.to(depth.scalar_type()).mul_(scale.reciprocal());
    return {depth, normals, source, pose_grad_from_partials(partials, partials.size(0))};
  }
};

}  // namespace detail
}  // namespace articu
