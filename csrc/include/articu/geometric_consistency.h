// articu::depth_consistency and articu::normal_consistency: per-pixel maths of the depth
// (SDC) and normal (SNC / PNC) consistency of context rows, shared by the CPU and CUDA
// backends and by both ops.
// The rows, groups and MVRC pairs are those of every context op (context::Plan).
//
// Each candidate compares a value sampled from the source at p' with the target's
// value at p (or, for an MVRC row, two sampled values):
//   depth:  the source depth lifted with K_src^-1, moved into the target camera by
//           tgt_T_src = src_T_tgt^-1, its z sampled bilinearly:
//           z~ = sum_k w_k r3 . (D_s(q_k) K_src^-1 q_k - t)   (r3: 3rd column of R)
//           error |D_t - z~|.
//   normal: the source normals sampled bilinearly, renormalised, rotated back:
//           n~ = R^T S / |S|,  S = sum_k w_k N_s(q_k);  error 1 - |N_t . n~|.
// A candidate is invalid where the warp is (context.h), where a tap of positive
// weight has an unusable depth / undefined normal (|n|^2 <= 1/4) or is cleared in the
// taps mask, where |S|^2 <= 1/4, or where the target normal is undefined. A depth
// candidate against the target is also invalid where the source sees another surface:
// occluded (z~ < (1 - occluded_rel) D_t) or seen through (z~ > (1 + seen_through_rel) D_t);
// a negative bound is off. The same test in the forward and the backward.
#pragma once

#include "articu/context.h"
#include "articu/context_plan.h"
#include "articu/geometry.h"
#include "articu/photometric_loss.h"
#include "articu/reproject.h"

