// Per-pixel maths of articu::normal_terms, shared by the CPU loop and the CUDA
// threads: the target-view normal consistency NC = 1 - |a . b| of the unit
// estimated and prior normals, and the camera height loss |h - h_gt| with
// h = |D (n . K^-1 p)| on the ground pixels. Normal planes are (3, H, W) of one image.
#pragma once

#include "articu/geometry.h"

#include <cmath>
#include <limits>

namespace articu {

// n / |n| and whether it exists: finite, |n|^2 finite and above the smallest normal.
template <typename T>
struct UnitNormal {
  Vec3<T> n;
  T inv_norm;
  bool ok;
};

template <typename T>
ARTICU_HD UnitNormal<T> unit_normal_at(const T* normals, long plane, long i) {
  const Vec3<T> n{normals[i], normals[plane + i], normals[2 * plane + i]};
  const T sq = dot(n, n);
  UnitNormal<T> r{{0, 0, 0}, 0, false};
  if (!(is_finite_value(sq) && sq > std::numeric_limits<T>::min())) return r;  // NaN fails too
  r.inv_norm = T(1) / std::sqrt(sq);
  r.n = r.inv_norm * n;
  r.ok = true;
  return r;
}

// d/dn of f(n / |n|) from g = df/d(unit): (g - (g . a) a) / |n|.
template <typename T>
ARTICU_HD Vec3<T> unit_normal_vjp(const UnitNormal<T>& a, Vec3<T> g) {
  return a.inv_norm * (g - dot(g, a.n) * a.n);
}

template <typename T>
ARTICU_HD T sign_of(T x) {
  return x > T(0) ? T(1) : (x < T(0) ? T(-1) : T(0));
}

// Gradient outputs of one pixel (each scaled by the upstream gradient).
template <typename T>
struct NormalTermsGrads {
  Vec3<T> est, prior;  // dL/dn_est, dL/dn_prior
  T depth, h_gt;       // dL/dD, dL/dh_gt
  T K_inv[9];          // dL/dK^-1 (row-major)
};

// NC of pixel i; `keep` is the optional mask. Adds its gradients into g when non-null.
template <typename T>
ARTICU_HD T target_nc_pixel(const T* est, const T* prior, long plane, long i, bool keep, bool& valid, T grad = T(0),
                            NormalTermsGrads<T>* g = nullptr) {
  const auto a = unit_normal_at(est, plane, i), b = unit_normal_at(prior, plane, i);
  valid = a.ok && b.ok && keep;
  if (!valid) return T(0);
  const T c = dot(a.n, b.n);
  if (g) {  // d(1 - |c|)/da = -sign(c) b, and symmetrically for b
    const T k = -grad * sign_of(c);
    g->est = g->est + unit_normal_vjp(a, k * b.n);
    g->prior = unit_normal_vjp(b, k * a.n);
  }
  return T(1) - std::abs(c);
}

// Camera height loss of pixel (u, v) under K_inv (row-major 3x3); `ground` the mask.
// Adds its gradients into g when non-null.
template <typename T>
ARTICU_HD T camera_height_pixel(const T* depth, const T* est, const T* K_inv, long plane, long i, int u, int v,
                                bool ground, T h_gt, bool& valid, T grad = T(0), NormalTermsGrads<T>* g = nullptr) {
  const auto a = unit_normal_at(est, plane, i);
  const T d = depth[i];
  valid = ground && a.ok && usable_depth(d);
  if (!valid) return T(0);
  const Vec3<T> ray = pixel_ray(K_inv, T(u), T(v));
  const T q = d * dot(a.n, ray), h = std::abs(q);
  if (g) {
    const T s = grad * sign_of(h - h_gt);
    const T dq = s * sign_of(q);  // dL/dq, q = D (a . ray)
    g->depth = dq * dot(a.n, ray);
    g->est = g->est + unit_normal_vjp(a, (dq * d) * ray);
    g->h_gt = -s;
    const Vec3<T> dray = (dq * d) * a.n;
    const T p[3] = {T(u), T(v), T(1)}, r[3] = {dray.x, dray.y, dray.z};
    for (int row = 0; row < 3; ++row)
      for (int col = 0; col < 3; ++col) g->K_inv[3 * row + col] = r[row] * p[col];
  }
  return std::abs(h - h_gt);
}

}  // namespace articu
