// articu::photometric_loss: per-pixel maths and the tile engine shared by the
// CPU and CUDA backends.
//
// A tile of target pixels is processed by an executor `ex` that runs
// `ex.for_each(n, f)` over n work items and `ex.sync()` between stages: on the
// CPU a plain loop, on the GPU the threads of a block with __syncthreads().
// Stage buffers live in `scratch` (shared memory on the GPU).
//
// Photometric error of images a, b at pixel p (monodepth2):
//   pe = 0.85 * mean_c clamp((1 - SSIM_c)/2, 0, 1) + 0.15 * mean_c |a_c - b_c|
// SSIM over the 3x3 window of the reflection-padded images, C1 = 0.01^2, C2 = 0.03^2.
// `a` is a warped source image (each pixel warped with its own depth), `b` the
// target image or, for MVRC rows, a second warp.
#pragma once

#include "articu/context.h"
#include "articu/context_plan.h"
#include "articu/geometry.h"
#include "articu/reproject.h"

// The tile functions call the executor, whose methods are __device__ in the
// CUDA instantiation and host in the CPU one.
#if defined(__CUDACC__)
#define ARTICU_EXEC_TEMPLATE _Pragma("nv_exec_check_disable")
#else
#define ARTICU_EXEC_TEMPLATE
#endif

namespace articu {
namespace photometric {

constexpr double kC1 = 1e-4, kC2 = 9e-4;
constexpr double kSsimWeight = 0.85, kL1Weight = 0.15;
// Added to the unwarped-source error of the auto-mask: a fixed offset, not
// noise, so that results are reproducible.
constexpr double kAutomaskOffset = 1e-5;

enum Reduce : int { kMin = 0, kMean = 1 };
enum Padding : int { kZeros = 0, kBorder = 1 };

// Image tensors and per-context geometry, all contiguous.
template <typename scalar_t>
struct Data {
  const scalar_t* target_images;     // (N, 3, H, W)
  const scalar_t* target_depth;      // (N, 1, H, W)
  const scalar_t* source_images;     // (M, 3, H, W)
  const scalar_t* src_T_tgt;         // (C, 4, 4)
  const scalar_t* K_src;             // (C, 3, 3)
  const scalar_t* K_tgt_inv;         // (C, 3, 3)
  const unsigned char* target_mask;  // (N, H, W) or null
  const unsigned char* source_mask;  // (M, H, W) or null
  int H, W;
  scalar_t eps;
};

// ReflectionPad2d(1) index; far-out indices (only for pixels outside the
// image, which produce no output) are clamped.
ARTICU_HD int reflect_index(int i, int n) {
  if (i < 0) i = -i;
  if (i >= n) i = 2 * (n - 1) - i;
  return i < 0 ? 0 : (i >= n ? n - 1 : i);
}

// How often pixel q appears in the 3x3 reflected window of pixel p (one axis).
ARTICU_HD int window_multiplicity(int p, int q, int n) {
  return (reflect_index(p - 1, n) == q) + (p == q) + (reflect_index(p + 1, n) == q);
}

// ---- bilinear sampling of a 3-channel planar image, align_corners=True ------

// Border padding samples at the coordinate clamped to the image (as
// grid_sample does); zeros padding reads zero outside.
template <typename acc_t>
ARTICU_HD void clamp_for_padding(int padding, int W, int H, acc_t& u, acc_t& v, acc_t& du_scale, acc_t& dv_scale) {
  du_scale = dv_scale = acc_t(1);
  if (padding == kBorder) {
    // grid_sample's clip: zero gradient on and beyond the edge.
    if (!(u > acc_t(0) && u < acc_t(W - 1))) du_scale = 0;
    if (!(v > acc_t(0) && v < acc_t(H - 1))) dv_scale = 0;
    u = u < acc_t(0) ? acc_t(0) : (u > acc_t(W - 1) ? acc_t(W - 1) : u);
    v = v < acc_t(0) ? acc_t(0) : (v > acc_t(H - 1) ? acc_t(H - 1) : v);
  }
}

template <typename scalar_t, typename acc_t>
ARTICU_HD void sample3(const scalar_t* img, int H, int W, acc_t u, acc_t v, int padding, acc_t out[3]) {
  acc_t su, sv;
  clamp_for_padding(padding, W, H, u, v, su, sv);
  out[0] = out[1] = out[2] = acc_t(0);
  const BilinearTaps<acc_t> taps = bilinear_taps(u, v);
  const long plane = static_cast<long>(H) * W;
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      const int x = taps.x0 + dx, y = taps.y0 + dy;
      if (x < 0 || y < 0 || x >= W || y >= H) continue;
      const acc_t w = taps.weight(dx, dy);
      const long i = static_cast<long>(y) * W + x;
      for (int c = 0; c < 3; ++c) out[c] += w * static_cast<acc_t>(img[c * plane + i]);
    }
}

// dL/du, dL/dv of sample3 given dL/dout.
template <typename scalar_t, typename acc_t>
ARTICU_HD void sample3_vjp(const scalar_t* img, int H, int W, acc_t u, acc_t v, int padding, const acc_t g[3],
                           acc_t& grad_u, acc_t& grad_v) {
  acc_t su, sv;
  clamp_for_padding(padding, W, H, u, v, su, sv);
  grad_u = grad_v = acc_t(0);
  const BilinearTaps<acc_t> taps = bilinear_taps(u, v);
  const long plane = static_cast<long>(H) * W;
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      const int x = taps.x0 + dx, y = taps.y0 + dy;
      if (x < 0 || y < 0 || x >= W || y >= H) continue;
      const long i = static_cast<long>(y) * W + x;
      acc_t gv = 0;
      for (int c = 0; c < 3; ++c) gv += g[c] * static_cast<acc_t>(img[c * plane + i]);
      acc_t dw_du, dw_dv;
      context::tap_weight_grads(taps, dx, dy, dw_du, dw_dv);
      grad_u += gv * dw_du;
      grad_v += gv * dw_dv;
    }
  grad_u *= su;
  grad_v *= sv;
}

