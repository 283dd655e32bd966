// Host side of articu::smoothness: its C++ API and the checked inputs shared by
// both backends. (Kept out of ops.h so that adding the op rebuilds only its files.)
#pragma once

#include <ATen/core/Tensor.h>

#include <optional>
#include <tuple>

namespace articu {

// Per-image edge-aware smoothness (monodepth2, `image` given) and disparity
// smoothness consistency (`prior_disp` given) of the mean-normalised disparity
// in one pass: (smoothness (N,) or (0,), dsc (N,) or (0,), stats (N, 10) for the
// backward). Gradients reach `disp` only. See articu_ops.smoothness.
std::tuple<at::Tensor, at::Tensor, at::Tensor> smoothness(const at::Tensor& disp,
                                                          const std::optional<at::Tensor>& image,
                                                          const std::optional<at::Tensor>& prior_disp = std::nullopt,
                                                          double edge_scale = 1.0);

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
