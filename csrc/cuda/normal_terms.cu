// CUDA kernels of articu::normal_terms: one thread per pixel in the forward; the
// backward runs one block per image row so that its parameter gradients (K^-1,
// h_gt) are fixed-order block sums into per-row partials.
#include "articu/normal_terms.h"
#include "articu/normal_terms_host.h"
#include "articu/row_partials.h"
#include "articu/strided.h"
#include "cuda/launch.cuh"

#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

using detail::NormalTermsInputs;

template <typename T>
struct NormalTermsData {
  const T *est, *prior, *depth, *K_inv, *h_gt;
  const bool *nc_mask, *ground;
  int H, W;
};

template <typename T>
NormalTermsData<T> data_of(const NormalTermsInputs& in) {
  auto ptr = [](const at::Tensor& t) { return t.defined() ? t.data_ptr<T>() : nullptr; };
  auto mask = [](const at::Tensor& t) { return t.defined() ? t.data_ptr<bool>() : nullptr; };
  return {ptr(in.est),      ptr(in.prior),   ptr(in.depth),          ptr(in.K_inv),         ptr(in.h_gt),
          mask(in.nc_mask), mask(in.ground), static_cast<int>(in.H), static_cast<int>(in.W)};
}

template <typename T>
__global__ void normal_terms_kernel(NormalTermsData<T> x, int64_t n, T* nc, bool* nc_valid, T* ch, bool* ch_valid) {
  const int64_t plane = static_cast<int64_t>(x.H) * x.W;
  for (int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; i < n; i += int64_t(gridDim.x) * blockDim.x) {
    const int64_t b = i / plane, p = i % plane;
    const T* est = x.est + b * 3 * plane;
    if (nc) nc[i] = target_nc_pixel(est, x.prior + b * 3 * plane, plane, p, !x.nc_mask || x.nc_mask[i], nc_valid[i]);
    if (ch)
      ch[i] = camera_height_pixel(x.depth + b * plane, est, x.K_inv + b * 9, plane, p, static_cast<int>(p % x.W),
                                  static_cast<int>(p / x.W), x.ground[i], x.h_gt[b], ch_valid[i]);
  }
}

