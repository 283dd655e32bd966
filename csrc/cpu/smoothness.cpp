// CPU kernels of articu::smoothness: at::parallel_for over image rows. Every
// reduction writes per-row partials that are summed in row order afterwards, so
// the result does not depend on the thread count.
#include "articu/smoothness_host.h"
#include "articu/smoothness.h"
#include "articu/strided.h"
#include "cpu/parallel_rows.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <array>
#include <utility>
#include <vector>

namespace articu {
namespace {

using detail::SmoothnessInputs;

// Per-row partial sums (values of type V, K per row) of B images of H rows.
template <typename V, int K>
struct RowSums {
  int64_t B, H;
  std::vector<V> rows;
  RowSums(int64_t B_, int64_t H_) : B(B_), H(H_), rows(B_ * H_ * K, V(0)) {}
  V* row(int64_t r) { return rows.data() + r * K; }
  // Totals of image b, rows in order.
  std::array<V, K> total(int64_t b) const {
    std::array<V, K> t{};
    for (int64_t r = b * H; r < (b + 1) * H; ++r)
      for (int k = 0; k < K; ++k) t[k] += rows[r * K + k];
    return t;
  }
};

template <typename scalar_t>
SmoothnessImage<scalar_t> image_view(const SmoothnessInputs& in, int64_t b) {
  const int64_t plane = in.H * in.W;
  SmoothnessImage<scalar_t> im{};
  im.disp = in.disp.data_ptr<scalar_t>() + b * plane;
  im.image = in.image.defined() ? in.image.data_ptr<scalar_t>() + b * in.C * plane : nullptr;
  im.prior = in.prior.defined() ? in.prior.data_ptr<scalar_t>() + b * plane : nullptr;
  im.C = static_cast<int>(in.C), im.H = static_cast<int>(in.H), im.W = static_cast<int>(in.W);
  im.edge_scale = static_cast<scalar_t>(in.edge_scale);
  return im;
}

// Runs body(b, v, im) over every row v of every image b in parallel.
template <typename scalar_t, typename Body>
void for_rows(const std::vector<SmoothnessImage<scalar_t>>& ims, int64_t H, int64_t W, const Body& body) {
  const int64_t B = static_cast<int64_t>(ims.size());
  at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) body(r, static_cast<int>(r % H), ims[r / H]);
  });
}

// The pair weights around the current row of a task: right neighbours (x),
// lower (down) and upper (up) neighbours; the lower row of one row is the upper
// row of the next.
template <typename T>
struct RowWeights {
  std::vector<T> x, down, up;
  explicit RowWeights(int64_t W) : x(W, T(0)), down(W, T(0)), up(W, T(0)) {}
  template <typename Weight>
  void advance(const SmoothnessImage<T>& im, int v, bool fresh, Weight weight) {
    const long W = im.W, row = static_cast<long>(v) * W;
    if (fresh) {
      if (v > 0)
        for (long u = 0; u < W; ++u) up[u] = weight(im, row + u, row - W + u);
    } else {
      std::swap(up, down);
    }
    for (long u = 0; u + 1 < W; ++u) x[u] = weight(im, row + u, row + u + 1);
    if (v + 1 < im.H)
      for (long u = 0; u < W; ++u) down[u] = weight(im, row + u, row + W + u);
  }
  // Weights of pixel u's pairs in the order of smoothness_grad_from_weights (unused slots
  // hold stale values; the neighbour list masks them).
  void pixel(int u, T (&w)[4]) const {
    w[0] = x[u];
    w[1] = u > 0 ? x[u - 1] : T(0);
    w[2] = down[u];
    w[3] = up[u];
  }
};

