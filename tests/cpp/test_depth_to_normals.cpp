// articu::depth_to_normals from C++: known answers on planes, undefined
// normals, and the gradients of depth and K^-1 against finite differences.
#include "test_util.h"

#include <articu/ops.h>

#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/autograd.h>

#include <cmath>
#include <limits>

namespace {

using articu_test::all_close;
using articu_test::f64;

using Forward = at::Tensor(const at::Tensor&, const at::Tensor&);
using Backward = std::tuple<at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&, const at::Tensor&, bool);

c10::TypedOperatorHandle<Forward> forward_op() {
  return c10::Dispatcher::singleton().findSchemaOrThrow("articu::depth_to_normals", "").typed<Forward>();
}
c10::TypedOperatorHandle<Backward> backward_op() {
  return c10::Dispatcher::singleton().findSchemaOrThrow("articu::_depth_to_normals_backward", "").typed<Backward>();
}

// Two cameras, the second with skew, as (2, 3, 3) K and K^-1 (inverted by torch).
at::Tensor two_cameras() {
  return at::cat({articu_test::intrinsics(40, 45, 2.7, 2.2), articu_test::intrinsics(30, 28, 3.1, 1.9, 0.5)});
}

// Depth of the plane n . X = d seen through K^-1: X = D r, r = K^-1 [u v 1]^T.
at::Tensor plane_depth(const at::Tensor& K_inv, int b, const double n[3], double d, int H, int W) {
  auto k = K_inv[b].contiguous();
  const double* m = k.data_ptr<double>();
  auto depth = at::empty({1, 1, H, W}, at::kDouble);
  for (int v = 0; v < H; ++v)
    for (int u = 0; u < W; ++u) {
      const double r[3] = {m[0] * u + m[1] * v + m[2], m[3] * u + m[4] * v + m[5], m[6] * u + m[7] * v + m[8]};
      depth[0][0][v][u] = d / (n[0] * r[0] + n[1] * r[1] + n[2] * r[2]);
    }
  return depth;
}

// Normals of two tilted planes: every pixel, the last row and column too, gets
// the plane's unit normal turned to face the camera (-n / |n| since d > 0).
at::Tensor two_planes(const at::Tensor& K_inv, int H, int W, at::Tensor& expected) {
  const double n0[3] = {0.5, -0.4, 1.0}, n1[3] = {-0.3, 0.6, 1.0};
  expected = at::empty({2, 3, H, W}, at::kDouble);
  const double* ns[2] = {n0, n1};
  for (int b = 0; b < 2; ++b) {
    const double len = std::sqrt(ns[b][0] * ns[b][0] + ns[b][1] * ns[b][1] + ns[b][2] * ns[b][2]);
    for (int k = 0; k < 3; ++k) expected[b][k].fill_(-ns[b][k] / len);
  }
  return at::cat({plane_depth(K_inv, 0, n0, 3.0, H, W), plane_depth(K_inv, 1, n1, 1.5, H, W)});
}

class DepthToNormals : public testing::TestWithParam<c10::DeviceType> {
 protected:
  void SetUp() override { ARTICU_SKIP_IF_UNAVAILABLE(GetParam()); }
  c10::Device dev() const { return GetParam(); }
};

TEST_P(DepthToNormals, TiltedPlaneGivesPlaneNormalEverywhere) {
  const int H = 5, W = 6;
  const auto K_inv = at::linalg_inv(two_cameras());
  at::Tensor expected;
  const auto depth = two_planes(K_inv, H, W, expected);
  auto normals = forward_op().call(depth.to(dev()), K_inv.to(dev()));
  EXPECT_EQ(normals.device().type(), dev().type());
  EXPECT_TRUE(all_close(normals, expected, 0, 1e-12));
  // float32 through the C++ API: the same answer to single precision.
  auto normals32 = articu::depth_to_normals(depth.to(dev(), at::kFloat), K_inv.to(dev(), at::kFloat));
  EXPECT_EQ(normals32.scalar_type(), at::kFloat);
  EXPECT_TRUE(all_close(normals32, expected, 0, 2e-5));
}

TEST_P(DepthToNormals, UnusableDepthZeroesEveryNormalThatUsesIt) {
  const int H = 5, W = 6;
  const auto K_inv = at::linalg_inv(two_cameras());
  at::Tensor expected;
  auto depth = two_planes(K_inv, H, W, expected);
  // Interior zero at (u=3, v=2): used by itself, (2, 2) (right neighbour) and
  // (3, 1) (neighbour below). NaN at (u=0, v=4) on the last row: used by itself
  // and by (0, 3); the last row's own stencil looks up, at (0, 3).
  depth[0][0][2][3] = 0.0;
  depth[1][0][4][0] = std::numeric_limits<double>::quiet_NaN();
  const int zeroed[][3] = {{0, 3, 2}, {0, 2, 2}, {0, 3, 1}, {1, 0, 4}, {1, 0, 3}};  // (b, u, v)
  for (const auto& z : zeroed) expected.select(0, z[0]).select(2, z[1]).select(1, z[2]).zero_();
  auto d = depth.to(dev()).requires_grad_(true);
  auto k = K_inv.to(dev()).requires_grad_(true);
  auto normals = articu::depth_to_normals(d, k);
  EXPECT_TRUE(all_close(normals, expected, 0, 1e-12));
  at::manual_seed(3);
  (normals * at::randn(normals.sizes(), f64(dev()))).sum().backward();
  EXPECT_TRUE(at::isfinite(d.grad()).all().item<bool>());
  EXPECT_TRUE(at::isfinite(k.grad()).all().item<bool>());
  EXPECT_EQ(d.grad()[0][0][2][3].item<double>(), 0.0);
  EXPECT_EQ(d.grad()[1][0][4][0].item<double>(), 0.0);
}

