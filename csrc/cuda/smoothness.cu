// CUDA kernels of articu::smoothness. Grid (blocks per image, images); each block
// covers kPixelsPerBlock consecutive pixels of one image and writes its partial
// sums to its own slot. Later kernels sum an image's slots in a fixed order, so
// the results are deterministic (no float atomics).
//   forward:  stats -> [prior spread] -> pair terms -> per-image totals
//   backward: gathered dL/dd and sum G d -> the mean normalisation's term
#include "articu/smoothness_host.h"
#include "articu/smoothness.h"
#include "cuda/launch.cuh"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

using detail::SmoothnessInputs;

constexpr int kPixelsPerThread = 8;
constexpr int kPixelsPerBlock = cuda::kThreads * kPixelsPerThread;

// Totals over the nblk slots (K values each) of one image, summed by warp 0 in a
// fixed order; every thread of the block receives them.
template <int K, typename V>
__device__ void image_totals(const V* slots, int nblk, V (&out)[K]) {
  __shared__ V totals[K];
  if (threadIdx.x < 32) {
#pragma unroll
    for (int k = 0; k < K; ++k) {
      V v = 0;
      for (int j = threadIdx.x; j < nblk; j += 32) v += slots[j * K + k];
      for (int offset = 16; offset > 0; offset /= 2) v += __shfl_down_sync(0xffffffffu, v, offset);
      if (threadIdx.x == 0) totals[k] = v;
    }
  }
  __syncthreads();
#pragma unroll
  for (int k = 0; k < K; ++k) out[k] = totals[k];
  __syncthreads();  // totals is reused by the next call
}

template <typename T>
struct Buffers {
  const T *disp, *image, *prior;  // image / prior nullptr when off
  int C, H, W;
  T edge_scale;
  int nblk;
  T* stat_sums;      // (B, nblk, 2): finite disparities, finite prior values
  int* stat_counts;  // (B, nblk, 2)
  T* prior_dev;      // (B, nblk, 1): sum |prior - mean|
  T* term_sums;      // (B, nblk, 4)
  int* pair_counts;  // (B, nblk, 4)
};

template <typename T>
__device__ SmoothnessImage<T> image_of(const Buffers<T>& buf, int b) {
  const int64_t plane = static_cast<int64_t>(buf.H) * buf.W;
  SmoothnessImage<T> im;
  im.disp = buf.disp + b * plane;
  im.image = buf.image ? buf.image + b * buf.C * plane : nullptr;
  im.prior = buf.prior ? buf.prior + b * plane : nullptr;
  im.C = buf.C, im.H = buf.H, im.W = buf.W;
  im.edge_scale = buf.edge_scale;
  im.scale = 1, im.prior_mean = 0, im.prior_spread = 1;
  return im;
}

// The image's s and prior mean (and, after the spread kernel, its spread) from the slots.
template <typename T>
__device__ void load_image_stats(const Buffers<T>& buf, int b, bool with_spread, SmoothnessImage<T>& im,
                                 int& n_finite, int& n_prior) {
  T sums[2];
  int counts[2];
  image_totals<2>(buf.stat_sums + static_cast<int64_t>(b) * buf.nblk * 2, buf.nblk, sums);
  image_totals<2>(buf.stat_counts + static_cast<int64_t>(b) * buf.nblk * 2, buf.nblk, counts);
  im.scale = disparity_scale(sums[0], counts[0]);
  im.prior_mean = counted_mean(sums[1], counts[1]);
  n_finite = counts[0], n_prior = counts[1];
  if (with_spread && im.prior) {
    T dev[1];
    image_totals<1>(buf.prior_dev + static_cast<int64_t>(b) * buf.nblk, buf.nblk, dev);
    im.prior_spread = prior_spread(dev[0], counts[1]);
  }
}

// Runs body(i) for the pixels of this block (i within the image plane).
template <typename Body>
__device__ void for_block_pixels(int64_t plane, const Body& body) {
#pragma unroll
  for (int k = 0; k < kPixelsPerThread; ++k) {
    const int64_t i = static_cast<int64_t>(blockIdx.x) * kPixelsPerBlock + k * cuda::kThreads + threadIdx.x;
    if (i < plane) body(i);
  }
}

template <typename T>
__global__ void smoothness_stats_kernel(Buffers<T> buf) {
  const int b = blockIdx.y;
  const auto im = image_of(buf, b);
  T sums[2] = {0, 0};
  int counts[2] = {0, 0};
  for_block_pixels(static_cast<int64_t>(buf.H) * buf.W, [&](int64_t i) {
    if (is_finite_value(im.disp[i])) sums[0] += im.disp[i], counts[0] += 1;
    if (im.prior && is_finite_value(im.prior[i])) sums[1] += im.prior[i], counts[1] += 1;
  });
  const int64_t slot = static_cast<int64_t>(b) * buf.nblk + blockIdx.x;
  cuda::block_sum_to<2>(sums, buf.stat_sums + slot * 2);
  cuda::block_sum_to<2>(counts, buf.stat_counts + slot * 2);
}

