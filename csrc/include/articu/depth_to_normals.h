// Per-pixel forward and backward of articu::depth_to_normals, shared by the
// CPU loop and the CUDA threads. Depth planes are contiguous (H, W) arrays of
// one batch element; `acc_t` is the float type the maths runs in.
#pragma once

#include "articu/geometry.h"

namespace articu {

template <typename scalar_t, typename acc_t>
struct NormalStencil {
  Vec3<acc_t> c, a, b;
};

// Loads the stencil of pixel (u, v) as 3D points; false if any depth is unusable
// or the image has no neighbour in one direction.
template <typename scalar_t, typename acc_t>
ARTICU_HD bool load_normal_stencil(const scalar_t* depth, const acc_t* K_inv, int u, int v, int H, int W,
                                   NormalStencil<scalar_t, acc_t>& s) {
  const int ua = normal_neighbour(u, W), vb = normal_neighbour(v, H);
  if (ua < 0 || vb < 0) return false;
  const acc_t dc = static_cast<acc_t>(depth[v * W + u]);
  const acc_t da = static_cast<acc_t>(depth[v * W + ua]);
  const acc_t db = static_cast<acc_t>(depth[vb * W + u]);
  if (!usable_depth(dc) || !usable_depth(da) || !usable_depth(db)) return false;
  s.c = dc * pixel_ray(K_inv, acc_t(u), acc_t(v));
  s.a = da * pixel_ray(K_inv, acc_t(ua), acc_t(v));
  s.b = db * pixel_ray(K_inv, acc_t(u), acc_t(vb));
  return true;
}

// Writes the unit normal of pixel (u, v) into channel planes normals[k*plane];
// zero where the normal is undefined.
template <typename scalar_t, typename acc_t>
ARTICU_HD void depth_to_normals_pixel(const scalar_t* depth, const acc_t* K_inv, int u, int v, int H, int W,
                                      scalar_t* normals) {
  const long plane = static_cast<long>(H) * W, idx = static_cast<long>(v) * W + u;
  Vec3<acc_t> n{0, 0, 0};
  NormalStencil<scalar_t, acc_t> s;
  NormalParts<acc_t> parts;
  if (load_normal_stencil(depth, K_inv, u, v, H, W, s) && normal_from_points(s.c, s.a, s.b, parts))
    n = unit_normal(parts);
  normals[idx] = static_cast<scalar_t>(n.x);
  normals[plane + idx] = static_cast<scalar_t>(n.y);
  normals[2 * plane + idx] = static_cast<scalar_t>(n.z);
}

// dL/dP of the three stencil points (centre, horizontal, vertical neighbour)
// of pixel (u, v)'s normal; false (and nothing written) where it has none.
template <typename scalar_t, typename acc_t>
ARTICU_HD bool normal_stencil_grads(const scalar_t* grad_normals, const scalar_t* depth, const acc_t* K_inv, int u,
                                    int v, int H, int W, Vec3<acc_t> (&grads)[3]) {
  NormalStencil<scalar_t, acc_t> s;
  NormalParts<acc_t> parts;
  if (!load_normal_stencil(depth, K_inv, u, v, H, W, s) || !normal_from_points(s.c, s.a, s.b, parts)) return false;
  const long plane = static_cast<long>(H) * W, idx = static_cast<long>(v) * W + u;
  const Vec3<acc_t> g{static_cast<acc_t>(grad_normals[idx]), static_cast<acc_t>(grad_normals[plane + idx]),
                      static_cast<acc_t>(grad_normals[2 * plane + idx])};
  normal_from_points_vjp(s.c, s.a, s.b, parts, g, grads[0], grads[1], grads[2]);
  return true;
}

// Stencil gradients computed on demand (one pass; suits the GPU, where
// recomputing is cheaper than a round trip through memory).
template <typename scalar_t, typename acc_t>
struct RecomputedStencilGrads {
  const scalar_t* grad_normals;
  const scalar_t* depth;
  const acc_t* K_inv;
  ARTICU_HD Vec3<acc_t> operator()(int pu, int pv, int role, int H, int W) const {
    Vec3<acc_t> g[3];
    if (!normal_stencil_grads(grad_normals, depth, K_inv, pu, pv, H, W, g)) return {0, 0, 0};
    return g[role];
  }
};

// Stencil gradients read from a (H, W, 9) buffer filled by normal_stencil_grads
// (two passes; suits the CPU, where each normal is then evaluated once).
template <typename acc_t>
struct StoredStencilGrads {
  const acc_t* buffer;
  ARTICU_HD Vec3<acc_t> operator()(int pu, int pv, int role, int H, int W) const {
    const acc_t* g = buffer + (static_cast<long>(pv) * W + pu) * 9 + role * 3;
    return {g[0], g[1], g[2]};
  }
};

// Gather-form backward for pixel q = (u, v): sums the gradient that every
// normal whose stencil contains q sends to the 3D point P_q, then returns
// dL/dD_q. If grad_K_inv is non-null, adds q's share of dL/dK^-1 (row-major 3x3).
template <typename scalar_t, typename acc_t, typename StencilGrads>
ARTICU_HD acc_t depth_to_normals_backward_pixel(const StencilGrads& stencil_grads, const scalar_t* depth,
                                                const acc_t* K_inv, int u, int v, int H, int W, acc_t* grad_K_inv) {
  Vec3<acc_t> grad_point{0, 0, 0};
  // Pixels p whose stencil (c = p, a = horizontal, b = vertical neighbour) holds q.
  const int cand_u[5] = {u, u - 1, u + 1, u, u};
  const int cand_v[5] = {v, v, v, v - 1, v + 1};
  for (int k = 0; k < 5; ++k) {
    const int pu = cand_u[k], pv = cand_v[k];
    if (pu < 0 || pv < 0 || pu >= W || pv >= H) continue;
    // Role of q in p's stencil: 0 centre, 1 horizontal, 2 vertical neighbour.
    int role;
    if (k == 0) role = 0;
    else if (k <= 2) role = normal_neighbour(pu, W) == u ? 1 : -1;
    else role = normal_neighbour(pv, H) == v ? 2 : -1;
    if (role >= 0) grad_point = grad_point + stencil_grads(pu, pv, role, H, W);
  }
  const Vec3<acc_t> ray = pixel_ray(K_inv, acc_t(u), acc_t(v));
  if (grad_K_inv != nullptr) {
    // P_q = D_q K^-1 [u v 1]^T
    const acc_t d = static_cast<acc_t>(depth[static_cast<long>(v) * W + u]);
    if (usable_depth(d)) add_outer3(grad_K_inv, 3, d * grad_point, Vec3<acc_t>{acc_t(u), acc_t(v), acc_t(1)});
  }
  return dot(grad_point, ray);
}

}  // namespace articu
