// articu::icp_point_to_plane and articu::estimate_normals from C++, through
// the dispatcher: recovery of known transforms on a scene of planes and a box
// built here, fitness and RMSE against brute-force nearest neighbours, normals
// of a plane and a line, and the argument checks.
#include "test_util.h"

#include <articu/ops.h>

#include <ATen/core/dispatch/Dispatcher.h>

#include <cmath>
#include <string>
#include <tuple>
#include <vector>

namespace {

using articu_test::all_close;

using Icp = articu::IcpOutputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, double, int64_t, double, double,
                               c10::string_view, double, double, int64_t, const std::optional<at::Tensor>&, double,
                               double);

c10::TypedOperatorHandle<Icp> icp_op() {
  return c10::Dispatcher::singleton().findSchemaOrThrow("articu::icp_point_to_plane", "").typed<Icp>();
}

// Points on a regular grid of `step` over a rectangle: origin + a u + b v, u, v in [0, 1].
void add_patch(std::vector<double>& p, const double o[3], const double a[3], const double b[3], double step,
               double offset) {
  const double la = std::sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]);
  const double lb = std::sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2]);
  for (double s = offset; s <= la; s += step)
    for (double t = offset; t <= lb; t += step)
      for (int k = 0; k < 3; ++k) p.push_back(o[k] + a[k] * s / la + b[k] * t / lb);
}

// A corner of a yard: ground (z = 0), two walls (x = 8, y = 6) and a 1 x 2 x 1.5 m
// box on the ground, sampled every `step` metres starting `offset` into each face.
// Together they pin all six degrees of freedom. (N, 3) float64.
at::Tensor yard(double step, double offset) {
  std::vector<double> p;
  const double ground_o[3] = {-8, -6, 0}, ground_a[3] = {16, 0, 0}, ground_b[3] = {0, 12, 0};
  const double wx_o[3] = {8, -6, 0}, wx_a[3] = {0, 12, 0}, up[3] = {0, 0, 4};
  const double wy_o[3] = {-8, 6, 0}, wy_a[3] = {16, 0, 0};
  add_patch(p, ground_o, ground_a, ground_b, step, offset);
  add_patch(p, wx_o, wx_a, up, step, offset);
  add_patch(p, wy_o, wy_a, up, step, offset);
  // The box's four sides and top: x in [2, 3], y in [-3, -1], z in [0, 1.5].
  const double h[3] = {0, 0, 1.5}, dx[3] = {1, 0, 0}, dy[3] = {0, 2, 0};
  const double s0[3] = {2, -3, 0}, s1[3] = {2, -1, 0}, s2[3] = {3, -3, 0}, top[3] = {2, -3, 1.5};
  add_patch(p, s0, dx, h, step, offset);
  add_patch(p, s1, dx, h, step, offset);
  add_patch(p, s0, dy, h, step, offset);
  add_patch(p, s2, dy, h, step, offset);
  add_patch(p, top, dx, dy, step, offset);
  return at::tensor(p, at::kDouble).view({-1, 3});
}

at::Tensor transform(const at::Tensor& T, const at::Tensor& pts) {
  return at::matmul(pts, T.narrow(0, 0, 3).narrow(1, 0, 3).t()) + T.narrow(0, 0, 3).select(1, 3);
}

// (rotation error in degrees, translation error in metres) of T against truth.
std::pair<double, double> pose_error(const at::Tensor& truth, const at::Tensor& T) {
  const auto E = at::matmul(at::linalg_inv(truth), T);
  const double c = std::max(-1.0, std::min(1.0, (E.narrow(0, 0, 3).narrow(1, 0, 3).trace().item<double>() - 1) / 2));
  return {std::acos(c) * 180.0 / M_PI, E.narrow(0, 0, 3).select(1, 3).norm().item<double>()};
}

at::Tensor truth() {
  const double w[3] = {0.03, -0.02, 0.12}, t[3] = {0.4, -0.25, 0.1};  // 7.3 deg, 0.48 m
  return articu_test::pose(w, t)[0];
}

