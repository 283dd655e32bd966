// CUDA kernels of articu::smoothness. Grid (blocks per image, images); each block
// covers kPixelsPerBlock consecutive pixels of one image and writes its partial
// sums to its own slot. The block that finishes an image last (a ticket per image)
// sums its slots in slot order, so the results are deterministic (no float atomics).
//   forward:  stats + smoothness pairs [-> prior spread -> DSC pairs], losses by the last block
//   backward: one pass (the mean normalisation's term is the loss itself, see smoothness.h)
#include "articu/smoothness.h"
#include "articu/smoothness_host.h"
#include "articu/strided.h"
#include "cuda/launch.cuh"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

using detail::SmoothnessInputs;

constexpr int kPixelsPerThread = 8;
constexpr int kPixelsPerBlock = cuda::kThreads * kPixelsPerThread;

// Totals over the nblk slots (K values each) of one image, summed by warp 0 in a
// fixed order; every thread of the block receives them. Loads bypass L1: the
// slots may have been written by other blocks of this kernel.
template <int K, typename V>
__device__ void image_totals(const V* slots, int nblk, V (&out)[K]) {
  __shared__ V totals[K];
  if (threadIdx.x < 32) {
#pragma unroll
    for (int k = 0; k < K; ++k) {
      V v = 0;
      for (int j = threadIdx.x; j < nblk; j += 32) v += __ldcg(slots + j * K + k);
      for (int offset = 16; offset > 0; offset /= 2) v += __shfl_down_sync(0xffffffffu, v, offset);
      if (threadIdx.x == 0) totals[k] = v;
    }
  }
  __syncthreads();
#pragma unroll
  for (int k = 0; k < K; ++k) out[k] = totals[k];
  __syncthreads();  // totals is reused by the next call
}

// True in every thread of the block that is the last of image blockIdx.y to get
// here; the slots written before by all blocks of the image are then visible.
__device__ bool last_block_of_image(unsigned* tickets, int nblk) {
  __shared__ bool last;
  __threadfence();
  __syncthreads();
  if (threadIdx.x == 0) last = atomicAdd(tickets + blockIdx.y, 1u) == static_cast<unsigned>(nblk - 1);
  __syncthreads();
  if (last) __threadfence();
  return last;
}

// Float slot layout per block, then int slot layout.
enum FloatSlot : int {
  kSlotDisp = 0,
  kSlotPrior,
  kSlotPriorDev,
  kSlotTerms,
  kFloatSlots = kSlotTerms + kSmoothnessSums
};
enum IntSlot : int { kSlotFinite = 0, kSlotPriorFinite, kSlotPairs, kIntSlots = kSlotPairs + kSmoothnessSums };

