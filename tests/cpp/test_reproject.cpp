// articu::reproject from C++: known answers for a translation and for points
// behind the camera, unusable depths, and the gradients of every input
// against finite differences.
#include "test_util.h"

#include <articu/ops.h>

#include <ATen/core/dispatch/Dispatcher.h>

#include <cmath>
#include <limits>

namespace {

using articu_test::all_close;
using articu_test::f64;

using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor>;
using Forward = Outputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, double);

c10::TypedOperatorHandle<Forward> forward_op() {
  return c10::Dispatcher::singleton().findSchemaOrThrow("articu::reproject", "").typed<Forward>();
}

class Reproject : public testing::TestWithParam<c10::DeviceType> {
 protected:
  void SetUp() override { ARTICU_SKIP_IF_UNAVAILABLE(GetParam()); }
  c10::Device dev() const { return GetParam(); }
};

TEST_P(Reproject, XTranslationOfFrontoParallelPlaneShiftsU) {
  // p' = K (Z K^-1 p + t) / Z = p + (fx tx / Z, 0, 0) when t = (tx, 0, 0).
  const int H = 5, W = 7;
  const double fx[2] = {40, 30}, Z[2] = {2, 3}, tx[2] = {0.075, -0.13};  // shifts +1.5 and -1.3
  const double zero[3] = {0, 0, 0};
  auto K = at::cat({articu_test::intrinsics(fx[0], 44, 3.2, 2.1), articu_test::intrinsics(fx[1], 33, 2.9, 1.7)});
  const double t0[3] = {tx[0], 0, 0}, t1[3] = {tx[1], 0, 0};
  auto T = at::cat({articu_test::pose(zero, t0), articu_test::pose(zero, t1)});
  auto depth = at::empty({2, 1, H, W}, at::kDouble);
  auto coords = at::empty({2, H, W, 2}, at::kDouble);
  auto valid = at::empty({2, 1, H, W}, at::kBool);
  for (int b = 0; b < 2; ++b) {
    depth[b].fill_(Z[b]);
    for (int v = 0; v < H; ++v)
      for (int u = 0; u < W; ++u) {
        const double us = u + fx[b] * tx[b] / Z[b];
        coords[b][v][u][0] = us;
        coords[b][v][u][1] = double(v);
        valid[b][0][v][u] = us >= 0 && us <= W - 1;
      }
  }
  for (auto dtype : {at::kDouble, at::kFloat}) {
    auto o = f64(dev()).dtype(dtype);
    auto [c, z, ok] = forward_op().call(depth.to(o), at::linalg_inv(K).to(o), T.to(o), K.to(o), 1e-3);
    const double tol = dtype == at::kDouble ? 1e-12 : 1e-5;
    EXPECT_EQ(c.scalar_type(), dtype);
    EXPECT_TRUE(all_close(c, coords, 0, tol)) << dtype;
    EXPECT_TRUE(all_close(z, depth, 0, tol)) << dtype;
    // Rows 0 and H-1 map to v' = v exactly on the border, where rounding
    // decides; there valid must agree with the coordinates returned.
    const auto inner = at::indexing::Slice(1, H - 1);
    EXPECT_TRUE(ok.cpu()
                    .index({at::indexing::Ellipsis, inner, at::indexing::Slice()})
                    .equal(valid.index({at::indexing::Ellipsis, inner, at::indexing::Slice()})))
        << dtype;
    const auto cc = c.cpu().to(at::kDouble);
    const auto inside =
        (cc.select(3, 0) >= 0) & (cc.select(3, 0) <= W - 1) & (cc.select(3, 1) >= 0) & (cc.select(3, 1) <= H - 1);
    EXPECT_TRUE(ok.cpu().squeeze(1).equal(inside)) << dtype;
  }
  EXPECT_EQ(valid.sum().item<int64_t>(), 5 * 5 + 5 * 5);  // the shift drops two columns per camera
}