// ---- SSIM and the photometric error from 3x3 window sums -------------------

template <typename acc_t>
struct WindowSums {
  acc_t a, b, aa, bb, ab;  // sums over the 9 window pixels
};

template <typename acc_t>
struct SsimTerm {
  acc_t loss;  // clamp((1 - SSIM)/2, 0, 1)
  // d loss / d(mean a, E[a^2], E[ab], mean b, E[b^2]): the coefficients of the backward.
  acc_t d_mu_a, d_e_aa, d_e_ab, d_mu_b, d_e_bb;
};

template <typename acc_t>
ARTICU_HD SsimTerm<acc_t> ssim_term(const WindowSums<acc_t>& s) {
  const acc_t ninth = acc_t(1) / acc_t(9), C1 = acc_t(kC1), C2 = acc_t(kC2);
  const acc_t mu_a = s.a * ninth, mu_b = s.b * ninth;
  const acc_t e_aa = s.aa * ninth, e_bb = s.bb * ninth, e_ab = s.ab * ninth;
  const acc_t A1 = 2 * mu_a * mu_b + C1, A2 = 2 * (e_ab - mu_a * mu_b) + C2;
  const acc_t B1 = mu_a * mu_a + mu_b * mu_b + C1, B2 = (e_aa - mu_a * mu_a) + (e_bb - mu_b * mu_b) + C2;
  const acc_t inv_den = acc_t(1) / (B1 * B2);
  const acc_t ssim = A1 * A2 * inv_den;
  const acc_t raw = (acc_t(1) - ssim) / 2;
  SsimTerm<acc_t> t;
  t.loss = raw < acc_t(0) ? acc_t(0) : (raw > acc_t(1) ? acc_t(1) : raw);
  // clamp passes the gradient on [0, 1] (torch.clamp's convention)
  const acc_t g = (raw >= acc_t(0) && raw <= acc_t(1)) ? acc_t(-0.5) : acc_t(0);
  const acc_t dA1 = g * A2 * inv_den, dA2 = g * A1 * inv_den;
  const acc_t dB1 = -g * ssim / B1, dB2 = -g * ssim / B2;
  t.d_mu_a = 2 * mu_b * dA1 - 2 * mu_b * dA2 + 2 * mu_a * dB1 - 2 * mu_a * dB2;
  t.d_mu_b = 2 * mu_a * dA1 - 2 * mu_a * dA2 + 2 * mu_b * dB1 - 2 * mu_b * dB2;
  t.d_e_aa = dB2;
  t.d_e_bb = dB2;
  t.d_e_ab = 2 * dA2;
  return t;
}

