// CPU kernels of articu::reproject: at::parallel_for over image rows.
#include "articu/reproject.h"
#include "articu/reproject_host.h"
#include "articu/row_partials.h"
#include "cpu/parallel_rows.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <torch/library.h>

namespace articu {
namespace {

std::tuple<at::Tensor, at::Tensor, at::Tensor> reproject_cpu(const at::Tensor& depth_in, const at::Tensor& K_tgt_inv_in,
                                                             const at::Tensor& src_T_tgt_in, const at::Tensor& K_src_in,
                                                             double eps) {
  const auto in = detail::reproject_inputs(depth_in, K_tgt_inv_in, src_T_tgt_in, K_src_in, eps);
  const auto &depth = in.depth, &K_tgt_inv = in.K_tgt_inv, &src_T_tgt = in.src_T_tgt, &K_src = in.K_src;
  const int64_t B = in.B, H = in.H, W = in.W;
  auto outputs = detail::empty_reproject_outputs(in);
  // Named references, not structured bindings: lambdas may capture them in C++17.
  at::Tensor &coords = std::get<0>(outputs), &z_src = std::get<1>(outputs), &valid = std::get<2>(outputs);
  if (depth.numel() == 0) return outputs;
  AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "reproject_cpu", [&] {
    const scalar_t* d = depth.data_ptr<scalar_t>();
    const scalar_t *ki = K_tgt_inv.data_ptr<scalar_t>(), *T = src_T_tgt.data_ptr<scalar_t>(),
                   *ks = K_src.data_ptr<scalar_t>();
    scalar_t *c = coords.data_ptr<scalar_t>(), *z = z_src.data_ptr<scalar_t>();
    bool* ok = valid.data_ptr<bool>();
    at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H, v = row % H;
        for (int64_t u = 0; u < W; ++u) {
          const int64_t i = row * W + u;
          const auto r = reproject_eval<scalar_t>(d[i], ki + b * 9, T + b * 16, ks + b * 9, u, v, H, W,
                                                  static_cast<scalar_t>(eps));
          reproject_outputs(r, c[2 * i], c[2 * i + 1], z[i]);
          ok[i] = r.valid;
        }
      }
    });
  });
  return outputs;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> reproject_backward_cpu(
    const at::Tensor& grad_coords_in, const at::Tensor& grad_z_in, const at::Tensor& depth_in,
    const at::Tensor& K_tgt_inv_in, const at::Tensor& src_T_tgt_in, const at::Tensor& K_src_in, double eps,
    bool need_param_grads) {
  const auto in =
      detail::reproject_backward_inputs(grad_coords_in, grad_z_in, depth_in, K_tgt_inv_in, src_T_tgt_in, K_src_in, eps);
  const auto &depth = in.depth, &K_tgt_inv = in.K_tgt_inv, &src_T_tgt = in.src_T_tgt, &K_src = in.K_src;
  const auto &grad_coords = in.grad_coords, &grad_z = in.grad_z;
  const int64_t B = in.B, H = in.H, W = in.W;
  auto grad_depth = at::empty_like(depth);
  RowPartials partials(B, H, kReprojectNumParamGrads, depth.options(), need_param_grads && depth.numel() > 0);
  if (depth.numel() > 0) {
    AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "reproject_backward_cpu", [&] {
      const scalar_t* d = depth.data_ptr<scalar_t>();
      const scalar_t *ki = K_tgt_inv.data_ptr<scalar_t>(), *T = src_T_tgt.data_ptr<scalar_t>(),
                     *ks = K_src.data_ptr<scalar_t>();
      const scalar_t *gc = grad_coords.data_ptr<scalar_t>(), *gz = grad_z.data_ptr<scalar_t>();
      scalar_t* gd = grad_depth.data_ptr<scalar_t>();
      scalar_t* part = static_cast<scalar_t*>(partials.data());
      at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
        for (int64_t row = begin; row < end; ++row) {
          const int64_t b = row / H, v = row % H;
          scalar_t* row_acc = part ? part + row * kReprojectNumParamGrads : nullptr;
          for (int64_t u = 0; u < W; ++u) {
            const int64_t i = row * W + u;
            const auto r = reproject_eval<scalar_t>(d[i], ki + b * 9, T + b * 16, ks + b * 9, u, v, H, W,
                                                    static_cast<scalar_t>(eps));
            gd[i] = reproject_backward_pixel<scalar_t>(r, gc[2 * i], gc[2 * i + 1], gz[i], T + b * 16, ks + b * 9, u, v,
                                                       row_acc);
          }
        }
      });
    });
  }
  auto [g_ki, g_T, g_ks] = detail::split_reproject_param_grads(partials.totals(), depth.scalar_type());
  return {grad_depth, g_ki, g_T, g_ks};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("reproject", &articu::reproject_cpu);
  m.impl("_reproject_backward", &articu::reproject_backward_cpu);
}