namespace articu {
namespace consistency {

using photometric::kMin;
using photometric::kPoseGrads;

enum Kind : int { kDepth = 0, kNormal = 1 };

// |n|^2 above which a normal counts as defined (undefined normals are zero).
constexpr double kDefinedNormalSq = 0.25;

template <typename scalar_t>
struct Data {
  const scalar_t* target_depth;      // (N, 1, H, W)
  const scalar_t* target_field;      // (N, ch, H, W): the depth again, or the normals
  const scalar_t* source_field;      // (M, ch, H, W)
  const scalar_t* src_T_tgt;         // (C, 4, 4)
  const scalar_t* K_src;             // (C, 3, 3)
  const scalar_t* K_tgt_inv;         // (C, 3, 3)
  const unsigned char* target_mask;  // (N, H, W) or null
  const unsigned char* source_mask;  // (M, H, W) or null
  int H, W, kind;
  scalar_t eps;
  const unsigned char* taps_mask;           // (M, H, W) or null: every tap of positive weight must be set
  scalar_t occluded_rel, seen_through_rel;  // depth against the target only; < 0: off
  ARTICU_HD int channels() const { return kind == kDepth ? 1 : 3; }
};

template <typename acc_t>
struct Value {
  Vec3<acc_t> v;  // depth in v.x
  bool valid;
};

template <typename acc_t>
ARTICU_HD bool defined_normal(Vec3<acc_t> n) {
  return dot(n, n) > acc_t(kDefinedNormalSq);
}

template <typename scalar_t, typename acc_t>
ARTICU_HD Vec3<acc_t> load3(const scalar_t* field, long plane, long idx) {
  return {static_cast<acc_t>(field[idx]), static_cast<acc_t>(field[plane + idx]),
          static_cast<acc_t>(field[2 * plane + idx])};
}

// The target's own value at (x, y).
template <typename scalar_t, typename acc_t>
ARTICU_HD Value<acc_t> target_value(const Data<scalar_t>& d, int n, int x, int y) {
  const long plane = static_cast<long>(d.H) * d.W, idx = static_cast<long>(y) * d.W + x;
  Value<acc_t> t;
  if (d.kind == kDepth) {
    const acc_t depth = static_cast<acc_t>(d.target_depth[n * plane + idx]);
    t.valid = usable_depth(depth);
    t.v = {t.valid ? depth : acc_t(0), acc_t(0), acc_t(0)};
  } else {
    t.v = load3<scalar_t, acc_t>(d.target_field + n * 3 * plane, plane, idx);
    t.valid = defined_normal(t.v);
    if (!t.valid) t.v = {0, 0, 0};
  }
  return t;
}

template <typename acc_t>
ARTICU_HD void invert3x3(const acc_t* m, acc_t* inv) {
  const acc_t c00 = m[4] * m[8] - m[5] * m[7], c01 = m[5] * m[6] - m[3] * m[8], c02 = m[3] * m[7] - m[4] * m[6];
  const acc_t r = acc_t(1) / (m[0] * c00 + m[1] * c01 + m[2] * c02);
  inv[0] = c00 * r;
  inv[1] = (m[2] * m[7] - m[1] * m[8]) * r;
  inv[2] = (m[1] * m[5] - m[2] * m[4]) * r;
  inv[3] = c01 * r;
  inv[4] = (m[0] * m[8] - m[2] * m[6]) * r;
  inv[5] = (m[2] * m[3] - m[0] * m[5]) * r;
  inv[6] = c02 * r;
  inv[7] = (m[1] * m[6] - m[0] * m[7]) * r;
  inv[8] = (m[0] * m[4] - m[1] * m[3]) * r;
}

// Everything the backward of a sampled value needs.
template <typename acc_t>
struct Sample {
  context::Projection<acc_t> p;
  BilinearTaps<acc_t> taps;
  Value<acc_t> value;
  acc_t tap[4][3];   // per tap: depth: zeta = r3 . (Y - t) in [0]; normal: N_s in [0..2]
  acc_t Ks_inv[9];   // depth only
  Vec3<acc_t> unit;  // normal only: S / |S|
  acc_t inv_norm;    // normal only: 1 / |S|
};

// Samples source image src's value at the projection s.p (already set).
template <typename scalar_t, typename acc_t>
ARTICU_HD void sample_projected(const Data<scalar_t>& d, int src, Sample<acc_t>& s) {
  s.value.valid = s.p.valid;
  s.value.v = {0, 0, 0};
  if (!s.p.valid) return;
  s.taps = bilinear_taps(s.p.u, s.p.v);
  const long plane = static_cast<long>(d.H) * d.W;
  const scalar_t* field = d.source_field + static_cast<long>(src) * d.channels() * plane;
  const acc_t* T = s.p.T;
  if (d.kind == kDepth) invert3x3(s.p.Ks, s.Ks_inv);
  // Taps inside the image keep their value even at zero weight: the weight's
  // derivative still reads it (grid_sample's convention). Unusable values read as
  // depth 0 / the zero normal, and invalidate the sample where their weight is positive.
  Vec3<acc_t> sum{0, 0, 0};
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      acc_t* q = s.tap[dy * 2 + dx];
      q[0] = q[1] = q[2] = acc_t(0);
      const acc_t w = s.taps.weight(dx, dy);
      const int tx = s.taps.x0 + dx, ty = s.taps.y0 + dy;
      if (tx < 0 || ty < 0 || tx >= d.W || ty >= d.H) continue;
      const long idx = static_cast<long>(ty) * d.W + tx;
      bool usable;
      if (d.kind == kDepth) {
        const acc_t depth = static_cast<acc_t>(field[idx]);
        usable = usable_depth(depth);
        const Vec3<acc_t> Y = (usable ? depth : acc_t(0)) * pixel_ray(s.Ks_inv, acc_t(tx), acc_t(ty));
        q[0] = T[2] * (Y.x - T[3]) + T[6] * (Y.y - T[7]) + T[10] * (Y.z - T[11]);
      } else {
        const Vec3<acc_t> n = load3<scalar_t, acc_t>(field, plane, idx);
        usable = defined_normal(n);
        if (usable) q[0] = n.x, q[1] = n.y, q[2] = n.z;
      }
      if (!(w > acc_t(0))) continue;
      if (!usable || (d.taps_mask && d.taps_mask[static_cast<long>(src) * plane + idx] == 0)) s.value.valid = false;
      sum = sum + w * Vec3<acc_t>{q[0], q[1], q[2]};
    }
  if (!s.value.valid) return;
  if (d.kind == kDepth) {
    s.value.v = sum;
    return;
  }
  const acc_t sq = dot(sum, sum);
  if (!(sq > acc_t(kDefinedNormalSq))) {
    s.value.valid = false;
    return;
  }
  s.inv_norm = acc_t(1) / sqrt(sq);
  s.unit = s.inv_norm * sum;
  s.value.v = matvec3_t(T, 4, s.unit);  // R^T S / |S|
}

// Samples context k's source value at target pixel (x, y).
template <typename scalar_t, typename acc_t>
ARTICU_HD void sample_context(const Data<scalar_t>& d, const context::Plan& plan, int k, int x, int y,
                              Sample<acc_t>& s) {
  context::project<acc_t>(d, k, plan.ctx_target[k], plan.ctx_source[k], x, y, s.p);
  sample_projected<scalar_t, acc_t>(d, plan.ctx_source[k], s);
}

// Whether the pair (a sampled value, b the target's own value if against_target, else a
// second sampled value) counts: both valid and, for depth against the target, the source
// sees the target's surface (neither occluded nor seen through).
template <typename scalar_t, typename acc_t>
ARTICU_HD bool comparable(const Data<scalar_t>& d, const Value<acc_t>& a, const Value<acc_t>& b, bool against_target) {
  if (!a.valid || !b.valid) return false;
  if (!against_target || d.kind != kDepth) return true;
  const acc_t near = static_cast<acc_t>(d.occluded_rel), far = static_cast<acc_t>(d.seen_through_rel);
  if (near >= acc_t(0) && a.v.x < (acc_t(1) - near) * b.v.x) return false;
  return !(far >= acc_t(0) && a.v.x > (acc_t(1) + far) * b.v.x);
}

// Error of the pair (a sampled value, b the target's or a second sampled value).
template <typename acc_t>
ARTICU_HD acc_t pair_error(int kind, const Vec3<acc_t>& a, const Vec3<acc_t>& b) {
  return kind == kDepth ? fabs(b.x - a.x) : acc_t(1) - fabs(dot(a, b));
}

// d error / d a and d error / d b, times G (torch's sign convention: sign(0) = 0).
template <typename acc_t>
ARTICU_HD void pair_error_vjp(int kind, const Vec3<acc_t>& a, const Vec3<acc_t>& b, acc_t G, Vec3<acc_t>& ga,
                              Vec3<acc_t>& gb) {
  if (kind == kDepth) {
    const acc_t s = G * photometric::sign_of(b.x - a.x);
    ga = {-s, 0, 0};
    gb = {s, 0, 0};
  } else {
    const acc_t s = -G * photometric::sign_of(dot(a, b));
    ga = s * b;
    gb = s * a;
  }
}

// Chains dL/d(sampled value s of context k at (x, y), from sample_context) into
// dL/dD_t (returned, through p'), dL/dT_k (pose_grad, top 3x4) and the source
// field (scatter(index, value)).
template <typename scalar_t, typename acc_t, typename Scatter>
ARTICU_HD acc_t sample_backward(const Data<scalar_t>& d, const context::Plan& plan, int k, int x, int y,
                                const Sample<acc_t>& s, Vec3<acc_t> g, acc_t pose_grad[kPoseGrads],
                                const Scatter& scatter) {
  if (g.x == acc_t(0) && g.y == acc_t(0) && g.z == acc_t(0)) return acc_t(0);
  if (!s.value.valid) return acc_t(0);
  const acc_t* T = s.p.T;
  const long plane = static_cast<long>(d.H) * d.W;
  const long field_base = static_cast<long>(plan.ctx_source[k]) * d.channels() * plane;
  // Gradient w.r.t. the interpolated quantity (z~, or S) before the interpolation.
  Vec3<acc_t> g_sum;
  if (d.kind == kDepth) {
    g_sum = {g.x, 0, 0};
    // z~ = sum_k w_k r3 . (Y_k - t): r3 = (T[2], T[6], T[10]), t = (T[3], T[7], T[11]).
    Vec3<acc_t> Ybar{0, 0, 0};
    for (int dy = 0; dy < 2; ++dy)
      for (int dx = 0; dx < 2; ++dx) {
        const acc_t w = s.taps.weight(dx, dy);
        if (!(w > acc_t(0))) continue;
        const int tx = s.taps.x0 + dx, ty = s.taps.y0 + dy;
        const acc_t depth = static_cast<acc_t>(d.source_field[field_base + static_cast<long>(ty) * d.W + tx]);
        Ybar = Ybar + (w * depth) * pixel_ray(s.Ks_inv, acc_t(tx), acc_t(ty));  // usable: the sample is valid
      }
    const acc_t wsum = acc_t(1);  // a valid sample has all of its weight inside the image
    pose_grad[2] += g.x * (Ybar.x - wsum * T[3]);
    pose_grad[6] += g.x * (Ybar.y - wsum * T[7]);
    pose_grad[10] += g.x * (Ybar.z - wsum * T[11]);
    pose_grad[3] -= g.x * T[2];
    pose_grad[7] -= g.x * T[6];
    pose_grad[11] -= g.x * T[10];
  } else {
    // n~ = R^T u, u = S/|S|: dL/dR_ji = g_i u_j; dL/du = R g; dL/dS = (I - u u^T) R g / |S|.
    const Vec3<acc_t> gu = matvec3(T, 4, g);
    const acc_t along = dot(gu, s.unit);
    g_sum = s.inv_norm * (gu - along * s.unit);
    const acc_t u[3] = {s.unit.x, s.unit.y, s.unit.z}, gv[3] = {g.x, g.y, g.z};
    for (int j = 0; j < 3; ++j)
      for (int i = 0; i < 3; ++i) pose_grad[j * 4 + i] += gv[i] * u[j];
  }
  acc_t grad_u = 0, grad_v = 0;
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      const acc_t w = s.taps.weight(dx, dy);
      const int tx = s.taps.x0 + dx, ty = s.taps.y0 + dy;
      if (tx < 0 || ty < 0 || tx >= d.W || ty >= d.H) continue;
      const acc_t* q = s.tap[dy * 2 + dx];
      acc_t dw_du, dw_dv;
      context::tap_weight_grads(s.taps, dx, dy, dw_du, dw_dv);
      const acc_t gq = g_sum.x * q[0] + g_sum.y * q[1] + g_sum.z * q[2];
      grad_u += dw_du * gq;
      grad_v += dw_dv * gq;
      if (!(w > acc_t(0))) continue;
      const long idx = field_base + static_cast<long>(ty) * d.W + tx;
      if (d.kind == kDepth) {
        // d zeta / d D_s = r3 . K_src^-1 q
        const Vec3<acc_t> ray = pixel_ray(s.Ks_inv, acc_t(tx), acc_t(ty));
        scatter(idx, w * g_sum.x * (T[2] * ray.x + T[6] * ray.y + T[10] * ray.z));
      } else {
        scatter(idx, w * g_sum.x);
        scatter(idx + plane, w * g_sum.y);
        scatter(idx + 2 * plane, w * g_sum.z);
      }
    }
  acc_t params[kReprojectNumParamGrads];
  for (int i = 0; i < kReprojectNumParamGrads; ++i) params[i] = 0;
  const acc_t gd = reproject_backward_pixel<acc_t>(s.p.r, grad_u, grad_v, acc_t(0), T, s.p.Ks, x, y, params);
  for (int i = 0; i < kPoseGrads; ++i) pose_grad[i] += params[kReprojectGradPose + i];
  return gd;
}