TEST_P(DepthToNormals, SingleRowOrColumnHasNoNormal) {
  for (auto [H, W] : {std::pair{1, 4}, std::pair{4, 1}}) {
    auto depth = at::full({2, 1, H, W}, 2.0, f64(dev()));
    auto normals = articu::depth_to_normals(depth, at::linalg_inv(two_cameras()).to(dev()));
    EXPECT_TRUE(all_close(normals, at::zeros({2, 3, H, W}, at::kDouble), 0, 0)) << H << "x" << W;
  }
}

// A bumpy surface, nowhere near degenerate or edge-on, so that every normal is
// smooth in depth and K^-1 and central differences are accurate.
at::Tensor bumpy_depth(int H, int W) {
  auto depth = at::empty({2, 1, H, W}, at::kDouble);
  for (int b = 0; b < 2; ++b)
    for (int v = 0; v < H; ++v)
      for (int u = 0; u < W; ++u)
        depth[b][0][v][u] = 2.0 + b + 0.3 * std::sin(0.9 * u + 0.2 + b) + 0.25 * std::cos(0.7 * v) + 0.01 * u * v;
  return depth;
}

TEST_P(DepthToNormals, GradientsMatchFiniteDifferences) {
  const int H = 5, W = 6;
  auto depth = bumpy_depth(H, W).to(dev());
  auto K_inv = at::linalg_inv(two_cameras()).contiguous().to(dev());  // contiguous: perturbed in place
  at::manual_seed(0);
  const auto w = at::randn({2, 3, H, W}, f64(dev()));
  auto loss = [&] { return (articu::depth_to_normals(depth, K_inv) * w).sum().item<double>(); };
  const auto fd_depth = articu_test::central_difference(loss, depth, 1e-6);
  const auto fd_K_inv = articu_test::central_difference(loss, K_inv, 1e-7);
  const double tol_d = 1e-6 * (1 + fd_depth.abs().max().item<double>());
  const double tol_k = 1e-6 * (1 + fd_K_inv.abs().max().item<double>());
  ASSERT_GT(fd_depth.abs().max().item<double>(), 1e-2);  // the check has something to check
  ASSERT_GT(fd_K_inv.abs().max().item<double>(), 1e-2);

  {  // C++ autograd, both inputs.
    auto d = depth.clone().requires_grad_(true), k = K_inv.clone().requires_grad_(true);
    (articu::depth_to_normals(d, k) * w).sum().backward();
    EXPECT_TRUE(all_close(d.grad(), fd_depth, 1e-6, tol_d)) << "grad depth";
    EXPECT_TRUE(all_close(k.grad(), fd_K_inv, 1e-6, tol_k)) << "grad K_inv";
  }
  {  // Depth only: K^-1 gets no gradient, depth's is unchanged.
    auto d = depth.clone().requires_grad_(true);
    const auto grads = torch::autograd::grad({(articu::depth_to_normals(d, K_inv) * w).sum()}, {d});
    EXPECT_TRUE(all_close(grads[0], fd_depth, 1e-6, tol_d)) << "grad depth (depth only)";
  }
  {  // The backward op itself.
    auto [g_depth, g_K_inv] = backward_op().call(w, depth, K_inv, true);
    EXPECT_TRUE(all_close(g_depth, fd_depth, 1e-6, tol_d));
    EXPECT_TRUE(all_close(g_K_inv, fd_K_inv, 1e-6, tol_k));
    auto [g_depth2, g_K_inv2] = backward_op().call(w, depth, K_inv, false);
    EXPECT_TRUE(all_close(g_depth2, fd_depth, 1e-6, tol_d));
    EXPECT_TRUE(all_close(g_K_inv2, at::zeros({2, 3, 3}, at::kDouble), 0, 0));
  }
}

TEST_P(DepthToNormals, RejectsBadArguments) {
  auto K_inv = at::linalg_inv(two_cameras()).to(dev());
  EXPECT_THROW(articu::depth_to_normals(at::ones({2, 2, 4, 4}, f64(dev())), K_inv), c10::Error);  // 2 channels
  EXPECT_THROW(articu::depth_to_normals(at::ones({3, 1, 4, 4}, f64(dev())), K_inv), c10::Error);  // batch
  EXPECT_THROW(articu::depth_to_normals(at::ones({2, 1, 4, 4}, f64(dev()).dtype(at::kFloat)), K_inv),
               c10::Error);  // dtype
  EXPECT_THROW(articu::depth_to_normals(at::ones({2, 1, 4, 4}, f64(dev()).dtype(at::kInt)), K_inv.to(at::kInt)),
               c10::Error);  // not floating
}

INSTANTIATE_TEST_SUITE_P(Devices, DepthToNormals, testing::ValuesIn(articu_test::devices()), articu_test::device_name);

}  // namespace
