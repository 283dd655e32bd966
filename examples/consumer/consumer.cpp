// Calls articu::reproject through the dispatcher (by schema name) and through the C++ API,
// on a fronto-parallel plane with an identity pose: every pixel maps onto itself.
#include <ATen/ATen.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <articu/ops.h>

#include <iostream>
#include <tuple>

int main() {
  const int64_t H = 4, W = 5;
  auto depth = at::full({1, 1, H, W}, 3.0, at::kDouble);
  auto K = at::tensor({2.0, 0.0, 2.0, 0.0, 2.0, 1.5, 0.0, 0.0, 1.0}, at::kDouble).view({1, 3, 3});
  auto pose = at::eye(4, at::kDouble).unsqueeze(0);
  using Fn = std::tuple<at::Tensor, at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                                            const at::Tensor&, double);
  auto op = c10::Dispatcher::singleton().findSchemaOrThrow("articu::reproject", "").typed<Fn>();
  auto [coords, z, valid] = op.call(depth, at::linalg_inv(K), pose, K, 1e-3);
  auto grid = at::stack(at::meshgrid({at::arange(W, at::kDouble), at::arange(H, at::kDouble)}, "xy"), -1);
  const double err = (coords[0] - grid).abs().max().item<double>();
  const double zerr = (z - 3.0).abs().max().item<double>();
  auto normals = articu::depth_to_normals(depth, at::linalg_inv(K));  // the C++ API: normals face the camera
  const double nerr = (normals.select(1, 2) + 1.0).abs().max().item<double>();
  std::cout << "consumer: reproject max error " << err << ", z error " << zerr << ", valid "
            << valid.sum().item<double>() << "/" << H * W << ", normals error " << nerr << "\n";
  return (err < 1e-9 && zerr < 1e-9 && valid.sum().item<double>() == H * W && nerr < 1e-9) ? 0 : 1;
}