template <typename T>
__global__ void smoothness_spread_kernel(Buffers<T> buf) {
  const int b = blockIdx.y;
  auto im = image_of(buf, b);
  int n_finite, n_prior;
  load_image_stats(buf, b, false, im, n_finite, n_prior);
  T dev[1] = {0};
  for_block_pixels(static_cast<int64_t>(buf.H) * buf.W, [&](int64_t i) {
    if (is_finite_value(im.prior[i])) dev[0] += std::abs(im.prior[i] - im.prior_mean);
  });
  cuda::block_sum_to<1>(dev, buf.prior_dev + static_cast<int64_t>(b) * buf.nblk + blockIdx.x);
}

template <typename T>
__global__ void smoothness_pairs_kernel(Buffers<T> buf) {
  const int b = blockIdx.y;
  auto im = image_of(buf, b);
  int n_finite, n_prior;
  load_image_stats(buf, b, true, im, n_finite, n_prior);
  T sums[kSmoothnessSums] = {0, 0, 0, 0};
  int counts[kSmoothnessSums] = {0, 0, 0, 0};
  for_block_pixels(static_cast<int64_t>(buf.H) * buf.W, [&](int64_t i) {
    smoothness_pixel_forward(im, static_cast<int>(i % buf.W), static_cast<int>(i / buf.W), sums, counts);
  });
  const int64_t slot = static_cast<int64_t>(b) * buf.nblk + blockIdx.x;
  cuda::block_sum_to<kSmoothnessSums>(sums, buf.term_sums + slot * kSmoothnessSums);
  cuda::block_sum_to<kSmoothnessSums>(counts, buf.pair_counts + slot * kSmoothnessSums);
}

// One warp per image: the losses and the stats row.
template <typename T>
__global__ void smoothness_finish_kernel(Buffers<T> buf, T* smooth, T* dsc, T* stats) {
  const int b = blockIdx.x;
  auto im = image_of(buf, b);
  int n_finite, n_prior;
  load_image_stats(buf, b, true, im, n_finite, n_prior);
  T sums[kSmoothnessSums];
  int counts[kSmoothnessSums];
  image_totals<kSmoothnessSums>(buf.term_sums + static_cast<int64_t>(b) * buf.nblk * kSmoothnessSums, buf.nblk, sums);
  image_totals<kSmoothnessSums>(buf.pair_counts + static_cast<int64_t>(b) * buf.nblk * kSmoothnessSums, buf.nblk,
                                counts);
  if (threadIdx.x != 0) return;
  T* row = stats + static_cast<int64_t>(b) * kNumSmoothnessStats;
  row[kStatScale] = im.scale;
  row[kStatFinite] = static_cast<T>(n_finite);
  row[kStatPriorMean] = im.prior_mean;
  row[kStatPriorSpread] = im.prior_spread;
  for (int k = 0; k < kSmoothnessSums; ++k) row[kStatPairsSmoothX + k] = static_cast<T>(counts[k]);
  if (im.image) smooth[b] = T(0) + counted_mean(sums[0], counts[0]) + counted_mean(sums[1], counts[1]);
  if (im.prior) dsc[b] = T(0) + counted_mean(sums[2], counts[2]) + counted_mean(sums[3], counts[3]);
}

template <typename T>
__device__ SmoothnessImage<T> image_with_stats(const Buffers<T>& buf, const T* stats, int b) {
  auto im = image_of(buf, b);
  const T* row = stats + static_cast<int64_t>(b) * kNumSmoothnessStats;
  im.scale = row[kStatScale], im.prior_mean = row[kStatPriorMean], im.prior_spread = row[kStatPriorSpread];
  return im;
}

// G = dL/dd of every pixel, into grad_disp, and the block's sum of G d.
template <typename T>
__global__ void smoothness_grad_kernel(Buffers<T> buf, const T* stats, const T* grad_smooth, const T* grad_dsc,
                                       T* grad_disp, T* weighted) {
  const int b = blockIdx.y;
  const auto im = image_with_stats(buf, stats, b);
  const auto k = smoothness_coefs(stats + static_cast<int64_t>(b) * kNumSmoothnessStats,
                                  im.image ? grad_smooth[b] : T(0), im.prior ? grad_dsc[b] : T(0));
  const int64_t plane = static_cast<int64_t>(buf.H) * buf.W;
  T acc[1] = {0};
  for_block_pixels(plane, [&](int64_t i) {
    const T G = smoothness_pixel_grad(im, k, static_cast<int>(i % buf.W), static_cast<int>(i / buf.W));
    grad_disp[b * plane + i] = G;
    if (G != T(0)) acc[0] += G * (im.disp[i] / im.scale);
  });
  cuda::block_sum_to<1>(acc, weighted + static_cast<int64_t>(b) * buf.nblk + blockIdx.x);
}

