// CPU kernels of articu::smoothness: at::parallel_for over image rows. Every
// reduction writes per-row partials that are summed in row order afterwards, so
// the result does not depend on the thread count.
#include "articu/smoothness.h"
#include "articu/smoothness_host.h"
#include "articu/strided.h"
#include "cpu/parallel_rows.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <algorithm>
#include <array>
#include <cstring>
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

// The row loops below are branch-free over u so that they vectorise; values go
// through row buffers and float sums through ordered_sum (no reassociation).

// Sum of x[0, n) in a fixed order: L interleaved partial sums, then added in
// lane order. Vectorises without -ffast-math; independent of the thread count.
template <typename T>
T ordered_sum(const T* x, long n) {
  constexpr int L = 32 / sizeof(T);
  T acc[L] = {};
  long u = 0;
  for (; u + L <= n; u += L)
    for (int j = 0; j < L; ++j) acc[j] += x[u + j];
  for (int j = 0; u + j < n; ++j) acc[j] += x[u + j];
  T s = 0;
  for (int j = 0; j < L; ++j) s += acc[j];
  return s;
}

// ok ? x : 0 through a bit mask: with a select the compiler computes x only
// where ok (it may raise FP flags), a branch that stops vectorisation.
template <typename T>
inline T keep_if(bool ok, T x) {
  using Bits = typename WeightExpTraits<T>::Bits;
  Bits b;
  std::memcpy(&b, &x, sizeof(T));
  b &= Bits(0) - Bits(ok);
  std::memcpy(&x, &b, sizeof(T));
  return x;
}

// A run of n pairs (i0 + u, i0 + u + step): the x pairs of a row (step 1) or the
// y pairs between it and the next (step W).
struct PairRun {
  long i0, step, n;
};

// image_edge_weight over a run, into w.
template <typename T>
void image_weights(const SmoothnessImage<T>& im, PairRun run, T* __restrict w) {
  const long plane = static_cast<long>(im.H) * im.W;
  for (long u = 0; u < run.n; ++u) w[u] = 0;
  for (int c = 0; c < im.C; ++c) {
    const T* p = im.image + c * plane + run.i0;
    for (long u = 0; u < run.n; ++u) w[u] += std::abs(p[u] - p[u + run.step]);
  }
  const T C = static_cast<T>(im.C);
  for (long u = 0; u < run.n; ++u) {
    const T e = weight_exp(-(w[u] / C));
    w[u] = is_finite_value(e) ? e : T(0);
  }
}

// standard_prior of row v's pixels, into sp.
template <typename T>
void standard_prior_row(const SmoothnessImage<T>& im, int v, T* __restrict sp) {
  const T* p = im.prior + static_cast<long>(v) * im.W;
  for (long u = 0; u < im.W; ++u) {
    sp[u] = keep_if(is_finite_value(p[u]), (p[u] - im.prior_mean) / im.prior_spread);
  }
}

// prior_edge_weight over a run of n pairs (a[u], b[u]) of standardised priors, into w.
template <typename T>
void prior_weights(const SmoothnessImage<T>& im, const T* a, const T* b, long n, T* __restrict w) {
  for (long u = 0; u < n; ++u) {
    const T e = weight_exp(-im.edge_scale * std::abs(a[u] - b[u]));
    w[u] = is_finite_value(e) ? e : T(0);
  }
}

// Row buffers of one task.
template <typename T>
struct Scratch {
  std::vector<T> w, c, sp0, sp1;
  explicit Scratch(int64_t W) : w(W), c(W), sp0(W), sp1(W) {}
};

// Runs body(r, v, im, scratch) over every row r (row v of image r / H) in parallel.
template <typename T, typename Body>
void for_rows(const std::vector<SmoothnessImage<T>>& ims, int64_t H, int64_t W, const Body& body) {
  const int64_t B = static_cast<int64_t>(ims.size());
  at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
    Scratch<T> sc(W);
    for (int64_t r = begin; r < end; ++r) body(r, static_cast<int>(r % H), ims[r / H], sc);
  });
}