std::tuple<at::Tensor, at::Tensor, at::Tensor> smoothness_cpu(const at::Tensor& disp_in,
                                                              const std::optional<at::Tensor>& image_in,
                                                              const std::optional<at::Tensor>& prior_in,
                                                              double edge_scale) {
  const auto in = detail::smoothness_inputs(disp_in, image_in, prior_in, edge_scale);
  if (in.disp.numel() == 0) return detail::empty_smoothness_outputs(in);
  const int64_t B = in.N, H = in.H, W = in.W;
  const bool has_image = in.image.defined(), has_prior = in.prior.defined();
  auto opt = in.disp.options();
  auto smooth = at::empty({has_image ? B : 0}, opt), dsc = at::empty({has_prior ? B : 0}, opt);
  auto stats = at::empty({B, kNumSmoothnessStats}, opt);
  AT_DISPATCH_FLOATING_TYPES(in.disp.scalar_type(), "smoothness_cpu", [&] {
    using T = scalar_t;
    std::vector<SmoothnessImage<T>> ims;
    for (int64_t b = 0; b < B; ++b) ims.push_back(image_view<T>(in, b));
    // 1. Sums and counts of the finite disparities and prior values, the smoothness
    // term's pair sums and every pair count (none of these needs a reduction first).
    RowSums<T, 2> sums(B, H);
    RowSums<int64_t, 2> counts(B, H);
    RowSums<T, kSmoothnessSums> terms(B, H);
    RowSums<int64_t, kSmoothnessSums> pairs(B, H);
    for_rows(ims, H, W, [&](int64_t r, int v, const SmoothnessImage<T>& im) {
      T* s = sums.row(r);
      int64_t* n = counts.row(r);
      for (int64_t i = int64_t(v) * W; i < int64_t(v + 1) * W; ++i) {
        if (is_finite_value(im.disp[i])) s[0] += im.disp[i], n[0] += 1;
        if (im.prior && is_finite_value(im.prior[i])) s[1] += im.prior[i], n[1] += 1;
      }
      for (int u = 0; u < W; ++u)
        smoothness_pixel_forward(im, u, v, kPartSmooth | kPartDscCounts, terms.row(r), pairs.row(r));
    });
    std::vector<std::array<int64_t, 2>> finite(B);   // finite disparities, prior values
    for (int64_t b = 0; b < B; ++b) {
      const auto s = sums.total(b);
      const auto& n = finite[b] = counts.total(b);
      ims[b].scale = disparity_scale(s[0], n[0]);
      ims[b].prior_mean = counted_mean(s[1], n[1]);
      ims[b].prior_spread = T(1);
    }
    // 2. The prior's mean absolute deviation (needs its mean), then DSC's pair sums (need it).
    if (has_prior) {
      RowSums<T, 1> dev(B, H);
      for_rows(ims, H, W, [&](int64_t r, int v, const SmoothnessImage<T>& im) {
        T* s = dev.row(r);
        for (int64_t i = int64_t(v) * W; i < int64_t(v + 1) * W; ++i)
          if (is_finite_value(im.prior[i])) s[0] += std::abs(im.prior[i] - im.prior_mean);
      });
      for (int64_t b = 0; b < B; ++b) ims[b].prior_spread = prior_spread(dev.total(b)[0], finite[b][1]);
      for_rows(ims, H, W, [&](int64_t r, int v, const SmoothnessImage<T>& im) {
        int64_t unused[kSmoothnessSums];
        for (int u = 0; u < W; ++u) smoothness_pixel_forward(im, u, v, kPartDscSums, terms.row(r), unused);
      });
    }
    T *st = stats.data_ptr<T>(), *out_s = smooth.data_ptr<T>(), *out_d = dsc.data_ptr<T>();
    for (int64_t b = 0; b < B; ++b) {
      const auto t = terms.total(b);
      const auto n = pairs.total(b);
      const T scale = ims[b].scale;
      T* row = st + b * kNumSmoothnessStats;
      row[kStatScale] = scale;
      row[kStatFinite] = static_cast<T>(finite[b][0]);
      row[kStatPriorMean] = ims[b].prior_mean;
      row[kStatPriorSpread] = ims[b].prior_spread;
      for (int k = 0; k < kSmoothnessSums; ++k) row[kStatPairsSmoothX + k] = static_cast<T>(n[k]);
      row[kStatLossSmooth] = has_image ? smoothness_term(t[0], t[1], n[0], n[1], scale) : T(0);
      row[kStatLossDsc] = has_prior ? smoothness_term(t[2], t[3], n[2], n[3], scale) : T(0);
      if (has_image) out_s[b] = row[kStatLossSmooth];
      if (has_prior) out_d[b] = row[kStatLossDsc];
    }
  });
  return {smooth, dsc, stats};
}