template <typename T>
ARTICU_HD T sign_of(T x) {
  return x > T(0) ? T(1) : (x < T(0) ? T(-1) : T(0));
}

// ---- tile layout -------------------------------------------------------------

// A tile of TH x TW target pixels starting at (y0, x0) and its halo regions:
// region r covers rows y0-r .. y0+TH-1+r (and columns likewise), stored
// row-major, each entry the value at the *reflected* image pixel, so that a
// pixel's 3x3 window is a plain neighbourhood in the region.
struct Tile {
  int y0, x0, TH, TW;
  ARTICU_HD int rows(int halo) const { return TH + 2 * halo; }
  ARTICU_HD int cols(int halo) const { return TW + 2 * halo; }
  ARTICU_HD int size(int halo) const { return rows(halo) * cols(halo); }
  // Image pixel (unreflected) of region entry i.
  ARTICU_HD void pixel(int halo, int i, int& y, int& x) const {
    y = y0 - halo + i / cols(halo);
    x = x0 - halo + i % cols(halo);
  }
};

// The tile at (y0, x0), cut to the image so that no work is spent outside it.
ARTICU_HD Tile clipped_tile(int y0, int x0, int TH, int TW, int H, int W) {
  return Tile{y0, x0, H - y0 < TH ? H - y0 : TH, W - x0 < TW ? W - x0 : TW};
}

// Values a candidate row needs at one (reflected) pixel: the warped colour, the
// colour it is compared with, and whether the candidate is valid there.
template <typename acc_t>
struct PixelSample {
  acc_t a[3], b[3];
  bool valid;
};

// Warp of context k evaluated at target pixel (x, y): colour (if `a`), validity
// and the projection.
template <typename scalar_t, typename acc_t>
ARTICU_HD void warp_context(const Data<scalar_t>& d, const context::Plan& plan, int k, int padding, int x, int y,
                            acc_t a[3], bool& valid, context::Projection<acc_t>* projection = nullptr) {
  context::Projection<acc_t> p;
  context::project<acc_t>(d, k, plan.ctx_target[k], plan.ctx_source[k], x, y, p);
  const long plane = static_cast<long>(d.H) * d.W;
  if (a) sample3(d.source_images + plan.ctx_source[k] * 3 * plane, d.H, d.W, p.u, p.v, padding, a);
  valid = p.valid;
  if (projection) *projection = p;
}

template <typename scalar_t, typename acc_t>
ARTICU_HD void target_colour(const Data<scalar_t>& d, int n, int x, int y, acc_t b[3]) {
  const long plane = static_cast<long>(d.H) * d.W, idx = static_cast<long>(y) * d.W + x;
  for (int c = 0; c < 3; ++c) b[c] = static_cast<acc_t>(d.target_images[(n * 3 + c) * plane + idx]);
}

// The candidate of group member m at image pixel (x, y). With `identity`, the
// unwarped source of context m instead (the auto-mask's competitor).
template <typename scalar_t, typename acc_t>
ARTICU_HD PixelSample<acc_t> sample_member(const Data<scalar_t>& d, const context::Plan& plan, int member, int padding,
                                           bool identity, int x, int y) {
  PixelSample<acc_t> s;
  if (member >= 0) {
    if (identity) {
      const long plane = static_cast<long>(d.H) * d.W, idx = static_cast<long>(y) * d.W + x;
      const int src = plan.ctx_source[member];
      for (int c = 0; c < 3; ++c) s.a[c] = static_cast<acc_t>(d.source_images[(src * 3 + c) * plane + idx]);
      s.valid = true;
    } else {
      warp_context<scalar_t, acc_t>(d, plan, member, padding, x, y, s.a, s.valid);
    }
    target_colour(d, plan.ctx_target[member], x, y, s.b);
  } else {
    const int row = -(member + 1);
    bool valid_b;
    warp_context<scalar_t, acc_t>(d, plan, plan.mvrc_a[row], padding, x, y, s.a, s.valid);
    warp_context<scalar_t, acc_t>(d, plan, plan.mvrc_b[row], padding, x, y, s.b, valid_b);
    s.valid = s.valid && valid_b;
  }
  return s;
}

// One context's warp at one region entry.
template <typename acc_t>
struct WarpSample {
  acc_t a[3];
  bool valid;
};

