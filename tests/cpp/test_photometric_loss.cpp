// articu::photometric_loss: the tile backward without a warp cache (the GPU's path: each
// member's colour gradients chained through its warps at once) equals the CPU op's
// backward (warp cache, gradients summed per warp and chained once per tile), on 8 x 32
// tiles as on the GPU, over temporal (border padding, auto-mask), spatial mean,
// spatial-temporal and MVRC groups, with masks and clipped tiles.
#include "test_util.h"

#include <articu/cpu_exec.h>
#include <articu/ops.h>
#include <articu/photometric_host.h>
#include <articu/photometric_loss.h>

#include <ATen/core/dispatch/Dispatcher.h>

#include <vector>

namespace {

using articu_test::all_close;
using articu_test::f64;
namespace ph = articu::photometric;

using articu_test::smooth;

TEST(PhotometricLoss, TileBackwardWithoutCacheEqualsTheCachedBackward) {
  at::manual_seed(3);
  const int64_t n_cams = 2, H = 13, W = 70;  // 2 x 3 tiles of 8 x 32, the last row and column clipped
  const auto K = articu_test::intrinsics(40.0, 40.0, 35.0, 6.5)[0];
  const auto target_images = smooth(n_cams, 3, H, W, 0.0, 1.0);
  const auto depth = smooth(n_cams, 1, H, W, 3.0, 12.0);
  // Pool: slot (t-1, t, t+1) * n_cams + camera; the targets are the cameras at t.
  auto pool = smooth(3 * n_cams, 3, H, W, 0.0, 1.0);
  pool.slice(0, n_cams, 2 * n_cams).copy_(target_images);
  const auto r =
      articu_test::two_camera_rows({ph::kMin, 1, ph::kBorder}, {ph::kMean, 0, ph::kZeros}, {ph::kMin, 0, ph::kZeros});
  const auto &contexts_t = r.contexts, &groups_t = r.groups, &mvrc_t = r.mvrc, &src_T_tgt = r.src_T_tgt;
  const int64_t C = contexts_t.size(0);
  const auto K_src = K.expand({C, 3, 3}).contiguous(), K_tgt_inv = at::linalg_inv(K).expand({C, 3, 3}).contiguous();
  auto target_mask = at::ones({n_cams, 1, H, W}, at::kDouble);
  target_mask.slice(2, 0, 3).slice(3, 0, 9).zero_();
  const auto source_mask = at::rand({3 * n_cams, 1, H, W}) > 0.15;

  const auto [loss, valid, selection] = articu::photometric_loss(
      target_images, depth, pool, contexts_t, src_T_tgt, K_src, K_tgt_inv, mvrc_t, groups_t, target_mask, source_mask);
  ASSERT_GT(valid.sum().item<int64_t>(), loss.numel() / 3);
  const auto grad_loss = at::rand(loss.sizes(), f64(c10::kCPU)) * valid;
  static auto backward =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::_photometric_loss_backward", "")
          .typed<std::tuple<at::Tensor, at::Tensor>(
              const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
              const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
              const at::Tensor&, const std::optional<at::Tensor>&, const std::optional<at::Tensor>&, double,
              const std::optional<at::Tensor>&)>();
  const auto [want_depth, want_pose] =
      backward.call(grad_loss, selection, target_images, depth, pool, contexts_t, src_T_tgt, K_src, K_tgt_inv, mvrc_t,
                    groups_t, target_mask, source_mask, 1e-3, std::nullopt);

  const auto in = articu::detail::photometric_backward_inputs(grad_loss, selection, target_images, depth, pool,
                                                              contexts_t, src_T_tgt, K_src, K_tgt_inv, mvrc_t, groups_t,
                                                              target_mask, source_mask, 1e-3, std::nullopt);
  const auto data = articu::detail::photometric_data<double>(in);
  const auto plan = articu::detail::plan_view(in.plan);
  constexpr int TH = 8, TW = 32;
  const int tiles_x = (W + TW - 1) / TW, tiles = tiles_x * ((H + TH - 1) / TH);
  auto grad_depth = at::zeros_like(depth);
  auto partials = at::zeros({C, tiles, ph::kPoseGrads}, at::kDouble);
  std::vector<unsigned char> scratch(ph::backward_scratch_bytes<double>(TH, TW));
  std::vector<double> tile_grad(TH * TW);
  for (int n = 0; n < n_cams; ++n)
    for (int t = 0; t < tiles; ++t)
      ph::backward_tile<double, double>(articu::CpuExec{}, articu::CpuPoseReduce{}, data, plan, n,
                                        ph::clipped_tile((t / tiles_x) * TH, (t % tiles_x) * TW, TH, TW, H, W), t,
                                        tiles, scratch.data(), in.grad_loss.data_ptr<double>(),
                                        in.selection.data_ptr<int>(), tile_grad.data(), grad_depth.data_ptr<double>(),
                                        partials.data_ptr<double>());
  const auto got_pose = articu::detail::pose_grad_from_partials(partials, C);
  EXPECT_GT(want_depth.abs().sum().item<double>(), 0.0);
  EXPECT_GT(want_pose.abs().sum().item<double>(), 0.0);
  EXPECT_TRUE(all_close(grad_depth, want_depth, 1e-12, 1e-12));
  EXPECT_TRUE(all_close(got_pose, want_pose, 1e-12, 1e-12));
}

}  // namespace
