// articu::depth_consistency, articu::normal_consistency and their pair
// articu::spatial_consistency from C++ (dispatcher API and C++ autograd): SDC of a
// plane fronto-parallel to the target is zero with the true depths and pose and its
// gradients match central differences of the op itself; SNC of an oblique plane is
// zero with the true rotation and positive with a wrong one. The GPU's two-pass tile
// backward of rows with MVRC pairs, run on the CPU, equals the CPU's backward.
#include "test_util.h"

#include <articu/cpu_exec.h>
#include <articu/geometric_consistency.h>
#include <articu/geometric_consistency_host.h>
#include <articu/ops.h>

#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/autograd.h>

#include <cmath>
#include <string>
#include <type_traits>
#include <vector>

namespace {

using articu_test::all_close;
using articu_test::f64;
namespace cs = articu::consistency;

class GeometricConsistency : public testing::TestWithParam<c10::DeviceType> {
 protected:
  void SetUp() override { ARTICU_SKIP_IF_UNAVAILABLE(GetParam()); }
  c10::Device dev() const { return GetParam(); }
};

constexpr int H = 12, W = 16;

// z-depth of the plane n . X = d seen by a camera with pose cam_T_ref (ref = target camera).
at::Tensor plane_depth(const at::Tensor& K, const at::Tensor& cam_T_ref, const double n[3], double d) {
  const auto ref_T_cam = at::linalg_inv(cam_T_ref[0]);
  const auto K_inv = at::linalg_inv(K[0]);
  auto depth = at::empty({1, 1, H, W}, at::kDouble);
  const auto nv = at::tensor({n[0], n[1], n[2]}, at::kDouble);
  const auto R = ref_T_cam.slice(0, 0, 3).slice(1, 0, 3), c = ref_T_cam.slice(0, 0, 3).select(1, 3);
  for (int v = 0; v < H; ++v)
    for (int u = 0; u < W; ++u) {
      const auto ray = R.matmul(K_inv.matmul(at::tensor({double(u), double(v), 1.0}, at::kDouble)));
      depth[0][0][v][u] = (d - nv.dot(c).item<double>()) / nv.dot(ray).item<double>();
    }
  return depth;
}

struct Scene {
  at::Tensor K, T, d_tgt, d_src, contexts, groups, mvrc;
};

Scene two_views(const double n[3], double d) {
  Scene s;
  s.K = articu_test::intrinsics(14.0, 14.0, 7.6, 5.4);
  const double w[3] = {0.05, 0.3, 0.02}, t[3] = {-0.5, 0.04, 0.1};
  s.T = articu_test::pose(w, t);
  s.d_tgt = plane_depth(s.K, at::eye(4, at::kDouble).unsqueeze(0), n, d);
  s.d_src = plane_depth(s.K, s.T, n, d);
  s.contexts = at::zeros({1, 3}, at::kLong);
  s.groups = at::zeros({1, 3}, at::kLong);
  s.mvrc = at::zeros({0, 3}, at::kLong);
  return s;
}

TEST_P(GeometricConsistency, DepthConsistencyOfAPlaneIsZeroAndItsGradientsMatchDifferences) {
  const double n[3] = {0, 0, 1};
  const auto s = two_views(n, 6.0);
  const auto o = f64(dev());
  auto d_tgt = s.d_tgt.to(o).requires_grad_(), d_src = s.d_src.to(o), T = s.T.to(o).requires_grad_();
  const auto K = s.K.to(o), K_inv = at::linalg_inv(s.K).to(o), ctx = s.contexts.to(dev()), grp = s.groups.to(dev());
  auto [loss, valid, sel] = articu::depth_consistency(d_tgt, d_src, ctx, T, K, K_inv, s.mvrc.to(dev()), grp);
  ASSERT_GT(valid.sum().item<int64_t>(), H * W / 4);
  EXPECT_LT(loss.abs().max().item<double>(), 1e-9);
  // Away from the optimum (|.| is not differentiable at 0): a scaled target depth.
  const auto weights = at::rand({1, 1, H, W}, o);
  auto scaled = (s.d_tgt * 1.1).to(o).contiguous().requires_grad_();
  auto total = [&](const at::Tensor& depth, const at::Tensor& pose) {
    return (std::get<0>(articu::depth_consistency(depth, d_src, ctx, pose, K, K_inv, s.mvrc.to(dev()), grp)) * weights)
        .sum();
  };
  const auto grads = torch::autograd::grad({total(scaled, T)}, {scaled, T});
  auto depth_probe = scaled.detach().clone(), pose_probe = T.detach().clone();
  const auto fd_depth =
      articu_test::central_difference([&] { return total(depth_probe, T.detach()).item<double>(); }, depth_probe, 1e-6);
  const auto fd_pose = articu_test::central_difference(
      [&] { return total(scaled.detach(), pose_probe).item<double>(); }, pose_probe, 1e-7);
  EXPECT_TRUE(all_close(grads[0], fd_depth, 1e-4, 1e-7));
  EXPECT_TRUE(all_close(grads[1].slice(1, 0, 3), fd_pose.slice(1, 0, 3), 1e-4, 1e-6));
}

// The source-visibility options: the true plane is visible; a target depth 1.5x too far is
// occluded by the source's own surface, 0.5x seen through; a cleared taps mask leaves nothing.
TEST_P(GeometricConsistency, DepthConsistencyVisibilityOptionsMaskWhatTheSourceCannotSee) {
  const double n[3] = {0, 0, 1};
  const auto s = two_views(n, 6.0);
  const auto o = f64(dev());
  const auto d_src = s.d_src.to(o), T = s.T.to(o), K = s.K.to(o), K_inv = at::linalg_inv(s.K).to(o);
  const auto ctx = s.contexts.to(dev()), grp = s.groups.to(dev()), mvrc = s.mvrc.to(dev());
  const auto taps = at::ones({1, 1, H, W}, at::TensorOptions().dtype(at::kBool).device(dev()));
  auto count = [&](double scale, const at::Tensor& taps_mask, std::optional<double> near, std::optional<double> far) {
    const auto d_tgt = (s.d_tgt * scale).to(o);
    return std::get<1>(articu::depth_consistency(d_tgt, d_src, ctx, T, K, K_inv, mvrc, grp, std::nullopt, std::nullopt,
                                                 1e-3, false, std::nullopt, taps_mask, near, far))
        .sum()
        .item<int64_t>();
  };
  const auto plain = count(1.0, at::Tensor(), std::nullopt, std::nullopt);
  ASSERT_GT(plain, H * W / 4);
  EXPECT_EQ(count(1.0, taps, 0.05, 0.3), plain);
  EXPECT_GT(count(1.5, at::Tensor(), std::nullopt, std::nullopt), H * W / 8);
  EXPECT_EQ(count(1.5, at::Tensor(), 0.05, std::nullopt), 0);
  EXPECT_GT(count(0.5, at::Tensor(), std::nullopt, std::nullopt), H * W / 8);
  EXPECT_EQ(count(0.5, at::Tensor(), std::nullopt, 0.3), 0);
  EXPECT_EQ(count(1.0, at::zeros_like(taps), std::nullopt, std::nullopt), 0);
}

TEST_P(GeometricConsistency, NormalConsistencyOfAPlaneIsZeroWithTheTrueRotationOnly) {
  const double n[3] = {0.3 / 1.0, -0.8, 0.5};
  const double norm = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
  const double unit[3] = {n[0] / norm, n[1] / norm, n[2] / norm};
  const auto s = two_views(unit, 3.0);
  const auto o = f64(dev());
  const auto K = s.K.to(o), K_inv = at::linalg_inv(s.K).to(o);
  const auto n_tgt = articu::depth_to_normals(s.d_tgt.to(o), K_inv),
             n_src = articu::depth_to_normals(s.d_src.to(o), K_inv);
  auto run = [&](const at::Tensor& T) {
    return articu::normal_consistency(n_tgt, s.d_tgt.to(o), n_src, s.contexts.to(dev()), T, K, K_inv, s.mvrc.to(dev()),
                                      s.groups.to(dev()));
  };
  auto [loss, valid, sel] = run(s.T.to(o));
  ASSERT_GT(valid.sum().item<int64_t>(), H * W / 4);
  EXPECT_LT(loss.abs().max().item<double>(), 1e-9);
  const double w[3] = {0.0, 0.1, 0.0}, zero[3] = {0, 0, 0};
  const auto wrong = articu_test::pose(w, zero).matmul(s.T).to(o);
  auto [loss2, valid2, sel2] = run(wrong);
  EXPECT_GT((loss2.sum() / valid2.sum().clamp_min(1)).item<double>(), 1e-3);
}

TEST_P(GeometricConsistency, APrebuiltPlanGivesTheResultsOfThePlanBuiltPerCall) {
  const double n[3] = {0, 0, 1};
  const auto s = two_views(n, 6.0);
  const auto o = f64(dev());
  const auto K = s.K.to(o), K_inv = at::linalg_inv(s.K).to(o), d_tgt = s.d_tgt.to(o), d_src = s.d_src.to(o);
  const auto ctx = s.contexts.to(dev()), mvrc = s.mvrc.to(dev()), grp = s.groups.to(dev());
  const auto plan = articu::context_plan(ctx, mvrc, grp, 1, 1, /*allow_automask=*/false);
  EXPECT_EQ(plan.scalar_type(), at::kInt);
  EXPECT_EQ(plan.device(), ctx.device());
  const auto per_call = articu::depth_consistency(d_tgt, d_src, ctx, s.T.to(o), K, K_inv, mvrc, grp);
  const auto prebuilt = articu::depth_consistency(d_tgt, d_src, ctx, s.T.to(o), K, K_inv, mvrc, grp, std::nullopt,
                                                  std::nullopt, 1e-3, false, plan);
  ASSERT_GT(std::get<1>(per_call).sum().item<int64_t>(), 0);
  EXPECT_TRUE(at::equal(std::get<0>(per_call), std::get<0>(prebuilt)));
  EXPECT_TRUE(at::equal(std::get<1>(per_call), std::get<1>(prebuilt)));
  EXPECT_TRUE(at::equal(std::get<2>(per_call), std::get<2>(prebuilt)));
}

// The one-pass pair from C++: each field's outputs equal its own op's, on a plane seen
// with a wrong rotation (both losses positive), and the pair's gradients reach the pose.
TEST_P(GeometricConsistency, SpatialConsistencyEqualsBothOpsFromCpp) {
  const double n[3] = {0.3, -0.8, 0.5};
  const auto s = two_views(n, 3.0);
  const auto o = f64(dev());
  const auto K = s.K.to(o), K_inv = at::linalg_inv(s.K).to(o), d_tgt = s.d_tgt.to(o), d_src = s.d_src.to(o);
  const auto n_tgt = articu::depth_to_normals(d_tgt, K_inv), n_src = articu::depth_to_normals(d_src, K_inv);
  const auto ctx = s.contexts.to(dev()), mvrc = s.mvrc.to(dev()), grp = s.groups.to(dev());
  const double w[3] = {0.0, 0.05, 0.0}, zero[3] = {0, 0, 0};
  const auto T = articu_test::pose(w, zero).matmul(s.T).to(o).requires_grad_();
  const auto pair = articu::spatial_consistency(d_tgt, d_src, n_tgt, n_src, ctx, T, K, K_inv, mvrc, grp);
  const auto depth = articu::depth_consistency(d_tgt, d_src, ctx, T, K, K_inv, mvrc, grp);
  const auto normal = articu::normal_consistency(n_tgt, d_tgt, n_src, ctx, T, K, K_inv, mvrc, grp);
  ASSERT_GT(std::get<1>(pair).sum().item<int64_t>(), H * W / 8);
  EXPECT_GT(std::get<0>(pair).sum().item<double>(), 0.0);
  EXPECT_GT(std::get<3>(pair).sum().item<double>(), 0.0);
  EXPECT_TRUE(at::equal(std::get<0>(pair), std::get<0>(depth)));
  EXPECT_TRUE(at::equal(std::get<2>(pair), std::get<2>(depth)));
  EXPECT_TRUE(at::equal(std::get<3>(pair), std::get<0>(normal)));
  EXPECT_TRUE(at::equal(std::get<5>(pair), std::get<2>(normal)));
  const auto g_pair = torch::autograd::grad({std::get<0>(pair).sum() + std::get<3>(pair).sum()}, {T});
  const auto g_apart = torch::autograd::grad({std::get<0>(depth).sum() + std::get<0>(normal).sum()}, {T});
  EXPECT_GT(g_pair[0].abs().sum().item<double>(), 0.0);
  EXPECT_TRUE(all_close(g_pair[0], g_apart[0], 1e-9, 1e-11));
}

// Both schemas share one implementation, which checks the kind it is given.
TEST(ConsistencyKind, TheSharedImplementationRejectsAnUnknownKind) {
  const double n[3] = {0, 0, 1};
  const auto s = two_views(n, 6.0);
  const auto K_inv = at::linalg_inv(s.K);
  try {
    articu::detail::consistency_inputs(2, s.d_tgt, std::nullopt, s.d_src, s.contexts, s.T, s.K, K_inv, s.mvrc, s.groups,
                                       std::nullopt, std::nullopt, 1e-3, std::nullopt);
    FAIL() << "kind 2 was accepted";
  } catch (const c10::Error& e) {
    EXPECT_NE(std::string(e.what()).find("'kind' must be 0 (depth) or 1 (normal)"), std::string::npos) << e.what();
  }
}

// The GPU's backward of rows with MVRC pairs runs in two passes over each tile: the
// members against the target, then the MVRC members adding to its outputs. Run
// sequentially over tiles of 256 pixels (the last one clipped), the two passes equal the
// CPU op's backward (one sample per row and pixel, value gradients summed per row) for
// PNC over temporal, spatial mean, spatial-temporal and MVRC groups with masks; and for
// the SDC + SNC pair, the one pass over every member that the CPU runs.
struct TileScene {
  int64_t n_cams = 2, H = 13, W = 70, C = 0;
  at::Tensor depth, pool_depth, normals, pool_normals, K_src, K_inv, target_mask, source_mask;
  articu_test::TwoCameraRows rows;
  TileScene() {
    at::manual_seed(5);
    const auto K = articu_test::intrinsics(40.0, 40.0, 35.0, 6.5)[0];
    depth = articu_test::smooth(n_cams, 1, H, W, 3.0, 12.0);
    pool_depth = articu_test::smooth(3 * n_cams, 1, H, W, 3.0, 12.0);
    pool_depth.slice(0, n_cams, 2 * n_cams).copy_(depth);
    rows = articu_test::two_camera_rows({cs::kMin, 0, 0}, {articu::photometric::kMean, 0, 0}, {cs::kMin, 0, 0});
    C = rows.contexts.size(0);
    K_src = K.expand({C, 3, 3}).contiguous();
    K_inv = at::linalg_inv(K).expand({C, 3, 3}).contiguous();
    normals = articu::depth_to_normals(depth, K_inv.slice(0, 0, n_cams));
    pool_normals = articu::depth_to_normals(pool_depth, K_inv.slice(0, 0, 3 * n_cams));
    target_mask = at::ones({n_cams, 1, H, W}, at::kDouble);
    target_mask.slice(2, 0, 3).slice(3, 0, 9).zero_();
    source_mask = at::rand({3 * n_cams, 1, H, W}) > 0.15;
  }
  int tiles() const { return static_cast<int>((H * W + 255) / 256); }
  // f(target, tile, first pixel, pixels) for every 256-pixel tile of every target, in order.
  template <typename F>
  void for_each_tile(F&& f) const {
    for (int n = 0; n < n_cams; ++n)
      for (int t = 0; t < tiles(); ++t) f(n, t, 256L * t, static_cast<int>(std::min<long>(256, H * W - 256L * t)));
  }
};

// Adds a scattered source gradient (the passes of one test run one after another).
struct AddScatter {
  double* out;
  template <typename T>
  void operator()(long idx, T value) const {
    out[idx] += value;
  }
};

template <cs::Members kWhich>
using MembersOf = std::integral_constant<cs::Members, kWhich>;

TEST(ConsistencyTiles, TwoPassBackwardWithMvrcRowsEqualsTheCpuBackward) {
  const TileScene s;
  const auto& r = s.rows;
  const auto [loss, valid, selection] =
      articu::normal_consistency(s.normals, s.depth, s.pool_normals, r.contexts, r.src_T_tgt, s.K_src, s.K_inv, r.mvrc,
                                 r.groups, s.target_mask, s.source_mask);
  ASSERT_GT(valid.sum().item<int64_t>(), loss.numel() / 4);
  const auto grad_loss = at::rand(loss.sizes(), f64(c10::kCPU)) * valid;
  using Opt = std::optional<at::Tensor>;
  static auto backward =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::_normal_consistency_backward", "")
          .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>(
              const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
              const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
              const at::Tensor&, const Opt&, const Opt&, double, bool, bool, bool, const Opt&)>();
  const auto [want_normals, want_depth, want_source, want_pose] =
      backward.call(grad_loss, selection, s.normals, s.depth, s.pool_normals, r.contexts, r.src_T_tgt, s.K_src, s.K_inv,
                    r.mvrc, r.groups, s.target_mask, s.source_mask, 1e-3, true, true, true, std::nullopt);

  const auto in = articu::detail::consistency_backward_inputs(
      cs::kNormal, grad_loss, selection, s.depth, s.normals, s.pool_normals, r.contexts, r.src_T_tgt, s.K_src, s.K_inv,
      r.mvrc, r.groups, s.target_mask, s.source_mask, 1e-3, std::nullopt);
  const auto data = articu::detail::consistency_data<double>(in);
  const auto plan = articu::detail::plan_view(in.plan);
  const int tiles = s.tiles();
  auto grad_depth = at::zeros_like(s.depth), grad_normals = at::zeros_like(s.normals);
  auto grad_source = at::zeros_like(s.pool_normals);
  auto partials = at::zeros({s.C, tiles, cs::kPoseGrads}, at::kDouble);
  std::vector<double> depth_tile(256), field_tile(3 * 256);
  auto pass = [&](auto which) {
    s.for_each_tile([&](int n, int t, long p0, int count) {
      cs::backward_tile<double, double, decltype(which)::value>(
          articu::CpuExec{}, articu::CpuPoseReduce{}, AddScatter{grad_source.data_ptr<double>()}, data, plan, n, p0,
          count, t, tiles, in.grad_loss.data_ptr<double>(), in.selection.data_ptr<int>(), depth_tile.data(),
          field_tile.data(), grad_depth.data_ptr<double>(), grad_normals.data_ptr<double>(),
          partials.data_ptr<double>());
    });
  };
  pass(MembersOf<cs::Members::kAgainstTarget>{});
  const auto first_pass_depth = grad_depth.clone();
  pass(MembersOf<cs::Members::kMvrc>{});
  const auto got_pose = articu::detail::pose_grad_from_partials(partials, s.C);
  // The MVRC pass matters: without it the depth gradient is off.
  EXPECT_GT((grad_depth - first_pass_depth).abs().max().item<double>(), 1e-3 * want_depth.abs().max().item<double>());
  for (const auto& [got, want, name] :
       {std::tuple<at::Tensor, at::Tensor, const char*>{grad_depth, want_depth, "depth"},
        {grad_normals, want_normals, "target normals"},
        {grad_source, want_source, "source normals"},
        {got_pose, want_pose, "pose"}}) {
    EXPECT_GT(want.abs().sum().item<double>(), 0.0) << name;
    EXPECT_TRUE(all_close(got, want, 1e-12, 1e-12)) << name;
  }
}

TEST(ConsistencyTiles, TwoPassPairBackwardEqualsTheOnePassOverEveryMember) {
  const TileScene s;
  const auto& r = s.rows;
  const auto fwd =
      articu::spatial_consistency(s.depth, s.pool_depth, s.normals, s.pool_normals, r.contexts, r.src_T_tgt, s.K_src,
                                  s.K_inv, r.mvrc, r.groups, s.target_mask, s.source_mask);
  ASSERT_GT(std::get<1>(fwd).sum().item<int64_t>(), std::get<1>(fwd).numel() / 4);
  const auto grad_d = at::rand(std::get<0>(fwd).sizes(), f64(c10::kCPU)) * std::get<1>(fwd);
  const auto grad_n = at::rand(std::get<3>(fwd).sizes(), f64(c10::kCPU)) * std::get<4>(fwd);
  const auto in = articu::detail::spatial_backward_inputs(
      grad_d, std::get<2>(fwd), grad_n, std::get<5>(fwd), s.depth, s.pool_depth, s.normals, s.pool_normals, r.contexts,
      r.src_T_tgt, s.K_src, s.K_inv, r.mvrc, r.groups, s.target_mask, s.source_mask, 1e-3, std::nullopt, {});
  const auto data = articu::detail::pair_data<double>(in);
  const auto plan = articu::detail::plan_view(in.depth.plan);
  const int tiles = s.tiles();
  struct Grads {
    at::Tensor depth, normals, source_depth, source_normals, partials;
  };
  auto run = [&](auto... passes) {
    Grads g{at::zeros_like(s.depth), at::zeros_like(s.normals), at::zeros_like(s.pool_depth),
            at::zeros_like(s.pool_normals), at::zeros({s.C, tiles, cs::kPoseGrads}, at::kDouble)};
    std::vector<double> depth_tile(256), normal_tile(3 * 256);
    auto pass = [&](auto which) {
      s.for_each_tile([&](int n, int t, long p0, int count) {
        cs::backward_tile_pair<double, double, decltype(which)::value>(
            articu::CpuExec{}, articu::CpuPoseReduce{}, AddScatter{g.source_depth.data_ptr<double>()},
            AddScatter{g.source_normals.data_ptr<double>()}, data, plan, n, p0, count, t, tiles,
            in.depth.grad_loss.data_ptr<double>(), in.depth.selection.data_ptr<int>(),
            in.normal.grad_loss.data_ptr<double>(), in.normal.selection.data_ptr<int>(), depth_tile.data(),
            normal_tile.data(), g.depth.data_ptr<double>(), g.normals.data_ptr<double>(),
            g.partials.data_ptr<double>());
      });
    };
    (pass(passes), ...);
    return g;
  };
  const auto want = run(MembersOf<cs::Members::kAll>{});
  const auto got = run(MembersOf<cs::Members::kAgainstTarget>{}, MembersOf<cs::Members::kMvrc>{});
  const auto first = run(MembersOf<cs::Members::kAgainstTarget>{});
  EXPECT_GT((want.depth - first.depth).abs().max().item<double>(), 1e-3 * want.depth.abs().max().item<double>());
  for (const auto& [a, b, name] : {std::tuple<at::Tensor, at::Tensor, const char*>{got.depth, want.depth, "depth"},
                                   {got.normals, want.normals, "target normals"},
                                   {got.source_depth, want.source_depth, "source depth"},
                                   {got.source_normals, want.source_normals, "source normals"},
                                   {got.partials, want.partials, "pose partials"}}) {
    EXPECT_GT(b.abs().sum().item<double>(), 0.0) << name;
    EXPECT_TRUE(all_close(a, b, 1e-12, 1e-12)) << name;
  }
}

INSTANTIATE_TEST_SUITE_P(Devices, GeometricConsistency, testing::ValuesIn(articu_test::devices()),
                         articu_test::device_name);

}  // namespace
