// articu::render_cameras and articu::render_lidar: schemas, argument checks, C++ API.
// CPU kernels in csrc/cpu/render.cpp; no autograd (the renderer makes ground truth).
#include "articu/ops.h"
#include "articu/render.h"
#include "articu/render_host.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/isfinite.h>
#include <torch/library.h>

namespace articu {
namespace {

void check_rows(const char* op, const char* name, const at::Tensor& t, int64_t cols, at::ScalarType dtype,
                const char* shape) {
  TORCH_CHECK(t.defined(), op, ": argument '", name, "' is undefined; expected a tensor of shape ", shape);
  TORCH_CHECK(t.dim() == 2 && t.size(1) == cols, op, ": argument '", name, "' must have shape ", shape, ", got ",
              t.sizes());
  TORCH_CHECK(t.scalar_type() == dtype, op, ": argument '", name, "' must have dtype ", dtype, ", got ",
              t.scalar_type());
  TORCH_CHECK(t.device().is_cpu(), op, ": argument '", name, "' must be on the CPU (the renderer is CPU only), got ",
              t.device());
  TORCH_CHECK(t.size(0) < (int64_t(1) << 30), op, ": argument '", name, "' has too many rows");
}

}  // namespace

namespace detail {

RenderSceneInputs render_scene_inputs(const char* op, const at::Tensor& boxes, const at::Tensor& cylinders,
                                      const at::Tensor& spheres, const at::Tensor& info, const at::Tensor& road) {
  check_rows(op, "boxes", boxes, 7, at::kDouble, "(nb, 7) float64 [cx, cy, cz, sx, sy, sz, yaw]");
  check_rows(op, "cylinders", cylinders, 5, at::kDouble, "(nc, 5) float64 [x, y, z0, radius, height]");
  check_rows(op, "spheres", spheres, 4, at::kDouble, "(ns, 4) float64 [x, y, z, radius]");
  check_rows(op, "info", info, 3, at::kLong, "(nb + nc + ns, 3) int64 [material, tag, texture]");
  const int64_t n = boxes.size(0) + cylinders.size(0) + spheres.size(0);
  TORCH_CHECK(info.size(0) == n, op, ": argument 'info' must have one row per primitive (nb + nc + ns = ", n,
              ", boxes then cylinders then spheres), got ", info.size(0));
  RenderSceneInputs in{boxes.contiguous(), cylinders.contiguous(), spheres.contiguous(), info.contiguous(),
                       at::Tensor()};
  if (n > 0) {
    const auto mat = in.info.select(1, 0), tag = in.info.select(1, 1);
    TORCH_CHECK(mat.min().item<int64_t>() >= 1 && mat.max().item<int64_t>() < render::kNumMaterials, op,
                ": argument 'info' column 0 (material) must lie in [1, ", render::kNumMaterials - 1,
                "] (0 is the ground plane)");
    TORCH_CHECK(tag.min().item<int64_t>() >= 0, op, ": argument 'info' column 1 (tag) must be >= 0");
  }
  // Degenerate sizes would give NaN normals / textures.
  TORCH_CHECK(boxes.size(0) == 0 || in.boxes.narrow(1, 3, 3).min().item<double>() > 0, op,
              ": argument 'boxes' sizes (columns 3-5) must be positive");
  TORCH_CHECK(cylinders.size(0) == 0 || in.cylinders.narrow(1, 3, 2).min().item<double>() > 0, op,
              ": argument 'cylinders' radius and height (columns 3-4) must be positive");
  TORCH_CHECK(spheres.size(0) == 0 || in.spheres.select(1, 3).min().item<double>() > 0, op,
              ": argument 'spheres' radius (column 3) must be positive");
  TORCH_CHECK(at::isfinite(in.boxes).all().item<bool>() && at::isfinite(in.cylinders).all().item<bool>() &&
                  at::isfinite(in.spheres).all().item<bool>(),
              op, ": the scene tensors 'boxes', 'cylinders', 'spheres' must be finite");
  if (road.defined()) {
    check_rows(op, "road", road, 5, at::kDouble, "(nr, 5) float64 [x0, y0, x1, y1, arc length at start]");
    TORCH_CHECK(at::isfinite(road).all().item<bool>(), op, ": argument 'road' must be finite");
    in.road = road.contiguous();
  }
  return in;
}

void render_view_inputs(const char* op, const char* name, const at::Tensor& poses, const at::Tensor& skip_tag) {
  TORCH_CHECK(poses.defined() && poses.dim() == 3 && poses.size(1) == 4 && poses.size(2) == 4, op, ": argument '", name,
              "' must have shape (N, 4, 4), got ", poses.defined() ? c10::str(poses.sizes()) : "undefined");
  TORCH_CHECK(poses.scalar_type() == at::kDouble, op, ": argument '", name, "' must be float64, got ",
              poses.scalar_type());
  TORCH_CHECK(poses.device().is_cpu(), op, ": argument '", name, "' must be on the CPU, got ", poses.device());
  TORCH_CHECK(at::isfinite(poses).all().item<bool>(), op, ": argument '", name, "' must be finite");
  const int64_t N = poses.size(0);
  TORCH_CHECK(skip_tag.defined() && skip_tag.dim() == 1 && skip_tag.size(0) == N, op,
              ": argument 'skip_tag' must have shape (N,) with N = ", N, " of '", name, "', got ",
              skip_tag.defined() ? c10::str(skip_tag.sizes()) : "undefined");
  TORCH_CHECK(skip_tag.scalar_type() == at::kLong && skip_tag.device().is_cpu(), op,
              ": argument 'skip_tag' must be int64 on the CPU, got ", skip_tag.scalar_type(), " on ",
              skip_tag.device());
}

}  // namespace detail

std::tuple<at::Tensor, at::Tensor, at::Tensor> render_cameras(const at::Tensor& world_T_cam, const at::Tensor& K,
                                                              int64_t height, int64_t width, const at::Tensor& skip_tag,
                                                              const at::Tensor& boxes, const at::Tensor& cylinders,
                                                              const at::Tensor& spheres, const at::Tensor& info,
                                                              const at::Tensor& road, double road_half_width,
                                                              double sidewalk_width, int64_t texture_seed,
                                                              int64_t supersample, double max_depth) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::render_cameras", "")
                       .typed<std::tuple<at::Tensor, at::Tensor, at::Tensor>(
                           const at::Tensor&, const at::Tensor&, int64_t, int64_t, const at::Tensor&, const at::Tensor&,
                           const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, double, double,
                           int64_t, int64_t, double)>();
  return op.call(world_T_cam, K, height, width, skip_tag, boxes, cylinders, spheres, info, road, road_half_width,
                 sidewalk_width, texture_seed, supersample, max_depth);
}

