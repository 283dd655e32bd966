// Calls articu::reproject through the dispatcher (by schema name) and through the C++ API,
// on a fronto-parallel plane with an identity pose: every pixel maps onto itself.
#include <ATen/core/dispatch/Dispatcher.h>
#include <articu/ops.h>
#include <torch/torch.h>

#include <iostream>
#include <tuple>

int main() {
  const int64_t H = 4, W = 5;
  auto depth = torch::full({1, 1, H, W}, 3.0, torch::kFloat64);
  auto K = torch::tensor({{2.0, 0.0, 2.0}, {0.0, 2.0, 1.5}, {0.0, 0.0, 1.0}}, torch::kFloat64).unsqueeze(0);
  auto pose = torch::eye(4, torch::kFloat64).unsqueeze(0);
  using Fn = std::tuple<at::Tensor, at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                                            const at::Tensor&, double);
  auto op = c10::Dispatcher::singleton().findSchemaOrThrow("articu::reproject", "").typed<Fn>();
  auto [coords, z, valid] = op.call(depth, torch::linalg_inv(K), pose, K, 1e-3);
  auto grid = torch::stack(torch::meshgrid({torch::arange(W, torch::kFloat64), torch::arange(H, torch::kFloat64)}, "xy"), -1);
  const double err = (coords[0] - grid).abs().max().item<double>();
  const double zerr = (z - 3.0).abs().max().item<double>();
  auto normals = articu::depth_to_normals(depth, torch::linalg_inv(K));   // the C++ API: normals face the camera
  const double nerr = (normals.select(1, 2) + 1.0).abs().max().item<double>();
  std::cout << "consumer: reproject max error " << err << ", z error " << zerr << ", valid "
            << valid.sum().item<double>() << "/" << H * W << ", normals error " << nerr << "\n";
  return (err < 1e-9 && zerr < 1e-9 && valid.sum().item<double>() == H * W && nerr < 1e-9) ? 0 : 1;
}