TEST(Icp, RecoversAKnownTransformOfTheSameSamples) {
  // Source = the target's own points moved by truth^-1: the exact minimum is truth, with
  // every point matched to itself (fitness 1, RMSE 0).
  const auto target = yard(0.25, 0.0);
  const auto T = truth();
  const auto source = transform(at::linalg_inv(T), target);
  auto [out, fitness, rmse, iterations] = icp_op().call(source, target, at::eye(4, at::kDouble), 1.0, 60, 1e-12, 1e-12,
                                                        "tukey", 0.0, 0.0, 30, std::nullopt, 0.002, 2.0);
  EXPECT_EQ(out.scalar_type(), at::kDouble);
  EXPECT_TRUE(all_close(out, T, 0, 1e-9));
  EXPECT_DOUBLE_EQ(fitness, 1.0);
  EXPECT_LT(rmse, 1e-9);
  EXPECT_GT(iterations, 0);
  EXPECT_LE(iterations, 60);
}

TEST(Icp, RecoversAKnownTransformWithPartialOverlapAndOutliers) {
  // Independent samples (the grid shifted by a quarter step: every sample is 7 cm from
  // the target's nearest), the source cut to x + y < 6 (part of each wall, ~80% of the
  // target) and 10% uniform outliers; coarse to fine through the C++ API.
  const auto target = yard(0.2, 0.0);
  const auto T = truth();
  auto moved = yard(0.2, 0.05);
  moved = moved.index({moved.select(1, 0) + moved.select(1, 1) < 6.0});
  at::manual_seed(7);
  const int64_t n_out = moved.size(0) / 9;
  const auto lo = at::tensor({-8.0, -6.0, 0.0}, at::kDouble), hi = at::tensor({8.0, 6.0, 4.0}, at::kDouble);
  const auto outliers = lo + (hi - lo) * at::rand({n_out, 3}, at::kDouble);
  const auto source = transform(at::linalg_inv(T), at::cat({moved, outliers}));
  at::Tensor est = at::eye(4, at::kDouble);
  double fitness = 0;
  for (double gate : {1.0, 0.3, 0.1}) {
    auto out = articu::icp_point_to_plane(source, target, est, gate, 40);
    est = std::get<0>(out);
    fitness = std::get<1>(out);
  }
  const auto [rot, trans] = pose_error(T, est);
  // Planes sampled independently are still the same planes: only points whose nearest
  // target point lies on another face (edges of the box and walls) bias the answer.
  EXPECT_LT(rot, 0.01);
  EXPECT_LT(trans, 1e-3);
  // Every inlier has a target point within 0.1 m, few outliers do (~4% of the volume).
  const double inliers = double(moved.size(0)) / source.size(0);
  EXPECT_GT(fitness, 0.98 * inliers);
  EXPECT_LT(fitness, inliers + 0.05);
}

TEST(Icp, FitnessAndRmseMatchBruteForceNearestNeighbours) {
  const auto target = yard(0.5, 0.0);
  const double w[3] = {0.0, 0.01, 0.05}, t[3] = {0.2, 0.1, 0.0};
  auto source = transform(articu_test::pose(w, t)[0], yard(0.5, 0.2));
  const double gate = 0.3;
  auto [out, fitness, rmse, iterations] = icp_op().call(source, target, at::eye(4, at::kDouble), gate, 5, 1e-6, 1e-6,
                                                        "huber", 0.05, 0.0, 10, std::nullopt, 0.002, 2.0);
  // Fitness and RMSE are reported at the returned transform.
  const auto d = at::cdist(transform(out, source), target).amin(1);
  const auto inl = d <= gate;
  EXPECT_NEAR(fitness, inl.to(at::kDouble).mean().item<double>(), 1e-12);
  EXPECT_NEAR(rmse, d.index({inl}).pow(2).mean().sqrt().item<double>(), 1e-9 * rmse);
  EXPECT_GT(fitness, 0.5);
  EXPECT_LE(rmse, gate);
  EXPECT_GT(iterations, 0);
}

