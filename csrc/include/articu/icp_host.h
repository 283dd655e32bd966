// Host side of articu::icp_point_to_plane and articu::estimate_normals: the checked inputs.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/string_view.h>
#include <Eigen/Dense>

#include <cstdint>
#include <optional>

namespace articu {
namespace detail {

// Checked inputs of articu::icp_point_to_plane: clouds as contiguous float64.
struct IcpInputs {
  at::Tensor source, target, target_normals;  // target_normals undefined: estimate them
  Eigen::Matrix4d init;
  double max_distance, relative_fitness, relative_rmse, kernel_scale, trim_fraction;
  double max_plane_rms, plane_rms_factor;  // plane test of estimated normals (see estimate_normals)
  int64_t max_iterations, normal_knn;
  int kernel;  // icp::Kernel
};
IcpInputs icp_inputs(const at::Tensor& source, const at::Tensor& target, const at::Tensor& init,
                     double max_correspondence_distance, int64_t max_iterations, double relative_fitness,
                     double relative_rmse, c10::string_view robust_kernel, double kernel_scale, double trim_fraction,
                     int64_t normal_knn, const std::optional<at::Tensor>& target_normals, double max_plane_rms,
                     double plane_rms_factor);
// Checked points of articu::estimate_normals as contiguous float64.
at::Tensor normals_inputs(const at::Tensor& points, int64_t knn, double min_eigen_ratio, double max_plane_rms,
                          double plane_rms_factor);

}  // namespace detail
}  // namespace articu
