// CUDA kernels of articu::depth_to_normals.
#include "articu/depth_to_normals.h"
#include "articu/depth_to_normals_host.h"
#include "articu/row_partials.h"
#include "cuda/launch.cuh"

#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

template <typename scalar_t, typename acc_t>
__global__ void depth_to_normals_kernel(const scalar_t* __restrict__ depth, const acc_t* __restrict__ K_inv,
                                        scalar_t* __restrict__ normals, int64_t n, int H, int W) {
  const int64_t plane = static_cast<int64_t>(H) * W;
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t b = i / plane, p = i % plane;
    depth_to_normals_pixel<scalar_t, acc_t>(depth + b * plane, K_inv + b * 9, static_cast<int>(p % W),
                                            static_cast<int>(p / W), H, W, normals + b * 3 * plane);
  }
}

// One block per image row, so that the dL/dK^-1 partial of a row is a
// fixed-order block sum.
template <typename scalar_t, typename acc_t, bool kNeedKGrad>
__global__ void depth_to_normals_backward_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ depth,
                                                 const acc_t* __restrict__ K_inv, scalar_t* __restrict__ grad_depth,
                                                 acc_t* __restrict__ partials, int64_t rows, int H, int W) {
  const int64_t plane = static_cast<int64_t>(H) * W;
  for (int64_t row = blockIdx.x; row < rows; row += gridDim.x) {
    const int64_t b = row / H;
    const int v = static_cast<int>(row % H);
    acc_t acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    const RecomputedStencilGrads<scalar_t, acc_t> stencil_grads{grad + b * 3 * plane, depth + b * plane, K_inv + b * 9};
    for (int u = threadIdx.x; u < W; u += blockDim.x) {
      grad_depth[row * W + u] = static_cast<scalar_t>(depth_to_normals_backward_pixel<scalar_t, acc_t>(
          stencil_grads, depth + b * plane, K_inv + b * 9, u, v, H, W, kNeedKGrad ? acc : nullptr));
    }
    if (kNeedKGrad) cuda::block_sum_to<9>(acc, partials + row * 9);
  }
}

at::Tensor depth_to_normals_cuda(const at::Tensor& depth_in, const at::Tensor& K_inv_in) {
  const auto in = detail::depth_to_normals_inputs(depth_in, K_inv_in);
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const auto &depth = in.depth, &K_inv = in.K_inv;
  const int64_t B = in.B, H = in.H, W = in.W;
  auto normals = at::empty({B, 3, H, W}, depth.options());
  if (normals.numel() == 0) return normals;
  const int64_t n = depth.numel();
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, depth.scalar_type(), "depth_to_normals_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    depth_to_normals_kernel<scalar_t, acc_t><<<cuda::grid_for(n), cuda::kThreads, 0, stream>>>(
        depth.data_ptr<scalar_t>(), K_inv.data_ptr<acc_t>(), normals.data_ptr<scalar_t>(), n, H, W);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return normals;
}

std::tuple<at::Tensor, at::Tensor> depth_to_normals_backward_cuda(const at::Tensor& grad_in, const at::Tensor& depth_in,
                                                                  const at::Tensor& K_inv_in, bool need_K_inv_grad) {
  const auto in = detail::depth_to_normals_backward_inputs(grad_in, depth_in, K_inv_in);
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const auto &depth = in.depth, &K_inv = in.K_inv, &grad = in.grad_normals;
  const int64_t B = in.B, H = in.H, W = in.W;
  const auto acc_type = K_inv.scalar_type();
  auto grad_depth = at::empty_like(depth);
  RowPartials partials(B, H, 9, depth.options().dtype(acc_type), need_K_inv_grad && depth.numel() > 0);
  if (depth.numel() > 0) {
    auto stream = at::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES_AND2(
        at::kHalf, at::kBFloat16, depth.scalar_type(), "depth_to_normals_backward_cuda", [&] {
          using acc_t = at::opmath_type<scalar_t>;
          auto* part = static_cast<acc_t*>(partials.data());
          const auto blocks = cuda::grid_for_rows(B * H);
          if (part)
            depth_to_normals_backward_kernel<scalar_t, acc_t, true><<<blocks, cuda::kThreads, 0, stream>>>(
                grad.data_ptr<scalar_t>(), depth.data_ptr<scalar_t>(), K_inv.data_ptr<acc_t>(),
                grad_depth.data_ptr<scalar_t>(), part, B * H, H, W);
          else
            depth_to_normals_backward_kernel<scalar_t, acc_t, false><<<blocks, cuda::kThreads, 0, stream>>>(
                grad.data_ptr<scalar_t>(), depth.data_ptr<scalar_t>(), K_inv.data_ptr<acc_t>(),
                grad_depth.data_ptr<scalar_t>(), nullptr, B * H, H, W);
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        });
  }
  return {grad_depth, partials.totals().view({B, 3, 3}).to(K_inv_in.scalar_type())};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CUDA, m) {
  m.impl("depth_to_normals", &articu::depth_to_normals_cuda);
  m.impl("_depth_to_normals_backward", &articu::depth_to_normals_backward_cuda);
}