template <typename T>
struct Buffers {
  const T *disp, *image, *prior;  // image / prior nullptr when off
  int C, H, W;
  T edge_scale;
  int nblk;
  T* sums;            // (kFloatSlots, B, nblk): one array per slot kind
  int* counts;        // (kIntSlots, B, nblk)
  unsigned* tickets;  // (B), zeroed before each kernel that finishes images
  T *smooth, *dsc, *stats;
  __device__ T* sum_slots(int kind, int b) const { return sums + (static_cast<int64_t>(kind) * gridDim.y + b) * nblk; }
  __device__ int* count_slots(int kind, int b) const {
    return counts + (static_cast<int64_t>(kind) * gridDim.y + b) * nblk;
  }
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

// Totals of one slot kind of image b.
template <typename T>
__device__ T total_of(const Buffers<T>& buf, int kind, int b) {
  T t[1];
  image_totals<1>(buf.sum_slots(kind, b), buf.nblk, t);
  return t[0];
}
template <typename T>
__device__ int count_of(const Buffers<T>& buf, int kind, int b) {
  int t[1];
  image_totals<1>(buf.count_slots(kind, b), buf.nblk, t);
  return t[0];
}

// Writes this block's partial sums (K values) into slots first_kind.. of image b.
template <int K, typename V, typename Slots>
__device__ void write_slots(const V (&acc)[K], int first_kind, const Slots& slots_of) {
  __shared__ V block[K];
  cuda::block_sum_to<K>(acc, block);
  if (threadIdx.x < K) slots_of(first_kind + threadIdx.x)[blockIdx.x] = block[threadIdx.x];
  __syncthreads();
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

// The last block of an image: the losses and the stats row.
template <typename T>
__device__ void finish_image(const Buffers<T>& buf, int b, T prior_mean, T prior_spread) {
  const int n_finite = count_of(buf, kSlotFinite, b);
  const T scale = disparity_scale(total_of(buf, kSlotDisp, b), n_finite);
  T terms[kSmoothnessSums];
  int pairs[kSmoothnessSums];
#pragma unroll
  for (int k = 0; k < kSmoothnessSums; ++k) {
    terms[k] = total_of(buf, kSlotTerms + k, b);
    pairs[k] = count_of(buf, kSlotPairs + k, b);
  }
  if (threadIdx.x != 0) return;
  T* row = buf.stats + static_cast<int64_t>(b) * kNumSmoothnessStats;
  row[kStatScale] = scale;
  row[kStatFinite] = static_cast<T>(n_finite);
  row[kStatPriorMean] = prior_mean;
  row[kStatPriorSpread] = prior_spread;
  for (int k = 0; k < kSmoothnessSums; ++k) row[kStatPairsSmoothX + k] = static_cast<T>(pairs[k]);
  row[kStatLossSmooth] = buf.image ? smoothness_term(terms[0], terms[1], pairs[0], pairs[1], scale) : T(0);
  row[kStatLossDsc] = buf.prior ? smoothness_term(terms[2], terms[3], pairs[2], pairs[3], scale) : T(0);
  if (buf.image) buf.smooth[b] = row[kStatLossSmooth];
  if (buf.prior) buf.dsc[b] = row[kStatLossDsc];
}

// Pass 1: disparity and prior sums and counts, smoothness pair sums, all pair counts.
// Finishes the images when there is no prior (nothing else to wait for).
template <typename T>
__global__ void smoothness_first_kernel(Buffers<T> buf) {
  const int b = blockIdx.y;
  const auto im = image_of(buf, b);
  T sums[2 + kSmoothnessSums] = {};
  int counts[2 + kSmoothnessSums] = {};
  const int W = buf.W;
  for_block_pixels(static_cast<int64_t>(buf.H) * W, [&](int64_t i) {
    if (is_finite_value(im.disp[i])) sums[0] += im.disp[i], counts[0] += 1;
    if (im.prior && is_finite_value(im.prior[i])) sums[1] += im.prior[i], counts[1] += 1;
    const int p = static_cast<int>(i);
    smoothness_pixel_forward(im, p % W, p / W, kPartSmooth | kPartDscCounts, sums + 2, counts + 2);
  });
  T s2[2] = {sums[0], sums[1]};
  T terms[kSmoothnessSums] = {sums[2], sums[3], sums[4], sums[5]};
  write_slots(s2, kSlotDisp, [&](int kind) { return buf.sum_slots(kind, b); });
  write_slots(terms, kSlotTerms, [&](int kind) { return buf.sum_slots(kind, b); });
  write_slots(counts, kSlotFinite, [&](int kind) { return buf.count_slots(kind, b); });
  if (!buf.prior && last_block_of_image(buf.tickets, buf.nblk)) finish_image(buf, b, T(0), T(1));
}

template <typename T>
__device__ T prior_mean_of(const Buffers<T>& buf, int b) {
  return counted_mean(total_of(buf, kSlotPrior, b), count_of(buf, kSlotPriorFinite, b));
}

template <typename T>
__global__ void smoothness_spread_kernel(Buffers<T> buf) {
  const int b = blockIdx.y;
  const auto im = image_of(buf, b);
  const T mean = prior_mean_of(buf, b);
  T dev[1] = {0};
  for_block_pixels(static_cast<int64_t>(buf.H) * buf.W, [&](int64_t i) {
    if (is_finite_value(im.prior[i])) dev[0] += std::abs(im.prior[i] - mean);
  });
  write_slots(dev, kSlotPriorDev, [&](int kind) { return buf.sum_slots(kind, b); });
}

// Pass 3 (with a prior): DSC pair sums; its last block per image finishes it.
template <typename T>
__global__ void smoothness_dsc_kernel(Buffers<T> buf) {
  const int b = blockIdx.y;
  auto im = image_of(buf, b);
  const int n_prior = count_of(buf, kSlotPriorFinite, b);
  im.prior_mean = counted_mean(total_of(buf, kSlotPrior, b), n_prior);
  im.prior_spread = prior_spread(total_of(buf, kSlotPriorDev, b), n_prior);
  T sums[kSmoothnessSums] = {};
  int unused[kSmoothnessSums];
  const int W = buf.W;
  for_block_pixels(static_cast<int64_t>(buf.H) * W, [&](int64_t i) {
    const int p = static_cast<int>(i);
    smoothness_pixel_forward(im, p % W, p / W, kPartDscSums, sums, unused);
  });
  T dsc[2] = {sums[2], sums[3]};
  write_slots(dsc, kSlotTerms + 2, [&](int kind) { return buf.sum_slots(kind, b); });
  if (last_block_of_image(buf.tickets, buf.nblk)) finish_image(buf, b, im.prior_mean, im.prior_spread);
}

template <typename T>
__device__ SmoothnessImage<T> image_with_stats(const Buffers<T>& buf, const T* stats, int b) {
  auto im = image_of(buf, b);
  const T* row = stats + static_cast<int64_t>(b) * kNumSmoothnessStats;
  im.scale = row[kStatScale], im.prior_mean = row[kStatPriorMean], im.prior_spread = row[kStatPriorSpread];
  return im;
}

// dL/ddisp of every pixel: the gathered G and the mean normalisation's term.
template <typename T>
__global__ void smoothness_grad_kernel(Buffers<T> buf, const T* stats, StridedVec<T> grad_smooth,
                                       StridedVec<T> grad_dsc, T* grad_disp) {
  const int b = blockIdx.y;
  const auto im = image_with_stats(buf, stats, b);
  const T* row = stats + static_cast<int64_t>(b) * kNumSmoothnessStats;
  const T gs = grad_smooth.at(b), gd = grad_dsc.at(b);  // absent: 0
  const auto k = smoothness_coefs(row, gs, gd);
  const T weighted_loss = smoothness_weighted_loss(row, gs, gd), n = row[kStatFinite];
  const int64_t plane = static_cast<int64_t>(buf.H) * buf.W;
  const int W = buf.W;
  for_block_pixels(plane, [&](int64_t i) {
    const int p = static_cast<int>(i);
    const T G = smoothness_pixel_grad(im, k, p % W, p / W);
    grad_disp[b * plane + i] = smoothness_disp_grad(G, im.disp[i], weighted_loss, n, im.scale);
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
    // One float and one int scratch buffer; the int one ends with the tickets.
    auto scratch = at::empty({slots * kFloatSlots}, opt);
    auto ints = at::empty({slots * kIntSlots + B}, opt.dtype(at::kInt));
    buf.sums = scratch.data_ptr<T>();
    buf.counts = ints.data_ptr<int>();
    buf.tickets = reinterpret_cast<unsigned*>(buf.counts + slots * kIntSlots);
    buf.smooth = has_image ? smooth.data_ptr<T>() : nullptr;
    buf.dsc = has_prior ? dsc.data_ptr<T>() : nullptr;
    buf.stats = stats.data_ptr<T>();
    C10_CUDA_CHECK(cudaMemsetAsync(buf.tickets, 0, B * sizeof(unsigned), stream));
    const dim3 grid(buf.nblk, static_cast<unsigned>(B));
    smoothness_first_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    if (has_prior) {
      smoothness_spread_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      smoothness_dsc_kernel<T><<<grid, cuda::kThreads, 0, stream>>>(buf);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  });
  return {smooth, dsc, stats};
}

at::Tensor smoothness_backward_cuda(const at::Tensor& grad_smoothness, const at::Tensor& grad_dsc,
                                    const at::Tensor& disp_in, const std::optional<at::Tensor>& image_in,
                                    const std::optional<at::Tensor>& prior_in, const at::Tensor& stats_in,
                                    double edge_scale) {
  const auto in =
      detail::smoothness_backward_inputs(grad_smoothness, grad_dsc, disp_in, image_in, prior_in, stats_in, edge_scale);
  const c10::cuda::CUDAGuard guard(disp_in.device());
  auto grad_disp = at::empty_like(in.disp);
  if (in.disp.numel() == 0) return grad_disp;
  check_grid(in);
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.disp.scalar_type(), "smoothness_backward_cuda", [&] {
    using T = scalar_t;
    auto buf = buffers_of<T>(in);
    const dim3 grid(buf.nblk, static_cast<unsigned>(in.N));
    smoothness_grad_kernel<T>
        <<<grid, cuda::kThreads, 0, stream>>>(buf, in.stats.data_ptr<T>(), strided_vec<T>(in.grad_smoothness),
                                              strided_vec<T>(in.grad_dsc), grad_disp.data_ptr<T>());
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
