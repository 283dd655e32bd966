// Host side of articu::reproject: the checked inputs and output helpers shared by both backends.
#pragma once

#include <ATen/core/Tensor.h>

#include <tuple>

namespace articu {
namespace detail {

struct ReprojectInputs {
  at::Tensor depth, K_tgt_inv, src_T_tgt, K_src, grad_coords, grad_z;
  int64_t B, H, W;
};
ReprojectInputs reproject_inputs(const at::Tensor& depth, const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                                 const at::Tensor& K_src, double eps);
ReprojectInputs reproject_backward_inputs(const at::Tensor& grad_coords, const at::Tensor& grad_z,
                                          const at::Tensor& depth, const at::Tensor& K_tgt_inv,
                                          const at::Tensor& src_T_tgt, const at::Tensor& K_src, double eps);
// Uninitialised (coords, z_src, valid) for `in`.
std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_reproject_outputs(const ReprojectInputs& in);
// Splits the (B, 30) parameter-gradient totals of the reproject backward into
// (grad_K_tgt_inv, grad_src_T_tgt, grad_K_src) of `dtype`.
std::tuple<at::Tensor, at::Tensor, at::Tensor> split_reproject_param_grads(const at::Tensor& totals,
                                                                           at::ScalarType dtype);

}  // namespace detail
}  // namespace articu