// Warps of contexts over one tile's halo region, each computed on first use: an MVRC row
// compares two warps that rows of other groups of the same target also make, so without
// it most warps of a tile are made twice. slot[2k + padding] is the slot of context k
// warped with that padding (-1: not cached), keys[slot] = 2k + padding; filled[slot] says
// whether it is computed. With `grads` (backward), dL/d(warped colour) of every slot is
// summed over the tile's groups and chained through each warp once.
template <typename acc_t>
struct WarpCache {
  const int* slot;
  const int* keys;
  int num_slots;
  unsigned char* filled;
  WarpSample<acc_t>* warps;  // (num_slots, tile.size(halo))
  int halo;
  acc_t* grads;  // (num_slots, tile.TH * tile.TW, 3) or null
};

// The slot of context k with `padding`, filled over the tile if it was not yet.
ARTICU_EXEC_TEMPLATE
template <typename scalar_t, typename acc_t, typename Exec>
ARTICU_HD const WarpSample<acc_t>* cached_warp(const Exec& ex, const Data<scalar_t>& d, const context::Plan& plan,
                                               const Tile& tile, const WarpCache<acc_t>& cache, int k, int padding) {
  const int s = cache.slot[2 * k + padding];
  WarpSample<acc_t>* w = cache.warps + static_cast<long>(s) * tile.size(cache.halo);
  if (!cache.filled[s]) {
    ex.for_each(tile.size(cache.halo), [&](int i) {
      int y, x;
      tile.pixel(cache.halo, i, y, x);
      warp_context<scalar_t, acc_t>(d, plan, k, padding, reflect_index(x, d.W), reflect_index(y, d.H), w[i].a,
                                    w[i].valid);
    });
    ex.sync();
    if (ex.thread_rank() == 0) cache.filled[s] = 1;
    ex.sync();
  }
  return w;
}

// Samples group member `member` over the tile and its halo into `region`; every
// entry holds the value at the reflected image pixel (see Tile). With a cache (of the
// same halo), warps come from it; the values are the same.
ARTICU_EXEC_TEMPLATE
template <typename scalar_t, typename acc_t, typename Exec>
ARTICU_HD void fill_region(const Exec& ex, const Data<scalar_t>& d, const context::Plan& plan, const Tile& tile,
                           int halo, int member, int padding, bool identity, PixelSample<acc_t>* region,
                           const WarpCache<acc_t>* cache = nullptr) {
  if (cache && !identity) {
    const bool mvrc = member < 0;
    const WarpSample<acc_t>* wa =
        cached_warp<scalar_t, acc_t>(ex, d, plan, tile, *cache, mvrc ? plan.mvrc_a[-(member + 1)] : member, padding);
    const WarpSample<acc_t>* wb =
        mvrc ? cached_warp<scalar_t, acc_t>(ex, d, plan, tile, *cache, plan.mvrc_b[-(member + 1)], padding) : nullptr;
    const int n = mvrc ? 0 : plan.ctx_target[member];
    ex.for_each(tile.size(halo), [&](int i) {
      PixelSample<acc_t>& r = region[i];
      for (int c = 0; c < 3; ++c) r.a[c] = wa[i].a[c];
      r.valid = wa[i].valid;
      if (mvrc) {
        for (int c = 0; c < 3; ++c) r.b[c] = wb[i].a[c];
        r.valid = r.valid && wb[i].valid;
      } else {
        int y, x;
        tile.pixel(halo, i, y, x);
        target_colour(d, n, reflect_index(x, d.W), reflect_index(y, d.H), r.b);
      }
    });
    return;
  }
  ex.for_each(tile.size(halo), [&](int i) {
    int y, x;
    tile.pixel(halo, i, y, x);
    region[i] = sample_member<scalar_t, acc_t>(d, plan, member, padding, identity, reflect_index(x, d.W),
                                               reflect_index(y, d.H));
  });
}

// Sums over the 3x3 window at region position (ry, rx), channel c.
template <typename acc_t>
ARTICU_HD WindowSums<acc_t> window_sums(const PixelSample<acc_t>* region, int cols, int ry, int rx, int c) {
  WindowSums<acc_t> s{0, 0, 0, 0, 0};
  for (int dy = -1; dy <= 1; ++dy)
    for (int dx = -1; dx <= 1; ++dx) {
      const PixelSample<acc_t>& q = region[(ry + dy) * cols + rx + dx];
      s.a += q.a[c];
      s.b += q.b[c];
      s.aa += q.a[c] * q.a[c];
      s.bb += q.b[c] * q.b[c];
      s.ab += q.a[c] * q.b[c];
    }
  return s;
}

