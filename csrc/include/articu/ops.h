// Public C++ API of articu_ops. Every function goes through the dispatcher, so
// C++ callers get the same CPU/CUDA kernels and autograd as torch.ops.articu.*.
// The checked inputs and helpers each op shares between its backends are internal:
// they live in articu/<op>_host.h.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/string_view.h>

#include <optional>
#include <string>
#include <tuple>

namespace articu {

// Unit surface normals (B,3,H,W) of depth (B,1,H,W) under K^-1 (B,3,3); zero
// where undefined. See articu_ops.depth_to_normals for the full contract.
at::Tensor depth_to_normals(const at::Tensor& depth, const at::Tensor& K_inv);

// Source-pixel coordinates (B,H,W,2), source z-depth (B,1,H,W) and validity
// (B,1,H,W, bool) of every target pixel. See articu_ops.reproject.
std::tuple<at::Tensor, at::Tensor, at::Tensor> reproject(const at::Tensor& depth, const at::Tensor& K_tgt_inv,
                                                         const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                                         double eps = 1e-3);

// The group plan of context rows (contexts (C,3), mvrc (R,3), groups (G,3)) for
// n_targets targets and n_sources sources: one int32 tensor on the contexts' device,
// built once (it reads the rows on the host) and passed as `plan` to every context op
// call with those rows, which then never reads the rows. allow_automask=false for the
// consistency ops. See articu_ops.context_plan.
at::Tensor context_plan(const at::Tensor& contexts, const at::Tensor& mvrc, const at::Tensor& groups, int64_t n_targets,
                        int64_t n_sources, bool allow_automask = true);

// Fused multi-context photometric loss: per group, the loss map (G,1,H,W), its
// validity (bool) and the selection (int32: winning candidate of min groups,
// valid count of mean groups). `plan`: from context_plan, or built here from the
// rows. See articu_ops.photometric_loss.
std::tuple<at::Tensor, at::Tensor, at::Tensor> photometric_loss(
    const at::Tensor& target_images, const at::Tensor& target_depth, const at::Tensor& source_images,
    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
    const at::Tensor& mvrc, const at::Tensor& groups, const std::optional<at::Tensor>& target_mask = std::nullopt,
    const std::optional<at::Tensor>& source_mask = std::nullopt, double eps = 1e-3,
    const std::optional<at::Tensor>& plan = std::nullopt);
// Fused depth consistency (SDC) of context rows: per group the loss map (G,1,H,W),
// its validity (bool) and the selection (int32), as photometric_loss. Gradients
// reach both depths and src_T_tgt. Optional source visibility: a taps mask (M,1,H,W) and
// the occluded / seen-through bounds. See articu_ops.depth_consistency.
std::tuple<at::Tensor, at::Tensor, at::Tensor> depth_consistency(
    const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask = std::nullopt,
    const std::optional<at::Tensor>& source_mask = std::nullopt, double eps = 1e-3, bool deterministic = false,
    const std::optional<at::Tensor>& plan = std::nullopt, const std::optional<at::Tensor>& taps_mask = std::nullopt,
    std::optional<double> occluded_rel = std::nullopt, std::optional<double> seen_through_rel = std::nullopt);
// Fused normal consistency (SNC / PNC) of context rows: target normals (N,3,H,W)
// against the source normals (M,3,H,W) sampled through target_depth; outputs as
// depth_consistency. See articu_ops.normal_consistency.
std::tuple<at::Tensor, at::Tensor, at::Tensor> normal_consistency(
    const at::Tensor& target_normals, const at::Tensor& target_depth, const at::Tensor& source_normals,
    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
    const at::Tensor& mvrc, const at::Tensor& groups, const std::optional<at::Tensor>& target_mask = std::nullopt,
    const std::optional<at::Tensor>& source_mask = std::nullopt, double eps = 1e-3, bool deterministic = false,
    const std::optional<at::Tensor>& plan = std::nullopt);
// depth_consistency and normal_consistency of the same rows in one pass (each candidate
// projected once): (depth loss, valid, selection, normal loss, valid, selection), each
// equal to its own op's. See articu_ops.spatial_consistency.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> spatial_consistency(
    const at::Tensor& target_depth, const at::Tensor& source_depth, const at::Tensor& target_normals,
    const at::Tensor& source_normals, const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
    const std::optional<at::Tensor>& target_mask = std::nullopt,
    const std::optional<at::Tensor>& source_mask = std::nullopt, double eps = 1e-3, bool deterministic = false,
    const std::optional<at::Tensor>& plan = std::nullopt, const std::optional<at::Tensor>& taps_mask = std::nullopt,
    std::optional<double> occluded_rel = std::nullopt, std::optional<double> seen_through_rel = std::nullopt);

// Per-image edge-aware smoothness (monodepth2, `image` given) and disparity
// smoothness consistency (`prior_disp` given) of the mean-normalised disparity
// in one pass: (smoothness (N,) or (0,), dsc (N,) or (0,), stats (N, 10) for the
// backward). Gradients reach `disp` only. See articu_ops.smoothness.
std::tuple<at::Tensor, at::Tensor, at::Tensor> smoothness(const at::Tensor& disp,
                                                          const std::optional<at::Tensor>& image,
                                                          const std::optional<at::Tensor>& prior_disp = std::nullopt,
                                                          double edge_scale = 1.0);

// Target-view normal consistency 1 - |a . b| (normals_prior given) and camera height
// loss |h - h_gt| on the ground (depth, K_inv, ground, h_gt given), per pixel in one pass:
// (nc, nc_valid, ch, ch_valid), each (N,1,H,W) or (0,) when its term is off. See
// articu_ops.normal_terms.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normal_terms(
    const at::Tensor& normals_est, const std::optional<at::Tensor>& normals_prior = std::nullopt,
    const std::optional<at::Tensor>& nc_mask = std::nullopt, const std::optional<at::Tensor>& depth = std::nullopt,
    const std::optional<at::Tensor>& K_inv = std::nullopt, const std::optional<at::Tensor>& ground = std::nullopt,
    const std::optional<at::Tensor>& h_gt = std::nullopt);

// Point-to-plane ICP (CPU only): the rigid target_T_source (4,4) float64 that
// aligns `source` (N,3) to `target` (M,3), with its fitness, inlier RMSE and
// the iterations used. See articu_ops.icp_point_to_plane for the full contract.
using IcpOutputs = std::tuple<at::Tensor, double, double, int64_t>;
IcpOutputs icp_point_to_plane(const at::Tensor& source, const at::Tensor& target,
                              const at::Tensor& init_target_T_source, double max_correspondence_distance,
                              int64_t max_iterations = 30, double relative_fitness = 1e-6, double relative_rmse = 1e-6,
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
std::tuple<at::Tensor, at::Tensor, at::Tensor> render_cameras(const at::Tensor& world_T_cam, const at::Tensor& K,
                                                              int64_t height, int64_t width, const at::Tensor& skip_tag,
                                                              const at::Tensor& boxes, const at::Tensor& cylinders,
                                                              const at::Tensor& spheres, const at::Tensor& info,
                                                              const at::Tensor& road, double road_half_width = 3.5,
                                                              double sidewalk_width = 3.0, int64_t texture_seed = 0,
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

}  // namespace articu