// Candidate `member` of a group at (x, y): its error and validity.
template <typename scalar_t, typename acc_t>
ARTICU_HD bool candidate_error(const Data<scalar_t>& d, const context::Plan& plan, int member, int n, int x, int y,
                               acc_t& error) {
  Sample<acc_t> a;
  Value<acc_t> b;
  if (member >= 0) {
    sample_context<scalar_t, acc_t>(d, plan, member, x, y, a);
    b = target_value<scalar_t, acc_t>(d, n, x, y);
  } else {
    const int row = -(member + 1);
    Sample<acc_t> second;
    sample_context<scalar_t, acc_t>(d, plan, plan.mvrc_a[row], x, y, a);
    sample_context<scalar_t, acc_t>(d, plan, plan.mvrc_b[row], x, y, second);
    b = second.value;
  }
  if (!comparable(d, a.value, b, member >= 0)) return false;
  error = pair_error(d.kind, a.value.v, b.v);
  return true;
}

// The running min (or mean) of one group's candidates at one pixel, and its outputs:
// loss, valid, selection (min groups: winning member in group order or -1; mean
// groups: valid count).
template <typename acc_t>
struct GroupReduction {
  bool is_min;
  acc_t best, sum;
  int best_member, count;
  ARTICU_HD explicit GroupReduction(bool min) : is_min(min), best(acc_t(INFINITY)), sum(0), best_member(-1), count(0) {}
  // Candidate `member` (its index in the group) with error e.
  ARTICU_HD void add(acc_t e, int member) {
    if (is_min) {
      if (e < best) best = e, best_member = member;
    } else {
      sum += e;
      ++count;
    }
  }
  template <typename scalar_t>
  ARTICU_HD void write(const Data<scalar_t>& d, int g, int n, long i, scalar_t* loss, bool* valid,
                       int* selection) const {
    bool ok = is_min ? best_member >= 0 : count > 0;
    const long plane = static_cast<long>(d.H) * d.W;
    if (d.target_mask && d.target_mask[n * plane + i] == 0) ok = false;
    const long out = g * plane + i;
    loss[out] = static_cast<scalar_t>(ok ? (is_min ? best : sum / acc_t(count)) : acc_t(0));
    valid[out] = ok;
    selection[out] = is_min ? (ok ? best_member : -1) : (ok ? count : 0);
  }
};

