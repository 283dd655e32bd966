// articu::icp_point_to_plane and articu::estimate_normals: schemas, argument
// checks, C++ API. CPU kernels in csrc/cpu/icp.cpp; no autograd (registration
// is a calibration step whose result is used as data).
#include "articu/icp.h"
#include "articu/icp_host.h"
#include "articu/ops.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include <cmath>

namespace articu {
namespace {

constexpr const char* kIcp = "articu::icp_point_to_plane";
constexpr const char* kNormals = "articu::estimate_normals";

void check_plane_test(const char* op, double max_plane_rms, double plane_rms_factor) {
  TORCH_CHECK(std::isfinite(max_plane_rms) && max_plane_rms >= 0, op,
              ": argument 'max_plane_rms' must be a distance >= 0 in metres (0: no absolute floor), got ",
              max_plane_rms);
  TORCH_CHECK(std::isfinite(plane_rms_factor) && plane_rms_factor >= 0, op,
              ": argument 'plane_rms_factor' must be >= 0 (0: no relative test), got ", plane_rms_factor);
}

void check_cloud(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK(t.defined() && t.dim() == 2 && t.size(1) == 3, op, ": argument '", name, "' must have shape (N, 3), got ",
              t.defined() ? c10::str(t.sizes()) : "undefined");
  TORCH_CHECK(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble, op, ": argument '", name,
              "' must be float32 or float64, got ", t.scalar_type());
  TORCH_CHECK(t.device().is_cpu(), op, ": argument '", name, "' must be on the CPU (ICP runs on the CPU only), got ",
              t.device());
  TORCH_CHECK(t.size(0) < (int64_t(1) << 31), op, ": argument '", name, "' has more than 2^31 points");
}

at::Tensor as_double(const at::Tensor& t) { return t.to(at::kDouble).contiguous(); }

}  // namespace

namespace detail {

IcpInputs icp_inputs(const at::Tensor& source, const at::Tensor& target, const at::Tensor& init,
                     double max_correspondence_distance, int64_t max_iterations, double relative_fitness,
                     double relative_rmse, c10::string_view robust_kernel, double kernel_scale, double trim_fraction,
                     int64_t normal_knn, const std::optional<at::Tensor>& target_normals, double max_plane_rms,
                     double plane_rms_factor) {
  check_cloud(kIcp, "source", source);
  check_cloud(kIcp, "target", target);
  TORCH_CHECK(target.size(0) >= 3, kIcp, ": argument 'target' needs at least 3 points, got ", target.size(0));
  TORCH_CHECK(init.defined() && init.dim() == 2 && init.size(0) == 4 && init.size(1) == 4, kIcp,
              ": argument 'init_target_T_source' must have shape (4, 4), got ",
              init.defined() ? c10::str(init.sizes()) : "undefined");
  TORCH_CHECK(init.is_floating_point() && init.device().is_cpu(), kIcp,
              ": argument 'init_target_T_source' must be a floating-point CPU tensor");
  auto T = as_double(init);
  Eigen::Matrix4d M;
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) M(r, c) = T[r][c].item<double>();
  const Eigen::Matrix3d R = M.topLeftCorner<3, 3>();
  const double ortho = (R.transpose() * R - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff();
  TORCH_CHECK(M.allFinite() && ortho < 1e-4 && R.determinant() > 0 &&
                  (M.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() < 1e-9,
              kIcp,
              ": argument 'init_target_T_source' must be a rigid transform (rotation block orthonormal to 1e-4, "
              "last row [0, 0, 0, 1]), got max |R^T R - I| = ",
              ortho);
  TORCH_CHECK(std::isfinite(max_correspondence_distance) && max_correspondence_distance > 0, kIcp,
              ": argument 'max_correspondence_distance' must be a positive distance in metres, got ",
              max_correspondence_distance);
  TORCH_CHECK(max_iterations >= 0, kIcp, ": argument 'max_iterations' must be >= 0, got ", max_iterations);
  TORCH_CHECK(relative_fitness >= 0 && relative_rmse >= 0, kIcp,
              ": arguments 'relative_fitness' and 'relative_rmse' must be >= 0, got ", relative_fitness, ", ",
              relative_rmse);
  icp::Kernel kernel;
  TORCH_CHECK(icp::parse_kernel(std::string(robust_kernel), kernel), kIcp,
              ": argument 'robust_kernel' must be one of "
              "'none', 'huber', 'tukey', 'cauchy', got '",
              std::string(robust_kernel), "'");
  TORCH_CHECK(std::isfinite(kernel_scale) && kernel_scale >= 0, kIcp,
              ": argument 'kernel_scale' must be >= 0 (0: max_correspondence_distance), got ", kernel_scale);
  TORCH_CHECK(trim_fraction >= 0 && trim_fraction < 1, kIcp, ": argument 'trim_fraction' must be in [0, 1), got ",
              trim_fraction);
  IcpInputs in;
  in.source = as_double(source);
  in.target = as_double(target);
  in.init = M;
  in.max_distance = max_correspondence_distance;
  in.max_iterations = max_iterations;
  in.relative_fitness = relative_fitness;
  in.relative_rmse = relative_rmse;
  in.kernel = static_cast<int>(kernel);
  in.kernel_scale = kernel_scale > 0 ? kernel_scale : max_correspondence_distance;
  in.trim_fraction = trim_fraction;
  check_plane_test(kIcp, max_plane_rms, plane_rms_factor);
  in.max_plane_rms = max_plane_rms;
  in.plane_rms_factor = plane_rms_factor;
  if (target_normals.has_value() && target_normals->defined()) {
    const auto& n = *target_normals;
    check_cloud(kIcp, "target_normals", n);
    TORCH_CHECK(n.size(0) == target.size(0), kIcp,
                ": argument 'target_normals' must have shape (M, 3) with M = ", target.size(0),
                " points of 'target', got ", n.sizes());
    in.target_normals = as_double(n);
  } else {
    TORCH_CHECK(normal_knn >= 3 && normal_knn <= target.size(0), kIcp, ": argument 'normal_knn' must be in [3, ",
                target.size(0), " (points in 'target')], got ", normal_knn);
  }
  in.normal_knn = normal_knn;
  return in;
}

at::Tensor normals_inputs(const at::Tensor& points, int64_t knn, double min_eigen_ratio, double max_plane_rms,
                          double plane_rms_factor) {
  check_cloud(kNormals, "points", points);
  TORCH_CHECK(knn >= 3 && knn <= points.size(0), kNormals, ": argument 'knn' must be in [3, ", points.size(0),
              " (points)], got ", knn);
  TORCH_CHECK(min_eigen_ratio >= 0 && min_eigen_ratio < 1, kNormals,
              ": argument 'min_eigen_ratio' must be in [0, 1), got ", min_eigen_ratio);
  check_plane_test(kNormals, max_plane_rms, plane_rms_factor);
  return as_double(points);
}

}  // namespace detail

IcpOutputs icp_point_to_plane(const at::Tensor& source, const at::Tensor& target,
                              const at::Tensor& init_target_T_source, double max_correspondence_distance,
                              int64_t max_iterations, double relative_fitness, double relative_rmse,
                              c10::string_view robust_kernel, double kernel_scale, double trim_fraction,
                              int64_t normal_knn, const std::optional<at::Tensor>& target_normals, double max_plane_rms,
                              double plane_rms_factor) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::icp_point_to_plane", "")
                       .typed<IcpOutputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, double, int64_t,
                                         double, double, c10::string_view, double, double, int64_t,
                                         const std::optional<at::Tensor>&, double, double)>();
  return op.call(source, target, init_target_T_source, max_correspondence_distance, max_iterations, relative_fitness,
                 relative_rmse, robust_kernel, kernel_scale, trim_fraction, normal_knn, target_normals, max_plane_rms,
                 plane_rms_factor);
}

at::Tensor estimate_normals(const at::Tensor& points, int64_t knn, double min_eigen_ratio, double max_plane_rms,
                            double plane_rms_factor) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::estimate_normals", "")
                       .typed<at::Tensor(const at::Tensor&, int64_t, double, double, double)>();
  return op.call(points, knn, min_eigen_ratio, max_plane_rms, plane_rms_factor);
}

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "icp_point_to_plane(Tensor source, Tensor target, Tensor init_target_T_source, float "
      "max_correspondence_distance, "
      "int max_iterations=30, float relative_fitness=1e-6, float relative_rmse=1e-6, str robust_kernel=\"tukey\", "
      "float kernel_scale=0.0, float trim_fraction=0.0, int normal_knn=30, Tensor? target_normals=None, "
      "float max_plane_rms=0.002, float plane_rms_factor=2.0) "
      "-> (Tensor target_T_source, float fitness, float inlier_rmse, int iterations)");
  m.def(
      "estimate_normals(Tensor points, int knn=30, float min_eigen_ratio=0.0, float max_plane_rms=0.0, "
      "float plane_rms_factor=0.0) -> Tensor");
}
