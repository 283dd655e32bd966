// Host side of articu::depth_to_normals: the checked inputs shared by both backends.
#pragma once

#include <ATen/core/Tensor.h>

namespace articu {
namespace detail {

// Checked, contiguous inputs. K_inv is in the op's maths type (float for half/bfloat16 depth).
struct NormalsInputs {
  at::Tensor depth, K_inv, grad_normals;
  int64_t B, H, W;
};
NormalsInputs depth_to_normals_inputs(const at::Tensor& depth, const at::Tensor& K_inv);
NormalsInputs depth_to_normals_backward_inputs(const at::Tensor& grad_normals, const at::Tensor& depth,
                                               const at::Tensor& K_inv);

}  // namespace detail
}  // namespace articu