at::Tensor smoothness_backward_cpu(const at::Tensor& grad_smoothness, const at::Tensor& grad_dsc,
                                   const at::Tensor& disp_in, const std::optional<at::Tensor>& image_in,
                                   const std::optional<at::Tensor>& prior_in, const at::Tensor& stats_in,
                                   double edge_scale) {
  const auto in = detail::smoothness_backward_inputs(grad_smoothness, grad_dsc, disp_in, image_in, prior_in, stats_in,
                                                     edge_scale);
  auto grad_disp = at::empty_like(in.disp);
  if (in.disp.numel() == 0) return grad_disp;
  const int64_t B = in.N, H = in.H, W = in.W;
  AT_DISPATCH_FLOATING_TYPES(in.disp.scalar_type(), "smoothness_backward_cpu", [&] {
    using T = scalar_t;
    const T* st = in.stats.data_ptr<T>();
    const auto gs = strided_vec<T>(in.grad_smoothness), gd = strided_vec<T>(in.grad_dsc);  // absent: 0
    std::vector<SmoothnessImage<T>> ims;
    std::vector<SmoothnessCoefs<T>> coefs;
    std::vector<T> weighted_loss;
    for (int64_t b = 0; b < B; ++b) {
      auto im = image_view<T>(in, b);
      const T* row = st + b * kNumSmoothnessStats;
      im.scale = row[kStatScale], im.prior_mean = row[kStatPriorMean], im.prior_spread = row[kStatPriorSpread];
      ims.push_back(im);
      coefs.push_back(smoothness_coefs(row, gs.at(b), gd.at(b)));
      weighted_loss.push_back(smoothness_weighted_loss(row, gs.at(b), gd.at(b)));
    }
    T* g = grad_disp.data_ptr<T>();
    // G = dL/dd per pixel, gathered from its pairs, then the mean normalisation's term.
    // A task walks consecutive rows and keeps the pair weights of the rows it has seen:
    // every weight is computed about once (the same value the per-pixel form computes, as
    // the weights are symmetric), not once per pixel of the pair.
    at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
      RowWeights<T> w_smooth(W), w_dsc(W);
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / H;
        const auto& im = ims[b];
        const auto& k = coefs[b];
        const T n = st[b * kNumSmoothnessStats + kStatFinite];
        const int v = static_cast<int>(r % H);
        const bool fresh = r == begin || v == 0;
        if (im.image) w_smooth.advance(im, v, fresh, image_edge_weight<T>);
        if (im.prior) w_dsc.advance(im, v, fresh, prior_edge_weight<T>);
        T* gr = g + r * W;
        const T* dr = im.disp + int64_t(v) * W;
        for (int u = 0; u < W; ++u) {
          long nb[4];
          smoothness_neighbours(im, u, v, nb);
          T ws[4], wd[4];
          w_smooth.pixel(u, ws);
          w_dsc.pixel(u, wd);
          const T G = smoothness_grad_from_weights(im, k, static_cast<long>(v) * W + u, nb, ws, wd);
          gr[u] = smoothness_disp_grad(G, dr[u], weighted_loss[b], n, im.scale);
        }
      }
    });
  });
  return grad_disp;
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("smoothness", &articu::smoothness_cpu);
  m.impl("_smoothness_backward", &articu::smoothness_backward_cpu);
}
