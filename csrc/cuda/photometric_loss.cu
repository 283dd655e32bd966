// CUDA kernels of articu::photometric_loss: the shared tile engine run by the
// threads of a block, one block per (group or target, tile), stage buffers in
// shared memory.
#include "articu/photometric_host.h"
#include "cuda/launch.cuh"

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <ATen/ops/zeros_like.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

namespace ph = photometric;

// 8 x 32 pixels: one thread per pixel, rows of 32 for coalesced access.
constexpr int kTileH = 8, kTileW = 32;
static_assert(kTileH * kTileW == cuda::kThreads, "one thread per tile pixel");

struct CudaExec {
  template <typename F>
  __device__ void for_each(int n, F&& f) const {
    for (int i = threadIdx.x; i < n; i += blockDim.x) f(i);
  }
  __device__ void sync() const { __syncthreads(); }
  __device__ int thread_rank() const { return threadIdx.x; }
};

struct CudaPoseReduce {
  template <typename T>
  __device__ void operator()(const T (&acc)[ph::kPoseGrads], T* out) const {
    cuda::block_sum_to<ph::kPoseGrads>(acc, out, /*accumulate=*/true);
  }
};

__device__ ph::Tile tile_of(int tile_id, int tiles_x, int H, int W) {
  return ph::clipped_tile((tile_id / tiles_x) * kTileH, (tile_id % tiles_x) * kTileW, kTileH, kTileW, H, W);
}

template <typename scalar_t>
__global__ void __launch_bounds__(cuda::kThreads)
    photometric_forward_kernel(ph::Data<scalar_t> d, context::Plan plan, int tiles_x, scalar_t* loss, bool* valid,
                               int* selection) {
  extern __shared__ __align__(16) unsigned char smem[];
  ph::forward_tile<scalar_t, scalar_t>(CudaExec{}, d, plan, blockIdx.y, tile_of(blockIdx.x, tiles_x, d.H, d.W), smem,
                                       loss, valid, selection);
}

// Blocks per SM the float backward is compiled for: 3 caps it at 80 registers (sm_90: 12 B
// of spill), which the shared memory of 3 blocks allows; at the default 1 it takes 121, and
// the register file holds only 2 blocks. Double keeps 1: capped it would spill heavily.
template <typename scalar_t>
constexpr int kBackwardMinBlocks = sizeof(scalar_t) == 4 ? 3 : 1;

template <typename scalar_t>
__global__ void __launch_bounds__(cuda::kThreads, kBackwardMinBlocks<scalar_t>)
    photometric_backward_kernel(ph::Data<scalar_t> d, context::Plan plan, int tiles_x, int num_tiles,
                                const scalar_t* grad_loss, const int* selection, scalar_t* grad_depth,
                                scalar_t* pose_partials) {
  extern __shared__ __align__(16) unsigned char smem[];
  auto* tile_grad = reinterpret_cast<scalar_t*>(smem + ph::backward_scratch_bytes<scalar_t>(kTileH, kTileW));
  ph::backward_tile<scalar_t, scalar_t>(CudaExec{}, CudaPoseReduce{}, d, plan, blockIdx.y,
                                        tile_of(blockIdx.x, tiles_x, d.H, d.W), blockIdx.x, num_tiles, smem, grad_loss,
                                        selection, tile_grad, grad_depth, pose_partials);
}

// Dynamic shared memory above 48 KiB must be opted into per kernel.
template <typename Kernel>
void allow_shared_memory(Kernel kernel, size_t bytes) {
  if (bytes > 48 * 1024)
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes)));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> photometric_loss_cuda(
    const at::Tensor& target_images, const at::Tensor& target_depth, const at::Tensor& source_images,
    const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
    const at::Tensor& mvrc, const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, const std::optional<at::Tensor>& prebuilt_plan) {
  const c10::cuda::CUDAGuard guard(target_images.device());
  const auto in = detail::photometric_inputs(target_images, target_depth, source_images, contexts, src_T_tgt, K_src,
                                             K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, prebuilt_plan);
  auto loss = at::empty({in.G, 1, in.H, in.W}, in.target_images.options());
  auto valid = at::empty({in.G, 1, in.H, in.W}, in.target_images.options().dtype(at::kBool));
  auto selection = at::empty({in.G, 1, in.H, in.W}, in.target_images.options().dtype(at::kInt));
  if (loss.numel() == 0) return {loss, valid, selection};
  TORCH_CHECK(in.G <= 65535, "articu::photometric_loss: at most 65535 groups per call on CUDA, got ", in.G);
  const int tiles_x = static_cast<int>((in.W + kTileW - 1) / kTileW);
  const int tiles = tiles_x * static_cast<int>((in.H + kTileH - 1) / kTileH);
  const auto plan = detail::plan_view(in.plan);
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.target_images.scalar_type(), "photometric_loss_cuda", [&] {
    const size_t bytes = ph::forward_scratch_bytes<scalar_t>(kTileH, kTileW);
    allow_shared_memory(photometric_forward_kernel<scalar_t>, bytes);
    photometric_forward_kernel<scalar_t><<<dim3(tiles, in.G), cuda::kThreads, bytes, stream>>>(
        detail::photometric_data<scalar_t>(in), plan, tiles_x, loss.data_ptr<scalar_t>(), valid.data_ptr<bool>(),
        selection.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {loss, valid, selection};
}

std::tuple<at::Tensor, at::Tensor> photometric_loss_backward_cuda(
    const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_images,
    const at::Tensor& target_depth, const at::Tensor& source_images, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, const std::optional<at::Tensor>& prebuilt_plan) {
  const c10::cuda::CUDAGuard guard(target_images.device());
  const auto in = detail::photometric_backward_inputs(grad_loss, selection, target_images, target_depth, source_images,
                                                      contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, target_mask,
                                                      source_mask, eps, prebuilt_plan);
  auto grad_depth = at::zeros_like(in.target_depth);
  const int tiles_x = static_cast<int>((in.W + kTileW - 1) / kTileW);
  const int tiles = tiles_x * static_cast<int>((in.H + kTileH - 1) / kTileH);
  auto partials = at::zeros({in.C, tiles, ph::kPoseGrads}, in.target_images.options());
  if (in.N * in.H * in.W > 0 && in.C > 0) {
    TORCH_CHECK(in.N <= 65535, "articu::photometric_loss: at most 65535 targets per call on CUDA, got ", in.N);
    const auto plan = detail::plan_view(in.plan);
    auto stream = at::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES(in.target_images.scalar_type(), "photometric_loss_backward_cuda", [&] {
      const size_t bytes = ph::backward_scratch_bytes<scalar_t>(kTileH, kTileW) + kTileH * kTileW * sizeof(scalar_t);
      allow_shared_memory(photometric_backward_kernel<scalar_t>, bytes);
      photometric_backward_kernel<scalar_t><<<dim3(tiles, in.N), cuda::kThreads, bytes, stream>>>(
          detail::photometric_data<scalar_t>(in), plan, tiles_x, tiles, in.grad_loss.data_ptr<scalar_t>(),
          in.selection.data_ptr<int>(), grad_depth.data_ptr<scalar_t>(), partials.data_ptr<scalar_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  return {grad_depth, detail::pose_grad_from_partials(partials, in.C)};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CUDA, m) {
  m.impl("photometric_loss", &articu::photometric_loss_cuda);
  m.impl("_photometric_loss_backward", &articu::photometric_loss_backward_cuda);
}