TEST_P(Reproject, HalfTurnPutsEveryPointBehindTheCamera) {
  // 180 degrees about y: (x, y, z) -> (-x, y, -z). No projection anywhere;
  // z_src = -D stays defined and differentiable: dz_src/dD = -r_z = -1.
  const int H = 4, W = 5;
  const double w[3] = {0, M_PI, 0}, t[3] = {0, 0, 0};
  auto K = at::cat({articu_test::intrinsics(40, 44, 2.2, 1.6), articu_test::intrinsics(30, 31, 1.9, 1.4)}).to(dev());
  auto T = at::cat({articu_test::pose(w, t), articu_test::pose(w, t)}).to(dev());
  at::manual_seed(1);
  auto depth = (1 + 4 * at::rand({2, 1, H, W}, f64(dev()))).requires_grad_(true);
  auto [coords, z_src, valid] = articu::reproject(depth, at::linalg_inv(K), T, K);
  EXPECT_FALSE(valid.any().item<bool>());
  EXPECT_TRUE(all_close(coords, at::full({2, H, W, 2}, -1.0, at::kDouble), 0, 0));
  EXPECT_TRUE(all_close(z_src, -depth, 0, 1e-12));
  const auto wc = at::randn({2, H, W, 2}, f64(dev())), wz = at::randn({2, 1, H, W}, f64(dev()));
  ((coords * wc).sum() + (z_src * wz).sum()).backward();
  EXPECT_TRUE(all_close(depth.grad(), -wz, 0, 1e-12));
}

TEST_P(Reproject, UnusableDepthHasNoProjectionAndNoGradient) {
  const int H = 3, W = 4;
  // Moving back along z contracts the image towards the principal point, so
  // every usable pixel stays inside.
  const double w[3] = {0, 0, 0}, t[3] = {0, 0, 0.05};
  auto K = at::cat({articu_test::intrinsics(10, 10, 1.5, 1), articu_test::intrinsics(12, 9, 1.5, 1)}).to(dev());
  auto T = at::cat({articu_test::pose(w, t), articu_test::pose(w, t)}).to(dev());
  auto depth = at::full({2, 1, H, W}, 5.0, f64(dev()));
  const double nan = std::numeric_limits<double>::quiet_NaN(), inf = std::numeric_limits<double>::infinity();
  const double bad[4] = {0.0, -1.0, nan, inf};
  for (int i = 0; i < 4; ++i) depth[i / 2][0][1][1 + 2 * (i % 2)] = bad[i];
  auto d = depth.requires_grad_(true);
  auto [coords, z_src, valid] = articu::reproject(d, at::linalg_inv(K), T, K);
  ((coords * coords).sum() + z_src.sum()).backward();
  for (int i = 0; i < 4; ++i) {
    const int b = i / 2, u = 1 + 2 * (i % 2);
    EXPECT_EQ(z_src[b][0][1][u].item<double>(), 0.0) << bad[i];
    EXPECT_EQ(coords[b][1][u][0].item<double>(), -1.0) << bad[i];
    EXPECT_EQ(coords[b][1][u][1].item<double>(), -1.0) << bad[i];
    EXPECT_FALSE(valid[b][0][1][u].item<bool>()) << bad[i];
    EXPECT_EQ(d.grad()[b][0][1][u].item<double>(), 0.0) << bad[i];
  }
  EXPECT_TRUE(at::isfinite(coords).all().item<bool>());
  EXPECT_TRUE(at::isfinite(d.grad()).all().item<bool>());
  EXPECT_EQ(valid.sum().item<int64_t>(), 2 * H * W - 4);
}