// Photometric error at region position (ry, rx) of a region with `cols`
// columns holding PixelSamples.
template <typename acc_t>
ARTICU_HD acc_t window_error(const PixelSample<acc_t>* region, int cols, int ry, int rx) {
  acc_t pe = 0;
  const PixelSample<acc_t>& centre = region[ry * cols + rx];
  for (int c = 0; c < 3; ++c) {
    pe += acc_t(kSsimWeight / 3) * ssim_term(window_sums(region, cols, ry, rx, c)).loss +
          acc_t(kL1Weight / 3) * fabs(centre.a[c] - centre.b[c]);
  }
  return pe;
}

// ---- forward -----------------------------------------------------------------

// Per-pixel running state of a group's reduction over its candidates.
template <typename acc_t>
struct Reduction {
  acc_t best, best_identity, sum;
  int best_member, count;
};

// Scratch needed by forward_tile, in acc_t-sized... bytes.
template <typename acc_t>
ARTICU_HD long forward_scratch_bytes(int TH, int TW) {
  return static_cast<long>(TH + 2) * (TW + 2) * sizeof(PixelSample<acc_t>) +
         static_cast<long>(TH) * TW * sizeof(Reduction<acc_t>);
}

// Evaluates group g on one tile: loss (G, H, W), valid (G, H, W), selection
// (G, H, W): for min groups the index of the winning member in group order
// (-1 where invalid), for mean groups the number of valid candidates.
ARTICU_EXEC_TEMPLATE
template <typename scalar_t, typename acc_t, typename Exec>
ARTICU_HD void forward_tile(const Exec& ex, const Data<scalar_t>& d, const context::Plan& plan, int g, Tile tile,
                            void* scratch, scalar_t* loss, bool* valid_out, int* selection,
                            const WarpCache<acc_t>* cache = nullptr) {
  PixelSample<acc_t>* region = static_cast<PixelSample<acc_t>*>(scratch);
  Reduction<acc_t>* state = reinterpret_cast<Reduction<acc_t>*>(region + tile.size(1));
  const int H = d.H, W = d.W, cols = tile.cols(1);
  const int reduce = plan.group_reduce[g], padding = plan.group_padding[g];
  const bool automask = reduce == kMin && plan.group_automask[g] != 0;
  const acc_t inf = acc_t(INFINITY);
  ex.for_each(tile.TH * tile.TW, [&](int i) { state[i] = Reduction<acc_t>{inf, inf, acc_t(0), -1, 0}; });
  const int first = plan.group_offsets[g], last = plan.group_offsets[g + 1];
  for (int pass = 0; pass < (automask ? 2 : 1); ++pass) {
    const bool identity = pass == 1;
    for (int j = first; j < last; ++j) {
      const int member = plan.group_members[j];
      if (identity && member < 0) continue;  // MVRC rows have no unwarped competitor
      ex.sync();
      fill_region<scalar_t, acc_t>(ex, d, plan, tile, 1, member, padding, identity, region, cache);
      ex.sync();
      ex.for_each(tile.TH * tile.TW, [&](int i) {
        const int ty = i / tile.TW, tx = i % tile.TW;
        if (tile.y0 + ty >= H || tile.x0 + tx >= W) return;
        const int ry = ty + 1, rx = tx + 1;
        if (!region[ry * cols + rx].valid) return;
        const acc_t pe = window_error(region, cols, ry, rx);
        Reduction<acc_t>& st = state[i];
        if (identity) {
          const acc_t e = pe + acc_t(kAutomaskOffset);
          if (e < st.best_identity) st.best_identity = e;
        } else if (reduce == kMin) {
          if (pe < st.best) {
            st.best = pe;
            st.best_member = j - first;
          }
        } else {
          st.sum += pe;
          st.count += 1;
        }
      });
    }
  }
  ex.sync();
  const int n = plan.group_target[g];
  ex.for_each(tile.TH * tile.TW, [&](int i) {
    const int y = tile.y0 + i / tile.TW, x = tile.x0 + i % tile.TW;
    if (y >= H || x >= W) return;
    const long idx = static_cast<long>(y) * W + x, out = static_cast<long>(g) * H * W + idx;
    const Reduction<acc_t>& st = state[i];
    bool ok = reduce == kMin ? st.best_member >= 0 && !(st.best_identity < st.best) : st.count > 0;
    if (d.target_mask && d.target_mask[static_cast<long>(n) * H * W + idx] == 0) ok = false;
    loss[out] = static_cast<scalar_t>(ok ? (reduce == kMin ? st.best : st.sum / acc_t(st.count)) : acc_t(0));
    valid_out[out] = ok;
    selection[out] = reduce == kMin ? (ok ? st.best_member : -1) : (ok ? st.count : 0);
  });
}