// Forward of group g at pixel index i (y * W + x).
template <typename scalar_t, typename acc_t>
ARTICU_HD void forward_pixel(const Data<scalar_t>& d, const context::Plan& plan, int g, long i, scalar_t* loss,
                             bool* valid, int* selection) {
  const int x = static_cast<int>(i % d.W), y = static_cast<int>(i / d.W);
  const int n = plan.group_target[g], first = plan.group_offsets[g], last = plan.group_offsets[g + 1];
  GroupReduction<acc_t> group(plan.group_reduce[g] == kMin);
  for (int j = first; j < last; ++j) {
    acc_t e;
    if (candidate_error<scalar_t, acc_t>(d, plan, plan.group_members[j], n, x, y, e)) group.add(e, j - first);
  }
  group.write(d, g, n, i, loss, valid, selection);
}

// Calls f(g, is_min, j, ctx_a, ctx_b) for every member of every group of target n: j its
// index in group g, ctx_a its (first) context row, ctx_b the second row of an MVRC member
// or -1.
ARTICU_EXEC_TEMPLATE
template <typename F>
ARTICU_HD void for_each_member(const context::Plan& plan, int n, F&& f) {
  for (int gi = plan.target_offsets[n]; gi < plan.target_offsets[n + 1]; ++gi) {
    const int g = plan.target_groups[gi];
    const bool is_min = plan.group_reduce[g] == kMin;
    for (int j = plan.group_offsets[g]; j < plan.group_offsets[g + 1]; ++j) {
      const int member = plan.group_members[j];
      f(g, is_min, j - plan.group_offsets[g], member >= 0 ? member : plan.mvrc_a[-(member + 1)],
        member >= 0 ? -1 : plan.mvrc_b[-(member + 1)]);
    }
  }
}

