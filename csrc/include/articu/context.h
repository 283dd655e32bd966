// The warp of one context row at one target pixel, shared by every context op
// (photometric, depth and normal consistency):
//   p' = K_src src_T_tgt D(p) K_tgt^-1 p, valid where the depth is usable, the point
//   is in front of the source camera (z > eps), p' lies in the source image and the
//   source pixel nearest to p' is not masked.
#pragma once

#include "articu/geometry.h"
#include "articu/reproject.h"

#include <math.h>

namespace articu {
namespace context {

template <typename acc_t>
struct Projection {
  ReprojectPixel<acc_t> r;
  acc_t u, v;  // p' (the no-coordinate sentinel where undefined)
  bool valid;
  acc_t T[16], Ks[9];  // the row's src_T_tgt and K_src in the maths type
};

// `d` is any view with target_depth (N,1,H,W), src_T_tgt (C,4,4), K_src, K_tgt_inv
// (C,3,3), source_mask (M,H,W) or null, H, W and eps.
template <typename acc_t, typename Data>
ARTICU_HD void project(const Data& d, int k, int target, int source, int x, int y, Projection<acc_t>& p) {
  const long plane = static_cast<long>(d.H) * d.W, idx = static_cast<long>(y) * d.W + x;
  acc_t Ki[9];
  for (int i = 0; i < 16; ++i) p.T[i] = static_cast<acc_t>(d.src_T_tgt[k * 16 + i]);
  for (int i = 0; i < 9; ++i) {
    p.Ks[i] = static_cast<acc_t>(d.K_src[k * 9 + i]);
    Ki[i] = static_cast<acc_t>(d.K_tgt_inv[k * 9 + i]);
  }
  p.r = reproject_eval<acc_t>(static_cast<acc_t>(d.target_depth[target * plane + idx]), Ki, p.T, p.Ks, x, y, d.H, d.W,
                              static_cast<acc_t>(d.eps));
  acc_t z;
  reproject_outputs(p.r, p.u, p.v, z);
  p.valid = p.r.valid;
  if (p.valid && d.source_mask) {
    // Nearest pixel, rounding half to even like grid_sample's nearest mode.
    const int mx = static_cast<int>(rint(p.u)), my = static_cast<int>(rint(p.v));
    p.valid = d.source_mask[source * plane + static_cast<long>(my) * d.W + mx] != 0;
  }
}

// d(bilinear weight of tap (dx, dy)) / du and / dv.
template <typename acc_t>
ARTICU_HD void tap_weight_grads(const BilinearTaps<acc_t>& taps, int dx, int dy, acc_t& dw_du, acc_t& dw_dv) {
  dw_du = (dx ? acc_t(1) : acc_t(-1)) * (dy ? taps.ay : acc_t(1) - taps.ay);
  dw_dv = (dy ? acc_t(1) : acc_t(-1)) * (dx ? taps.ax : acc_t(1) - taps.ax);
}

}  // namespace context
}  // namespace articu