TEST(Icp, TrimmingAndEveryKernelRecoverTheTransform) {
  // The same samples moved (their exact minimum is the truth) with a third of the source
  // (every third point) replaced by uniform outliers: each kernel, and trimming, still ends at the truth.
  const auto target = yard(0.25, 0.0);
  const auto T = truth();
  at::manual_seed(3);
  auto moved = target.clone();
  const auto every_third = at::arange(0, moved.size(0), 3, at::kLong);
  const auto lo = at::tensor({-8.0, -6.0, 0.0}, at::kDouble), hi = at::tensor({8.0, 6.0, 4.0}, at::kDouble);
  moved.index_put_({every_third}, lo + (hi - lo) * at::rand({every_third.size(0), 3}, at::kDouble));
  const auto source = transform(at::linalg_inv(T), moved);
  struct Setting {
    const char* kernel;
    double scale, trim;
  };
  // Huber and Cauchy at a tenth of the first gate take the start's large residuals at
  // reduced weight: they need the finer gates and more iterations.
  for (const auto& s : {Setting{"none", 0.0, 0.35}, Setting{"huber", 0.1, 0.0}, Setting{"cauchy", 0.1, 0.0},
                        Setting{"tukey", 0.0, 0.0}}) {
    at::Tensor est = at::eye(4, at::kDouble);
    for (double gate : {1.0, 0.5, 0.1, 0.02})
      est = std::get<0>(icp_op().call(source, target, est, gate, 100, 1e-12, 1e-12, s.kernel, s.scale, s.trim, 30,
                                      std::nullopt, 0.002, 2.0));
    const auto [rot, trans] = pose_error(T, est);
    // Not exact: the few outliers within the last gate of a plane pull by microns.
    EXPECT_LT(rot, 1e-4) << s.kernel;
    EXPECT_LT(trans, 1e-5) << s.kernel;
  }
}

TEST(Icp, ZeroIterationsReturnTheInitialGuessAndItsFitness) {
  const auto target = yard(0.5, 0.0);
  const auto T = truth();
  const auto source = transform(at::linalg_inv(T), target);
  auto [out, fitness, rmse, iterations] =
      icp_op().call(source, target, T, 0.5, 0, 1e-6, 1e-6, "tukey", 0.0, 0.0, 10, std::nullopt, 0.002, 2.0);
  EXPECT_TRUE(all_close(out, T, 0, 1e-12));
  EXPECT_EQ(iterations, 0);
  EXPECT_DOUBLE_EQ(fitness, 1.0);
  EXPECT_LT(rmse, 1e-9);
}

TEST(EstimateNormals, PlaneAndLine) {
  // A tilted plane: every normal is +-n. A line: no plane, zero normals.
  const auto plane = yard(0.5, 0.0).narrow(0, 0, 200);  // ground rows only
  const auto R =
      articu_test::pose(std::array<double, 3>{0.3, -0.2, 0.5}.data(), std::array<double, 3>{1, 2, 3}.data())[0];
  const auto N = articu::estimate_normals(transform(R, plane), 12);
  const auto n = R.narrow(0, 0, 3).select(1, 2);  // the ground's normal z, rotated
  EXPECT_TRUE(all_close(at::matmul(N, n).abs(), at::ones({plane.size(0)}, at::kDouble), 0, 1e-9));
  const auto line = at::linspace(0, 1, 30, at::kDouble).unsqueeze(1) * at::tensor({1.0, 2.0, 3.0}, at::kDouble);
  EXPECT_EQ(articu::estimate_normals(line, 5).abs().max().item<double>(), 0.0);
}

TEST(EstimateNormals, PlaneTestZeroesOnlyNeighbourhoodsThatStraddleFaces) {
  // Noise-free, a neighbourhood within one face of the yard is exactly planar (RMS ~0) and
  // keeps its normal under the plane test (2 mm floor); only neighbourhoods spanning two
  // faces may lose it, and most of those do (a point of the other face sits >= 0.5 m off
  // the plane). The yard's faces are axis planes, so "within one face" is: some coordinate
  // is the same for the point and all its k nearest neighbours (brute force). Grid ties at
  // the k-th distance: "may lose" counts every tied point, "must mostly lose" none.
  const int64_t knn = 12;
  const auto pts = yard(0.5, 0.0);
  const auto plain = articu::estimate_normals(pts, knn);
  const auto tested = articu::estimate_normals(pts, knn, 0.0, 0.002, 2.0);
  const auto D = at::cdist(pts, pts);
  const auto dk = std::get<0>(D.topk(knn, 1, /*largest=*/false)).select(1, knn - 1).unsqueeze(1);
  auto straddles = [&](const at::Tensor& member) {  // member (N, N): neighbourhoods
    at::Tensor planar = at::zeros({pts.size(0)}, at::kBool);
    for (int64_t a = 0; a < 3; ++a) {
      const auto c = pts.select(1, a);
      const auto off = (c.unsqueeze(0) - c.unsqueeze(1)).abs() * member.to(at::kDouble);
      planar = planar | (off.amax(1) < 1e-9);
    }
    return ~planar;
  };
  const auto may = straddles(D <= dk + 1e-9), must = straddles(D < dk - 1e-9);
  const auto zeroed = tested.abs().sum(1) == 0;
  EXPECT_GT(zeroed.sum().item<int64_t>(), 0);
  EXPECT_EQ((zeroed & ~may).sum().item<int64_t>(), 0);
  EXPECT_GE((zeroed & must).sum().item<int64_t>(), must.sum().item<int64_t>() / 2);
  EXPECT_TRUE(at::equal(tested.index({~zeroed}), plain.index({~zeroed})));  // kept normals: the untested ones
}