template <typename T>
__global__ void smoothness_grad_finish_kernel(Buffers<T> buf, const T* stats, const T* weighted, T* grad_disp) {
  const int b = blockIdx.y;
  const auto im = image_with_stats(buf, stats, b);
  T sum_G_d[1];
  image_totals<1>(weighted + static_cast<int64_t>(b) * buf.nblk, buf.nblk, sum_G_d);
  const T n = stats[static_cast<int64_t>(b) * kNumSmoothnessStats + kStatFinite];
  const int64_t plane = static_cast<int64_t>(buf.H) * buf.W;
  for_block_pixels(plane, [&](int64_t i) {
    T& g = grad_disp[b * plane + i];
    g = smoothness_disp_grad(g, im.disp[i], sum_G_d[0], n, im.scale);
  });
}

template <typename T>
Buffers<T> buffers_of(const SmoothnessInputs& in) {
  Buffers<T> buf{};
  buf.disp = in.disp.data_ptr<T>();
  buf.image = in.image.defined() ? in.image.data_ptr<T>() : nullptr;
  buf.prior = in.prior.defined() ? in.prior.data_ptr<T>() : nullptr;
  buf.C = static_cast<int>(in.C), buf.H = static_cast<int>(in.H), buf.W = static_cast<int>(in.W);
  buf.edge_scale = static_cast<T>(in.edge_scale);
  buf.nblk = static_cast<int>((in.H * in.W + kPixelsPerBlock - 1) / kPixelsPerBlock);
  return buf;
}

void check_grid(const SmoothnessInputs& in) {
  TORCH_CHECK(in.N <= 65535, "articu::smoothness: at most 65535 images per call on CUDA, got ", in.N);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> smoothness_cuda(const at::Tensor& disp_in,
                                                               const std::optional<at::Tensor>& image_in,
                                                               const std::optional<at::Tensor>& prior_in,
                                                               double edge_scale) {
  const auto in = detail::smoothness_inputs(disp_in, image_in, prior_in, edge_scale);
  const c10::cuda::CUDAGuard guard(disp_in.device());
  if (in.disp.numel() == 0) return detail::empty_smoothness_outputs(in);
  check_grid(in);
  const int64_t B = in.N;
  const bool has_image = in.image.defined(), has_prior = in.prior.defined();
  auto opt = in.disp.options();
  auto smooth = at::empty({has_image ? B : 0}, opt), dsc = at::empty({has_prior ? B : 0}, opt);
  auto stats = at::empty({B, kNumSmoothnessStats}, opt);
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.disp.scalar_type(), "smoothness_cuda", [&] {
    using T = scalar_t;
    auto buf = buffers_of<T>(in);
    const int64_t slots = B * buf.nblk;
    // One float and one int scratch buffer: stat sums (2), prior deviation (1), terms (4).
    auto scratch = at::empty({slots * (2 + 1 + kSmoothnessSums)}, opt);
    auto counts = at::empty({slots * (2 + kSmoothnessSums)}, opt.dtype(at::kInt));
    buf.stat_sums = scratch.data_ptr<T>();
    buf.prior_dev = buf.stat_sums + slots * 2;
    buf.term_sums = buf.prior_dev + slots;
    buf.stat_counts = counts.data_ptr<int>();
    buf.pair_counts = buf.stat_counts + slots * 2;
    const dim3 grid(buf.nblk, static_cast<unsigned>(B));
    smoothness_stats_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    if (has_prior) {
      smoothness_spread_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    smoothness_pairs_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    smoothness_finish_kernel<T><<<static_cast<unsigned>(B), 32, 0, stream>>>(
        buf, has_image ? smooth.data_ptr<T>() : nullptr, has_prior ? dsc.data_ptr<T>() : nullptr, stats.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {smooth, dsc, stats};
}

at::Tensor smoothness_backward_cuda(const at::Tensor& grad_smoothness, const at::Tensor& grad_dsc,
                                    const at::Tensor& disp_in, const std::optional<at::Tensor>& image_in,
                                    const std::optional<at::Tensor>& prior_in, const at::Tensor& stats_in,
                                    double edge_scale) {
  const auto in = detail::smoothness_backward_inputs(grad_smoothness, grad_dsc, disp_in, image_in, prior_in, stats_in,
                                                     edge_scale);
  const c10::cuda::CUDAGuard guard(disp_in.device());
  auto grad_disp = at::empty_like(in.disp);
  if (in.disp.numel() == 0) return grad_disp;
  check_grid(in);
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.disp.scalar_type(), "smoothness_backward_cuda", [&] {
    using T = scalar_t;
    auto buf = buffers_of<T>(in);
    auto weighted = at::empty({in.N * buf.nblk}, in.disp.options());
    const T* stats = in.stats.data_ptr<T>();
    const dim3 grid(buf.nblk, static_cast<unsigned>(in.N));
    smoothness_grad_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(
        buf, stats, in.grad_smoothness.data_ptr<T>(), in.grad_dsc.data_ptr<T>(), grad_disp.data_ptr<T>(),
        weighted.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    smoothness_grad_finish_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf, stats, weighted.data_ptr<T>(),
                                                                           grad_disp.data_ptr<T>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return grad_disp;
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CUDA, m) {
  m.impl("smoothness", &articu::smoothness_cuda);
  m.impl("_smoothness_backward", &articu::smoothness_backward_cuda);
}