// The members one backward pass takes. The GPU runs a target's members in two passes
// where the plan has MVRC rows: the pass against the target alone, without the MVRC
// path's second sample and pose sums, needs about half the registers (2 blocks a SM
// instead of 1).
enum class Members {
  kAll,
  kAgainstTarget,  // members compared with the target's own value; writes the outputs
  kMvrc,           // MVRC members only; adds to the outputs of a kAgainstTarget pass
};

// Whether a pass over kWhich takes a member whose second row is mvrc_b (-1: none).
template <Members kWhich>
ARTICU_HD bool takes(int mvrc_b) {
  return kWhich == Members::kAll || (kWhich == Members::kMvrc) == (mvrc_b >= 0);
}

// A tile's sum written to out[idx], or added to it by the pass that completes another.
template <Members kWhich, typename scalar_t, typename acc_t>
ARTICU_HD void store(scalar_t* out, long idx, acc_t tile_sum) {
  out[idx] = static_cast<scalar_t>(kWhich == Members::kMvrc ? static_cast<acc_t>(out[idx]) + tile_sum : tile_sum);
}

// Whether candidate j (index in its group) of a group carries the upstream gradient
// `up` of a field at this pixel, and the factor of its error.
template <typename acc_t>
ARTICU_HD bool selected(bool is_min, int sel, int j, acc_t up, acc_t& G) {
  if (up == acc_t(0) || (is_min ? sel != j : sel <= 0)) return false;
  G = is_min ? up : up / acc_t(sel);
  return true;
}

