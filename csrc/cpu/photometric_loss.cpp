// CPU kernels of articu::photometric_loss: the shared tile engine run by one
// thread per tile, tiles spread with at::parallel_for. A task is one tile of one
// target with all of its groups: each context is warped once per tile (a warp cache
// that MVRC rows read too) and, in the backward, its colour gradients are summed over
// the groups and chained through the warp once.
#include "articu/cpu_exec.h"
#include "articu/photometric_host.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>
#include <torch/library.h>

#include <vector>

namespace articu {
namespace {

namespace ph = photometric;

// Larger tiles than on the GPU: less halo recomputed, scratch lives in cache.
constexpr int kTileH = 32, kTileW = 64;

ph::Tile tile_at(int64_t tile_id, int64_t H, int64_t W) {
  const int64_t tiles_x = (W + kTileW - 1) / kTileW;
  return ph::clipped_tile(static_cast<int>(tile_id / tiles_x) * kTileH, static_cast<int>(tile_id % tiles_x) * kTileW,
                          kTileH, kTileW, static_cast<int>(H), static_cast<int>(W));
}

int64_t num_tiles(int64_t H, int64_t W) { return ((H + kTileH - 1) / kTileH) * ((W + kTileW - 1) / kTileW); }

// One thread's warp cache: a slot for each (context, padding) the groups of one target
// use, over a tile's halo region; slots are assigned per target and emptied per tile.
template <typename acc_t>
class ThreadWarpCache {
 public:
  // `grads`: also the per-warp gradient sums of the backward.
  ThreadWarpCache(const context::Plan& plan, int64_t C, int halo, bool grads = false)
      : plan_(plan),
        slot_(2 * C, -1),
        halo_(halo),
        region_(ph::Tile{0, 0, kTileH, kTileW}.size(halo)),
        with_grads_(grads) {}

  // Slots for the warps of target n's groups; a no-op when n is the current target.
  void use_target(int n) {
    if (n == target_) return;
    for (int key : keys_) slot_[key] = -1;
    keys_.clear();
    for (int gi = plan_.target_offsets[n]; gi < plan_.target_offsets[n + 1]; ++gi) {
      const int g = plan_.target_groups[gi], padding = plan_.group_padding[g];
      for (int j = plan_.group_offsets[g]; j < plan_.group_offsets[g + 1]; ++j) {
        const int m = plan_.group_members[j];
        if (m >= 0) {
          add(2 * m + padding);
        } else {
          add(2 * plan_.mvrc_a[-(m + 1)] + padding);
          add(2 * plan_.mvrc_b[-(m + 1)] + padding);
        }
      }
    }
    warps_.resize(keys_.size() * region_);
    if (with_grads_) grads_.resize(keys_.size() * kTileH * kTileW * 3);
    target_ = n;
  }

  // The cache view for a new tile of the current target: every slot still to compute.
  ph::WarpCache<acc_t> for_tile() {
    filled_.assign(keys_.size(), 0);
    return ph::WarpCache<acc_t>{slot_.data(),  keys_.data(), static_cast<int>(keys_.size()),       filled_.data(),
                                warps_.data(), halo_,        with_grads_ ? grads_.data() : nullptr};
  }

