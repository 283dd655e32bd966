// CUDA kernels of articu::reproject.
#include "articu/reproject.h"
#include "articu/reproject_host.h"
#include "articu/row_partials.h"
#include "cuda/launch.cuh"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

template <typename scalar_t>
__global__ void reproject_kernel(const scalar_t* __restrict__ depth, const scalar_t* __restrict__ K_tgt_inv,
                                 const scalar_t* __restrict__ src_T_tgt, const scalar_t* __restrict__ K_src,
                                 scalar_t* __restrict__ coords, scalar_t* __restrict__ z_src, bool* __restrict__ valid,
                                 int64_t n, int H, int W, scalar_t eps) {
  const int64_t plane = static_cast<int64_t>(H) * W;
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t b = i / plane, p = i % plane;
    const auto r = reproject_eval<scalar_t>(depth[i], K_tgt_inv + b * 9, src_T_tgt + b * 16, K_src + b * 9,
                                            static_cast<int>(p % W), static_cast<int>(p / W), H, W, eps);
    reproject_outputs(r, coords[2 * i], coords[2 * i + 1], z_src[i]);
    valid[i] = r.valid;
  }
}

// One block per image row: the parameter-gradient partial of a row is a
// fixed-order block sum.
template <typename scalar_t, bool kNeedParams>
__global__ void reproject_backward_kernel(const scalar_t* __restrict__ grad_coords, const scalar_t* __restrict__ grad_z,
                                          const scalar_t* __restrict__ depth, const scalar_t* __restrict__ K_tgt_inv,
                                          const scalar_t* __restrict__ src_T_tgt, const scalar_t* __restrict__ K_src,
                                          scalar_t* __restrict__ grad_depth, scalar_t* __restrict__ partials,
                                          int64_t rows, int H, int W, scalar_t eps) {
  for (int64_t row = blockIdx.x; row < rows; row += gridDim.x) {
    const int64_t b = row / H;
    const int v = static_cast<int>(row % H);
    scalar_t acc[kReprojectNumParamGrads];
#pragma unroll
    for (int k = 0; k < kReprojectNumParamGrads; ++k) acc[k] = 0;
    for (int u = threadIdx.x; u < W; u += blockDim.x) {
      const int64_t i = row * W + u;
      const auto r =
          reproject_eval<scalar_t>(depth[i], K_tgt_inv + b * 9, src_T_tgt + b * 16, K_src + b * 9, u, v, H, W, eps);
      grad_depth[i] =
          reproject_backward_pixel<scalar_t>(r, grad_coords[2 * i], grad_coords[2 * i + 1], grad_z[i],
                                             src_T_tgt + b * 16, K_src + b * 9, u, v, kNeedParams ? acc : nullptr);
    }
    if (kNeedParams) cuda::block_sum_to<kReprojectNumParamGrads>(acc, partials + row * kReprojectNumParamGrads);
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> reproject_cuda(const at::Tensor& depth_in,
                                                              const at::Tensor& K_tgt_inv_in,
                                                              const at::Tensor& src_T_tgt_in,
                                                              const at::Tensor& K_src_in, double eps) {
  const auto in = detail::reproject_inputs(depth_in, K_tgt_inv_in, src_T_tgt_in, K_src_in, eps);
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const auto &depth = in.depth, &K_tgt_inv = in.K_tgt_inv, &src_T_tgt = in.src_T_tgt, &K_src = in.K_src;
  const int64_t H = in.H, W = in.W, n = depth.numel();
  auto outputs = detail::empty_reproject_outputs(in);
  // Named references, not structured bindings: lambdas may capture them in C++17.
  at::Tensor &coords = std::get<0>(outputs), &z_src = std::get<1>(outputs), &valid = std::get<2>(outputs);
  if (n == 0) return outputs;
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "reproject_cuda", [&] {
    reproject_kernel<scalar_t><<<cuda::grid_for(n), cuda::kThreads, 0, stream>>>(
        depth.data_ptr<scalar_t>(), K_tgt_inv.data_ptr<scalar_t>(), src_T_tgt.data_ptr<scalar_t>(),
        K_src.data_ptr<scalar_t>(), coords.data_ptr<scalar_t>(), z_src.data_ptr<scalar_t>(), valid.data_ptr<bool>(), n,
        H, W, static_cast<scalar_t>(eps));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return outputs;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> reproject_backward_cuda(
    const at::Tensor& grad_coords_in, const at::Tensor& grad_z_in, const at::Tensor& depth_in,
    const at::Tensor& K_tgt_inv_in, const at::Tensor& src_T_tgt_in, const at::Tensor& K_src_in, double eps,
    bool need_param_grads) {
  const auto in =
      detail::reproject_backward_inputs(grad_coords_in, grad_z_in, depth_in, K_tgt_inv_in, src_T_tgt_in, K_src_in, eps);
  const c10::cuda::CUDAGuard guard(depth_in.device());
  const auto &depth = in.depth, &K_tgt_inv = in.K_tgt_inv, &src_T_tgt = in.src_T_tgt, &K_src = in.K_src;
  const auto &grad_coords = in.grad_coords, &grad_z = in.grad_z;
  const int64_t B = in.B, H = in.H, W = in.W;
  auto grad_depth = at::empty_like(depth);
  RowPartials partials(B, H, kReprojectNumParamGrads, depth.options(), need_param_grads && depth.numel() > 0);
  if (depth.numel() > 0) {
    auto stream = at::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES(depth.scalar_type(), "reproject_backward_cuda", [&] {
      auto* part = static_cast<scalar_t*>(partials.data());
      const auto blocks = cuda::grid_for_rows(B * H);
      auto launch = [&](auto need_params) {
        reproject_backward_kernel<scalar_t, decltype(need_params)::value><<<blocks, cuda::kThreads, 0, stream>>>(
            grad_coords.data_ptr<scalar_t>(), grad_z.data_ptr<scalar_t>(), depth.data_ptr<scalar_t>(),
            K_tgt_inv.data_ptr<scalar_t>(), src_T_tgt.data_ptr<scalar_t>(), K_src.data_ptr<scalar_t>(),
            grad_depth.data_ptr<scalar_t>(), part, B * H, H, W, static_cast<scalar_t>(eps));
      };
      if (part) launch(std::true_type{});
      else launch(std::false_type{});
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  auto [g_ki, g_T, g_ks] = detail::split_reproject_param_grads(partials.totals(), depth.scalar_type());
  return {grad_depth, g_ki, g_T, g_ks};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CUDA, m) {
  m.impl("reproject", &articu::reproject_cuda);
  m.impl("_reproject_backward", &articu::reproject_backward_cuda);
}