// Forward, no reduction needed first: the finite sums and counts of row v
// (s[0..1], n[0..1]), its smoothness pair sums and every pair count.
template <typename T>
void forward_row(const SmoothnessImage<T>& im, int v, Scratch<T>& sc, T* s, int64_t* n, T* terms, int64_t* pairs) {
  const long W = im.W, i0 = static_cast<long>(v) * W;
  T* c = sc.c.data();
  const T* d = im.disp + i0;
  int fin = 0;
  for (long u = 0; u < W; ++u) {
    const bool f = is_finite_value(d[u]);
    c[u] = f ? d[u] : T(0);
    fin += f;
  }
  s[0] += ordered_sum(c, W), n[0] += fin;
  if (im.prior) {
    const T* p = im.prior + i0;
    fin = 0;
    for (long u = 0; u < W; ++u) {
      const bool f = is_finite_value(p[u]);
      c[u] = f ? p[u] : T(0);
      fin += f;
    }
    s[1] += ordered_sum(c, W), n[1] += fin;
  }
  const PairRun runs[2] = {{i0, 1, W - 1}, {i0, W, v + 1 < im.H ? W : 0}};
  for (int dir = 0; dir < 2; ++dir) {
    const PairRun run = runs[dir];
    const T* da = im.disp + run.i0;
    const T* db = da + run.step;
    if (im.image) {
      T* w = sc.w.data();
      image_weights(im, run, w);
      int cnt = 0;
      for (long u = 0; u < run.n; ++u) {
        const bool ok = is_finite_value(da[u]) & is_finite_value(db[u]);
        c[u] = keep_if(ok, std::abs(da[u] - db[u]) * w[u]);
        cnt += ok;
      }
      terms[dir] += ordered_sum(c, run.n), pairs[dir] += cnt;
    }
    if (im.prior) {
      const T* pa = im.prior + run.i0;
      const T* pb = pa + run.step;
      int cnt = 0;
      for (long u = 0; u < run.n; ++u)
        cnt += is_finite_value(da[u]) & is_finite_value(db[u]) & is_finite_value(pa[u]) & is_finite_value(pb[u]);
      pairs[2 + dir] += cnt;
    }
  }
}

// Forward, after the prior's spread: DSC's pair sums of row v.
template <typename T>
void dsc_row(const SmoothnessImage<T>& im, int v, Scratch<T>& sc, T* terms) {
  const long W = im.W, i0 = static_cast<long>(v) * W;
  T *c = sc.c.data(), *w = sc.w.data(), *sp0 = sc.sp0.data(), *sp1 = sc.sp1.data();
  standard_prior_row(im, v, sp0);
  const bool down = v + 1 < im.H;
  if (down) standard_prior_row(im, v + 1, sp1);
  const PairRun runs[2] = {{i0, 1, W - 1}, {i0, W, down ? W : 0}};
  const T* sb[2] = {sp0 + 1, sp1};
  for (int dir = 0; dir < 2; ++dir) {
    const PairRun run = runs[dir];
    prior_weights(im, sp0, sb[dir], run.n, w);
    const T *da = im.disp + run.i0, *db = da + run.step, *pa = im.prior + run.i0, *pb = pa + run.step;
    for (long u = 0; u < run.n; ++u) {
      const bool ok = is_finite_value(da[u]) & is_finite_value(db[u]) & is_finite_value(pa[u]) & is_finite_value(pb[u]);
      c[u] = keep_if(ok, std::abs(da[u] - db[u]) * w[u]);
    }
    terms[2 + dir] += ordered_sum(c, run.n);
  }
}

// Backward: what pair u of a run adds to G of its pixels a (ga) and b (gb), as
// smoothness_grad_from_weights: +-t by the sign of d_a / s - d_b / s seen from
// that pixel (-t for both where it is NaN), 0 at a tie or where not valid; t is
// the pair's weight summed over the terms. Template flags: which terms are on.
template <bool kImage, bool kPrior, typename T>
void pair_grads(const SmoothnessImage<T>& im, const SmoothnessCoefs<T>& k, int dir, PairRun run, const T* ws,
                const T* wd, T* __restrict ga, T* __restrict gb) {
  const T *da = im.disp + run.i0, *db = da + run.step;
  const T *pa = kPrior ? im.prior + run.i0 : nullptr, *pb = kPrior ? pa + run.step : nullptr;
  const T ks = k.c[dir], kd = k.c[2 + dir], s = im.scale;
  for (long u = 0; u < run.n; ++u) {
    const bool ok = is_finite_value(da[u]) & is_finite_value(db[u]);
    const T diff = da[u] / s - db[u] / s;
    T t = kImage ? ks * ws[u] : T(0);
    if (kPrior) t = t + keep_if(is_finite_value(pa[u]) & is_finite_value(pb[u]), kd * wd[u]);
    const T nt = -t;
    const bool on = ok & (diff != T(0));
    ga[u] = keep_if(on, diff > T(0) ? t : nt);
    gb[u] = keep_if(on, diff < T(0) ? t : nt);
  }
}

