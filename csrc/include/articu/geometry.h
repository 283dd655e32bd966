// Pinhole and rigid-body maths shared by the CPU and CUDA kernels.
// Everything here is header-only and host+device so that both backends run
// the same formulas; kernels only add the memory access around them.
//
// Conventions (kornia's): pixel (u, v) has its centre at integer coordinates
// (align_corners=True), u runs along W and v along H. Matrices are row-major
// 3x3 (K, K^-1) and 4x4 rigid transforms a_T_b whose last row is taken to be
// [0 0 0 1] (it is never read).
#pragma once

#include <cmath>

#if defined(__CUDACC__) || defined(__HIPCC__)
#define ARTICU_HD __host__ __device__ __forceinline__
#else
#define ARTICU_HD inline
#endif

namespace articu {

template <typename T>
struct Vec3 {
  T x, y, z;
};

template <typename T>
ARTICU_HD Vec3<T> operator+(Vec3<T> a, Vec3<T> b) {
  return {a.x + b.x, a.y + b.y, a.z + b.z};
}
template <typename T>
ARTICU_HD Vec3<T> operator-(Vec3<T> a, Vec3<T> b) {
  return {a.x - b.x, a.y - b.y, a.z - b.z};
}
template <typename T>
ARTICU_HD Vec3<T> operator*(T s, Vec3<T> a) {
  return {s * a.x, s * a.y, s * a.z};
}
template <typename T>
ARTICU_HD T dot(Vec3<T> a, Vec3<T> b) {
  return a.x * b.x + a.y * b.y + a.z * b.z;
}
template <typename T>
ARTICU_HD Vec3<T> cross(Vec3<T> a, Vec3<T> b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}

// y = M x for a row-major 3x3 block with row stride `ld` (3 for K, 4 for the
// rotation inside a 4x4 pose).
template <typename T>
ARTICU_HD Vec3<T> matvec3(const T* m, int ld, Vec3<T> x) {
  return {m[0] * x.x + m[1] * x.y + m[2] * x.z, m[ld] * x.x + m[ld + 1] * x.y + m[ld + 2] * x.z,
          m[2 * ld] * x.x + m[2 * ld + 1] * x.y + m[2 * ld + 2] * x.z};
}
// y = M^T x, the vector-Jacobian product of matvec3 with respect to x.
template <typename T>
ARTICU_HD Vec3<T> matvec3_t(const T* m, int ld, Vec3<T> g) {
  return {m[0] * g.x + m[ld] * g.y + m[2 * ld] * g.z, m[1] * g.x + m[ld + 1] * g.y + m[2 * ld + 1] * g.z,
          m[2] * g.x + m[ld + 2] * g.y + m[2 * ld + 2] * g.z};
}
// acc += g x^T (row-major 3x3 block, row stride ld): the matrix gradient of y = M x.
template <typename T>
ARTICU_HD void add_outer3(T* acc, int ld, Vec3<T> g, Vec3<T> x) {
  const T gv[3] = {g.x, g.y, g.z};
  for (int r = 0; r < 3; ++r) {
    acc[r * ld + 0] += gv[r] * x.x;
    acc[r * ld + 1] += gv[r] * x.y;
    acc[r * ld + 2] += gv[r] * x.z;
  }
}

// ---- back-projection, rigid transform, projection ------------------------

// Ray K^-1 [u v 1]^T; the 3D point is depth times this ray (z-depth).
template <typename T>
ARTICU_HD Vec3<T> pixel_ray(const T* K_inv, T u, T v) {
  return matvec3(K_inv, 3, Vec3<T>{u, v, T(1)});
}

// a_T_b applied to a point of frame b: R p + t.
template <typename T>
ARTICU_HD Vec3<T> transform_point(const T* a_T_b, Vec3<T> p) {
  Vec3<T> r = matvec3(a_T_b, 4, p);
  return {r.x + a_T_b[3], r.y + a_T_b[7], r.z + a_T_b[11]};
}

// Finite test that needs no <cmath> overloads on either side (no fast-math here).
template <typename T>
ARTICU_HD bool is_finite_value(T x) {
  return x - x == T(0);
}

// A depth that can be back-projected: positive and finite (NaN fails both).
template <typename T>
ARTICU_HD bool usable_depth(T d) {
  return d > T(0) && d < T(INFINITY);
}

// Inside the image under align_corners=True: every bilinear tap is a real pixel.
template <typename T>
ARTICU_HD bool inside_image(T u, T v, int W, int H) {
  return u >= T(0) && v >= T(0) && u <= T(W - 1) && v <= T(H - 1);
}

// ---- bilinear sampling (align_corners=True) -------------------------------

// The four taps around (u, v): (x0,y0), (x0+1,y0), (x0,y0+1), (x0+1,y0+1)
// with weights (1-ax)(1-ay), ax(1-ay), (1-ax)ay, ax*ay.
template <typename T>
struct BilinearTaps {
  int x0, y0;
  T ax, ay;
  ARTICU_HD T weight(int dx, int dy) const { return (dx ? ax : T(1) - ax) * (dy ? ay : T(1) - ay); }
};

template <typename T>
ARTICU_HD BilinearTaps<T> bilinear_taps(T u, T v) {
  const T fu = floor(u), fv = floor(v);
  return {static_cast<int>(fu), static_cast<int>(fv), u - fu, v - fv};
}

// ---- surface normal from neighbour offsets --------------------------------

// Normal of the surface through 3D points c (the pixel), a (its horizontal
// neighbour) and b (its vertical neighbour): (a - c) x (b - c), normalised and
// flipped to face the camera at the origin (n . c <= 0). Which side the
// neighbours lie on only changes the sign, which the orientation removes, so
// one rule serves interior pixels and the last row/column alike.
// Returns false (normal left at zero) when the offsets are degenerate.
template <typename T>
struct NormalParts {
  Vec3<T> n;  // unnormalised cross product
  T inv_norm;
  T sign;  // orientation, +1 or -1
};

template <typename T>
ARTICU_HD T normal_min_sq_norm() {
  // |n| scales as depth^2/focal^2; this only rejects exact degeneracy.
  return sizeof(T) >= 8 ? T(1e-200) : T(1e-30);
}

template <typename T>
ARTICU_HD bool normal_from_points(Vec3<T> c, Vec3<T> a, Vec3<T> b, NormalParts<T>& out) {
  const Vec3<T> n = cross(a - c, b - c);
  const T sq = dot(n, n);
  if (!(sq > normal_min_sq_norm<T>()) || !(sq < T(INFINITY))) return false;
  out.n = n;
  out.inv_norm = T(1) / sqrt(sq);
  out.sign = dot(n, c) > T(0) ? T(-1) : T(1);
  return true;
}

template <typename T>
ARTICU_HD Vec3<T> unit_normal(const NormalParts<T>& p) {
  return (p.sign * p.inv_norm) * p.n;
}

// Vector-Jacobian product of unit_normal(normal_from_points(c, a, b)):
// given dL/dN, the gradients with respect to the three points.
template <typename T>
ARTICU_HD void normal_from_points_vjp(Vec3<T> c, Vec3<T> a, Vec3<T> b, const NormalParts<T>& p, Vec3<T> grad_normal,
                                      Vec3<T>& gc, Vec3<T>& ga, Vec3<T>& gb) {
  // N = s n/|n|  =>  dL/dn = s (g - nh (nh . g)) / |n|
  const Vec3<T> nh = p.inv_norm * p.n;
  const Vec3<T> gn = (p.sign * p.inv_norm) * (grad_normal - dot(nh, grad_normal) * nh);
  // n = va x vb  =>  dL/dva = vb x gn, dL/dvb = gn x va
  const Vec3<T> va = a - c, vb = b - c;
  ga = cross(vb, gn);
  gb = cross(gn, va);
  gc = T(-1) * (ga + gb);
}

// Stencil of pixel (u, v) for the normal: the neighbour to the right and the
// one below, or to the left / above on the last column / row. -1 when the
// image has a single column (row) and there is no neighbour.
ARTICU_HD int normal_neighbour(int i, int n) { return i + 1 < n ? i + 1 : i - 1; }

}  // namespace articu
