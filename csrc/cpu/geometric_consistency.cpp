// CPU kernels of articu::depth_consistency, articu::normal_consistency and their pair
// articu::spatial_consistency: pixels of a
// group (forward) or of a target tile (backward) spread with at::parallel_for. The source
// field's scattered gradient always accumulates in fixed point (int64) in buffers private
// to each worker, summed at the end: deterministic for any thread count.
#include "articu/cpu_exec.h"
#include "articu/geometric_consistency_host.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace articu {
namespace {

namespace cs = consistency;
namespace ph = photometric;

constexpr int64_t kTile = 4096;                         // pixels per backward task
constexpr int64_t kForwardChunk = 512;                  // pixels per forward task
constexpr int64_t kScatterBudget = int64_t(256) << 20;  // bytes of private fixed-point buffers

// The per-pixel maths inlined whole into the pixel loops: GCC otherwise keeps
// sample_context / matvec3 as calls and passes their structs through memory.
#define ARTICU_CPU_FLATTEN __attribute__((flatten))

// Without MVRC rows every row is a candidate of one group only: the forward runs
// group by group (one source image and one row's constants at a time), which
// measured 5-20% faster than sampling every row per pixel (forward_target).
template <typename scalar_t>
ARTICU_CPU_FLATTEN void forward_groups(const cs::Data<scalar_t>& data, const context::Plan& plan, int64_t pixels,
                                       int64_t begin, int64_t end, scalar_t* loss, bool* valid, int* selection) {
  for (int64_t task = begin; task < end; ++task)
    cs::forward_pixel<scalar_t, scalar_t>(data, plan, static_cast<int>(task / pixels), task % pixels, loss, valid,
                                          selection);
}

// The context rows of each target (CSR) and each row's slot among its target's rows.
struct TargetRows {
  std::vector<int> offsets, rows, slot;
  int most = 0;  // rows of the busiest target
  TargetRows(const context::Plan& plan, int64_t N, int64_t C) : offsets(N + 1, 0), slot(C) {
    for (int64_t k = 0; k < C; ++k) ++offsets[plan.ctx_target[k] + 1];
    for (int64_t n = 0; n < N; ++n) {
      most = std::max(most, offsets[n + 1]);
      offsets[n + 1] += offsets[n];
    }
    rows.resize(C);
    std::vector<int> fill(offsets.begin(), offsets.end() - 1);
    for (int64_t k = 0; k < C; ++k) {
      const int n = plan.ctx_target[k];
      slot[k] = fill[n] - offsets[n];
      rows[fill[n]++] = static_cast<int>(k);
    }
  }
};

// With MVRC rows: the forward of every group of target n at the pixels [begin, end)
// of n. Each context row is sampled once per pixel (an MVRC row reuses the samples of
// its two rows, which forward_groups samples again for it: 328 samples per pixel
// instead of 152 in the paper's PNC set, ~2x the time), then each group reduces its
// candidates exactly as cs::forward_pixel does.
template <typename scalar_t>
ARTICU_CPU_FLATTEN void forward_target(const cs::Data<scalar_t>& d, const context::Plan& plan, const TargetRows& tr,
                                       int n, int64_t begin, int64_t end, cs::Value<scalar_t>* values, scalar_t* loss,
                                       bool* valid, int* selection) {
  const int first_row = tr.offsets[n], rows = tr.offsets[n + 1] - first_row;
  for (int64_t i = begin; i < end; ++i) {
    const int x = static_cast<int>(i % d.W), y = static_cast<int>(i / d.W);
    for (int r = 0; r < rows; ++r) {
      cs::Sample<scalar_t> s;
      cs::sample_context<scalar_t, scalar_t>(d, plan, tr.rows[first_row + r], x, y, s);
      values[r] = s.value;
    }
    const cs::Value<scalar_t> target = cs::target_value<scalar_t, scalar_t>(d, n, x, y);
    for (int gi = plan.target_offsets[n]; gi < plan.target_offsets[n + 1]; ++gi) {
      const int g = plan.target_groups[gi], first = plan.group_offsets[g], last = plan.group_offsets[g + 1];
      cs::GroupReduction<scalar_t> group(plan.group_reduce[g] == ph::kMin);
      for (int j = first; j < last; ++j) {
        const int member = plan.group_members[j];
        const bool mvrc = member < 0;
        const cs::Value<scalar_t>& a = values[tr.slot[mvrc ? plan.mvrc_a[-(member + 1)] : member]];
        const cs::Value<scalar_t>& b = mvrc ? values[tr.slot[plan.mvrc_b[-(member + 1)]]] : target;
        if (cs::comparable(d, a, b, !mvrc)) group.add(cs::pair_error(d.kind, a.v, b.v), j - first);
      }
      group.write(d, g, n, i, loss, valid, selection);
    }
  }
}

// Nearest integer (ties to even, the default rounding mode), as llrint but inlined.
inline int64_t round_to_int64(double x) {
#if defined(__SSE2__)
  return _mm_cvtsd_si64(_mm_set_sd(x));
#else
  return std::llrint(x);
#endif
}

// Fixed-point scatter into a buffer private to one worker: plain adds, no atomics.
// Integer sums do not depend on their order, so the workers' buffers summed in any
// order give the same bits for every thread count.
struct FixedPointScatter {
  int64_t* out;
  double scale;
  template <typename T>
  void operator()(long idx, T value) const {
    if (out) out[idx] += round_to_int64(static_cast<double>(value) * scale);
  }
};

// Without MVRC rows: the shared backward tile (cs::backward_tile), member by member
// over the tile's pixels.
template <typename scalar_t, typename Scatter>
ARTICU_CPU_FLATTEN void backward_members(const Scatter& scatter, const cs::Data<scalar_t>& data,
                                         const context::Plan& plan, int n, int64_t p0, int64_t count, int tile,
                                         int num_tiles, const scalar_t* grad_loss, const int* selection,
                                         scalar_t* depth_tile, scalar_t* field_tile, scalar_t* grad_depth,
                                         scalar_t* grad_normals, scalar_t* pose_partials) {
  cs::backward_tile<scalar_t, scalar_t, cs::Members::kAgainstTarget>(
      CpuExec{}, CpuPoseReduce{}, scatter, data, plan, n, p0, static_cast<int>(count), tile, num_tiles, grad_loss,
      selection, depth_tile, field_tile, grad_depth, grad_normals, pose_partials);
}

// Per-worker scratch of the backward: one cached sample, its summed value gradient
// and its pose gradient over the tile per context row of the target.
template <typename scalar_t>
struct BackwardScratch {
  std::vector<cs::Sample<scalar_t>> samples;
  std::vector<Vec3<scalar_t>> grads;
  std::vector<scalar_t> pose;
  std::vector<char> sampled;
  explicit BackwardScratch(int rows) : samples(rows), grads(rows), pose(rows * ph::kPoseGrads), sampled(rows) {}
};

// With MVRC rows: the backward of every group of target n over one tile of pixels
// [p0, p0 + count), pixel by pixel. Each context row needed by a selected candidate
// is sampled once, the candidates' value gradients are summed per row
// (sample_backward is linear in them) and chained once per row: 10-25% faster than
// backward_members on the PNC set, 10-15% slower without MVRC rows. dL/dT of row k over the tile goes to
// pose_partials[(k * num_tiles + tile) * 12] (fixed order: deterministic, and the
// same for every thread count); the source field receives scatter(index, value).
template <typename scalar_t, typename Scatter>
ARTICU_CPU_FLATTEN void backward_pixels(const Scatter& scatter, const cs::Data<scalar_t>& d, const context::Plan& plan,
                                        const TargetRows& tr, int n, int64_t p0, int64_t count, int tile, int num_tiles,
                                        const scalar_t* grad_loss, const int* selection, BackwardScratch<scalar_t>& sc,
                                        scalar_t* grad_depth, scalar_t* grad_normals, scalar_t* pose_partials) {
  const int64_t plane = static_cast<int64_t>(d.H) * d.W;
  const int first_row = tr.offsets[n], rows = tr.offsets[n + 1] - first_row;
  std::fill(sc.pose.begin(), sc.pose.begin() + rows * ph::kPoseGrads, scalar_t(0));
  for (int64_t pix = p0; pix < p0 + count; ++pix) {
    const int x = static_cast<int>(pix % d.W), y = static_cast<int>(pix / d.W);
    std::fill(sc.sampled.begin(), sc.sampled.begin() + rows, 0);
    auto sample = [&](int k) -> const cs::Sample<scalar_t>& {
      const int r = tr.slot[k];
      if (!sc.sampled[r]) {
        cs::sample_context<scalar_t, scalar_t>(d, plan, k, x, y, sc.samples[r]);
        sc.grads[r] = {0, 0, 0};
        sc.sampled[r] = 1;
      }
      return sc.samples[r];
    };
    bool have_target = false;
    cs::Value<scalar_t> target;
    Vec3<scalar_t> grad_target{0, 0, 0};  // dL/d(the target's own value)
    for (int gi = plan.target_offsets[n]; gi < plan.target_offsets[n + 1]; ++gi) {
      const int g = plan.target_groups[gi];
      const bool is_min = plan.group_reduce[g] == ph::kMin;
      const int64_t out = g * plane + pix;
      const int sel = selection[out];
      const scalar_t up = grad_loss[out];
      if (up == scalar_t(0) || (is_min ? sel < 0 : sel <= 0)) continue;
      const int first = plan.group_offsets[g];
      const int begin = is_min ? first + sel : first, end = is_min ? begin + 1 : plan.group_offsets[g + 1];
      const scalar_t G = is_min ? up : up / scalar_t(sel);
      for (int j = begin; j < end; ++j) {
        const int member = plan.group_members[j];
        const int ctx_a = member >= 0 ? member : plan.mvrc_a[-(member + 1)];
        const int ctx_b = member >= 0 ? -1 : plan.mvrc_b[-(member + 1)];
        const cs::Sample<scalar_t>& a = sample(ctx_a);
        cs::Value<scalar_t> b;
        if (ctx_b >= 0) {
          b = sample(ctx_b).value;
        } else {
          if (!have_target) target = cs::target_value<scalar_t, scalar_t>(d, n, x, y), have_target = true;
          b = target;
        }
        if (!cs::comparable(d, a.value, b, ctx_b < 0)) continue;  // mean groups: this candidate did not count
        Vec3<scalar_t> ga, gb;
        cs::pair_error_vjp(d.kind, a.value.v, b.v, G, ga, gb);
        sc.grads[tr.slot[ctx_a]] = sc.grads[tr.slot[ctx_a]] + ga;
        if (ctx_b >= 0) sc.grads[tr.slot[ctx_b]] = sc.grads[tr.slot[ctx_b]] + gb;
        else grad_target = grad_target + gb;
      }
    }
    scalar_t gd = d.kind == cs::kDepth ? grad_target.x : scalar_t(0);  // the target depth compared directly
    for (int r = 0; r < rows; ++r) {
      if (!sc.sampled[r]) continue;
      // A local accumulator (no aliasing with the cached sample) added to the row's tile sum.
      scalar_t pose[ph::kPoseGrads] = {};
      gd += cs::sample_backward<scalar_t, scalar_t>(d, plan, tr.rows[first_row + r], x, y, sc.samples[r], sc.grads[r],
                                                    pose, scatter);
      for (int q = 0; q < ph::kPoseGrads; ++q) sc.pose[r * ph::kPoseGrads + q] += pose[q];
    }
    grad_depth[n * plane + pix] = gd;
    if (grad_normals && d.kind == cs::kNormal) {
      grad_normals[(n * 3 + 0) * plane + pix] = grad_target.x;
      grad_normals[(n * 3 + 1) * plane + pix] = grad_target.y;
      grad_normals[(n * 3 + 2) * plane + pix] = grad_target.z;
    }
  }
  for (int r = 0; r < rows; ++r) {
    scalar_t* out = pose_partials + (static_cast<int64_t>(tr.rows[first_row + r]) * num_tiles + tile) * ph::kPoseGrads;
    for (int q = 0; q < ph::kPoseGrads; ++q) out[q] += sc.pose[r * ph::kPoseGrads + q];
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> consistency_cpu(
    int64_t kind, const at::Tensor& target_depth, const std::optional<at::Tensor>& target_normals,
    const at::Tensor& source_field, const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
    const std::optional<at::Tensor>& target_mask, const std::optional<at::Tensor>& source_mask, double eps,
    bool /*deterministic: always on the CPU*/, const std::optional<at::Tensor>& prebuilt_plan,
    const detail::DepthOcclusion& occlusion) {
  const auto in =
      detail::consistency_inputs(kind, target_depth, target_normals, source_field, contexts, src_T_tgt, K_src,
                                 K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, prebuilt_plan, occlusion);
  auto [loss, valid, selection] = detail::empty_consistency_outputs(in);
  if (loss.numel() == 0) return {loss, valid, selection};
  const auto plan = detail::plan_view(in.plan);
  const TargetRows rows(plan, in.N, in.plan.C);
  const int64_t pixels = in.H * in.W;
  AT_DISPATCH_FLOATING_TYPES(in.target_depth.scalar_type(), "geometric_consistency_cpu", [&] {
    const auto data = detail::consistency_data<scalar_t>(in);
    scalar_t* loss_ptr = loss.data_ptr<scalar_t>();
    bool* valid_ptr = valid.data_ptr<bool>();
    int* sel_ptr = selection.data_ptr<int>();
    if (in.plan.R == 0) {
      at::parallel_for(0, in.plan.G * pixels, 1024, [&](int64_t begin, int64_t end) {
        forward_groups(data, plan, pixels, begin, end, loss_ptr, valid_ptr, sel_ptr);
      });
      return;
    }
    // Tasks of kForwardChunk pixels of one target.
    const int64_t chunks = (pixels + kForwardChunk - 1) / kForwardChunk;
    at::parallel_for(0, in.N * chunks, 1, [&](int64_t begin, int64_t end) {
      std::vector<cs::Value<scalar_t>> values(std::max(rows.most, 1));
      for (int64_t task = begin; task < end; ++task) {
        const int64_t p0 = task % chunks * kForwardChunk;
        forward_target(data, plan, rows, static_cast<int>(task / chunks), p0, std::min(p0 + kForwardChunk, pixels),
                       values.data(), loss_ptr, valid_ptr, sel_ptr);
      }
    });
  });
  return {loss, valid, selection};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> consistency_backward_cpu(
    int64_t kind, const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_depth,
    const std::optional<at::Tensor>& target_normals, const at::Tensor& source_field, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, bool /*deterministic*/, bool normals_grad,
    bool source_grad, const std::optional<at::Tensor>& prebuilt_plan, const detail::DepthOcclusion& occlusion) {
  const auto in = detail::consistency_backward_inputs(kind, grad_loss, selection, target_depth, target_normals,
                                                      source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                                                      target_mask, source_mask, eps, prebuilt_plan, occlusion);
  const int64_t pixels = in.H * in.W, tiles = (pixels + kTile - 1) / kTile;
  detail::ConsistencyGrads grads(in, tiles, normals_grad, source_grad, /*fixed_point=*/true);
  const auto scale = detail::fixed_point_scale(detail::consistency_scatter_bound(in));
  const int64_t tasks = in.N * tiles;
  if (tasks > 0 && in.plan.C > 0) {
    const auto plan = detail::plan_view(in.plan);
    const TargetRows rows(plan, in.N, in.plan.C);
    // One fixed-point buffer per worker (at most kScatterBudget bytes in all); worker b
    // takes the tasks b, b + workers, ...
    const int64_t field_bytes = in.source_field.numel() * static_cast<int64_t>(sizeof(int64_t));
    const int64_t workers = std::max<int64_t>(
        1, std::min<int64_t>({at::get_num_threads(), tasks,
                              source_grad ? kScatterBudget / std::max<int64_t>(field_bytes, 1) : tasks}));
    at::Tensor private_fixed;
    if (source_grad)
      private_fixed = workers > 1 ? at::zeros({workers, in.source_field.numel()}, grads.source_fixed.options())
                                  : grads.source_fixed.view({1, -1});
    int64_t* fixed_base = source_grad ? private_fixed.data_ptr<int64_t>() : nullptr;
    const double fixed_scale = scale.item<double>();
    AT_DISPATCH_FLOATING_TYPES(in.target_depth.scalar_type(), "geometric_consistency_backward_cpu", [&] {
      const auto data = detail::consistency_data<scalar_t>(in);
      const scalar_t* g = in.grad_loss.data_ptr<scalar_t>();
      const int* sel = in.selection.data_ptr<int>();
      scalar_t* gd = grads.depth.data_ptr<scalar_t>();
      scalar_t* gn = grads.normals.numel() ? grads.normals.data_ptr<scalar_t>() : nullptr;
      scalar_t* part = grads.partials.data_ptr<scalar_t>();
      at::parallel_for(0, workers, 1, [&](int64_t begin, int64_t end) {
        const bool by_pixel = in.plan.R > 0;
        BackwardScratch<scalar_t> scratch(by_pixel ? std::max(rows.most, 1) : 0);
        std::vector<scalar_t> depth_tile(by_pixel ? 0 : kTile), field_tile(by_pixel ? 0 : 3 * kTile);
        for (int64_t b = begin; b < end; ++b) {
          const FixedPointScatter scatter{source_grad ? fixed_base + b * in.source_field.numel() : nullptr,
                                          fixed_scale};
          for (int64_t task = b; task < tasks; task += workers) {
            const int64_t tile = task % tiles, p0 = tile * kTile, count = std::min<int64_t>(kTile, pixels - p0);
            const int n = static_cast<int>(task / tiles);
            if (by_pixel)
              backward_pixels(scatter, data, plan, rows, n, p0, count, static_cast<int>(tile), static_cast<int>(tiles),
                              g, sel, scratch, gd, gn, part);
            else
              backward_members(scatter, data, plan, n, p0, count, static_cast<int>(tile), static_cast<int>(tiles), g,
                               sel, depth_tile.data(), field_tile.data(), gd, gn, part);
          }
        }
      });
    });
    if (source_grad && workers > 1) grads.source_fixed = private_fixed.sum(0).view(in.source_field.sizes());
  }
  return grads.finish(scale);
}

// articu::spatial_consistency: both fields group by group (forward) and tile by tile
// (backward), each candidate projected once; flattened as the single-field loops.
template <typename scalar_t>
ARTICU_CPU_FLATTEN void forward_pairs(const cs::PairData<scalar_t>& data, const context::Plan& plan, int64_t pixels,
                                      int64_t begin, int64_t end, scalar_t* ld, bool* vd, int* sd, scalar_t* ln,
                                      bool* vn, int* sn) {
  for (int64_t task = begin; task < end; ++task)
    cs::forward_pixel_pair<scalar_t, scalar_t>(data, plan, static_cast<int>(task / pixels), task % pixels, ld, vd, sd,
                                               ln, vn, sn);
}

template <typename scalar_t>
ARTICU_CPU_FLATTEN void backward_pair_tile(const FixedPointScatter& scatter_d, const FixedPointScatter& scatter_n,
                                           const cs::PairData<scalar_t>& data, const context::Plan& plan, int n,
                                           int64_t p0, int64_t count, int tile, int num_tiles, const scalar_t* g_d,
                                           const int* s_d, const scalar_t* g_n, const int* s_n, scalar_t* depth_tile,
                                           scalar_t* normal_tile, scalar_t* grad_depth, scalar_t* grad_normals,
                                           scalar_t* pose_partials, bool with_mvrc) {
  auto run = [&](auto which) {
    cs::backward_tile_pair<scalar_t, scalar_t, decltype(which)::value>(
        CpuExec{}, CpuPoseReduce{}, scatter_d, scatter_n, data, plan, n, p0, static_cast<int>(count), tile, num_tiles,
        g_d, s_d, g_n, s_n, depth_tile, normal_tile, grad_depth, grad_normals, pose_partials);
  };
  if (with_mvrc) run(std::integral_constant<cs::Members, cs::Members::kAll>{});
  else run(std::integral_constant<cs::Members, cs::Members::kAgainstTarget>{});
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> spatial_consistency_cpu(
    const detail::SpatialInputs& in) {
  auto [loss_d, valid_d, sel_d] = detail::empty_consistency_outputs(in.depth);
  auto [loss_n, valid_n, sel_n] = detail::empty_consistency_outputs(in.normal);
  if (loss_d.numel() > 0) {
    const auto plan = detail::plan_view(in.depth.plan);
    const int64_t pixels = in.depth.H * in.depth.W;
    AT_DISPATCH_FLOATING_TYPES(in.depth.target_depth.scalar_type(), "spatial_consistency_cpu", [&] {
      const auto data = detail::pair_data<scalar_t>(in);
      scalar_t *ld = loss_d.data_ptr<scalar_t>(), *ln = loss_n.data_ptr<scalar_t>();
      bool *vd = valid_d.data_ptr<bool>(), *vn = valid_n.data_ptr<bool>();
      int *sd = sel_d.data_ptr<int>(), *sn = sel_n.data_ptr<int>();
      at::parallel_for(0, in.depth.plan.G * pixels, 1024, [&](int64_t begin, int64_t end) {
        forward_pairs(data, plan, pixels, begin, end, ld, vd, sd, ln, vn, sn);
      });
    });
  }
  return {loss_d, valid_d, sel_d, loss_n, valid_n, sel_n};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> spatial_consistency_backward_cpu(
    const detail::SpatialInputs& in, bool /*deterministic*/, bool normals_grad, bool source_depth_grad,
    bool source_normals_grad) {
  const int64_t pixels = in.depth.H * in.depth.W, tiles = (pixels + kTile - 1) / kTile;
  detail::ConsistencyGrads gd(in.depth, tiles, false, source_depth_grad, /*fixed_point=*/true);
  detail::ConsistencyGrads gn(in.normal, tiles, normals_grad, source_normals_grad, /*fixed_point=*/true,
                              /*with_depth_and_pose=*/false);
  const auto scale_d = detail::fixed_point_scale(detail::consistency_scatter_bound(in.depth));
  const auto scale_n = detail::fixed_point_scale(detail::consistency_scatter_bound(in.normal));
  const int64_t tasks = in.depth.N * tiles;
  if (tasks > 0 && in.depth.plan.C > 0) {
    const auto plan = detail::plan_view(in.depth.plan);
    // Private fixed-point buffers of both fields per worker, as consistency_backward_cpu.
    const int64_t numel_d = source_depth_grad ? in.depth.source_field.numel() : 0;
    const int64_t numel_n = source_normals_grad ? in.normal.source_field.numel() : 0;
    const int64_t bytes = (numel_d + numel_n) * static_cast<int64_t>(sizeof(int64_t));
    const int64_t workers =
        std::max<int64_t>(1, std::min<int64_t>({at::get_num_threads(), tasks, bytes ? kScatterBudget / bytes : tasks}));
    auto private_buffer = [&](bool wanted, at::Tensor& fixed) {
      if (!wanted) return at::Tensor();
      return workers > 1 ? at::zeros({workers, fixed.numel()}, fixed.options()) : fixed.view({1, -1});
    };
    at::Tensor private_d = private_buffer(source_depth_grad, gd.source_fixed);
    at::Tensor private_n = private_buffer(source_normals_grad, gn.source_fixed);
    int64_t* base_d = source_depth_grad ? private_d.data_ptr<int64_t>() : nullptr;
    int64_t* base_n = source_normals_grad ? private_n.data_ptr<int64_t>() : nullptr;
    const double fixed_d = scale_d.item<double>(), fixed_n = scale_n.item<double>();
    AT_DISPATCH_FLOATING_TYPES(in.depth.target_depth.scalar_type(), "spatial_consistency_backward_cpu", [&] {
      const auto data = detail::pair_data<scalar_t>(in);
      const scalar_t *g_d = in.depth.grad_loss.data_ptr<scalar_t>(), *g_n = in.normal.grad_loss.data_ptr<scalar_t>();
      const int *s_d = in.depth.selection.data_ptr<int>(), *s_n = in.normal.selection.data_ptr<int>();
      scalar_t* grad_depth = gd.depth.data_ptr<scalar_t>();
      scalar_t* grad_normals = gn.normals.numel() ? gn.normals.data_ptr<scalar_t>() : nullptr;
      scalar_t* part = gd.partials.data_ptr<scalar_t>();
      at::parallel_for(0, workers, 1, [&](int64_t begin, int64_t end) {
        std::vector<scalar_t> depth_tile(kTile), normal_tile(3 * kTile);
        for (int64_t b = begin; b < end; ++b) {
          const FixedPointScatter scatter_d{base_d ? base_d + b * numel_d : nullptr, fixed_d};
          const FixedPointScatter scatter_n{base_n ? base_n + b * numel_n : nullptr, fixed_n};
          for (int64_t task = b; task < tasks; task += workers) {
            const int64_t tile = task % tiles, p0 = tile * kTile, count = std::min<int64_t>(kTile, pixels - p0);
            backward_pair_tile(scatter_d, scatter_n, data, plan, static_cast<int>(task / tiles), p0, count,
                               static_cast<int>(tile), static_cast<int>(tiles), g_d, s_d, g_n, s_n, depth_tile.data(),
                               normal_tile.data(), grad_depth, grad_normals, part, in.depth.plan.R > 0);
          }
        }
      });
    });
    if (source_depth_grad && workers > 1) gd.source_fixed = private_d.sum(0).view(in.depth.source_field.sizes());
    if (source_normals_grad && workers > 1) gn.source_fixed = private_n.sum(0).view(in.normal.source_field.sizes());
  }
  auto [grad_depth, unused, grad_source_d, grad_pose] = gd.finish(scale_d);
  return {grad_depth, grad_source_d, gn.normals, gn.finish_source(scale_n), grad_pose};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  using Schemas = articu::detail::ConsistencySchemas<&articu::consistency_cpu, &articu::consistency_backward_cpu>;
  m.impl("depth_consistency", &Schemas::depth);
  m.impl("_depth_consistency_backward", &Schemas::depth_backward);
  m.impl("normal_consistency", &Schemas::normal);
  m.impl("_normal_consistency_backward", &Schemas::normal_backward);
  using Spatial =
      articu::detail::SpatialSchemas<&articu::spatial_consistency_cpu, &articu::spatial_consistency_backward_cpu>;
  m.impl("spatial_consistency", &Spatial::forward);
  m.impl("_spatial_consistency_backward", &Spatial::backward);
}