// One field's share of a selected candidate's backward: dL/dD_t (returned), the pose
// gradients of its rows and the scattered source gradient. b: the second sample of an
// MVRC member (row ctx_b >= 0; read only then); against the target (ctx_b < 0) vb is
// the target's value and its gradient goes to gt.
template <typename scalar_t, typename acc_t, typename Scatter>
ARTICU_HD acc_t candidate_backward(const Data<scalar_t>& d, const context::Plan& plan, int ctx_a, int ctx_b, int x,
                                   int y, const Sample<acc_t>& a, const Sample<acc_t>& b, const Value<acc_t>& vb,
                                   acc_t G, acc_t pose_a[kPoseGrads], acc_t pose_b[kPoseGrads], const Scatter& scatter,
                                   Vec3<acc_t>& gt) {
  if (!comparable(d, a.value, vb, ctx_b < 0)) return acc_t(0);  // mean groups: this candidate did not count
  Vec3<acc_t> ga, gb;
  pair_error_vjp(d.kind, a.value.v, vb.v, G, ga, gb);
  acc_t gd = sample_backward<scalar_t, acc_t>(d, plan, ctx_a, x, y, a, ga, pose_a, scatter);
  if (ctx_b >= 0) gd += sample_backward<scalar_t, acc_t>(d, plan, ctx_b, x, y, b, gb, pose_b, scatter);
  else gt = gt + gb;
  return gd;
}

// Backward of every group of target n over the pixels [p0, p0 + count) of one tile
// (thread i of the executor owns pixel p0 + i), for the members kWhich. Gathers dL/dD_t
// and dL/dN_t per pixel; dL/dT of each context goes to pose_partials[(k * num_tiles +
// tile) * 12] through reduce_pose (each slot written by this tile only: fixed order);
// the source field receives scatter(index, value).
ARTICU_EXEC_TEMPLATE
template <typename scalar_t, typename acc_t, Members kWhich = Members::kAll, typename Exec, typename ReducePose,
          typename Scatter>
ARTICU_HD void backward_tile(const Exec& ex, const ReducePose& reduce_pose, const Scatter& scatter,
                             const Data<scalar_t>& d, const context::Plan& plan, int n, long p0, int count, int tile,
                             int num_tiles, const scalar_t* grad_loss, const int* selection, acc_t* grad_depth_tile,
                             acc_t* grad_field_tile, scalar_t* grad_depth, scalar_t* grad_field, acc_t* pose_partials) {
  const long plane = static_cast<long>(d.H) * d.W;
  const int ch = d.channels();
  ex.for_each(count, [&](int i) {
    grad_depth_tile[i] = 0;
    for (int c = 0; c < ch; ++c) grad_field_tile[c * count + i] = 0;
  });
  for_each_member(plan, n, [&](int g, bool is_min, int j, int ctx_a, int mvrc_b) {
    if (!takes<kWhich>(mvrc_b)) return;
    const int ctx_b = kWhich == Members::kAgainstTarget ? -1 : mvrc_b;
    acc_t pose_a[kPoseGrads], pose_b[kPoseGrads];
    for (int q = 0; q < kPoseGrads; ++q) pose_a[q] = pose_b[q] = 0;
    ex.for_each(count, [&](int i) {
      const long pix = p0 + i, out = g * plane + pix;
      acc_t G;
      if (!selected(is_min, selection[out], j, static_cast<acc_t>(grad_loss[out]), G)) return;
      const int x = static_cast<int>(pix % d.W), y = static_cast<int>(pix / d.W);
      Sample<acc_t> a, second;
      sample_context<scalar_t, acc_t>(d, plan, ctx_a, x, y, a);
      if (ctx_b >= 0) sample_context<scalar_t, acc_t>(d, plan, ctx_b, x, y, second);
      const Value<acc_t> b = ctx_b >= 0 ? second.value : target_value<scalar_t, acc_t>(d, n, x, y);
      Vec3<acc_t> gt{0, 0, 0};  // dL/d(the target's own value)
      const acc_t gd = candidate_backward<scalar_t, acc_t>(d, plan, ctx_a, ctx_b, x, y, a, second, b, G, pose_a, pose_b,
                                                           scatter, gt);
      if (d.kind == kDepth) {
        grad_depth_tile[i] += gd + gt.x;  // the target depth compared directly
      } else {
        grad_depth_tile[i] += gd;
        grad_field_tile[i] += gt.x;
        grad_field_tile[count + i] += gt.y;
        grad_field_tile[2 * count + i] += gt.z;
      }
    });
    reduce_pose(pose_a, pose_partials + (static_cast<long>(ctx_a) * num_tiles + tile) * kPoseGrads);
    if (ctx_b >= 0) reduce_pose(pose_b, pose_partials + (static_cast<long>(ctx_b) * num_tiles + tile) * kPoseGrads);
  });
  ex.sync();
  ex.for_each(count, [&](int i) {
    store<kWhich>(grad_depth, n * plane + p0 + i, grad_depth_tile[i]);
    if (grad_field && d.kind == kNormal)
      for (int c = 0; c < 3; ++c)
        store<kWhich>(grad_field, (static_cast<long>(n) * 3 + c) * plane + p0 + i, grad_field_tile[c * count + i]);
  });
}