std::tuple<at::Tensor, at::Tensor> render_lidar(const at::Tensor& world_T_lidar, const at::Tensor& elevation,
                                                int64_t azimuth_steps, const at::Tensor& skip_tag,
                                                const at::Tensor& boxes, const at::Tensor& cylinders,
                                                const at::Tensor& spheres, const at::Tensor& info, double max_range) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::render_lidar", "")
                       .typed<std::tuple<at::Tensor, at::Tensor>(
                           const at::Tensor&, const at::Tensor&, int64_t, const at::Tensor&, const at::Tensor&,
                           const at::Tensor&, const at::Tensor&, const at::Tensor&, double)>();
  return op.call(world_T_lidar, elevation, azimuth_steps, skip_tag, boxes, cylinders, spheres, info, max_range);
}

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "render_cameras(Tensor world_T_cam, Tensor K, int height, int width, Tensor skip_tag, Tensor boxes, "
      "Tensor cylinders, Tensor spheres, Tensor info, Tensor road, float road_half_width=3.5, "
      "float sidewalk_width=3.0, int texture_seed=0, int supersample=1, float max_depth=300.0) "
      "-> (Tensor image, Tensor depth, Tensor tag)");
  m.def(
      "render_lidar(Tensor world_T_lidar, Tensor elevation, int azimuth_steps, Tensor skip_tag, Tensor boxes, "
      "Tensor cylinders, Tensor spheres, Tensor info, float max_range=80.0) -> (Tensor range, Tensor tag)");
}
