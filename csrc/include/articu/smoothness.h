// Per-pixel maths of articu::smoothness (edge-aware smoothness and DSC of the
// mean-normalised disparity), shared by the CPU loop and the CUDA threads.
//
// Per image, with d0 = disp where finite else 0, s = mean_finite(d0) + 1e-7 and
// d = d0 / s, every neighbour pair (a, b) (right and lower neighbour) adds
//   |d_a - d_b| w_ab / P_k = |d0_a - d0_b| w_ab / (P_k |s|)
// to its term, P_k being the number of valid pairs of that direction. The sums
// run over the raw disparities and the totals are divided by |s|, so that s (a
// reduction) and the pair sums come from one pass over the image. The
// smoothness weight is exp(-mean_c |I_a - I_b|) over the image channels, the
// DSC weight exp(-edge_scale |p_a - p_b|) on the standardised prior
// p = (prior - mean) / mean|prior - mean| (0 where not finite). A non-finite
// weight counts as an edge (0). A pixel owns its right and lower pairs in the
// forward; the backward gathers the four pairs that touch it.
#pragma once

#include "articu/geometry.h"

#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>

namespace articu {

// Layout of the per-image statistics the forward returns and the backward reads.
enum SmoothnessStat : int {
  kStatScale = 0,     // s = mean of the finite disparities + 1e-7
  kStatFinite,        // number of finite disparities
  kStatPriorMean,     // mean of the finite prior values
  kStatPriorSpread,   // their mean absolute deviation, clamped to the smallest normal
  kStatPairsSmoothX,  // valid pairs of each term and direction
  kStatPairsSmoothY,
  kStatPairsDscX,
  kStatPairsDscY,
  kStatLossSmooth,  // the two losses (the backward's mean-normalisation term)
  kStatLossDsc,
  kNumSmoothnessStats
};
constexpr double kSmoothnessMeanEps = 1e-7;  // monodepth2's guard

// Forward sums of the pairs a pixel owns: [smooth x, smooth y, dsc x, dsc y].
constexpr int kSmoothnessSums = 4;

// Mean over n counted values, 0 where there are none (torch's sum / count.clamp_min(1)).
template <typename T, typename Count>
ARTICU_HD T counted_mean(T sum, Count n) {
  return sum / static_cast<T>(n > 1 ? n : 1);
}

// s of the mean normalisation from the sum and count of the finite disparities.
template <typename T, typename Count>
ARTICU_HD T disparity_scale(T sum, Count n) {
  return counted_mean(sum, n) + static_cast<T>(kSmoothnessMeanEps);
}

// The prior's mean absolute deviation, clamped so that the division stays finite.
template <typename T, typename Count>
ARTICU_HD T prior_spread(T abs_dev_sum, Count n) {
  const T spread = counted_mean(abs_dev_sum, n);
  return spread > std::numeric_limits<T>::min() ? spread : std::numeric_limits<T>::min();
}

// One image of the inputs. image / prior are nullptr when the term is off.
template <typename T>
struct SmoothnessImage {
  const T* disp;   // (H, W)
  const T* image;  // (C, H, W)
  const T* prior;  // (H, W)
  int C, H, W;
  T scale;  // s
  T prior_mean, prior_spread, edge_scale;
};

// exp(x) for x <= 0 (the weights' arguments) on the CPU: straight-line code
// without tables or calls, so that the row loops over it vectorise. Cody-Waite
// reduction x = n ln2 + r, |r| <= ln2 / 2, Taylor polynomial of exp(r), 2^n from
// exponent bits in two factors (subnormal results round once). Within 1 ulp of
// the exact value for float and double; NaN stays NaN. (CUDA keeps std::exp.)
template <typename T>
struct WeightExpTraits;
template <>
struct WeightExpTraits<float> {
  using Bits = uint32_t;
  static constexpr float lo = -110.f;                  // exp(lo) rounds to 0
  static constexpr float round = 12582912.f;           // 1.5 * 2^23: adding it rounds to an integer
  static constexpr float ln2_hi = 0.693145751953125f;  // 15 bits: n * ln2_hi is exact
  static constexpr float ln2_lo = 1.4286068203094173e-06f;
  static constexpr int mant = 23, bias = 127, degree = 7;
  static constexpr float taylor[degree + 1] = {1.f, 1.f, 1.f / 2, 1.f / 6, 1.f / 24, 1.f / 120, 1.f / 720, 1.f / 5040};
};
template <>
struct WeightExpTraits<double> {
  using Bits = uint64_t;
  static constexpr double lo = -760.;
  static constexpr double round = 6755399441055744.;    // 1.5 * 2^52
  static constexpr double ln2_hi = 0.6931471803691238;  // 32 bits
  static constexpr double ln2_lo = 1.9082149292705877e-10;
  static constexpr int mant = 52, bias = 1023, degree = 13;
  static constexpr double taylor[degree + 1] = {
      1.,        1.,         1. / 2,      1. / 6,       1. / 24,       1. / 120,       1. / 720,
      1. / 5040, 1. / 40320, 1. / 362880, 1. / 3628800, 1. / 39916800, 1. / 479001600, 1. / 6227020800};
};

template <typename T>
inline T weight_exp(T x) {
  using E = WeightExpTraits<T>;
  using Bits = typename E::Bits;
  Bits xb, lb;
  const T lo = E::lo, rnd = E::round;
  std::memcpy(&xb, &x, sizeof(T));
  std::memcpy(&lb, &lo, sizeof(T));
  // x = max(x, lo) on the bits (reversed order for x <= 0): a float select is
  // turned into a branch around the folded exp(lo), which stops vectorisation.
  xb = xb < lb ? xb : lb;
  std::memcpy(&x, &xb, sizeof(T));
  const T t = x * T(1.4426950408889634) + rnd;
  const T n = t - rnd;  // round(x / ln2)
  const T r = (x - n * E::ln2_hi) - n * E::ln2_lo;
  T p = E::taylor[E::degree];
  for (int k = E::degree - 1; k >= 0; --k) p = p * r + E::taylor[k];
  Bits tb, rb;
  std::memcpy(&tb, &t, sizeof(T));
  std::memcpy(&rb, &rnd, sizeof(T));
  const Bits ni = tb - rb;  // n in two's complement, in [-1100, 0]
  const Bits off = Bits(2048);
  const Bits n1 = ((ni + off) >> 1) - (off >> 1), n2 = ni - n1;  // floor(n / 2), the rest
  const Bits b1 = (n1 + Bits(E::bias)) << E::mant, b2 = (n2 + Bits(E::bias)) << E::mant;
  T f1, f2;
  std::memcpy(&f1, &b1, sizeof(T));
  std::memcpy(&f2, &b2, sizeof(T));
  return p * f1 * f2;
}

// exp(-mean_c |I_a - I_b|); 0 where not finite.
template <typename T>
ARTICU_HD T image_edge_weight(const SmoothnessImage<T>& im, long a, long b) {
  const long plane = static_cast<long>(im.H) * im.W;
  T g = 0;
  for (int c = 0; c < im.C; ++c) g += std::abs(im.image[c * plane + a] - im.image[c * plane + b]);
  const T w = std::exp(-(g / static_cast<T>(im.C)));
  return is_finite_value(w) ? w : T(0);
}

// The standardised prior of pixel i, 0 where the prior is not finite.
template <typename T>
ARTICU_HD T standard_prior(const SmoothnessImage<T>& im, long i) {
  const T p = im.prior[i];
  return is_finite_value(p) ? (p - im.prior_mean) / im.prior_spread : T(0);
}

template <typename T>
ARTICU_HD T prior_edge_weight(const SmoothnessImage<T>& im, long a, long b) {
  const T w = std::exp(-im.edge_scale * std::abs(standard_prior(im, a) - standard_prior(im, b)));
  return is_finite_value(w) ? w : T(0);
}

// Which parts of the forward sums a pass computes: the smoothness term needs
// nothing but the inputs, DSC's weights need the prior's spread (a reduction of
// its own), its pair counts do not.
enum SmoothnessParts : int { kPartSmooth = 1, kPartDscCounts = 2, kPartDscSums = 4 };

// The pair (a, b) of one direction: adds |d0_a - d0_b| w and the pair to the sums
// and counts of each term (of `parts`) that is on and for which both pixels are valid.
template <typename T, typename Count>
ARTICU_HD void smoothness_pair_forward(const SmoothnessImage<T>& im, long a, long b, int dir, int parts, T* sums,
                                       Count* counts) {
  const T da = im.disp[a], db = im.disp[b];
  if (!is_finite_value(da) || !is_finite_value(db)) return;
  const T diff = std::abs(da - db);
  if (im.image && (parts & kPartSmooth)) {
    sums[dir] += diff * image_edge_weight(im, a, b);
    counts[dir] += 1;
  }
  if (im.prior && (parts & (kPartDscCounts | kPartDscSums)) && is_finite_value(im.prior[a]) &&
      is_finite_value(im.prior[b])) {
    if (parts & kPartDscSums) sums[2 + dir] += diff * prior_edge_weight(im, a, b);
    if (parts & kPartDscCounts) counts[2 + dir] += 1;
  }
}

// Forward contribution of pixel (u, v): its right (dir 0) and lower (dir 1) pairs.
template <typename T, typename Count>
ARTICU_HD void smoothness_pixel_forward(const SmoothnessImage<T>& im, int u, int v, int parts, T* sums, Count* counts) {
  const long i = static_cast<long>(v) * im.W + u;
  if (u + 1 < im.W) smoothness_pair_forward(im, i, i + 1, 0, parts, sums, counts);
  if (v + 1 < im.H) smoothness_pair_forward(im, i, i + im.W, 1, parts, sums, counts);
}

// One term's loss from its raw pair sums and counts (x and y) and the scale s.
template <typename T, typename Count>
ARTICU_HD T smoothness_term(T sum_x, T sum_y, Count pairs_x, Count pairs_y, T scale) {
  return (counted_mean(sum_x, pairs_x) + counted_mean(sum_y, pairs_y)) / std::abs(scale);
}

// Per-pair weights of the loss: upstream gradient / pair count of each term
// and direction, in the order of the forward sums.
template <typename T>
struct SmoothnessCoefs {
  T c[kSmoothnessSums];
};

// From one image's stats row and the upstream gradients of its two losses.
template <typename T>
ARTICU_HD SmoothnessCoefs<T> smoothness_coefs(const T* stats, T grad_smoothness, T grad_dsc) {
  SmoothnessCoefs<T> k;
  for (int t = 0; t < kSmoothnessSums; ++t) {
    const T pairs = stats[kStatPairsSmoothX + t];
    k.c[t] = (t < 2 ? grad_smoothness : grad_dsc) / (pairs > T(1) ? pairs : T(1));
  }
  return k;
}

// The gather of pixel i: its neighbours nb (right, left, lower, upper; -1 where
// there is none) and the weights of those pairs for each term (w_smooth, w_dsc).
// d|d_i - d_j| / d d_i = sign(d_i - d_j), 0 at a tie as torch's abs.
template <typename T>
ARTICU_HD T smoothness_grad_from_weights(const SmoothnessImage<T>& im, const SmoothnessCoefs<T>& k, long i,
                                         const long (&nb)[4], const T (&w_smooth)[4], const T (&w_dsc)[4]) {
  const T di = im.disp[i];
  if (!is_finite_value(di)) return T(0);
  const bool prior_i = im.prior && is_finite_value(im.prior[i]);
  T g = 0;
  for (int n = 0; n < 4; ++n) {
    const long j = nb[n];
    if (j < 0 || !is_finite_value(im.disp[j])) continue;
    const T diff = di / im.scale - im.disp[j] / im.scale;
    if (diff == T(0)) continue;
    const int dir = n / 2;
    T t = 0;
    if (im.image) t += k.c[dir] * w_smooth[n];
    if (prior_i && is_finite_value(im.prior[j])) t += k.c[2 + dir] * w_dsc[n];
    g += diff > T(0) ? t : -t;
  }
  return g;
}

// The neighbours of pixel (u, v) in the order of smoothness_grad_from_weights.
template <typename T>
ARTICU_HD void smoothness_neighbours(const SmoothnessImage<T>& im, int u, int v, long (&nb)[4]) {
  const long i = static_cast<long>(v) * im.W + u;
  nb[0] = u + 1 < im.W ? i + 1 : -1;
  nb[1] = u > 0 ? i - 1 : -1;
  nb[2] = v + 1 < im.H ? i + im.W : -1;
  nb[3] = v > 0 ? i - im.W : -1;
}

// Gather form: d loss / d d at pixel (u, v) from the up to four pairs touching it,
// their weights computed here; 0 where the disparity is not finite.
template <typename T>
ARTICU_HD T smoothness_pixel_grad(const SmoothnessImage<T>& im, const SmoothnessCoefs<T>& k, int u, int v) {
  const long i = static_cast<long>(v) * im.W + u;
  if (!is_finite_value(im.disp[i])) return T(0);
  long nb[4];
  smoothness_neighbours(im, u, v, nb);
  T w_smooth[4] = {0, 0, 0, 0}, w_dsc[4] = {0, 0, 0, 0};
  for (int n = 0; n < 4; ++n) {
    if (nb[n] < 0) continue;
    if (im.image) w_smooth[n] = image_edge_weight(im, i, nb[n]);
    if (im.prior) w_dsc[n] = prior_edge_weight(im, i, nb[n]);
  }
  return smoothness_grad_from_weights(im, k, i, nb, w_smooth, w_dsc);
}

// d loss / d disp_i from G_i = d loss / d d_i. With d_j = d0_j / s and
// s = sum_finite d0 / n + eps: dL/dd0_i = (G_i - (sum_j G_j d_j) / n) / s for finite i.
// The loss is homogeneous of degree 1 in d (|d_a - d_b| w, w independent of d), so
// sum_j G_j d_j is the loss itself (weighted by the upstream gradients): no second pass.
template <typename T>
ARTICU_HD T smoothness_disp_grad(T G_i, T disp_i, T weighted_loss, T n_finite, T scale) {
  if (!is_finite_value(disp_i)) return T(0);
  return (G_i - weighted_loss / n_finite) / scale;
}

// That weighted loss of one image from its stats row.
template <typename T>
ARTICU_HD T smoothness_weighted_loss(const T* stats, T grad_smoothness, T grad_dsc) {
  return grad_smoothness * stats[kStatLossSmooth] + grad_dsc * stats[kStatLossDsc];
}

}  // namespace articu