// The pair weights of a run and then pair_grads; spa / spb: the standardised
// priors of the run's a and b pixels.
template <typename T>
void run_grads(const SmoothnessImage<T>& im, const SmoothnessCoefs<T>& k, int dir, PairRun run, const T* spa,
               const T* spb, Scratch<T>& sc, T* ga, T* gb) {
  T *ws = sc.w.data(), *wd = sc.c.data();
  if (im.image) image_weights(im, run, ws);
  if (im.prior) prior_weights(im, spa, spb, run.n, wd);
  if (im.image && im.prior) pair_grads<true, true>(im, k, dir, run, ws, wd, ga, gb);
  else if (im.image) pair_grads<true, false>(im, k, dir, run, ws, wd, ga, gb);
  else pair_grads<false, true>(im, k, dir, run, ws, wd, ga, gb);
}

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
    for_rows(ims, H, W, [&](int64_t r, int v, const SmoothnessImage<T>& im, Scratch<T>& sc) {
      forward_row(im, v, sc, sums.row(r), counts.row(r), terms.row(r), pairs.row(r));
    });
    std::vector<std::array<int64_t, 2>> finite(B);  // finite disparities, prior values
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
      for_rows(ims, H, W, [&](int64_t r, int v, const SmoothnessImage<T>& im, Scratch<T>& sc) {
        T* c = sc.c.data();
        const T* p = im.prior + int64_t(v) * W;
        for (int64_t u = 0; u < W; ++u) {
          c[u] = keep_if(is_finite_value(p[u]), std::abs(p[u] - im.prior_mean));
        }
        dev.row(r)[0] = ordered_sum(c, W);
      });
      for (int64_t b = 0; b < B; ++b) ims[b].prior_spread = prior_spread(dev.total(b)[0], finite[b][1]);
      for_rows(ims, H, W, [&](int64_t r, int v, const SmoothnessImage<T>& im, Scratch<T>& sc) {
        dsc_row(im, v, sc, terms.row(r));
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
  const auto in =
      detail::smoothness_backward_inputs(grad_smoothness, grad_dsc, disp_in, image_in, prior_in, stats_in, edge_scale);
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
    // A task walks consecutive rows; the y pairs below one row are those above the next,
    // so every pair's weights are computed about once.
    at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
      Scratch<T> sc(W);
      // x pairs: xa[u] to pixel u, xb[u] to pixel u + 1 (xb[-1] = 0); y pairs below
      // (down_a to row v) and above (up_b to row v).
      std::vector<T> xa(W, T(0)), xb(W + 1, T(0)), down_a(W), down_b(W, T(0)), up_b(W);
      T* xb1 = xb.data() + 1;
      for (int64_t r = begin; r < end; ++r) {
        const int64_t b = r / H;
        const auto& im = ims[b];
        const auto& k = coefs[b];
        const T n = st[b * kNumSmoothnessStats + kStatFinite];
        const int v = static_cast<int>(r % H);
        const long i0 = static_cast<long>(v) * W;
        T *sp0 = sc.sp0.data(), *sp1 = sc.sp1.data();
        if (r == begin || v == 0) {
          std::fill(up_b.begin(), up_b.end(), T(0));
          if (v > 0) {
            if (im.prior) standard_prior_row(im, v - 1, sp0), standard_prior_row(im, v, sp1);
            run_grads(im, k, 1, PairRun{i0 - W, W, W}, sp0, sp1, sc, down_a.data(), up_b.data());
          }
        } else {
          std::swap(up_b, down_b);
        }
        const bool down = v + 1 < H;
        if (im.prior) {
          standard_prior_row(im, v, sp0);
          if (down) standard_prior_row(im, v + 1, sp1);
        }
        run_grads(im, k, 0, PairRun{i0, 1, W - 1}, sp0, sp0 + 1, sc, xa.data(), xb1);
        if (down) run_grads(im, k, 1, PairRun{i0, W, W}, sp0, sp1, sc, down_a.data(), down_b.data());
        else std::fill(down_a.begin(), down_a.end(), T(0)), std::fill(down_b.begin(), down_b.end(), T(0));
        T* gr = g + r * W;
        const T* dr = im.disp + i0;
        const T wl = weighted_loss[b], s = im.scale;
        // xa[W - 1] stays 0 (a row has W - 1 x pairs); xb[-1] is the 0 in front.
        for (long u = 0; u < W; ++u) {
          const T G = ((xa[u] + xb1[u - 1]) + down_a[u]) + up_b[u];
          gr[u] = keep_if(is_finite_value(dr[u]), (G - wl / n) / s);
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