// ---- backward ----------------------------------------------------------------

// Backward coefficients at pixel p for one candidate, already scaled by the
// upstream gradient that p's loss sends to this candidate:
//   dL/da_q = sum_p m(p,q) (ka + 2 kaa a_q + kab b_q) + [q == p] l1
//   dL/db_q = sum_p m(p,q) (kb + 2 kbb b_q + kab a_q) - [q == p] l1
template <typename acc_t>
struct Coeffs {
  acc_t ka[3], kaa[3], kab[3], kb[3], kbb[3], l1[3];
};

// Backward scratch: region 2 samples, region 1 coefficients, the `active` flag (16 bytes),
// then the colour gradients of one member's two sides (used without a warp cache).
template <typename acc_t>
ARTICU_HD long backward_member_grads_offset(int TH, int TW) {
  return static_cast<long>(TH + 4) * (TW + 4) * sizeof(PixelSample<acc_t>) +
         static_cast<long>(TH + 2) * (TW + 2) * sizeof(Coeffs<acc_t>) + 16;
}
template <typename acc_t>
ARTICU_HD long backward_scratch_bytes(int TH, int TW) {
  return backward_member_grads_offset<acc_t>(TH, TW) + 2L * TH * TW * 3 * sizeof(acc_t);
}

// Pose-gradient accumulator of one thread for one tile (12 = top 3x4 of src_T_tgt).
constexpr int kPoseGrads = 12;

// Chains dL/d(warped colour of context k at (x, y)) into dL/dD and dL/dT_k.
template <typename scalar_t, typename acc_t>
ARTICU_HD acc_t warp_backward(const Data<scalar_t>& d, const context::Plan& plan, int k, int padding, int x, int y,
                              const acc_t grad_colour[3], acc_t pose_grad[kPoseGrads]) {
  if (grad_colour[0] == acc_t(0) && grad_colour[1] == acc_t(0) && grad_colour[2] == acc_t(0)) return acc_t(0);
  bool valid;
  context::Projection<acc_t> p;
  warp_context<scalar_t, acc_t>(d, plan, k, padding, x, y, static_cast<acc_t*>(nullptr), valid, &p);
  if (!p.r.has_coords) return acc_t(0);  // sampled at a constant sentinel
  const long plane = static_cast<long>(d.H) * d.W;
  acc_t gu, gv;
  sample3_vjp(d.source_images + plan.ctx_source[k] * 3 * plane, d.H, d.W, p.u, p.v, padding, grad_colour, gu, gv);
  acc_t params[kReprojectNumParamGrads];
  for (int i = 0; i < kReprojectNumParamGrads; ++i) params[i] = 0;
  const acc_t gd = reproject_backward_pixel<acc_t>(p.r, gu, gv, acc_t(0), p.T, p.Ks, x, y, params);
  for (int i = 0; i < kPoseGrads; ++i) pose_grad[i] += params[kReprojectGradPose + i];
  return gd;
}