// ---------------------------------------------------------------- SDC and SNC in one pass
// articu::spatial_consistency: the depth and the normal consistency of the same rows and
// groups. Each candidate is projected once for both fields; every per-field rule
// (validity, visibility, reduction, selection) is that of the op of its kind, so each
// field's outputs equal those of its own op.
template <typename scalar_t>
struct PairData {
  Data<scalar_t> depth, normal;  // one geometry, masks and eps; kinds kDepth and kNormal
};

// The samples of context k at (x, y) that are wanted, from one projection.
template <typename scalar_t, typename acc_t>
ARTICU_HD void sample_pair(const PairData<scalar_t>& d, const context::Plan& plan, int k, int x, int y, bool want_depth,
                           bool want_normal, Sample<acc_t>& sd, Sample<acc_t>& sn) {
  context::project<acc_t>(d.depth, k, plan.ctx_target[k], plan.ctx_source[k], x, y, sd.p);
  if (want_normal) {
    sn.p = sd.p;
    sample_projected<scalar_t, acc_t>(d.normal, plan.ctx_source[k], sn);
  }
  if (want_depth) sample_projected<scalar_t, acc_t>(d.depth, plan.ctx_source[k], sd);
}

// Forward of group g at pixel index i for both fields.
template <typename scalar_t, typename acc_t>
ARTICU_HD void forward_pixel_pair(const PairData<scalar_t>& d, const context::Plan& plan, int g, long i,
                                  scalar_t* loss_depth, bool* valid_depth, int* sel_depth, scalar_t* loss_normal,
                                  bool* valid_normal, int* sel_normal) {
  const int x = static_cast<int>(i % d.depth.W), y = static_cast<int>(i / d.depth.W);
  const int n = plan.group_target[g], first = plan.group_offsets[g], last = plan.group_offsets[g + 1];
  const bool is_min = plan.group_reduce[g] == kMin;
  GroupReduction<acc_t> depth(is_min), normal(is_min);
  const Value<acc_t> target_depth = target_value<scalar_t, acc_t>(d.depth, n, x, y);
  const Value<acc_t> target_normal = target_value<scalar_t, acc_t>(d.normal, n, x, y);
  for (int j = first; j < last; ++j) {
    const int member = plan.group_members[j];
    Sample<acc_t> ad, an, bd, bn;
    Value<acc_t> vd = target_depth, vn = target_normal;
    if (member >= 0) {
      sample_pair<scalar_t, acc_t>(d, plan, member, x, y, true, true, ad, an);
    } else {
      const int row = -(member + 1);
      sample_pair<scalar_t, acc_t>(d, plan, plan.mvrc_a[row], x, y, true, true, ad, an);
      sample_pair<scalar_t, acc_t>(d, plan, plan.mvrc_b[row], x, y, true, true, bd, bn);
      vd = bd.value, vn = bn.value;
    }
    if (comparable(d.depth, ad.value, vd, member >= 0)) depth.add(pair_error(kDepth, ad.value.v, vd.v), j - first);
    if (comparable(d.normal, an.value, vn, member >= 0)) normal.add(pair_error(kNormal, an.value.v, vn.v), j - first);
  }
  depth.write(d.depth, g, n, i, loss_depth, valid_depth, sel_depth);
  normal.write(d.normal, g, n, i, loss_normal, valid_normal, sel_normal);
}

