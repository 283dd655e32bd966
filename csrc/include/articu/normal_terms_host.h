// Host side of articu::normal_terms: the checked inputs shared by both backends.
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>
#include <tuple>

namespace articu {

class RowPartials;

// dL/dK^-1 (9) and dL/dh_gt (1) per image row.
constexpr int kNormalTermsParamGrads = 10;

namespace detail {
struct NormalTermsInputs {
  at::Tensor est, prior, nc_mask, depth, K_inv, ground, h_gt;  // masks as bool; undefined when off
  at::Tensor grad_nc, grad_ch;                                 // backward only; empty = zero
  bool nc, ch;
  int64_t N, H, W;
};
NormalTermsInputs normal_terms_inputs(const at::Tensor& normals_est, const std::optional<at::Tensor>& normals_prior,
                                      const std::optional<at::Tensor>& nc_mask, const std::optional<at::Tensor>& depth,
                                      const std::optional<at::Tensor>& K_inv, const std::optional<at::Tensor>& ground,
                                      const std::optional<at::Tensor>& h_gt);
NormalTermsInputs normal_terms_backward_inputs(
    const at::Tensor& grad_nc, const at::Tensor& grad_ch, const at::Tensor& normals_est,
    const std::optional<at::Tensor>& normals_prior, const std::optional<at::Tensor>& nc_mask,
    const std::optional<at::Tensor>& depth, const std::optional<at::Tensor>& K_inv,
    const std::optional<at::Tensor>& ground, const std::optional<at::Tensor>& h_gt);
// Uninitialised outputs (nc, nc_valid, ch, ch_valid) of `in`.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> empty_normal_terms_outputs(const NormalTermsInputs& in);
// (grad_normals_est, grad_normals_prior, grad_depth) of `in`, the unused ones (0,);
// grad_normals_prior only with `prior`.
std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_normal_terms_grads(const NormalTermsInputs& in, bool prior);
// The row partials of dL/dK^-1 and dL/dh_gt summed per image -> (grad_K_inv (B,3,3),
// grad_h_gt (B,)); (0,) each without the camera height term.
std::tuple<at::Tensor, at::Tensor> normal_terms_param_grads(const RowPartials& partials, bool ch,
                                                            const at::TensorOptions& options);
}  // namespace detail

}  // namespace articu
