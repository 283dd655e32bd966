// Helpers shared by the C++ op tests: devices to run on, camera matrices built
// by hand, central finite differences and a tolerance check that reports where.
#pragma once

#include <ATen/ATen.h>
#include <c10/core/GradMode.h>
#include <gtest/gtest.h>
#include <torch/cuda.h>

#include <cmath>
#include <functional>
#include <string>
#include <vector>

namespace articu_test {

// CPU always; CUDA when a device is visible (the suites skip it otherwise).
inline std::vector<c10::DeviceType> devices() { return {c10::kCPU, c10::kCUDA}; }

inline std::string device_name(const testing::TestParamInfo<c10::DeviceType>& info) {
  return info.param == c10::kCPU ? "CPU" : "CUDA";
}

#define ARTICU_SKIP_IF_UNAVAILABLE(dev)                                                        \
  do {                                                                                         \
    if ((dev) == c10::kCUDA && !torch::cuda::is_available()) GTEST_SKIP() << "no CUDA device"; \
  } while (0)

inline at::TensorOptions f64(c10::Device dev) { return at::TensorOptions().dtype(at::kDouble).device(dev); }

// Pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (1, 3, 3).
inline at::Tensor intrinsics(double fx, double fy, double cx, double cy, double skew = 0.0) {
  return at::tensor({fx, skew, cx, 0.0, fy, cy, 0.0, 0.0, 1.0}, at::kDouble).view({1, 3, 3});
}

// A smooth random field (n, c, H, W) in [lo, hi]: bilinear upsampling of a 4 x 6 grid.
inline at::Tensor smooth(int64_t n, int64_t c, int64_t H, int64_t W, double lo, double hi) {
  const auto coarse = at::rand({n, c, 4, 6}, at::kDouble);
  return lo + (hi - lo) * at::upsample_bilinear2d(coarse, {H, W}, /*align_corners=*/true);
}

// 4x4 pose from the rotation exp([w]x) (Rodrigues) and translation t (1, 4, 4).
inline at::Tensor pose(const double w[3], const double t[3]) {
  const double th = std::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
  double k[3] = {0, 0, 0};
  if (th > 0) k[0] = w[0] / th, k[1] = w[1] / th, k[2] = w[2] / th;
  const double c = std::cos(th), s = std::sin(th), v = 1 - c;
  const double R[9] = {c + k[0] * k[0] * v,        k[0] * k[1] * v - k[2] * s, k[0] * k[2] * v + k[1] * s,
                       k[1] * k[0] * v + k[2] * s, c + k[1] * k[1] * v,        k[1] * k[2] * v - k[0] * s,
                       k[2] * k[0] * v - k[1] * s, k[2] * k[1] * v + k[0] * s, c + k[2] * k[2] * v};
  return at::tensor({R[0], R[1], R[2], t[0], R[3], R[4], R[5], t[1], R[6], R[7], R[8], t[2], 0.0, 0.0, 0.0, 1.0},
                    at::kDouble)
      .view({1, 4, 4});
}

// Context rows of two cameras that see each other, with every kind of group: sources
// are pool slots s * 2 + camera (s = 0, 1, 2 for t-1, t, t+1), the targets the cameras
// at t. Per target: a temporal group (row `temporal`) of t-1 and t+1, a spatial group
// (row `spatial`) of the other camera at t, a spatial-temporal group (row `spatial_temporal`)
// of the other camera at t-1 and t+1, and an MVRC group (row `spatial_temporal`) of the
// spatial row against each spatial-temporal one. Poses: small motions and yaws.
struct TwoCameraRows {
  at::Tensor contexts, groups, mvrc, src_T_tgt;  // (C, 3), (G, 3), (R, 3), (C, 4, 4)
};

inline TwoCameraRows two_camera_rows(const std::vector<int64_t>& temporal, const std::vector<int64_t>& spatial,
                                     const std::vector<int64_t>& spatial_temporal) {
  const int64_t n_cams = 2;
  std::vector<std::vector<int64_t>> contexts, groups, mvrc;
  std::vector<at::Tensor> poses;
  auto motion = [](double x, double y, double z, double yaw) {
    const double w[3] = {0.0, yaw, 0.0}, t[3] = {x, y, z};
    return pose(w, t)[0];
  };
  auto ctx = [&](int64_t target, int64_t source, int64_t group, const at::Tensor& T) {
    contexts.push_back({target, source, group});
    poses.push_back(T);
    return static_cast<int64_t>(contexts.size()) - 1;
  };
  auto group = [&](const std::vector<int64_t>& row) {
    groups.push_back(row);
    return static_cast<int64_t>(groups.size()) - 1;
  };
  for (int64_t i = 0; i < n_cams; ++i) {
    const int64_t j = 1 - i, side = i == 0 ? 1 : -1;
    const int64_t gt = group(temporal);
    ctx(i, i, gt, motion(0.02, 0.0, 0.4, 0.01));
    ctx(i, 2 * n_cams + i, gt, motion(-0.02, 0.01, -0.4, -0.01));
    const int64_t spatial_row = ctx(i, n_cams + j, group(spatial), motion(0.3 * side, 0.0, 0.0, 0.05 * side));
    const int64_t gst = group(spatial_temporal);
    const int64_t st0 = ctx(i, j, gst, motion(0.3 * side, 0.0, 0.4, 0.05 * side));
    const int64_t st1 = ctx(i, 2 * n_cams + j, gst, motion(0.3 * side, 0.0, -0.4, 0.05 * side));
    const int64_t gm = group(spatial_temporal);
    mvrc.push_back({spatial_row, st0, gm});
    mvrc.push_back({spatial_row, st1, gm});
  }
  auto rows = [](const std::vector<std::vector<int64_t>>& r) {
    auto t = at::empty({static_cast<int64_t>(r.size()), 3}, at::kLong);
    for (size_t a = 0; a < r.size(); ++a)
      for (int b = 0; b < 3; ++b) t[a][b] = r[a][b];
    return t;
  };
  return {rows(contexts), rows(groups), rows(mvrc), at::stack(poses)};
}

// dL/dx by central differences: perturbs each element of `x` in place (x must
// be a contiguous tensor that `loss` reads) and restores it. Result on CPU.
inline at::Tensor central_difference(const std::function<double()>& loss, at::Tensor x, double h) {
  c10::NoGradGuard no_grad;
  TORCH_CHECK(x.is_contiguous(), "central_difference: x must be contiguous");
  auto grad = at::zeros(x.sizes(), at::kDouble);
  auto flat = x.view({-1});
  auto g = grad.view({-1});
  for (int64_t i = 0; i < flat.numel(); ++i) {
    const double orig = flat[i].item<double>();
    flat[i] = orig + h;
    const double lp = loss();
    flat[i] = orig - h;
    const double lm = loss();
    flat[i] = orig;
    g[i] = (lp - lm) / (2 * h);
  }
  return grad;
}

// |actual - expected| <= atol + rtol |expected| elementwise; on failure names
// the worst element.
inline testing::AssertionResult all_close(const at::Tensor& actual_in, const at::Tensor& expected_in, double rtol,
                                          double atol) {
  const auto actual = actual_in.detach().to(at::kCPU, at::kDouble).contiguous();
  const auto expected = expected_in.detach().to(at::kCPU, at::kDouble).contiguous();
  if (actual.sizes() != expected.sizes())
    return testing::AssertionFailure() << "shape " << actual.sizes() << " != " << expected.sizes();
  const auto err = (actual - expected).abs() - rtol * expected.abs();
  if (!at::isfinite(actual).all().item<bool>()) return testing::AssertionFailure() << "non-finite values";
  const int64_t worst = err.view({-1}).argmax().item<int64_t>();
  const double e = err.view({-1})[worst].item<double>();
  if (e <= atol) return testing::AssertionSuccess();
  return testing::AssertionFailure() << "element " << worst << " of " << actual.sizes() << ": got "
                                     << actual.view({-1})[worst].item<double>() << ", expected "
                                     << expected.view({-1})[worst].item<double>() << " (rtol " << rtol << ", atol "
                                     << atol << ")";
}

}  // namespace articu_test