// Backward of every group of target n over one tile for both fields, as backward_tile:
// dL/dD_t of both fields summed per pixel, dL/dN_t gathered, the pose gradients of both
// fields summed per row and tile through reduce_pose, the source depth and normals
// receiving scatter_depth / scatter_normal; the members kWhich.
ARTICU_EXEC_TEMPLATE
template <typename scalar_t, typename acc_t, Members kWhich, typename Exec, typename ReducePose, typename Scatter>
ARTICU_HD void backward_tile_pair(const Exec& ex, const ReducePose& reduce_pose, const Scatter& scatter_depth,
                                  const Scatter& scatter_normal, const PairData<scalar_t>& d, const context::Plan& plan,
                                  int n, long p0, int count, int tile, int num_tiles, const scalar_t* grad_loss_depth,
                                  const int* sel_depth, const scalar_t* grad_loss_normal, const int* sel_normal,
                                  acc_t* grad_depth_tile, acc_t* grad_normal_tile, scalar_t* grad_depth,
                                  scalar_t* grad_normals, acc_t* pose_partials) {
  const long plane = static_cast<long>(d.depth.H) * d.depth.W;
  ex.for_each(count, [&](int i) {
    grad_depth_tile[i] = 0;
    for (int c = 0; c < 3; ++c) grad_normal_tile[c * count + i] = 0;
  });
  for_each_member(plan, n, [&](int g, bool is_min, int j, int ctx_a, int mvrc_b) {
    if (!takes<kWhich>(mvrc_b)) return;
    const int ctx_b = kWhich == Members::kAgainstTarget ? -1 : mvrc_b;
    acc_t pose_a[kPoseGrads], pose_b[kPoseGrads];
    for (int q = 0; q < kPoseGrads; ++q) pose_a[q] = pose_b[q] = 0;
    ex.for_each(count, [&](int i) {
      const long pix = p0 + i, out = g * plane + pix;
      acc_t Gd = 0, Gn = 0;
      const bool use_depth = selected(is_min, sel_depth[out], j, static_cast<acc_t>(grad_loss_depth[out]), Gd);
      const bool use_normal = selected(is_min, sel_normal[out], j, static_cast<acc_t>(grad_loss_normal[out]), Gn);
      if (!use_depth && !use_normal) return;
      const int x = static_cast<int>(pix % d.depth.W), y = static_cast<int>(pix / d.depth.W);
      Sample<acc_t> ad, an, bd, bn;
      sample_pair<scalar_t, acc_t>(d, plan, ctx_a, x, y, use_depth, use_normal, ad, an);
      Value<acc_t> vd, vn;  // what a is compared with: the second sample or the target's value
      if (ctx_b >= 0) sample_pair<scalar_t, acc_t>(d, plan, ctx_b, x, y, use_depth, use_normal, bd, bn);
      if (use_depth) vd = ctx_b >= 0 ? bd.value : target_value<scalar_t, acc_t>(d.depth, n, x, y);
      if (use_normal) vn = ctx_b >= 0 ? bn.value : target_value<scalar_t, acc_t>(d.normal, n, x, y);
      acc_t gd = 0;
      Vec3<acc_t> gt_depth{0, 0, 0}, gt_normal{0, 0, 0};
      if (use_depth)
        gd += candidate_backward<scalar_t, acc_t>(d.depth, plan, ctx_a, ctx_b, x, y, ad, bd, vd, Gd, pose_a, pose_b,
                                                  scatter_depth, gt_depth);
      if (use_normal)
        gd += candidate_backward<scalar_t, acc_t>(d.normal, plan, ctx_a, ctx_b, x, y, an, bn, vn, Gn, pose_a, pose_b,
                                                  scatter_normal, gt_normal);
      grad_depth_tile[i] += gd + gt_depth.x;  // the target depth compared directly
      grad_normal_tile[i] += gt_normal.x;
      grad_normal_tile[count + i] += gt_normal.y;
      grad_normal_tile[2 * count + i] += gt_normal.z;
    });
    reduce_pose(pose_a, pose_partials + (static_cast<long>(ctx_a) * num_tiles + tile) * kPoseGrads);
    if (ctx_b >= 0) reduce_pose(pose_b, pose_partials + (static_cast<long>(ctx_b) * num_tiles + tile) * kPoseGrads);
  });
  ex.sync();
  ex.for_each(count, [&](int i) {
    store<kWhich>(grad_depth, n * plane + p0 + i, grad_depth_tile[i]);
    if (grad_normals)
      for (int c = 0; c < 3; ++c)
        store<kWhich>(grad_normals, (static_cast<long>(n) * 3 + c) * plane + p0 + i, grad_normal_tile[c * count + i]);
  });
}

}  // namespace consistency
}  // namespace articu
