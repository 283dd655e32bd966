// Public C++ API of articu_ops. Every function goes through the dispatcher, so
// C++ callers get the same CPU/CUDA kernels and autograd as torch.ops.articu.*.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/string_view.h>

#include <optional>

#include <optional>
#include <string>
#include <tuple>

namespace articu {
namespace photometric {
struct Plan;
}

// Unit surface normals (B,3,H,W) of depth (B,1,H,W) under K^-1 (B,3,3); zero
// where undefined. See articu_ops.depth_to_normals for the full contract.
at::Tensor depth_to_normals(const at::Tensor& depth, const at::Tensor& K_inv);

// Source-pixel coordinates (B,H,W,2), source z-depth (B,1,H,W) and validity
// (B,1,H,W, bool) of every target pixel. See articu_ops.reproject.
std::tuple<at::Tensor, at::Tensor, at::Tensor> reproject(const at::Tensor& depth,
                                                         const at::Tensor& K_tgt_inv,
                                                         const at::Tensor& src_T_tgt,
                                                         const at::Tensor& K_src,
                                                         double eps = 1e-3);

// Fused multi-context photometric loss: per group, the loss map (G,1,H,W), its
// validity (bool) and the selection (int32: winning candidate of min groups,
// valid count of mean groups). See articu_ops.photometric_loss.
std::tuple<at::Tensor, at::Tensor, at::Tensor> photometric_loss(
    const at::Tensor& target_images, const at::Tensor& target_depth, const at::Tensor& source_images,
    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
    const at::Tensor& mvrc, const at::Tensor& groups, const std::optional<at::Tensor>& target_mask = std::nullopt,
    const std::optional<at::Tensor>& source_mask = std::nullopt, double eps = 1e-3);
// Fused depth (kind 0, SDC) or normal (kind 1, SNC / PNC) consistency of context
// rows: per group the loss map (G,1,H,W), validity and selection. target_normals
// (N,3,H,W) is required for kind 1 and ignored for kind 0; source_field is the
// source depth (M,1,H,W) or normals (M,3,H,W). See articu_ops.depth_consistency
// and articu_ops.normal_consistency.
std::tuple<at::Tensor, at::Tensor, at::Tensor> geometric_consistency(
    int64_t kind, const at::Tensor& target_depth, const std::optional<at::Tensor>& target_normals,
    const at::Tensor& source_field, const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
    const std::optional<at::Tensor>& target_mask = std::nullopt,
    const std::optional<at::Tensor>& source_mask = std::nullopt, double eps = 1e-3, bool deterministic = false);

// Point-to-plane ICP (CPU only): the rigid target_T_source (4,4) float64 that
// aligns `source` (N,3) to `target` (M,3), with its fitness, inlier RMSE and
// the iterations used. See articu_ops.icp_point_to_plane for the full contract.
using IcpOutputs = std::tuple<at::Tensor, double, double, int64_t>;
IcpOutputs icp_point_to_plane(const at::Tensor& source, const at::Tensor& target, const at::Tensor& init_target_T_source,
                              double max_correspondence_distance, int64_t max_iterations = 30,
                              double relative_fitness = 1e-6, double relative_rmse = 1e-6,
                              c10::string_view robust_kernel = "tukey", double kernel_scale = 0.0,
                              double trim_fraction = 0.0, int64_t normal_knn = 30,
                              const std::optional<at::Tensor>& target_normals = std::nullopt,
                              double max_plane_rms = 0.002, double plane_rms_factor = 2.0);

// Unit normals (N,3) float64 of a point cloud from the covariance of each
// point's `knn` nearest neighbours (CPU only; sign arbitrary); zero where the
// neighbourhood is a line (middle/largest eigenvalue <= min_eigen_ratio) and,
// when max_plane_rms or plane_rms_factor is positive, where its RMS distance
// from the fitted plane exceeds max(max_plane_rms, plane_rms_factor * median).
at::Tensor estimate_normals(const at::Tensor& points, int64_t knn = 30, double min_eigen_ratio = 0.0,
                            double max_plane_rms = 0.0, double plane_rms_factor = 0.0);

// Ray-cast images (N,3,H,W) float32, z-depth (N,1,H,W) float32 (0 = sky / beyond
// max_depth) and tags (N,1,H,W) int32 of the procedural town (CPU only). See
// train/data/render.py and articu/render.h for the scene tensors.
std::tuple<at::Tensor, at::Tensor, at::Tensor> render_cameras(
    const at::Tensor& world_T_cam, const at::Tensor& K, int64_t height, int64_t width, const at::Tensor& skip_tag,
    const at::Tensor& boxes, const at::Tensor& cylinders, const at::Tensor& spheres, const at::Tensor& info,
    const at::Tensor& road, double road_half_width = 3.5, double sidewalk_width = 3.0, int64_t texture_seed = 0,
    int64_t supersample = 1, double max_depth = 300.0);

// Spinning-LiDAR sweeps (CPU only): ranges (S,beams,azimuth_steps) float64 along unit
// rays (0 = no return) and tags (S,beams,azimuth_steps) int32.
std::tuple<at::Tensor, at::Tensor> render_lidar(const at::Tensor& world_T_lidar, const at::Tensor& elevation,
                                                int64_t azimuth_steps, const at::Tensor& skip_tag,
                                                const at::Tensor& boxes, const at::Tensor& cylinders,
                                                const at::Tensor& spheres, const at::Tensor& info,
                                                double max_range = 80.0);

// "torch=<version>;cuda=<version or none>" of the build. Calling it also keeps
// the op registrations linked into executables that use the library.
std::string build_info();

namespace detail {
// Checked, contiguous inputs of an op, shared by its CPU and CUDA kernels.
// K_inv is in the op's maths type (float for half/bfloat16 depth).
struct NormalsInputs {
  at::Tensor depth, K_inv, grad_normals;
  int64_t B, H, W;
};
NormalsInputs depth_to_normals_inputs(const at::Tensor& depth, const at::Tensor& K_inv);
NormalsInputs depth_to_normals_backward_inputs(const at::Tensor& grad_normals, const at::Tensor& depth,
                                               const at::Tensor& K_inv);

struct ReprojectInputs {
  at::Tensor depth, K_tgt_inv, src_T_tgt, K_src, grad_coords, grad_z;
  int64_t B, H, W;
};
ReprojectInputs reproject_inputs(const at::Tensor& depth, const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                                 const at::Tensor& K_src, double eps);
ReprojectInputs reproject_backward_inputs(const at::Tensor& grad_coords, const at::Tensor& grad_z,
                                          const at::Tensor& depth, const at::Tensor& K_tgt_inv,
                                          const at::Tensor& src_T_tgt, const at::Tensor& K_src, double eps);
// Uninitialised (coords, z_src, valid) for `in`.
std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_reproject_outputs(const ReprojectInputs& in);
// Splits the (B, 30) parameter-gradient totals of the reproject backward into
// (grad_K_tgt_inv, grad_src_T_tgt, grad_K_src) of `dtype`.
std::tuple<at::Tensor, at::Tensor, at::Tensor> split_reproject_param_grads(const at::Tensor& totals,
                                                                           at::ScalarType dtype);

// The group plan of a batch of context rows (photometric::Plan's int32 buffer).
struct ContextPlan {
  at::Tensor plan;  // int32, on the inputs' device
  long offsets[12];
  int64_t C, R, G;
};
// Checks the (C,3) contexts, (R,3) mvrc and (G,3) groups rows against N targets and
// M sources and builds the plan; errors name `op` and the row.
ContextPlan build_context_plan(const char* op, const at::Tensor& contexts, const at::Tensor& mvrc,
                               const at::Tensor& groups, int64_t N, int64_t M, at::Device device, bool allow_automask);
// A visibility mask (count, 1, H, W) with the H, W and device of `like`.
void check_context_mask(const char* op, const char* name, const at::Tensor& mask, int64_t count,
                        const char* count_name, const char* like_name, const at::Tensor& like);
photometric::Plan plan_view(const ContextPlan& plan);

struct ConsistencyInputs {
  int kind;
  at::Tensor target_depth, target_normals, source_field, src_T_tgt, K_src, K_tgt_inv;
  at::Tensor target_mask, source_mask;  // uint8 (N|M, 1, H, W) or undefined
  ContextPlan plan;
  at::Tensor grad_loss, selection;      // backward only
  int64_t N, M, H, W;
  double eps;
};
ConsistencyInputs consistency_inputs(int64_t kind, const at::Tensor& target_depth,
                                     const std::optional<at::Tensor>& target_normals, const at::Tensor& source_field,
                                     const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                     const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                                     const std::optional<at::Tensor>& target_mask,
                                     const std::optional<at::Tensor>& source_mask, double eps);
ConsistencyInputs consistency_backward_inputs(int64_t kind, const at::Tensor& grad_loss, const at::Tensor& selection,
                                              const at::Tensor& target_depth,
                                              const std::optional<at::Tensor>& target_normals,
                                              const at::Tensor& source_field, const at::Tensor& contexts,
                                              const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                              const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                                              const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
                                              const std::optional<at::Tensor>& source_mask, double eps);
// Upper bound of sum |dL/d source_field| over all contributions (0-dim, on the device):
// the scale of the fixed-point accumulation of the deterministic scatter.
at::Tensor consistency_scatter_bound(const ConsistencyInputs& in);

struct PhotometricInputs {
  at::Tensor target_images, target_depth, source_images, src_T_tgt, K_src, K_tgt_inv;
  at::Tensor target_mask, source_mask;  // uint8 (N|M, 1, H, W) or undefined
  at::Tensor plan;                      // int32 group plan on the inputs' device
  long plan_offsets[12];
  at::Tensor grad_loss, selection;      // backward only
  int64_t N, M, C, R, G, H, W;
  double eps;
};
PhotometricInputs photometric_inputs(const at::Tensor& target_images, const at::Tensor& target_depth,
                                     const at::Tensor& source_images, const at::Tensor& contexts,
                                     const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                     const at::Tensor& mvrc, const at::Tensor& groups,
                                     const std::optional<at::Tensor>& target_mask,
                                     const std::optional<at::Tensor>& source_mask, double eps);
PhotometricInputs photometric_backward_inputs(
    const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_images,
    const at::Tensor& target_depth, const at::Tensor& source_images, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps);
// (C, tiles, 12) per-tile partials of dL/d(top 3x4 of src_T_tgt) -> (C, 4, 4), summed in tile order.
at::Tensor pose_grad_from_partials(const at::Tensor& partials, int64_t C);
// Device pointers into in.plan.
photometric::Plan plan_view(const PhotometricInputs& in);
struct RenderSceneInputs {
  at::Tensor boxes, cylinders, spheres, info, road;  // contiguous float64 / int64
};
// Checks the scene tensors of `op` (road may be undefined: no road).
RenderSceneInputs render_scene_inputs(const char* op, const at::Tensor& boxes, const at::Tensor& cylinders,
                                      const at::Tensor& spheres, const at::Tensor& info, const at::Tensor& road);
// Checks `poses` (N,4,4) float64 named `name` and `skip_tag` (N,) int64 on the CPU.
void render_view_inputs(const char* op, const char* name, const at::Tensor& poses, const at::Tensor& skip_tag);
}  // namespace detail

}  // namespace articu