// c10::Error whose message contains `needle`.
testing::AssertionResult throws_with(const std::function<void()>& f, const std::string& needle) {
  try {
    f();
  } catch (const c10::Error& e) {
    const std::string msg = e.what_without_backtrace();
    if (msg.find(needle) != std::string::npos) return testing::AssertionSuccess();
    return testing::AssertionFailure() << "message '" << msg << "' lacks '" << needle << "'";
  }
  return testing::AssertionFailure() << "no c10::Error thrown (expected '" << needle << "')";
}

TEST(Icp, BadInputGivesClearErrors) {
  const auto pts = at::rand({50, 3}, at::kDouble);
  const auto I = at::eye(4, at::kDouble);
  auto call = [&](const at::Tensor& s, const at::Tensor& t, const at::Tensor& init, double gate = 0.5,
                  const char* kernel = "tukey", double trim = 0.0, int64_t knn = 30,
                  const std::optional<at::Tensor>& normals = std::nullopt) {
    return [=] { icp_op().call(s, t, init, gate, 30, 1e-6, 1e-6, kernel, 0.0, trim, knn, normals, 0.002, 2.0); };
  };
  EXPECT_TRUE(throws_with(call(pts.narrow(1, 0, 2), pts, I), "argument 'source' must have shape (N, 3), got [50, 2]"));
  EXPECT_TRUE(throws_with(call(pts, pts.to(at::kInt), I), "argument 'target' must be float32 or float64"));
  EXPECT_TRUE(throws_with(call(pts, pts, at::eye(3, at::kDouble)), "'init_target_T_source' must have shape (4, 4)"));
  EXPECT_TRUE(throws_with(call(pts, pts, 2 * I), "must be a rigid transform"));
  EXPECT_TRUE(throws_with(call(pts, pts, I, 0.0), "'max_correspondence_distance' must be a positive distance"));
  EXPECT_TRUE(throws_with(call(pts, pts, I, 0.5, "welsch"), "'robust_kernel' must be one of"));
  EXPECT_TRUE(throws_with(call(pts, pts, I, 0.5, "tukey", 1.0), "'trim_fraction' must be in [0, 1)"));
  EXPECT_TRUE(throws_with(call(pts, pts, I, 0.5, "tukey", 0.0, 2), "'normal_knn' must be in [3, 50"));
  EXPECT_TRUE(throws_with(call(pts, pts, I, 0.5, "tukey", 0.0, 30, pts.narrow(0, 0, 10)),
                          "'target_normals' must have shape (M, 3) with M = 50"));
  EXPECT_TRUE(throws_with(call(pts, pts.narrow(0, 0, 2), I), "'target' needs at least 3 points"));
  EXPECT_TRUE(throws_with([&] { articu::estimate_normals(pts, 100); }, "estimate_normals: argument 'knn' must be in"));
  EXPECT_TRUE(throws_with(
      [&] { articu::icp_point_to_plane(pts, pts, I, 0.5, 30, 1e-6, 1e-6, "tukey", 0.0, 0.0, 30, std::nullopt, -1.0); },
      "argument 'max_plane_rms' must be a distance >= 0"));
  EXPECT_TRUE(throws_with([&] { articu::estimate_normals(pts, 10, 0.0, 0.0, -2.0); },
                          "argument 'plane_rms_factor' must be >= 0"));
}

}  // namespace
