// Host side of articu::smoothness: the checked inputs shared by both backends.
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>
#include <tuple>

namespace articu {
namespace detail {

struct SmoothnessInputs {
  at::Tensor disp, image, prior;                // image / prior undefined when off
  at::Tensor grad_smoothness, grad_dsc, stats;  // backward only
  int64_t N, C, H, W;
  double edge_scale;
};
SmoothnessInputs smoothness_inputs(const at::Tensor& disp, const std::optional<at::Tensor>& image,
                                   const std::optional<at::Tensor>& prior_disp, double edge_scale);
SmoothnessInputs smoothness_backward_inputs(const at::Tensor& grad_smoothness, const at::Tensor& grad_dsc,
                                            const at::Tensor& disp, const std::optional<at::Tensor>& image,
                                            const std::optional<at::Tensor>& prior_disp, const at::Tensor& stats,
                                            double edge_scale);
// The outputs for an input without pixels: zero losses, the stats of an empty image.
std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_smoothness_outputs(const SmoothnessInputs& in);
}  // namespace detail

}  // namespace articu
