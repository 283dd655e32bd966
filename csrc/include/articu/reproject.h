// Per-pixel forward and backward of articu::reproject, shared by both backends:
//   X = D K_tgt^-1 [u v 1]^T,  Y = src_T_tgt X,  [a b c]^T = K_src Y,
//   coords = (a/c, b/c),  z_src = Y_z.
#pragma once

#include "articu/geometry.h"

namespace articu {

// Gradient slots of the per-pixel parameter accumulator (row-major blocks).
constexpr int kReprojectGradKtgtInv = 0;  // 9: dL/dK_tgt^-1
constexpr int kReprojectGradPose = 9;     // 12: dL/d(top 3x4 of src_T_tgt)
constexpr int kReprojectGradKsrc = 21;    // 9: dL/dK_src
constexpr int kReprojectNumParamGrads = 30;

// Coordinates given to pixels without a projection: one pixel outside the
// image, where zero-padded bilinear sampling reads nothing.
template <typename T>
ARTICU_HD T reproject_no_coord() {
  return T(-1);
}

template <typename acc_t>
struct ReprojectPixel {
  acc_t depth;  // the depth used (0 where unusable)
  Vec3<acc_t> ray, X, Y, proj;
  bool has_z;       // depth usable: z_src defined and differentiable
  bool has_coords;  // z_src > eps and projective depth > eps: coords defined
  bool valid;       // has_coords and inside the source image
};

template <typename acc_t>
ARTICU_HD ReprojectPixel<acc_t> reproject_eval(acc_t depth, const acc_t* K_tgt_inv, const acc_t* src_T_tgt,
                                               const acc_t* K_src, int u, int v, int H, int W, acc_t eps) {
  ReprojectPixel<acc_t> r;
  r.ray = pixel_ray(K_tgt_inv, acc_t(u), acc_t(v));
  r.has_z = usable_depth(depth);
  r.depth = r.has_z ? depth : acc_t(0);
  r.X = r.depth * r.ray;
  r.Y = transform_point(src_T_tgt, r.X);
  r.proj = matvec3(K_src, 3, r.Y);
  r.has_coords = r.has_z && r.Y.z > eps && r.proj.z > eps;
  if (r.has_coords) {
    const acc_t cu = r.proj.x / r.proj.z, cv = r.proj.y / r.proj.z;
    r.has_coords = is_finite_value(cu) && is_finite_value(cv);
    r.valid = r.has_coords && inside_image(cu, cv, W, H);
  } else {
    r.valid = false;
  }
  return r;
}

// Forward outputs of one pixel.
template <typename acc_t>
ARTICU_HD void reproject_outputs(const ReprojectPixel<acc_t>& r, acc_t& cu, acc_t& cv, acc_t& z) {
  cu = r.has_coords ? r.proj.x / r.proj.z : reproject_no_coord<acc_t>();
  cv = r.has_coords ? r.proj.y / r.proj.z : reproject_no_coord<acc_t>();
  z = r.has_z && is_finite_value(r.Y.z) ? r.Y.z : acc_t(0);
}

// Backward of one pixel: returns dL/dD and, if param_grads is non-null, adds
// this pixel's share of the parameter gradients (layout above).
template <typename acc_t>
ARTICU_HD acc_t reproject_backward_pixel(const ReprojectPixel<acc_t>& r, acc_t grad_u, acc_t grad_v, acc_t grad_z,
                                         const acc_t* src_T_tgt, const acc_t* K_src, int u, int v, acc_t* param_grads) {
  if (!r.has_z || !is_finite_value(r.Y.z)) return acc_t(0);
  Vec3<acc_t> grad_Y{0, 0, grad_z};
  if (r.has_coords) {
    // (a/c, b/c): d/da = 1/c, d/db = 1/c, d/dc = -(u' gu + v' gv)/c
    const acc_t inv_c = acc_t(1) / r.proj.z;
    const acc_t cu = r.proj.x * inv_c, cv = r.proj.y * inv_c;
    const Vec3<acc_t> grad_proj{grad_u * inv_c, grad_v * inv_c, -(grad_u * cu + grad_v * cv) * inv_c};
    grad_Y = grad_Y + matvec3_t(K_src, 3, grad_proj);
    if (param_grads) add_outer3(param_grads + kReprojectGradKsrc, 3, grad_proj, r.Y);
  }
  const Vec3<acc_t> grad_X = matvec3_t(src_T_tgt, 4, grad_Y);
  if (param_grads) {
    acc_t* gT = param_grads + kReprojectGradPose;  // 3x4 block, row stride 4
    add_outer3(gT, 4, grad_Y, r.X);
    gT[3] += grad_Y.x;
    gT[7] += grad_Y.y;
    gT[11] += grad_Y.z;
    // X = D K^-1 [u v 1]^T
    add_outer3(param_grads + kReprojectGradKtgtInv, 3, r.depth * grad_X, Vec3<acc_t>{acc_t(u), acc_t(v), acc_t(1)});
  }
  return dot(grad_X, r.ray);
}

}  // namespace articu