 private:
  void add(int key) {
    if (slot_[key] >= 0) return;
    slot_[key] = static_cast<int>(keys_.size());
    keys_.push_back(key);
  }
  context::Plan plan_;
  std::vector<int> slot_, keys_;
  std::vector<unsigned char> filled_;
  std::vector<ph::WarpSample<acc_t>> warps_;
  std::vector<acc_t> grads_;
  int halo_;
  int64_t region_;
  bool with_grads_;
  int target_ = -1;
};

std::tuple<at::Tensor, at::Tensor, at::Tensor> photometric_loss_cpu(
    const at::Tensor& target_images, const at::Tensor& target_depth, const at::Tensor& source_images,
    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
    const at::Tensor& mvrc, const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, const std::optional<at::Tensor>& prebuilt_plan) {
  const auto in = detail::photometric_inputs(target_images, target_depth, source_images, contexts, src_T_tgt, K_src,
                                             K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, prebuilt_plan);
  auto loss = at::empty({in.G, 1, in.H, in.W}, in.target_images.options());
  auto valid = at::empty({in.G, 1, in.H, in.W}, in.target_images.options().dtype(at::kBool));
  auto selection = at::empty({in.G, 1, in.H, in.W}, in.target_images.options().dtype(at::kInt));
  if (loss.numel() == 0) return {loss, valid, selection};
  const auto plan = detail::plan_view(in.plan);
  const int64_t tiles = num_tiles(in.H, in.W);
  AT_DISPATCH_FLOATING_TYPES(in.target_images.scalar_type(), "photometric_loss_cpu", [&] {
    const auto data = detail::photometric_data<scalar_t>(in);
    scalar_t* loss_ptr = loss.data_ptr<scalar_t>();
    bool* valid_ptr = valid.data_ptr<bool>();
    int* sel_ptr = selection.data_ptr<int>();
    // A task is one tile of one target with all of its groups, which share the tile's warps.
    at::parallel_for(0, in.N * tiles, 1, [&](int64_t begin, int64_t end) {
      std::vector<unsigned char> scratch(ph::forward_scratch_bytes<scalar_t>(kTileH, kTileW));
      ThreadWarpCache<scalar_t> warps(plan, in.C, 1);
      for (int64_t task = begin; task < end; ++task) {
        const int n = static_cast<int>(task / tiles);
        const ph::Tile tile = tile_at(task % tiles, in.H, in.W);
        warps.use_target(n);
        const ph::WarpCache<scalar_t> cache = warps.for_tile();
        for (int gi = plan.target_offsets[n]; gi < plan.target_offsets[n + 1]; ++gi)
          ph::forward_tile<scalar_t, scalar_t>(CpuExec{}, data, plan, plan.target_groups[gi], tile, scratch.data(),
                                               loss_ptr, valid_ptr, sel_ptr, &cache);
      }
    });
  });
  return {loss, valid, selection};
}

std::tuple<at::Tensor, at::Tensor> photometric_loss_backward_cpu(
    const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_images,
    const at::Tensor& target_depth, const at::Tensor& source_images, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, const std::optional<at::Tensor>& prebuilt_plan) {
  const auto in = detail::photometric_backward_inputs(grad_loss, selection, target_images, target_depth, source_images,
                                                      contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask,
                                                      source_mask, eps, prebuilt_plan);
  auto grad_depth = at::zeros_like(in.target_depth);
  const int64_t tiles = num_tiles(in.H, in.W);
  auto partials = at::zeros({in.C, tiles, ph::kPoseGrads}, in.target_images.options());
  if (in.N * in.H * in.W > 0 && in.C > 0) {
    const auto plan = detail::plan_view(in.plan);
    AT_DISPATCH_FLOATING_TYPES(in.target_images.scalar_type(), "photometric_loss_backward_cpu", [&] {
      const auto data = detail::photometric_data<scalar_t>(in);
      const scalar_t* g = in.grad_loss.data_ptr<scalar_t>();
      const int* sel = in.selection.data_ptr<int>();
      scalar_t* gd = grad_depth.data_ptr<scalar_t>();
      scalar_t* part = partials.data_ptr<scalar_t>();
      at::parallel_for(0, in.N * tiles, 1, [&](int64_t begin, int64_t end) {
        std::vector<unsigned char> scratch(ph::backward_scratch_bytes<scalar_t>(kTileH, kTileW));
        std::vector<scalar_t> tile_grad(kTileH * kTileW);
        ThreadWarpCache<scalar_t> warps(plan, in.C, 2, /*grads=*/true);
        for (int64_t task = begin; task < end; ++task) {
          const int n = static_cast<int>(task / tiles);
          warps.use_target(n);
          const ph::WarpCache<scalar_t> cache = warps.for_tile();
          ph::backward_tile<scalar_t, scalar_t>(CpuExec{}, CpuPoseReduce{}, data, plan, n,
                                                tile_at(task % tiles, in.H, in.W), static_cast<int>(task % tiles),
                                                static_cast<int>(tiles), scratch.data(), g, sel, tile_grad.data(), gd,
                                                part, &cache);
        }
      });
    });
  }
  return {grad_depth, detail::pose_grad_from_partials(partials, in.C)};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("photometric_loss", &articu::photometric_loss_cpu);
  m.impl("_photometric_loss_backward", &articu::photometric_loss_backward_cpu);
}
