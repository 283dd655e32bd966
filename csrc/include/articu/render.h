// Ray casting of the procedural town of the synthetic dataset (train/data): scene
// primitives, ray intersection maths, a uniform 2D grid over the ground plane, and the
// Lambertian procedural textures. Host only (the renderer is CPU only).
//
// World frame: metres, z up, the ground is the plane z = 0. Primitives:
//   box      (7): centre x, y, z, size x, y, z, yaw (radians, about z)
//   cylinder (5): x, y, base z, radius, height (vertical, capped)
//   sphere   (4): centre x, y, z, radius
// Each primitive has an info row (material, tag, texture_id): the material picks the
// texture, the tag is reported per pixel / beam (the caller's labels: own bodies, moving
// vehicles ...), texture_id varies colours between objects. Textures are evaluated in the
// primitive's own frame (box: centre + yaw; cylinder: base; sphere: centre), so static
// objects are fixed in world coordinates and moving ones carry their texture along.
// Road: polyline segments (x0, y0, x1, y1, arc length at the start), with a half width
// and a sidewalk band; the ground is asphalt with markings on it, paving next to it,
// grass elsewhere.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace articu {
namespace render {

enum Material : int64_t {
  kGround = 0,  // implicit plane z = 0 (not a primitive)
  kBuilding = 1,
  kVehicle = 2,
  kPole = 3,
  kTrunk = 4,
  kFoliage = 5,
  kClutter = 6,
  kOwnBody = 7,
  kNumMaterials = 8,
};

constexpr int kBox = 0, kCylinder = 1, kSphere = 2;
constexpr int32_t kSkyTag = -1, kGroundTag = 0;
constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kHitEps = 1e-6;  // rays start exactly on the camera / sensor

struct V3 {
  double x, y, z;
};
inline V3 operator+(V3 a, V3 b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
inline V3 operator-(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline V3 operator*(double s, V3 a) { return {s * a.x, s * a.y, s * a.z}; }
inline double dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
inline V3 normalized(V3 a) {
  const double n = std::sqrt(dot(a, a));
  return n > 0 ? (1.0 / n) * a : a;
}

// One primitive, flattened for the intersection loop.
struct Prim {
  int type;
  double p[7];
  double c, s;  // cos / sin of a box's yaw
  int64_t material, tag, texture;
  double xmin, xmax, ymin, ymax, zmax;  // bounds (grid binning, early exit)
};

struct Hit {
  double t = kInf;
  int prim = -1;      // -1: ground (when t finite) or nothing
  V3 n{0, 0, 1};      // world normal
  V3 local{0, 0, 0};  // hit point in the primitive's texture frame
};

// ------------------------------------------------------------------ intersections
// Directions need not be unit: t is in units of |d| (z-depth for camera rays with d_z = 1
// in the camera frame).

inline void hit_box(const Prim& b, int idx, V3 o, V3 d, Hit& h) {
  const double cx = b.p[0], cy = b.p[1], cz = b.p[2];
  const double hx = 0.5 * b.p[3], hy = 0.5 * b.p[4], hz = 0.5 * b.p[5];
  // Into the box frame (rotate by -yaw).
  const double ox = o.x - cx, oy = o.y - cy;
  const V3 ol{b.c * ox + b.s * oy, -b.s * ox + b.c * oy, o.z - cz};
  const V3 dl{b.c * d.x + b.s * d.y, -b.s * d.x + b.c * d.y, d.z};
  double tn = -kInf, tf = kInf;
  int axis = -1;
  double sign = 0;
  const double lo[3] = {-hx, -hy, -hz}, hi[3] = {hx, hy, hz};
  const double oa[3] = {ol.x, ol.y, ol.z}, da[3] = {dl.x, dl.y, dl.z};
  for (int a = 0; a < 3; ++a) {
    if (std::abs(da[a]) < 1e-300) {
      if (oa[a] < lo[a] || oa[a] > hi[a]) return;
      continue;
    }
    const double inv = 1.0 / da[a];
    double t0 = (lo[a] - oa[a]) * inv, t1 = (hi[a] - oa[a]) * inv;
    double s = -1;  // entering through the low face: outward normal -axis
    if (t0 > t1) {
      std::swap(t0, t1);
      s = 1;
    }
    if (t0 > tn) {
      tn = t0;
      axis = a;
      sign = s;
    }
    tf = std::min(tf, t1);
    if (tn > tf) return;
  }
  if (axis < 0 || tn <= kHitEps || tn >= h.t) return;  // origin inside: no entry hit
  h.t = tn;
  h.prim = idx;
  const V3 nl{axis == 0 ? sign : 0.0, axis == 1 ? sign : 0.0, axis == 2 ? sign : 0.0};
  h.n = {b.c * nl.x - b.s * nl.y, b.s * nl.x + b.c * nl.y, nl.z};
  h.local = ol + tn * dl;
}

inline void hit_cylinder(const Prim& c, int idx, V3 o, V3 d, Hit& h) {
  const double r = c.p[3], z0 = c.p[2], z1 = c.p[2] + c.p[4];
  const double ox = o.x - c.p[0], oy = o.y - c.p[1];
  const double a = d.x * d.x + d.y * d.y;
  if (a > 1e-300) {
    const double bq = ox * d.x + oy * d.y, cq = ox * ox + oy * oy - r * r;
    const double disc = bq * bq - a * cq;
    if (disc >= 0) {
      const double t = (-bq - std::sqrt(disc)) / a;
      const double z = o.z + t * d.z;
      if (t > kHitEps && t < h.t && z >= z0 && z <= z1) {
        h.t = t;
        h.prim = idx;
        h.n = {(ox + t * d.x) / r, (oy + t * d.y) / r, 0};
        h.local = {ox + t * d.x, oy + t * d.y, z - z0};
      }
    }
  }
  if (std::abs(d.z) > 1e-300) {  // caps
    for (double zc : {z0, z1}) {
      const double t = (zc - o.z) / d.z;
      if (t <= kHitEps || t >= h.t) continue;
      const double x = ox + t * d.x, y = oy + t * d.y;
      if (x * x + y * y > r * r) continue;
      h.t = t;
      h.prim = idx;
      h.n = {0, 0, zc == z1 ? 1.0 : -1.0};
      h.local = {x, y, zc - z0};
    }
  }
}

inline void hit_sphere(const Prim& s, int idx, V3 o, V3 d, Hit& h) {
  const V3 oc = o - V3{s.p[0], s.p[1], s.p[2]};
  const double r = s.p[3];
  const double a = dot(d, d), bq = dot(oc, d), cq = dot(oc, oc) - r * r;
  const double disc = bq * bq - a * cq;
  if (disc < 0) return;
  const double t = (-bq - std::sqrt(disc)) / a;
  if (t <= kHitEps || t >= h.t) return;
  h.t = t;
  h.prim = idx;
  h.local = oc + t * d;
  h.n = (1.0 / r) * h.local;
}

inline void hit_prim(const Prim& p, int idx, V3 o, V3 d, Hit& h) {
  if (p.type == kBox) hit_box(p, idx, o, d, h);
  else if (p.type == kCylinder) hit_cylinder(p, idx, o, d, h);
  else hit_sphere(p, idx, o, d, h);
}

// ------------------------------------------------------------------ uniform grid
// Cells over the xy bounds of the primitives; a cell lists every primitive whose xy
// bounds overlap it. Rays walk the cells in order (2D DDA) and stop once the best hit is
// closer than the current cell's exit. Road segments have their own cell lists.
struct Grid {
  double x0 = 0, y0 = 0, cell = 1;
  int nx = 0, ny = 0;
  double zmax = 0;
  std::vector<int> start, items;  // primitives, CSR over cells
  std::vector<float> cell_top;    // highest primitive top per cell (rays above it skip the cell)
  std::vector<int> road_start, road_items;

  template <class Bounds>
  static void bin(int n, int nx, int ny, double x0, double y0, double cell, Bounds bounds, std::vector<int>& start,
                  std::vector<int>& items) {
    start.assign(static_cast<size_t>(nx) * ny + 1, 0);
    auto range = [&](int i, int& ia, int& ib, int& ja, int& jb) {
      double a, b, c, d;
      bounds(i, a, b, c, d);
      ia = std::clamp(int(std::floor((a - x0) / cell)), 0, nx - 1);
      ib = std::clamp(int(std::floor((b - x0) / cell)), 0, nx - 1);
      ja = std::clamp(int(std::floor((c - y0) / cell)), 0, ny - 1);
      jb = std::clamp(int(std::floor((d - y0) / cell)), 0, ny - 1);
    };
    for (int i = 0; i < n; ++i) {
      int ia, ib, ja, jb;
      range(i, ia, ib, ja, jb);
      for (int j = ja; j <= jb; ++j)
        for (int k = ia; k <= ib; ++k) ++start[size_t(j) * nx + k + 1];
    }
    for (size_t c = 1; c < start.size(); ++c) start[c] += start[c - 1];
    items.assign(start.back(), 0);
    std::vector<int> fill(start.begin(), start.end() - 1);
    for (int i = 0; i < n; ++i) {
      int ia, ib, ja, jb;
      range(i, ia, ib, ja, jb);
      for (int j = ja; j <= jb; ++j)
        for (int k = ia; k <= ib; ++k) items[fill[size_t(j) * nx + k]++] = i;
    }
  }
};

// ------------------------------------------------------------------ textures

inline uint32_t hash_u32(uint32_t x) {
  x ^= x >> 16;
  x *= 0x7feb352dU;
  x ^= x >> 15;
  x *= 0x846ca68bU;
  x ^= x >> 16;
  return x;
}
inline double hash01(int64_t a, int64_t b, int64_t c, uint32_t seed) {
  // One mixing round over a linear combination: cheap, and the lattice shows no pattern.
  const uint32_t h = hash_u32(uint32_t(a) * 73856093U ^ uint32_t(b) * 19349663U ^ uint32_t(c) * 83492791U ^ seed);
  return (h >> 8) * (1.0 / 16777216.0);
}
// Value noise in [0, 1), smooth (C1) trilinear interpolation of lattice hashes.
inline double value_noise(double x, double y, double z, uint32_t seed) {
  const double fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
  const int64_t ix = int64_t(fx), iy = int64_t(fy), iz = int64_t(fz);
  double u = x - fx, v = y - fy, w = z - fz;
  u = u * u * (3 - 2 * u);
  v = v * v * (3 - 2 * v);
  w = w * w * (3 - 2 * w);
  auto lerp = [](double a, double b, double t) { return a + (b - a) * t; };
  const double c00 = lerp(hash01(ix, iy, iz, seed), hash01(ix + 1, iy, iz, seed), u);
  const double c10 = lerp(hash01(ix, iy + 1, iz, seed), hash01(ix + 1, iy + 1, iz, seed), u);
  const double c01 = lerp(hash01(ix, iy, iz + 1, seed), hash01(ix + 1, iy, iz + 1, seed), u);
  const double c11 = lerp(hash01(ix, iy + 1, iz + 1, seed), hash01(ix + 1, iy + 1, iz + 1, seed), u);
  return lerp(lerp(c00, c10, v), lerp(c01, c11, v), w);
}
inline double value_noise2(double x, double y, uint32_t seed) {
  const double fx = std::floor(x), fy = std::floor(y);
  const int64_t ix = int64_t(fx), iy = int64_t(fy);
  double u = x - fx, v = y - fy;
  u = u * u * (3 - 2 * u);
  v = v * v * (3 - 2 * v);
  const double a = hash01(ix, iy, 0, seed), b = hash01(ix + 1, iy, 0, seed);
  const double c = hash01(ix, iy + 1, 0, seed), d = hash01(ix + 1, iy + 1, 0, seed);
  return (a + (b - a) * u) + ((c + (d - c) * u) - (a + (b - a) * u)) * v;
}
inline double fbm2(double x, double y, double freq, uint32_t seed) {
  return (2.0 * value_noise2(x * freq, y * freq, seed) + value_noise2(x * 2.03 * freq, y * 2.03 * freq, seed + 17)) /
         3.0;
}
// Two octaves around `freq` cycles per metre, in [0, 1).
inline double fbm(V3 p, double freq, uint32_t seed) {
  return (2.0 * value_noise(p.x * freq, p.y * freq, p.z * freq, seed) +
          value_noise(p.x * 2.03 * freq, p.y * 2.03 * freq, p.z * 2.03 * freq, seed + 17)) /
         3.0;
}

struct RGB {
  double r, g, b;
};
inline RGB scale(RGB c, double s) { return {c.r * s, c.g * s, c.b * s}; }
inline RGB mix(RGB a, RGB b, double t) { return {a.r + (b.r - a.r) * t, a.g + (b.g - a.g) * t, a.b + (b.b - a.b) * t}; }

inline RGB palette(int64_t id, uint32_t seed, const RGB* colours, int n) {
  return colours[hash_u32(uint32_t(id) * 2654435761U ^ seed) % uint32_t(n)];
}
inline double band(double x, double period, double lo, double hi) {  // 1 inside [lo, hi) of each period
  const double f = x - period * std::floor(x / period);
  return (f >= lo && f < hi) ? 1.0 : 0.0;
}

struct Road {
  const double* seg = nullptr;  // (nr, 5)
  int n = 0;
  double half_width = 0, sidewalk = 0;
};

// Albedo of the ground at world (x, y): asphalt with markings, paving, grass.
inline RGB ground_albedo(double x, double y, const Road& road, const Grid& g, uint32_t seed) {
  double best = kInf, s_best = 0;
  const int i = int(std::floor((x - g.x0) / g.cell)), j = int(std::floor((y - g.y0) / g.cell));
  if (road.n > 0 && i >= 0 && j >= 0 && i < g.nx && j < g.ny) {
    const size_t c = size_t(j) * g.nx + i;
    for (int k = g.road_start[c]; k < g.road_start[c + 1]; ++k) {
      const double* s = road.seg + 5 * g.road_items[k];
      const double ex = s[2] - s[0], ey = s[3] - s[1], L2 = ex * ex + ey * ey;
      double u = L2 > 0 ? ((x - s[0]) * ex + (y - s[1]) * ey) / L2 : 0;
      u = std::clamp(u, 0.0, 1.0);
      const double dx = x - s[0] - u * ex, dy = y - s[1] - u * ey, d = std::sqrt(dx * dx + dy * dy);
      if (d < best) {
        best = d;
        s_best = s[4] + u * std::sqrt(L2);
      }
    }
  }
  const double grain = fbm2(x, y, 3.0, seed + 1), coarse = fbm2(x, y, 0.35, seed + 2);
  if (best < road.half_width) {
    const double hw = road.half_width;
    const bool centre = best < 0.08 && band(s_best, 6.0, 0.0, 3.0) > 0;
    const bool edge = std::abs(best - (hw - 0.35)) < 0.08;
    if (centre || edge) return scale({0.86, 0.86, 0.82}, 0.92 + 0.08 * grain);
    const double v = 0.22 + 0.10 * coarse + 0.08 * grain;
    return {v, v, v * 1.04};
  }
  if (best < road.half_width + road.sidewalk) {
    const double joint = band(x, 0.6, 0.0, 0.05) + band(y, 0.6, 0.0, 0.05);
    const double v = (joint > 0 ? 0.38 : 0.58) + 0.10 * grain + 0.06 * coarse;
    return {v, v * 0.97, v * 0.92};
  }
  const double v = 0.55 + 0.45 * grain;
  return scale(mix({0.20, 0.33, 0.12}, {0.36, 0.40, 0.18}, coarse), v);
}

inline RGB prim_albedo(const Prim& pr, const Hit& h, uint32_t seed) {
  static const RGB facade[] = {{0.72, 0.64, 0.52}, {0.60, 0.32, 0.25}, {0.55, 0.56, 0.58},
                               {0.80, 0.76, 0.66}, {0.45, 0.40, 0.36}, {0.66, 0.55, 0.40}};
  static const RGB paint[] = {{0.65, 0.08, 0.08}, {0.10, 0.18, 0.50}, {0.85, 0.85, 0.85},
                              {0.12, 0.12, 0.12}, {0.50, 0.52, 0.55}, {0.75, 0.60, 0.10}};
  static const RGB crate[] = {{0.15, 0.35, 0.55}, {0.60, 0.25, 0.10}, {0.25, 0.45, 0.25}, {0.55, 0.55, 0.50}};
  const V3 q = h.local;
  const uint32_t sd = seed + uint32_t(pr.texture) * 7919U;
  const double grain = fbm(q, 2.5, sd);
  switch (pr.material) {
    case kBuilding: {
      const RGB base = palette(pr.texture, seed, facade, 6);
      if (h.n.z > 0.5) return scale({0.35, 0.34, 0.33}, 0.8 + 0.4 * grain);  // roof
      // Horizontal coordinate along the facade: local x on the +-y faces, y on the +-x faces.
      const bool x_face = std::abs(q.y) > std::abs(q.x) * pr.p[4] / std::max(pr.p[3], 1e-9);
      const double along = x_face ? q.x : q.y, up = q.z + 0.5 * pr.p[5];
      const bool window = up > 1.2 && band(along, 3.0, 0.9, 2.1) > 0 && band(up, 3.2, 1.0, 2.4) > 0;
      if (window) return scale({0.18, 0.23, 0.30}, 0.8 + 0.5 * grain);
      return scale(base, 0.75 + 0.45 * grain);
    }
    case kVehicle: {
      const RGB base = palette(pr.texture, seed + 3, paint, 6);
      const double up = q.z + 0.5 * pr.p[5];
      if (up > 0.55 * pr.p[5] && up < 0.9 * pr.p[5]) return scale({0.10, 0.12, 0.15}, 0.8 + 0.4 * grain);
      if (up < 0.25 * pr.p[5]) return scale({0.08, 0.08, 0.08}, 0.8 + 0.4 * grain);
      return scale(base, 0.8 + 0.35 * grain);
    }
    case kOwnBody: {
      const double up = q.z + 0.5 * pr.p[5];
      if (up > 0.95 && up < 1.45) return scale({0.12, 0.14, 0.18}, 0.8 + 0.4 * grain);
      if (band(q.x, 1.3, 0.0, 0.12) > 0) return {0.15, 0.15, 0.15};
      return scale({0.88, 0.78, 0.16}, 0.82 + 0.3 * grain);
    }
    case kPole:
      return scale({0.45, 0.46, 0.48}, 0.7 + 0.5 * grain);
    case kTrunk:
      return scale({0.32, 0.22, 0.13}, 0.6 + 0.7 * fbm(q, 6.0, sd));
    case kFoliage: {
      const double leaves = fbm(q, 4.0, sd + 5);
      return scale({0.14 + 0.10 * leaves, 0.34 + 0.18 * leaves, 0.10}, 0.6 + 0.6 * grain);
    }
    default: {  // clutter: containers, kiosks, with vertical ribs
      const RGB base = palette(pr.texture, seed + 5, crate, 4);
      const double rib = band(q.x + q.y, 0.5, 0.0, 0.12);
      return scale(base, (rib > 0 ? 0.7 : 1.0) * (0.8 + 0.35 * grain));
    }
  }
}

// Lambertian: albedo * (ambient + diffuse max(0, n . sun)); depends on the surface only.
inline RGB shade(RGB albedo, V3 n) {
  const V3 sun = normalized(V3{0.45, 0.3, 0.84});
  const double k = 0.38 + 0.62 * std::max(0.0, dot(n, sun));
  return scale(albedo, k);
}

// Sky colour by elevation of the (unit) view direction: no parallax, so consistent too.
inline RGB sky(V3 d_unit) {
  const double e = std::clamp(d_unit.z, 0.0, 1.0);
  return mix({0.78, 0.84, 0.92}, {0.36, 0.54, 0.84}, std::sqrt(e));
}

}  // namespace render
}  // namespace articu

namespace articu {
namespace render {

// A scene ready for tracing: flattened primitives, the grid, the road.
struct Scene {
  std::vector<Prim> prims;
  Grid grid;
  Road road;
};

// boxes (nb,7), cylinders (nc,5), spheres (ns,4), info (nb+nc+ns,3) [material, tag,
// texture], road (nr,5); all row-major. The grid covers every primitive and the road's
// band (half width + sidewalk).
inline Scene build_scene(const double* boxes, int nb, const double* cylinders, int nc, const double* spheres, int ns,
                         const int64_t* info, const double* road, int nr, double road_half_width, double sidewalk) {
  Scene S;
  S.prims.reserve(size_t(nb) + nc + ns);
  auto add = [&](int type, const double* p, int np, int i) {
    Prim pr{};
    pr.type = type;
    std::copy(p, p + np, pr.p);
    const int64_t* f = info + 3 * S.prims.size();
    pr.material = f[0];
    pr.tag = f[1];
    pr.texture = f[2];
    (void)i;
    if (type == kBox) {
      pr.c = std::cos(p[6]);
      pr.s = std::sin(p[6]);
      const double ex = 0.5 * (std::abs(pr.c) * p[3] + std::abs(pr.s) * p[4]);
      const double ey = 0.5 * (std::abs(pr.s) * p[3] + std::abs(pr.c) * p[4]);
      pr.xmin = p[0] - ex, pr.xmax = p[0] + ex, pr.ymin = p[1] - ey, pr.ymax = p[1] + ey;
      pr.zmax = p[2] + 0.5 * p[5];
    } else if (type == kCylinder) {
      pr.xmin = p[0] - p[3], pr.xmax = p[0] + p[3], pr.ymin = p[1] - p[3], pr.ymax = p[1] + p[3];
      pr.zmax = p[2] + p[4];
    } else {
      pr.xmin = p[0] - p[3], pr.xmax = p[0] + p[3], pr.ymin = p[1] - p[3], pr.ymax = p[1] + p[3];
      pr.zmax = p[2] + p[3];
    }
    S.prims.push_back(pr);
  };
  for (int i = 0; i < nb; ++i) add(kBox, boxes + 7 * i, 7, i);
  for (int i = 0; i < nc; ++i) add(kCylinder, cylinders + 5 * i, 5, i);
  for (int i = 0; i < ns; ++i) add(kSphere, spheres + 4 * i, 4, i);
  S.road = Road{road, nr, road_half_width, sidewalk};

  const double band_w = road_half_width + sidewalk + 0.01;
  auto road_bounds = [&](int i, double& a, double& b, double& c, double& d) {
    const double* s = road + 5 * i;
    a = std::min(s[0], s[2]) - band_w, b = std::max(s[0], s[2]) + band_w;
    c = std::min(s[1], s[3]) - band_w, d = std::max(s[1], s[3]) + band_w;
  };
  double x0 = kInf, x1 = -kInf, y0 = kInf, y1 = -kInf, zmax = 0;
  for (const auto& p : S.prims) {
    x0 = std::min(x0, p.xmin), x1 = std::max(x1, p.xmax), y0 = std::min(y0, p.ymin), y1 = std::max(y1, p.ymax);
    zmax = std::max(zmax, p.zmax);
  }
  for (int i = 0; i < nr; ++i) {
    double a, b, c, d;
    road_bounds(i, a, b, c, d);
    x0 = std::min(x0, a), x1 = std::max(x1, b), y0 = std::min(y0, c), y1 = std::max(y1, d);
  }
  Grid& g = S.grid;
  if (!(x0 < x1)) x0 = -1, x1 = 1;
  if (!(y0 < y1)) y0 = -1, y1 = 1;
  // ~3 m cells (a few primitives each in a town), at most 4M cells.
  double cell = 3.0;
  while ((x1 - x0) / cell * (y1 - y0) / cell > 4.0e6) cell *= 1.5;
  g.cell = cell;
  g.x0 = x0, g.y0 = y0;
  g.nx = std::max(1, int(std::ceil((x1 - x0) / cell)));
  g.ny = std::max(1, int(std::ceil((y1 - y0) / cell)));
  g.zmax = zmax;
  Grid::bin(
      int(S.prims.size()), g.nx, g.ny, g.x0, g.y0, cell,
      [&](int i, double& a, double& b, double& c, double& d) {
        const auto& p = S.prims[i];
        a = p.xmin, b = p.xmax, c = p.ymin, d = p.ymax;
      },
      g.start, g.items);
  Grid::bin(nr, g.nx, g.ny, g.x0, g.y0, cell, road_bounds, g.road_start, g.road_items);
  g.cell_top.assign(size_t(g.nx) * g.ny, -std::numeric_limits<float>::infinity());
  for (size_t c = 0; c + 1 < g.start.size(); ++c)
    for (int k = g.start[c]; k < g.start[c + 1]; ++k)
      g.cell_top[c] = std::max(g.cell_top[c], float(S.prims[g.items[k]].zmax) + 1e-3f);  // rounded up
  return S;
}

// First hit along o + t d, 0 < t < t_max, ignoring primitives tagged `skip`. `ground`
// tells a ground hit (prim = -1) from a miss (t = inf).
inline Hit trace(const Scene& S, V3 o, V3 d, double t_max, int64_t skip, bool& ground) {
  Hit h;
  h.t = t_max;
  ground = false;
  if (d.z < 0 && o.z > 0) {
    const double tg = -o.z / d.z;
    if (tg < h.t) {
      h.t = tg;
      ground = true;
    }
  }
  const Grid& g = S.grid;
  double t_end = h.t;
  if (d.z > 0) t_end = std::min(t_end, (g.zmax - o.z) / d.z);
  else if (o.z > g.zmax) t_end = -1;  // above everything and not climbing
  // Clip to the grid's xy box.
  double t0 = 0, t1 = t_end;
  const double lo[2] = {g.x0, g.y0}, hi[2] = {g.x0 + g.nx * g.cell, g.y0 + g.ny * g.cell};
  const double oa[2] = {o.x, o.y}, da[2] = {d.x, d.y};
  for (int a = 0; a < 2 && t0 < t1; ++a) {
    if (da[a] == 0) {
      if (oa[a] < lo[a] || oa[a] >= hi[a]) t1 = -1;
      continue;
    }
    double ta = (lo[a] - oa[a]) / da[a], tb = (hi[a] - oa[a]) / da[a];
    if (ta > tb) std::swap(ta, tb);
    t0 = std::max(t0, ta), t1 = std::min(t1, tb);
  }
  if (t0 < t1 && !S.prims.empty()) {
    const double px = o.x + t0 * d.x, py = o.y + t0 * d.y;
    int i = std::clamp(int(std::floor((px - g.x0) / g.cell)), 0, g.nx - 1);
    int j = std::clamp(int(std::floor((py - g.y0) / g.cell)), 0, g.ny - 1);
    const int sx = d.x > 0 ? 1 : -1, sy = d.y > 0 ? 1 : -1;
    const double tdx = d.x != 0 ? g.cell / std::abs(d.x) : kInf, tdy = d.y != 0 ? g.cell / std::abs(d.y) : kInf;
    double tnx = d.x > 0 ? (g.x0 + (i + 1) * g.cell - o.x) / d.x : d.x < 0 ? (g.x0 + i * g.cell - o.x) / d.x : kInf;
    double tny = d.y > 0 ? (g.y0 + (j + 1) * g.cell - o.y) / d.y : d.y < 0 ? (g.y0 + j * g.cell - o.y) / d.y : kInf;
    const double t_before = h.t;
    double t_in = t0;
    for (;;) {
      const size_t c = size_t(j) * g.nx + i;
      const double t_exit = std::min(tnx, tny);
      // The ray's lowest point in this cell (z is linear in t): above every primitive -> skip.
      const double z_low = o.z + std::min(t_in * d.z, std::min(t_exit, t1) * d.z);
      if (z_low <= g.cell_top[c]) {
        for (int k = g.start[c]; k < g.start[c + 1]; ++k) {
          const int p = g.items[k];
          if (S.prims[p].tag == skip) continue;
          hit_prim(S.prims[p], p, o, d, h);
        }
      }
      t_in = t_exit;
      if (h.t <= t_exit || t_exit >= t1) break;
      if (tnx < tny) {
        i += sx;
        tnx += tdx;
        if (i < 0 || i >= g.nx) break;
      } else {
        j += sy;
        tny += tdy;
        if (j < 0 || j >= g.ny) break;
      }
    }
    if (h.t < t_before) ground = false;
  }
  if (h.prim < 0 && !ground) h.t = kInf;
  return h;
}

}  // namespace render
}  // namespace articu