// Gradients of every group of target n on one tile: dL/dD into grad_depth
// (N, H, W), dL/dT of each context into pose_partials[(k * num_tiles + tile_id) * 12]
// (each slot written by this tile only, so the sum order is fixed).
// `reduce_pose(acc, out)` adds a per-thread accumulator into out over the executor.
ARTICU_EXEC_TEMPLATE
template <typename scalar_t, typename acc_t, typename Exec, typename ReducePose>
ARTICU_HD void backward_tile(const Exec& ex, const ReducePose& reduce_pose, const Data<scalar_t>& d,
                             const context::Plan& plan, int n, Tile tile, int tile_id, int num_tiles, void* scratch,
                             const scalar_t* grad_loss, const int* selection, acc_t* grad_depth_tile,
                             scalar_t* grad_depth, acc_t* pose_partials, const WarpCache<acc_t>* cache = nullptr) {
  PixelSample<acc_t>* region = static_cast<PixelSample<acc_t>*>(scratch);
  Coeffs<acc_t>* coeffs = reinterpret_cast<Coeffs<acc_t>*>(region + tile.size(2));
  int* active = reinterpret_cast<int*>(coeffs + tile.size(1));
  const int H = d.H, W = d.W, cols2 = tile.cols(2), cols1 = tile.cols(1);
  ex.for_each(tile.TH * tile.TW, [&](int i) { grad_depth_tile[i] = acc_t(0); });
  // Warp gradients summed per cached warp and chained once at the end (the chain is linear).
  const bool deferred = cache && cache->grads;
  const int pixels = tile.TH * tile.TW;
  acc_t* member_grads = reinterpret_cast<acc_t*>(static_cast<unsigned char*>(scratch) +
                                                 backward_member_grads_offset<acc_t>(tile.TH, tile.TW));
  // Chains the colour gradients `grads` (pixels x 3) of context k's warp into dL/dD and
  // the tile's pose partial of k.
  auto chain = [&](int k, int padding, const acc_t* grads) {
    acc_t pose[kPoseGrads];
    for (int i = 0; i < kPoseGrads; ++i) pose[i] = 0;
    ex.for_each(pixels, [&](int i) {
      const int y = tile.y0 + i / tile.TW, x = tile.x0 + i % tile.TW;
      if (y >= H || x >= W) return;
      grad_depth_tile[i] += warp_backward<scalar_t, acc_t>(d, plan, k, padding, x, y, grads + i * 3, pose);
    });
    reduce_pose(pose, pose_partials + (static_cast<long>(k) * num_tiles + tile_id) * kPoseGrads);
  };
  if (deferred) ex.for_each(cache->num_slots * pixels * 3, [&](int i) { cache->grads[i] = acc_t(0); });
  for (int gi = plan.target_offsets[n]; gi < plan.target_offsets[n + 1]; ++gi) {
    const int g = plan.target_groups[gi];
    const int reduce = plan.group_reduce[g], padding = plan.group_padding[g];
    const int first = plan.group_offsets[g], last = plan.group_offsets[g + 1];
    for (int j = first; j < last; ++j) {
      const int member = plan.group_members[j];
      ex.sync();
      // Min groups: only pixels that selected this member pass gradient to it.
      if (ex.thread_rank() == 0) *active = 0;
      ex.sync();
      ex.for_each(tile.size(1), [&](int i) {
        int y, x;
        tile.pixel(1, i, y, x);
        if (y < 0 || x < 0 || y >= H || x >= W) return;
        const long out = static_cast<long>(g) * H * W + static_cast<long>(y) * W + x;
        const int sel = selection[out];
        if ((reduce == kMin ? sel == j - first : sel > 0) && grad_loss[out] != scalar_t(0)) *active = 1;
      });
      ex.sync();
      if (*active == 0) continue;  // uniform across the block: every thread read the same flag
      fill_region<scalar_t, acc_t>(ex, d, plan, tile, 2, member, padding, false, region, cache);
      ex.sync();
      // Coefficients at every pixel p whose window can reach the tile.
      ex.for_each(tile.size(1), [&](int i) {
        int y, x;
        tile.pixel(1, i, y, x);
        Coeffs<acc_t>& k = coeffs[i];
        for (int c = 0; c < 3; ++c) k.ka[c] = k.kaa[c] = k.kab[c] = k.kb[c] = k.kbb[c] = k.l1[c] = 0;
        if (y < 0 || x < 0 || y >= H || x >= W) return;
        const long out = static_cast<long>(g) * H * W + static_cast<long>(y) * W + x;
        const int sel = selection[out];
        const int ry = i / cols1 + 1, rx = i % cols1 + 1;  // p in region 2
        const PixelSample<acc_t>& centre = region[ry * cols2 + rx];
        acc_t G = 0;
        if (reduce == kMin) G = sel == j - first ? static_cast<acc_t>(grad_loss[out]) : acc_t(0);
        else if (sel > 0 && centre.valid) G = static_cast<acc_t>(grad_loss[out]) / acc_t(sel);
        if (G == acc_t(0)) return;
        for (int c = 0; c < 3; ++c) {
          const SsimTerm<acc_t> t = ssim_term(window_sums(region, cols2, ry, rx, c));
          const acc_t w = G * acc_t(kSsimWeight / 3) / acc_t(9);
          k.ka[c] = w * t.d_mu_a;
          k.kaa[c] = w * t.d_e_aa;
          k.kab[c] = w * t.d_e_ab;
          k.kb[c] = w * t.d_mu_b;
          k.kbb[c] = w * t.d_e_bb;
          k.l1[c] = G * acc_t(kL1Weight / 3) * sign_of(centre.a[c] - centre.b[c]);
        }
      });
      ex.sync();
      const int ctx_a = member >= 0 ? member : plan.mvrc_a[-(member + 1)];
      const int ctx_b = member >= 0 ? -1 : plan.mvrc_b[-(member + 1)];
      // The colour gradients of both sides go to the cache's per-warp sums, or to this
      // member's buffers, chained below: the chain through the warp runs in a stage of its
      // own, which keeps the registers of this stage and of the chain apart.
      acc_t* sum_a =
          deferred ? cache->grads + static_cast<long>(cache->slot[2 * ctx_a + padding]) * pixels * 3 : member_grads;
      acc_t* sum_b = ctx_b < 0  ? nullptr
                     : deferred ? cache->grads + static_cast<long>(cache->slot[2 * ctx_b + padding]) * pixels * 3
                                : member_grads + pixels * 3;
      ex.for_each(tile.TH * tile.TW, [&](int i) {
        const int ty = i / tile.TW, tx = i % tile.TW, y = tile.y0 + ty, x = tile.x0 + tx;
        if (y >= H || x >= W) return;
        const PixelSample<acc_t>& q = region[(ty + 2) * cols2 + tx + 2];
        acc_t grad_a[3] = {0, 0, 0}, grad_b[3] = {0, 0, 0};
        int mx[3];
        for (int dx = -1; dx <= 1; ++dx) mx[dx + 1] = x + dx < 0 || x + dx >= W ? 0 : window_multiplicity(x + dx, x, W);
        for (int dy = -1; dy <= 1; ++dy) {
          const int py = y + dy;
          if (py < 0 || py >= H) continue;
          const int my = window_multiplicity(py, y, H);
          for (int dx = -1; dx <= 1; ++dx) {
            const int px = x + dx;
            if (px < 0 || px >= W) continue;
            const acc_t m = acc_t(my * mx[dx + 1]);
            if (m == acc_t(0)) continue;
            const Coeffs<acc_t>& k = coeffs[(ty + 1 + dy) * cols1 + tx + 1 + dx];
            for (int c = 0; c < 3; ++c) {
              grad_a[c] += m * (k.ka[c] + 2 * k.kaa[c] * q.a[c] + k.kab[c] * q.b[c]);
              grad_b[c] += m * (k.kb[c] + 2 * k.kbb[c] * q.b[c] + k.kab[c] * q.a[c]);
            }
          }
        }
        const Coeffs<acc_t>& own = coeffs[(ty + 1) * cols1 + tx + 1];
        for (int c = 0; c < 3; ++c) {
          grad_a[c] += own.l1[c];
          grad_b[c] -= own.l1[c];
        }
        acc_t* ga = sum_a + i * 3;
        for (int c = 0; c < 3; ++c) ga[c] = (deferred ? ga[c] : acc_t(0)) + grad_a[c];
        if (sum_b) {
          acc_t* gb = sum_b + i * 3;
          for (int c = 0; c < 3; ++c) gb[c] = (deferred ? gb[c] : acc_t(0)) + grad_b[c];
        }
      });
      if (deferred) continue;
      ex.sync();
      chain(ctx_a, padding, sum_a);
      if (sum_b) chain(ctx_b, padding, sum_b);
    }
  }
  ex.sync();
  for (int s = 0; deferred && s < cache->num_slots; ++s)
    chain(cache->keys[s] / 2, cache->keys[s] % 2, cache->grads + static_cast<long>(s) * pixels * 3);
  ex.sync();
  ex.for_each(tile.TH * tile.TW, [&](int i) {
    const int y = tile.y0 + i / tile.TW, x = tile.x0 + i % tile.TW;
    if (y < H && x < W)
      grad_depth[static_cast<long>(n) * H * W + static_cast<long>(y) * W + x] =
          static_cast<scalar_t>(grad_depth_tile[i]);
  });
}

}  // namespace photometric
}  // namespace articu
