// CPU kernels of articu::depth_to_normals: at::parallel_for over image rows.
#include "articu/depth_to_normals.h"
#include "articu/depth_to_normals_host.h"
#include "articu/row_partials.h"
#include "cpu/parallel_rows.h"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

namespace articu {
namespace {

at::Tensor depth_to_normals_cpu(const at::Tensor& depth_in, const at::Tensor& K_inv_in) {
  const auto in = detail::depth_to_normals_inputs(depth_in, K_inv_in);
  const auto &depth = in.depth, &K_inv = in.K_inv;
  const int64_t B = in.B, H = in.H, W = in.W;
  auto normals = at::empty({B, 3, H, W}, depth.options());
  if (normals.numel() == 0) return normals;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, depth.scalar_type(), "depth_to_normals_cpu", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* d = depth.data_ptr<scalar_t>();
    const acc_t* k = K_inv.data_ptr<acc_t>();
    scalar_t* out = normals.data_ptr<scalar_t>();
    at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H, v = row % H;
        for (int64_t u = 0; u < W; ++u)
          depth_to_normals_pixel<scalar_t, acc_t>(d + b * H * W, k + b * 9, u, v, H, W, out + b * 3 * H * W);
      }
    });
  });
  return normals;
}

std::tuple<at::Tensor, at::Tensor> depth_to_normals_backward_cpu(const at::Tensor& grad_in, const at::Tensor& depth_in,
                                                                 const at::Tensor& K_inv_in, bool need_K_inv_grad) {
  const auto in = detail::depth_to_normals_backward_inputs(grad_in, depth_in, K_inv_in);
  const auto &depth = in.depth, &K_inv = in.K_inv, &grad = in.grad_normals;
  const int64_t B = in.B, H = in.H, W = in.W;
  const auto acc_type = K_inv.scalar_type();
  auto grad_depth = at::empty_like(depth);
  RowPartials partials(B, H, 9, depth.options().dtype(acc_type), need_K_inv_grad && depth.numel() > 0);
  if (depth.numel() > 0) {
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::kHalf, at::kBFloat16, depth.scalar_type(), "depth_to_normals_backward_cpu", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          const scalar_t* d = depth.data_ptr<scalar_t>();
          const scalar_t* g = grad.data_ptr<scalar_t>();
          const acc_t* k = K_inv.data_ptr<acc_t>();
          scalar_t* gd = grad_depth.data_ptr<scalar_t>();
          acc_t* part = static_cast<acc_t*>(partials.data());
          // Pass 1: every normal's stencil gradients once, into (B, H, W, 9).
          auto stencil = at::zeros({B, H, W, 9}, depth.options().dtype(acc_type));
          acc_t* st = stencil.data_ptr<acc_t>();
          at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
            for (int64_t row = begin; row < end; ++row) {
              const int64_t b = row / H, v = row % H;
              for (int64_t u = 0; u < W; ++u) {
                Vec3<acc_t> grads[3];
                if (normal_stencil_grads<scalar_t, acc_t>(g + b * 3 * H * W, d + b * H * W, k + b * 9, u, v, H, W,
                                                          grads)) {
                  acc_t* out = st + (row * W + u) * 9;
                  for (int r = 0; r < 3; ++r) {
                    out[3 * r] = grads[r].x;
                    out[3 * r + 1] = grads[r].y;
                    out[3 * r + 2] = grads[r].z;
                  }
                }
              }
            }
          });
          // Pass 2: gather them per depth pixel.
          at::parallel_for(0, B * H, row_grain(W), [&](int64_t begin, int64_t end) {
            for (int64_t row = begin; row < end; ++row) {
              const int64_t b = row / H, v = row % H;
              const StoredStencilGrads<acc_t> stencil_grads{st + b * H * W * 9};
              acc_t* row_acc = part ? part + row * 9 : nullptr;
              for (int64_t u = 0; u < W; ++u)
                gd[row * W + u] = static_cast<scalar_t>(depth_to_normals_backward_pixel<scalar_t, acc_t>(
                    stencil_grads, d + b * H * W, k + b * 9, u, v, H, W, row_acc));
            }
          });
        });
  }
  auto grad_K_inv = partials.totals().view({B, 3, 3}).to(K_inv_in.scalar_type());
  return {grad_depth, grad_K_inv};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("depth_to_normals", &articu::depth_to_normals_cpu);
  m.impl("_depth_to_normals_backward", &articu::depth_to_normals_backward_cpu);
}
