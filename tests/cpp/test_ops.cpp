// The op library as a whole: every schema is registered with its kernels,
// build_info describes this build, and the header-only maths in
// articu/geometry.h (shared by both backends) is right on its own.
#include "test_util.h"

#include <articu/geometry.h>
#include <articu/ops.h>

#include <ATen/core/dispatch/Dispatcher.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

namespace {

// ---- registration -----------------------------------------------------------

std::vector<std::string> argument_names(const c10::FunctionSchema& s) {
  std::vector<std::string> names;
  for (const auto& a : s.arguments()) names.push_back(a.name());
  return names;
}

TEST(Registration, EverySchemaIsFound) {
  auto& d = c10::Dispatcher::singleton();
  using V = std::vector<std::string>;
  struct Expect {
    const char* name;
    V args;
    size_t returns;
  };
  const Expect ops[] = {
      {"articu::_build_info", {}, 1},
      {"articu::depth_to_normals", {"depth", "K_inv"}, 1},
      {"articu::_depth_to_normals_backward", {"grad_normals", "depth", "K_inv", "need_K_inv_grad"}, 2},
      {"articu::reproject", {"depth", "K_tgt_inv", "src_T_tgt", "K_src", "eps"}, 3},
      {"articu::_reproject_backward",
       {"grad_coords", "grad_z_src", "depth", "K_tgt_inv", "src_T_tgt", "K_src", "eps", "need_param_grads"},
       4},
      {"articu::icp_point_to_plane",
       {"source", "target", "init_target_T_source", "max_correspondence_distance", "max_iterations", "relative_fitness",
        "relative_rmse", "robust_kernel", "kernel_scale", "trim_fraction", "normal_knn", "target_normals",
        "max_plane_rms", "plane_rms_factor"},
       4},
      {"articu::estimate_normals", {"points", "knn", "min_eigen_ratio", "max_plane_rms", "plane_rms_factor"}, 1},
  };
  for (const auto& e : ops) {
    const auto op = d.findSchemaOrThrow(e.name, "");
    EXPECT_EQ(op.schema().name(), e.name);
    EXPECT_EQ(argument_names(op.schema()), e.args) << e.name;
    EXPECT_EQ(op.schema().returns().size(), e.returns) << e.name;
  }
  const auto& eps = d.findSchemaOrThrow("articu::reproject", "").schema().arguments().at(4);
  ASSERT_TRUE(eps.default_value().has_value());
  EXPECT_DOUBLE_EQ(eps.default_value()->toDouble(), 1e-3);
}

TEST(Registration, KernelsForEveryBackend) {
  auto& d = c10::Dispatcher::singleton();
  for (const char* name : {"articu::depth_to_normals", "articu::_depth_to_normals_backward", "articu::reproject",
                           "articu::_reproject_backward"}) {
    const auto op = d.findSchemaOrThrow(name, "");
    EXPECT_TRUE(op.hasKernelForDispatchKey(c10::DispatchKey::CPU)) << name;
    EXPECT_EQ(op.hasKernelForDispatchKey(c10::DispatchKey::CUDA), bool(ARTICU_EXPECT_CUDA_KERNELS)) << name;
  }
  for (const char* name : {"articu::depth_to_normals", "articu::reproject"})
    EXPECT_TRUE(d.findSchemaOrThrow(name, "").hasKernelForDispatchKey(c10::DispatchKey::Autograd)) << name;
  // ICP is a CPU calibration step: no CUDA kernel in any build.
  for (const char* name : {"articu::icp_point_to_plane", "articu::estimate_normals"}) {
    const auto op = d.findSchemaOrThrow(name, "");
    EXPECT_TRUE(op.hasKernelForDispatchKey(c10::DispatchKey::CPU)) << name;
    EXPECT_FALSE(op.hasKernelForDispatchKey(c10::DispatchKey::CUDA)) << name;
  }
}

TEST(Registration, BuildInfoDescribesThisBuild) {
  const std::string expected = std::string("torch=") + ARTICU_EXPECT_TORCH_VERSION + ";cuda=" + ARTICU_EXPECT_CUDA;
  EXPECT_EQ(articu::build_info(), expected);
  auto op = c10::Dispatcher::singleton().findSchemaOrThrow("articu::_build_info", "").typed<std::string()>();
  EXPECT_EQ(op.call(), expected);
}

// ---- header maths -----------------------------------------------------------

using V3 = articu::Vec3<double>;

TEST(Geometry, BilinearTapsAreAPartitionOfUnityAndReproduceBilinearFunctions) {
  // f is bilinear, so its bilinear interpolation from the four taps is exact.
  auto f = [](double x, double y) { return 0.7 - 1.3 * x + 2.1 * y + 0.4 * x * y; };
  const double coords[] = {-1.75, -0.5, 0.0, 0.3, 2.0, 2.999, 5.5};
  for (double u : coords)
    for (double v : coords) {
      const auto taps = articu::bilinear_taps(u, v);
      EXPECT_LE(taps.x0, u);
      EXPECT_GT(taps.x0 + 1, u);
      EXPECT_LE(taps.y0, v);
      EXPECT_GT(taps.y0 + 1, v);
      double sum = 0, interp = 0;
      for (int dy = 0; dy < 2; ++dy)
        for (int dx = 0; dx < 2; ++dx) {
          const double wt = taps.weight(dx, dy);
          EXPECT_GE(wt, 0);
          sum += wt;
          interp += wt * f(taps.x0 + dx, taps.y0 + dy);
        }
      EXPECT_NEAR(sum, 1.0, 1e-14) << u << "," << v;
      EXPECT_NEAR(interp, f(u, v), 1e-12) << u << "," << v;
    }
  const auto at_pixel = articu::bilinear_taps(3.0, 2.0);  // integer: all weight on (x0, y0)
  EXPECT_EQ(at_pixel.x0, 3);
  EXPECT_EQ(at_pixel.y0, 2);
  EXPECT_EQ(at_pixel.weight(0, 0), 1.0);
}

TEST(Geometry, PixelRayAndTransformPoint) {
  // K^-1 of fx=2, fy=4, cx=1, cy=3, written out by hand.
  const double K_inv[9] = {0.5, 0, -0.5, 0, 0.25, -0.75, 0, 0, 1};
  const V3 r = articu::pixel_ray(K_inv, 5.0, 7.0);
  EXPECT_DOUBLE_EQ(r.x, 2.0);
  EXPECT_DOUBLE_EQ(r.y, 1.0);
  EXPECT_DOUBLE_EQ(r.z, 1.0);
  // 90 degrees about z, then t = (1, 2, 3); the last row is never read.
  const double T[16] = {0, -1, 0, 1, 1, 0, 0, 2, 0, 0, 1, 3, 9, 9, 9, 9};
  const V3 p = articu::transform_point(T, V3{1, 2, 3});
  EXPECT_DOUBLE_EQ(p.x, -1.0);
  EXPECT_DOUBLE_EQ(p.y, 3.0);
  EXPECT_DOUBLE_EQ(p.z, 6.0);
}

TEST(Geometry, NormalFromPointsKnownAnswers) {
  articu::NormalParts<double> parts;
  // Plane z = 2 facing the camera: (1,0,0) x (0,1,0) = +z, flipped to -z.
  ASSERT_TRUE(articu::normal_from_points(V3{0, 0, 2}, V3{1, 0, 2}, V3{0, 1, 2}, parts));
  V3 n = articu::unit_normal(parts);
  EXPECT_DOUBLE_EQ(n.x, 0.0);
  EXPECT_DOUBLE_EQ(n.y, 0.0);
  EXPECT_DOUBLE_EQ(n.z, -1.0);
  // The neighbours on the other sides give the same oriented normal.
  ASSERT_TRUE(articu::normal_from_points(V3{0, 0, 2}, V3{-1, 0, 2}, V3{0, 1, 2}, parts));
  n = articu::unit_normal(parts);
  EXPECT_DOUBLE_EQ(n.z, -1.0);
  // Collinear points and coincident points have no normal.
  EXPECT_FALSE(articu::normal_from_points(V3{0, 0, 1}, V3{1, 1, 1}, V3{2, 2, 1}, parts));
  EXPECT_FALSE(articu::normal_from_points(V3{0, 0, 1}, V3{0, 0, 1}, V3{0, 1, 1}, parts));
  EXPECT_EQ(articu::normal_neighbour(0, 5), 1);
  EXPECT_EQ(articu::normal_neighbour(4, 5), 3);
  EXPECT_EQ(articu::normal_neighbour(0, 1), -1);
}

// L = g . unit_normal(c, a, b) by evaluation; false where undefined.
double normal_loss(const double x[9], V3 g) {
  articu::NormalParts<double> parts;
  if (!articu::normal_from_points(V3{x[0], x[1], x[2]}, V3{x[3], x[4], x[5]}, V3{x[6], x[7], x[8]}, parts))
    ADD_FAILURE() << "degenerate stencil";
  const V3 n = articu::unit_normal(parts);
  return articu::dot(n, g);
}

TEST(Geometry, NormalFromPointsVjpMatchesFiniteDifferences) {
  // Two stencils, one of each orientation (n . c > 0 and < 0).
  const double cases[2][9] = {{0.1, -0.2, 2.0, 0.35, -0.15, 2.2, 0.05, 0.1, 1.9},
                              {-0.3, 0.4, 3.0, -0.25, 0.2, 3.3, -0.5, 0.45, 2.7}};
  const V3 g{0.7, -1.1, 0.4};
  int flips = 0;
  for (const auto& x0 : cases) {
    const V3 c{x0[0], x0[1], x0[2]}, a{x0[3], x0[4], x0[5]}, b{x0[6], x0[7], x0[8]};
    articu::NormalParts<double> parts;
    ASSERT_TRUE(articu::normal_from_points(c, a, b, parts));
    flips += parts.sign < 0;
    V3 gc, ga, gb;
    articu::normal_from_points_vjp(c, a, b, parts, g, gc, ga, gb);
    const double analytic[9] = {gc.x, gc.y, gc.z, ga.x, ga.y, ga.z, gb.x, gb.y, gb.z};
    const double h = 1e-6;
    for (int i = 0; i < 9; ++i) {
      double xp[9], xm[9];
      std::copy(x0, x0 + 9, xp);
      std::copy(x0, x0 + 9, xm);
      xp[i] += h;
      xm[i] -= h;
      const double fd = (normal_loss(xp, g) - normal_loss(xm, g)) / (2 * h);
      EXPECT_NEAR(analytic[i], fd, 1e-7 * (1 + std::abs(fd))) << "coordinate " << i;
    }
  }
  EXPECT_EQ(flips, 1);  // one case of each orientation
}

}  // namespace
