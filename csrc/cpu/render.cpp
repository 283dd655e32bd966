// CPU kernels of articu::render_cameras and articu::render_lidar: the scene's grid is
// built once per call, then at::parallel_for over image rows / LiDAR beams. Every pixel
// is independent, so the result does not depend on the thread count.
#include "articu/ops.h"
#include "articu/render.h"
#include "articu/render_host.h"

#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/isfinite.h>
#include <ATen/ops/linalg_inv.h>
#include <torch/library.h>

#include <cmath>

namespace articu {
namespace {

constexpr const char* kCams = "articu::render_cameras";
constexpr const char* kLidar = "articu::render_lidar";

render::Scene make_scene(const detail::RenderSceneInputs& in, double road_half_width, double sidewalk) {
  const bool has_road = in.road.defined() && in.road.size(0) > 0;
  return render::build_scene(in.boxes.data_ptr<double>(), int(in.boxes.size(0)), in.cylinders.data_ptr<double>(),
                             int(in.cylinders.size(0)), in.spheres.data_ptr<double>(), int(in.spheres.size(0)),
                             in.info.data_ptr<int64_t>(), has_road ? in.road.data_ptr<double>() : nullptr,
                             has_road ? int(in.road.size(0)) : 0, road_half_width, sidewalk);
}

render::RGB colour_of(const render::Scene& S, const render::Hit& h, bool ground, render::V3 o, render::V3 d,
                      uint32_t seed) {
  using namespace render;
  if (h.prim >= 0) return shade(prim_albedo(S.prims[h.prim], h, seed), h.n);
  if (ground) {
    const V3 p = o + h.t * d;
    return shade(ground_albedo(p.x, p.y, S.road, S.grid, seed), V3{0, 0, 1});
  }
  return sky(normalized(d));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> render_cameras_cpu(
    const at::Tensor& world_T_cam_in, const at::Tensor& K_in, int64_t height, int64_t width,
    const at::Tensor& skip_tag_in, const at::Tensor& boxes, const at::Tensor& cylinders, const at::Tensor& spheres,
    const at::Tensor& info, const at::Tensor& road, double road_half_width, double sidewalk_width, int64_t texture_seed,
    int64_t supersample, double max_depth) {
  detail::render_view_inputs(kCams, "world_T_cam", world_T_cam_in, skip_tag_in);
  const int64_t N = world_T_cam_in.size(0);
  TORCH_CHECK(K_in.defined() && K_in.dim() == 3 && K_in.size(0) == N && K_in.size(1) == 3 && K_in.size(2) == 3, kCams,
              ": argument 'K' must have shape (N, 3, 3) with N = ", N, " of 'world_T_cam', got ",
              K_in.defined() ? c10::str(K_in.sizes()) : "undefined");
  TORCH_CHECK(K_in.scalar_type() == at::kDouble && K_in.device().is_cpu(), kCams,
              ": argument 'K' must be float64 on the CPU, got ", K_in.scalar_type(), " on ", K_in.device());
  TORCH_CHECK(height > 0 && width > 0 && height * width < (int64_t(1) << 28), kCams,
              ": arguments 'height' and 'width' must be positive (and the image under 2^28 pixels), got ", height,
              " x ", width);
  TORCH_CHECK(supersample >= 1 && supersample <= 8, kCams, ": argument 'supersample' must lie in [1, 8], got ",
              supersample);
  TORCH_CHECK(max_depth > 0, kCams, ": argument 'max_depth' must be positive, got ", max_depth);
  TORCH_CHECK(road_half_width >= 0 && sidewalk_width >= 0, kCams,
              ": arguments 'road_half_width' and 'sidewalk_width' must be >= 0, got ", road_half_width, ", ",
              sidewalk_width);
  const auto Kinv = at::linalg_inv(K_in.contiguous()).contiguous();
  TORCH_CHECK(at::isfinite(Kinv).all().item<bool>(), kCams, ": argument 'K' must be invertible");
  const auto sc = detail::render_scene_inputs(kCams, boxes, cylinders, spheres, info, road);
  const render::Scene S = make_scene(sc, road_half_width, sidewalk_width);
  const auto pose = world_T_cam_in.contiguous();
  const auto skip = skip_tag_in.contiguous();
  const int64_t H = height, W = width;
  auto image = at::empty({N, 3, H, W}, pose.options().dtype(at::kFloat));
  auto depth = at::empty({N, 1, H, W}, pose.options().dtype(at::kFloat));
  auto tag = at::empty({N, 1, H, W}, pose.options().dtype(at::kInt));
  const double* T = pose.data_ptr<double>();
  const double* Ki = Kinv.data_ptr<double>();
  const int64_t* sk = skip.data_ptr<int64_t>();
  float *img = image.data_ptr<float>(), *dep = depth.data_ptr<float>();
  int32_t* tg = tag.data_ptr<int32_t>();
  const uint32_t seed = uint32_t(texture_seed);
  const int ss = int(supersample);
  at::parallel_for(0, N * H, std::max<int64_t>(1, 4096 / W), [&](int64_t begin, int64_t end) {
    using namespace render;
    for (int64_t row = begin; row < end; ++row) {
      const int64_t n = row / H, v = row % H;
      const double* P = T + 16 * n;
      const double* k = Ki + 9 * n;
      const V3 o{P[3], P[7], P[11]};
      auto ray = [&](double u, double vv) {  // world direction with camera-frame z = 1
        const double cx = k[0] * u + k[1] * vv + k[2], cy = k[3] * u + k[4] * vv + k[5],
                     cz = k[6] * u + k[7] * vv + k[8];
        const double inv = 1.0 / cz;
        const double x = cx * inv, y = cy * inv;
        return V3{P[0] * x + P[1] * y + P[2], P[4] * x + P[5] * y + P[6], P[8] * x + P[9] * y + P[10]};
      };
      for (int64_t u = 0; u < W; ++u) {
        const V3 d = ray(double(u), double(v));
        bool ground;
        const Hit h = trace(S, o, d, max_depth, sk[n], ground);
        RGB c{0, 0, 0};
        if (ss == 1) {
          c = colour_of(S, h, ground, o, d, seed);
        } else {
          for (int a = 0; a < ss; ++a)
            for (int b = 0; b < ss; ++b) {
              const V3 ds = ray(u + (b + 0.5) / ss - 0.5, v + (a + 0.5) / ss - 0.5);
              bool gs;
              const Hit hs = trace(S, o, ds, max_depth, sk[n], gs);
              const RGB cs = colour_of(S, hs, gs, o, ds, seed);
              c = {c.r + cs.r, c.g + cs.g, c.b + cs.b};
            }
          c = scale(c, 1.0 / (ss * ss));
        }
        const int64_t plane = H * W, px = v * W + u;
        float* out = img + n * 3 * plane + px;
        out[0] = float(std::clamp(c.r, 0.0, 1.0));
        out[plane] = float(std::clamp(c.g, 0.0, 1.0));
        out[2 * plane] = float(std::clamp(c.b, 0.0, 1.0));
        const bool hit = std::isfinite(h.t);
        dep[n * plane + px] = hit ? float(h.t) : 0.0f;
        tg[n * plane + px] = h.prim >= 0 ? int32_t(S.prims[h.prim].tag) : ground ? kGroundTag : kSkyTag;
      }
    }
  });
  return {image, depth, tag};
}

std::tuple<at::Tensor, at::Tensor> render_lidar_cpu(const at::Tensor& world_T_lidar_in, const at::Tensor& elevation_in,
                                                    int64_t azimuth_steps, const at::Tensor& skip_tag_in,
                                                    const at::Tensor& boxes, const at::Tensor& cylinders,
                                                    const at::Tensor& spheres, const at::Tensor& info,
                                                    double max_range) {
  detail::render_view_inputs(kLidar, "world_T_lidar", world_T_lidar_in, skip_tag_in);
  TORCH_CHECK(elevation_in.defined() && elevation_in.dim() == 1 && elevation_in.size(0) > 0 &&
                  elevation_in.scalar_type() == at::kDouble && elevation_in.device().is_cpu(),
              kLidar, ": argument 'elevation' must be a non-empty (beams,) float64 CPU tensor of radians, got ",
              elevation_in.defined() ? c10::str(elevation_in.sizes(), " ", elevation_in.scalar_type()) : "undefined");
  TORCH_CHECK(azimuth_steps > 0 && azimuth_steps <= (int64_t(1) << 20), kLidar,
              ": argument 'azimuth_steps' must lie in [1, 2^20], got ", azimuth_steps);
  TORCH_CHECK(max_range > 0, kLidar, ": argument 'max_range' must be positive, got ", max_range);
  const auto sc = detail::render_scene_inputs(kLidar, boxes, cylinders, spheres, info, at::Tensor());
  const render::Scene S = make_scene(sc, 0, 0);
  const auto pose = world_T_lidar_in.contiguous();
  const auto el = elevation_in.contiguous();
  const auto skip = skip_tag_in.contiguous();
  const int64_t N = pose.size(0), B = el.size(0), A = azimuth_steps;
  auto range = at::empty({N, B, A}, pose.options());
  auto tag = at::empty({N, B, A}, pose.options().dtype(at::kInt));
  const double *T = pose.data_ptr<double>(), *e = el.data_ptr<double>();
  const int64_t* sk = skip.data_ptr<int64_t>();
  double* r = range.data_ptr<double>();
  int32_t* tg = tag.data_ptr<int32_t>();
  at::parallel_for(0, N * B, 1, [&](int64_t begin, int64_t end) {
    using namespace render;
    for (int64_t row = begin; row < end; ++row) {
      const int64_t n = row / B, b = row % B;
      const double* P = T + 16 * n;
      const V3 o{P[3], P[7], P[11]};
      const double ce = std::cos(e[b]), se = std::sin(e[b]);
      for (int64_t a = 0; a < A; ++a) {
        const double az = 2.0 * M_PI * double(a) / double(A);
        const double x = ce * std::cos(az), y = ce * std::sin(az), z = se;
        const V3 d{P[0] * x + P[1] * y + P[2] * z, P[4] * x + P[5] * y + P[6] * z, P[8] * x + P[9] * y + P[10] * z};
        bool ground;
        const Hit h = trace(S, o, d, max_range, sk[n], ground);
        const int64_t i = row * A + a;
        const bool hit = std::isfinite(h.t);
        r[i] = hit ? h.t : 0.0;
        tg[i] = h.prim >= 0 ? int32_t(S.prims[h.prim].tag) : ground ? kGroundTag : kSkyTag;
      }
    }
  });
  return {range, tag};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("render_cameras", &articu::render_cameras_cpu);
  m.impl("render_lidar", &articu::render_lidar_cpu);
}