template <typename T, bool kNeedParams>
__global__ void normal_terms_backward_kernel(NormalTermsData<T> x, int64_t rows, StridedMap<T> grad_nc,
                                             StridedMap<T> grad_ch, T* grad_est, T* grad_prior, T* grad_depth,
                                             T* partials) {
  const int64_t plane = static_cast<int64_t>(x.H) * x.W;
  for (int64_t row = blockIdx.x; row < rows; row += gridDim.x) {
    const int64_t b = row / x.H;
    const int v = static_cast<int>(row % x.H);
    const T* est = x.est + b * 3 * plane;
    T acc[kNormalTermsParamGrads];
#pragma unroll
    for (int k = 0; k < kNormalTermsParamGrads; ++k) acc[k] = 0;
    for (int u = threadIdx.x; u < x.W; u += blockDim.x) {
      const int64_t p = static_cast<int64_t>(v) * x.W + u, i = row * x.W + u;
      NormalTermsGrads<T> g{};
      bool valid;
      if (grad_nc)
        target_nc_pixel(est, x.prior + b * 3 * plane, plane, p, !x.nc_mask || x.nc_mask[i], valid, grad_nc.at(b, v, u),
                        &g);
      if (grad_ch)
        camera_height_pixel(x.depth + b * plane, est, x.K_inv + b * 9, plane, p, u, v, x.ground[i], x.h_gt[b], valid,
                            grad_ch.at(b, v, u), &g);
      const int64_t e = b * 3 * plane + p;
      grad_est[e] = g.est.x, grad_est[e + plane] = g.est.y, grad_est[e + 2 * plane] = g.est.z;
      if (grad_prior)
        grad_prior[e] = g.prior.x, grad_prior[e + plane] = g.prior.y, grad_prior[e + 2 * plane] = g.prior.z;
      if (grad_depth) grad_depth[i] = g.depth;
      if (kNeedParams) {
#pragma unroll
        for (int k = 0; k < 9; ++k) acc[k] += g.K_inv[k];
        acc[9] += g.h_gt;
      }
    }
    if (kNeedParams) cuda::block_sum_to<kNormalTermsParamGrads>(acc, partials + row * kNormalTermsParamGrads);
  }
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normal_terms_cuda(
    const at::Tensor& est_in, const std::optional<at::Tensor>& prior_in, const std::optional<at::Tensor>& nc_mask_in,
    const std::optional<at::Tensor>& depth_in, const std::optional<at::Tensor>& K_inv_in,
    const std::optional<at::Tensor>& ground_in, const std::optional<at::Tensor>& h_gt_in) {
  const c10::cuda::CUDAGuard guard(est_in.device());
  const auto in = detail::normal_terms_inputs(est_in, prior_in, nc_mask_in, depth_in, K_inv_in, ground_in, h_gt_in);
  auto outputs = detail::empty_normal_terms_outputs(in);
  at::Tensor &nc = std::get<0>(outputs), &nc_valid = std::get<1>(outputs), &ch = std::get<2>(outputs),
             &ch_valid = std::get<3>(outputs);
  const int64_t n = in.N * in.H * in.W;
  if (n == 0) return outputs;
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.est.scalar_type(), "normal_terms_cuda", [&] {
    using T = scalar_t;
    normal_terms_kernel<T><<<cuda::grid_for(n), cuda::kThreads, 0, stream>>>(
        data_of<T>(in), n, in.nc ? nc.data_ptr<T>() : nullptr, in.nc ? nc_valid.data_ptr<bool>() : nullptr,
        in.ch ? ch.data_ptr<T>() : nullptr, in.ch ? ch_valid.data_ptr<bool>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return outputs;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> normal_terms_backward_cuda(
    const at::Tensor& grad_nc, const at::Tensor& grad_ch, const at::Tensor& est_in,
    const std::optional<at::Tensor>& prior_in, const std::optional<at::Tensor>& nc_mask_in,
    const std::optional<at::Tensor>& depth_in, const std::optional<at::Tensor>& K_inv_in,
    const std::optional<at::Tensor>& ground_in, const std::optional<at::Tensor>& h_gt_in, bool need_prior_grad,
    bool need_param_grads) {
  const c10::cuda::CUDAGuard guard(est_in.device());
  const auto in = detail::normal_terms_backward_inputs(grad_nc, grad_ch, est_in, prior_in, nc_mask_in, depth_in,
                                                       K_inv_in, ground_in, h_gt_in);
  auto grads = detail::empty_normal_terms_grads(in, need_prior_grad);
  at::Tensor &g_est = std::get<0>(grads), &g_prior = std::get<1>(grads), &g_depth = std::get<2>(grads);
  const int64_t rows = in.N * in.H;
  RowPartials partials(in.N, in.H, kNormalTermsParamGrads, in.est.options(),
                       need_param_grads && in.ch && in.grad_ch.defined() && in.est.numel() > 0);
  if (in.est.numel() > 0) {
    auto stream = at::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES(in.est.scalar_type(), "normal_terms_backward_cuda", [&] {
      using T = scalar_t;
      auto* part = static_cast<T*>(partials.data());
      auto launch = [&](auto need_params) {
        normal_terms_backward_kernel<T, decltype(need_params)::value>
            <<<cuda::grid_for_rows(rows), cuda::kThreads, 0, stream>>>(
                data_of<T>(in), rows, strided_map<T>(in.grad_nc), strided_map<T>(in.grad_ch), g_est.data_ptr<T>(),
                g_prior.numel() ? g_prior.data_ptr<T>() : nullptr, in.ch ? g_depth.data_ptr<T>() : nullptr, part);
      };
      if (part) launch(std::true_type{});
      else launch(std::false_type{});
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  auto [g_K_inv, g_h_gt] = detail::normal_terms_param_grads(partials, in.ch, in.est.options());
  return {g_est, g_prior, g_depth, g_K_inv, g_h_gt};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CUDA, m) {
  m.impl("normal_terms", &articu::normal_terms_cuda);
  m.impl("_normal_terms_backward", &articu::normal_terms_backward_cuda);
}