TEST_P(Reproject, GradientsMatchFiniteDifferences) {
  // A general motion and two different cameras; every point stays well in
  // front of the source camera, so coords and z_src are smooth everywhere.
  const int H = 4, W = 6;
  const double w0[3] = {0.05, -0.08, 0.03}, t0[3] = {0.2, -0.1, 0.05};
  const double w1[3] = {-0.1, 0.04, 0.12}, t1[3] = {-0.15, 0.3, -0.2};
  auto K_tgt = at::cat({articu_test::intrinsics(40, 44, 3.2, 2.1), articu_test::intrinsics(30, 33, 2.4, 1.3, 0.4)});
  auto K_src = at::cat({articu_test::intrinsics(38, 41, 3.0, 2.4, 0.3), articu_test::intrinsics(35, 30, 2.0, 1.0)});
  auto depth = at::empty({2, 1, H, W}, at::kDouble);
  for (int b = 0; b < 2; ++b)
    for (int v = 0; v < H; ++v)
      for (int u = 0; u < W; ++u) depth[b][0][v][u] = 2.5 + b + 0.4 * std::sin(0.8 * u + v) + 0.05 * v;
  depth = depth.to(dev());
  auto K_tgt_inv = at::linalg_inv(K_tgt).contiguous().to(dev()),
       src_T_tgt = at::cat({articu_test::pose(w0, t0), articu_test::pose(w1, t1)}).to(dev());
  K_src = K_src.to(dev());
  at::manual_seed(2);
  const auto wc = at::randn({2, H, W, 2}, f64(dev())), wz = at::randn({2, 1, H, W}, f64(dev()));
  auto loss_of = [&](const at::Tensor& d, const at::Tensor& ki, const at::Tensor& T, const at::Tensor& ks) {
    auto [coords, z_src, valid] = articu::reproject(d, ki, T, ks);
    return (coords * wc).sum() + (z_src * wz).sum();
  };
  auto loss = [&] { return loss_of(depth, K_tgt_inv, src_T_tgt, K_src).item<double>(); };
  {  // every coordinate is defined, so the check covers the whole image
    auto [coords, z_src, valid] = articu::reproject(depth, K_tgt_inv, src_T_tgt, K_src);
    ASSERT_TRUE((coords != -1.0).all().item<bool>());
    ASSERT_TRUE((z_src > 0.5).all().item<bool>());
  }
  const at::Tensor fd[4] = {
      articu_test::central_difference(loss, depth, 1e-6), articu_test::central_difference(loss, K_tgt_inv, 1e-7),
      articu_test::central_difference(loss, src_T_tgt, 1e-7), articu_test::central_difference(loss, K_src, 1e-6)};
  at::Tensor in[4] = {depth.clone(), K_tgt_inv.clone(), src_T_tgt.clone(), K_src.clone()};
  for (auto& x : in) x.requires_grad_(true);
  loss_of(in[0], in[1], in[2], in[3]).backward();
  const char* names[4] = {"depth", "K_tgt_inv", "src_T_tgt", "K_src"};
  for (int i = 0; i < 4; ++i) {
    const double scale = fd[i].abs().max().item<double>();
    ASSERT_GT(scale, 1e-2) << names[i];
    auto got = in[i].grad(), want = fd[i];
    if (i == 2) {  // the pose's last row is never read: zero gradient, by contract
      EXPECT_TRUE(all_close(got.narrow(1, 3, 1), at::zeros({2, 1, 4}, at::kDouble), 0, 0));
      got = got.narrow(1, 0, 3), want = want.narrow(1, 0, 3);
    }
    EXPECT_TRUE(all_close(got, want, 1e-6, 1e-6 * (1 + scale))) << "grad " << names[i];
  }
}

TEST_P(Reproject, RejectsBadArguments) {
  auto K = at::cat({articu_test::intrinsics(10, 10, 1, 1), articu_test::intrinsics(10, 10, 1, 1)}).to(dev());
  auto T = at::eye(4, f64(dev())).expand({2, 4, 4}).contiguous();
  auto depth = at::ones({2, 1, 3, 3}, f64(dev()));
  EXPECT_THROW(articu::reproject(depth, K, T.narrow(1, 0, 3), K), c10::Error);  // (B, 3, 4) pose
  EXPECT_THROW(articu::reproject(depth, K, T, K, -1.0), c10::Error);            // eps < 0
  EXPECT_THROW(articu::reproject(depth.to(at::kHalf), K.to(at::kHalf), T.to(at::kHalf), K.to(at::kHalf)),
               c10::Error);  // half precision coordinates
}

INSTANTIATE_TEST_SUITE_P(Devices, Reproject, testing::ValuesIn(articu_test::devices()), articu_test::device_name);

}  // namespace
