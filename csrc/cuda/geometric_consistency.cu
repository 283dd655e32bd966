// CUDA kernels of articu::depth_consistency, articu::normal_consistency and their pair
// articu::spatial_consistency. Forward:
// one thread per (group, pixel). Backward: one block per (target, tile of kThreads
// pixels), one thread per pixel; pose gradients summed per block in a fixed order. With
// MVRC rows the members against the target and the MVRC members are two launches (the
// first needs about half the registers: two blocks a SM instead of one). The
// source field's scattered gradient goes through float atomics (the default: the
// fixed-point path measured 31-47% slower on an H100) or, with deterministic=True or
// torch.use_deterministic_algorithms(True), int64 fixed-point atomics (bitwise
// reproducible).
#include "articu/geometric_consistency_host.h"
#include "cuda/launch.cuh"

#include <ATen/Context.h>
#include <ATen/Dispatch.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

namespace articu {
namespace {

namespace cs = consistency;
namespace ph = photometric;

struct CudaExec {
  template <typename F>
  __device__ void for_each(int n, F&& f) const {
    for (int i = threadIdx.x; i < n; i += blockDim.x) f(i);
  }
  __device__ void sync() const { __syncthreads(); }
};

struct CudaPoseReduce {
  template <typename T>
  __device__ void operator()(const T (&acc)[ph::kPoseGrads], T* out) const {
    cuda::block_sum_to<ph::kPoseGrads>(acc, out, /*accumulate=*/true);
  }
};

struct FixedPointScatter {
  unsigned long long* out;
  const double* scale;
  template <typename T>
  __device__ void operator()(long idx, T value) const {
    // Two's complement wraps, so unsigned addition sums signed values exactly.
    if (out) atomicAdd(out + idx, static_cast<unsigned long long>(llrint(static_cast<double>(value) * *scale)));
  }
};

template <typename scalar_t>
struct FloatScatter {
  scalar_t* out;
  template <typename T>
  __device__ void operator()(long idx, T value) const {
    if (out) atomicAdd(out + idx, static_cast<scalar_t>(value));
  }
};

template <typename scalar_t>
__global__ void __launch_bounds__(cuda::kThreads)
    consistency_forward_kernel(cs::Data<scalar_t> d, context::Plan plan, scalar_t* loss, bool* valid, int* selection) {
  const long pixels = static_cast<long>(d.H) * d.W;
  for (long i = blockIdx.x * static_cast<long>(blockDim.x) + threadIdx.x; i < pixels;
       i += static_cast<long>(gridDim.x) * blockDim.x)
    cs::forward_pixel<scalar_t, scalar_t>(d, plan, blockIdx.y, i, loss, valid, selection);
}

template <typename scalar_t, cs::Members kWhich, typename Scatter>
__global__ void __launch_bounds__(cuda::kThreads)
    consistency_backward_kernel(cs::Data<scalar_t> d, context::Plan plan, int num_tiles, const scalar_t* grad_loss,
                                const int* selection, Scatter scatter, scalar_t* grad_depth, scalar_t* grad_normals,
                                scalar_t* pose_partials) {
  __shared__ scalar_t depth_tile[cuda::kThreads], field_tile[3 * cuda::kThreads];
  const long pixels = static_cast<long>(d.H) * d.W, p0 = static_cast<long>(blockIdx.x) * cuda::kThreads;
  const int count = static_cast<int>(pixels - p0 < cuda::kThreads ? pixels - p0 : cuda::kThreads);
  cs::backward_tile<scalar_t, scalar_t, kWhich>(CudaExec{}, CudaPoseReduce{}, scatter, d, plan, blockIdx.y, p0, count,
                                                blockIdx.x, num_tiles, grad_loss, selection, depth_tile, field_tile,
                                                grad_depth, grad_normals, pose_partials);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> consistency_cuda(
    int64_t kind, const at::Tensor& target_depth, const std::optional<at::Tensor>& target_normals,
    const at::Tensor& source_field, const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
    const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
    const std::optional<at::Tensor>& target_mask, const std::optional<at::Tensor>& source_mask, double eps,
    bool /*deterministic: the forward always is*/, const std::optional<at::Tensor>& prebuilt_plan,
    const detail::DepthOcclusion& occlusion) {
  const c10::cuda::CUDAGuard guard(target_depth.device());
  const auto in =
      detail::consistency_inputs(kind, target_depth, target_normals, source_field, contexts, src_T_tgt, K_src,
                                 K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, prebuilt_plan, occlusion);
  auto [loss, valid, selection] = detail::empty_consistency_outputs(in);
  if (loss.numel() == 0) return {loss, valid, selection};
  TORCH_CHECK(in.plan.G <= 65535, detail::consistency_op_name(kind), ": at most 65535 groups per call on CUDA, got ",
              in.plan.G);
  const auto plan = detail::plan_view(in.plan);
  const unsigned int blocks = std::min<int64_t>((in.H * in.W + cuda::kThreads - 1) / cuda::kThreads, 65535);
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.target_depth.scalar_type(), "geometric_consistency_cuda", [&] {
    consistency_forward_kernel<scalar_t><<<dim3(blocks, in.plan.G), cuda::kThreads, 0, stream>>>(
        detail::consistency_data<scalar_t>(in), plan, loss.data_ptr<scalar_t>(), valid.data_ptr<bool>(),
        selection.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {loss, valid, selection};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> consistency_backward_cuda(
    int64_t kind, const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_depth,
    const std::optional<at::Tensor>& target_normals, const at::Tensor& source_field, const at::Tensor& contexts,
    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
    const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
    const std::optional<at::Tensor>& source_mask, double eps, bool deterministic, bool normals_grad, bool source_grad,
    const std::optional<at::Tensor>& prebuilt_plan, const detail::DepthOcclusion& occlusion) {
  const c10::cuda::CUDAGuard guard(target_depth.device());
  const auto in = detail::consistency_backward_inputs(kind, grad_loss, selection, target_depth, target_normals,
                                                      source_field, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                                                      target_mask, source_mask, eps, prebuilt_plan, occlusion);
  const bool fixed_point = deterministic || at::globalContext().deterministicAlgorithms();
  if (source_grad && !fixed_point)
    at::globalContext().alertNotDeterministic(kind == cs::kNormal
                                                  ? "articu::normal_consistency backward with deterministic=False"
                                                  : "articu::depth_consistency backward with deterministic=False");
  const int64_t pixels = in.H * in.W;
  const int tiles = static_cast<int>((pixels + cuda::kThreads - 1) / cuda::kThreads);
  detail::ConsistencyGrads grads(in, tiles, normals_grad, source_grad, fixed_point);
  const auto scale = fixed_point ? detail::fixed_point_scale(detail::consistency_scatter_bound(in))
                                 : at::ones({}, in.target_depth.options().dtype(at::kDouble));
  if (in.N * pixels > 0 && in.plan.C > 0) {
    TORCH_CHECK(in.N <= 65535, detail::consistency_op_name(kind), ": at most 65535 targets per call on CUDA, got ",
                in.N);
    const auto plan = detail::plan_view(in.plan);
    auto stream = at::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES(in.target_depth.scalar_type(), "geometric_consistency_backward_cuda", [&] {
      const auto data = detail::consistency_data<scalar_t>(in);
      scalar_t* gn = grads.normals.numel() ? grads.normals.data_ptr<scalar_t>() : nullptr;
      const dim3 grid(tiles, in.N);
      auto launch = [&](const auto& scatter) {
        using Scatter = std::decay_t<decltype(scatter)>;
        auto pass = [&](auto kernel) {
          kernel<<<grid, cuda::kThreads, 0, stream>>>(
              data, plan, tiles, in.grad_loss.data_ptr<scalar_t>(), in.selection.data_ptr<int>(), scatter,
              grads.depth.data_ptr<scalar_t>(), gn, grads.partials.data_ptr<scalar_t>());
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        };
        pass(consistency_backward_kernel<scalar_t, cs::Members::kAgainstTarget, Scatter>);
        if (in.plan.R > 0) pass(consistency_backward_kernel<scalar_t, cs::Members::kMvrc, Scatter>);
      };
      if (fixed_point)
        launch(FixedPointScatter{
            source_grad ? reinterpret_cast<unsigned long long*>(grads.source_fixed.data_ptr<int64_t>()) : nullptr,
            scale.data_ptr<double>()});
      else launch(FloatScatter<scalar_t>{source_grad ? grads.source.data_ptr<scalar_t>() : nullptr});
    });
  }
  return grads.finish(scale);
}

// articu::spatial_consistency: the kernels of both fields, laid out as those of one.
template <typename scalar_t>
__global__ void __launch_bounds__(cuda::kThreads)
    spatial_forward_kernel(cs::PairData<scalar_t> d, context::Plan plan, scalar_t* loss_d, bool* valid_d, int* sel_d,
                           scalar_t* loss_n, bool* valid_n, int* sel_n) {
  const long pixels = static_cast<long>(d.depth.H) * d.depth.W;
  for (long i = blockIdx.x * static_cast<long>(blockDim.x) + threadIdx.x; i < pixels;
       i += static_cast<long>(gridDim.x) * blockDim.x)
    cs::forward_pixel_pair<scalar_t, scalar_t>(d, plan, blockIdx.y, i, loss_d, valid_d, sel_d, loss_n, valid_n, sel_n);
}

template <typename scalar_t, cs::Members kWhich, typename Scatter>
__global__ void __launch_bounds__(cuda::kThreads)
    spatial_backward_kernel(cs::PairData<scalar_t> d, context::Plan plan, int num_tiles, const scalar_t* grad_d,
                            const int* sel_d, const scalar_t* grad_n, const int* sel_n, Scatter scatter_d,
                            Scatter scatter_n, scalar_t* grad_depth, scalar_t* grad_normals, scalar_t* pose_partials) {
  __shared__ scalar_t depth_tile[cuda::kThreads], normal_tile[3 * cuda::kThreads];
  const long pixels = static_cast<long>(d.depth.H) * d.depth.W, p0 = static_cast<long>(blockIdx.x) * cuda::kThreads;
  const int count = static_cast<int>(pixels - p0 < cuda::kThreads ? pixels - p0 : cuda::kThreads);
  cs::backward_tile_pair<scalar_t, scalar_t, kWhich>(
      CudaExec{}, CudaPoseReduce{}, scatter_d, scatter_n, d, plan, blockIdx.y, p0, count, blockIdx.x, num_tiles, grad_d,
      sel_d, grad_n, sel_n, depth_tile, normal_tile, grad_depth, grad_normals, pose_partials);
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> spatial_consistency_cuda(
    const detail::SpatialInputs& in) {
  const c10::cuda::CUDAGuard guard(in.depth.target_depth.device());
  at::Tensor loss_d, valid_d, sel_d, loss_n, valid_n,
      sel_n;  // not structured bindings: the kernel lambda captures them
  std::tie(loss_d, valid_d, sel_d) = detail::empty_consistency_outputs(in.depth);
  std::tie(loss_n, valid_n, sel_n) = detail::empty_consistency_outputs(in.normal);
  if (loss_d.numel() == 0) return {loss_d, valid_d, sel_d, loss_n, valid_n, sel_n};
  TORCH_CHECK(in.depth.plan.G <= 65535, detail::kSpatialOp, ": at most 65535 groups per call on CUDA, got ",
              in.depth.plan.G);
  const auto plan = detail::plan_view(in.depth.plan);
  const unsigned int blocks = std::min<int64_t>((in.depth.H * in.depth.W + cuda::kThreads - 1) / cuda::kThreads, 65535);
  auto stream = at::cuda::getCurrentCUDAStream();
  AT_DISPATCH_FLOATING_TYPES(in.depth.target_depth.scalar_type(), "spatial_consistency_cuda", [&] {
    spatial_forward_kernel<scalar_t><<<dim3(blocks, in.depth.plan.G), cuda::kThreads, 0, stream>>>(
        detail::pair_data<scalar_t>(in), plan, loss_d.data_ptr<scalar_t>(), valid_d.data_ptr<bool>(),
        sel_d.data_ptr<int>(), loss_n.data_ptr<scalar_t>(), valid_n.data_ptr<bool>(), sel_n.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {loss_d, valid_d, sel_d, loss_n, valid_n, sel_n};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> spatial_consistency_backward_cuda(
    const detail::SpatialInputs& in, bool deterministic, bool normals_grad, bool source_depth_grad,
    bool source_normals_grad) {
  const c10::cuda::CUDAGuard guard(in.depth.target_depth.device());
  const bool fixed_point = deterministic || at::globalContext().deterministicAlgorithms();
  if ((source_depth_grad || source_normals_grad) && !fixed_point)
    at::globalContext().alertNotDeterministic("articu::spatial_consistency backward with deterministic=False");
  const int64_t pixels = in.depth.H * in.depth.W;
  const int tiles = static_cast<int>((pixels + cuda::kThreads - 1) / cuda::kThreads);
  detail::ConsistencyGrads gd(in.depth, tiles, false, source_depth_grad, fixed_point);
  detail::ConsistencyGrads gn(in.normal, tiles, normals_grad, source_normals_grad, fixed_point,
                              /*with_depth_and_pose=*/false);
  const auto ones = at::ones({}, in.depth.target_depth.options().dtype(at::kDouble));
  const auto scale_d = fixed_point ? detail::fixed_point_scale(detail::consistency_scatter_bound(in.depth)) : ones;
  const auto scale_n = fixed_point ? detail::fixed_point_scale(detail::consistency_scatter_bound(in.normal)) : ones;
  if (in.depth.N * pixels > 0 && in.depth.plan.C > 0) {
    TORCH_CHECK(in.depth.N <= 65535, detail::kSpatialOp, ": at most 65535 targets per call on CUDA, got ", in.depth.N);
    const auto plan = detail::plan_view(in.depth.plan);
    auto stream = at::cuda::getCurrentCUDAStream();
    AT_DISPATCH_FLOATING_TYPES(in.depth.target_depth.scalar_type(), "spatial_consistency_backward_cuda", [&] {
      const auto data = detail::pair_data<scalar_t>(in);
      scalar_t* gnorm = gn.normals.numel() ? gn.normals.data_ptr<scalar_t>() : nullptr;
      const dim3 grid(tiles, in.depth.N);
      auto launch = [&](const auto& scatter_d, const auto& scatter_n) {
        using Scatter = std::decay_t<decltype(scatter_d)>;
        auto pass = [&](auto kernel) {
          kernel<<<grid, cuda::kThreads, 0, stream>>>(
              data, plan, tiles, in.depth.grad_loss.data_ptr<scalar_t>(), in.depth.selection.data_ptr<int>(),
              in.normal.grad_loss.data_ptr<scalar_t>(), in.normal.selection.data_ptr<int>(), scatter_d, scatter_n,
              gd.depth.data_ptr<scalar_t>(), gnorm, gd.partials.data_ptr<scalar_t>());
          C10_CUDA_KERNEL_LAUNCH_CHECK();
        };
        // Without MVRC rows (the objective's SDC + SNC) one launch.
        pass(spatial_backward_kernel<scalar_t, cs::Members::kAgainstTarget, Scatter>);
        if (in.depth.plan.R > 0) pass(spatial_backward_kernel<scalar_t, cs::Members::kMvrc, Scatter>);
      };
      if (fixed_point) {
        auto fixed = [](bool wanted, at::Tensor& t) {
          return wanted ? reinterpret_cast<unsigned long long*>(t.data_ptr<int64_t>()) : nullptr;
        };
        launch(FixedPointScatter{fixed(source_depth_grad, gd.source_fixed), scale_d.data_ptr<double>()},
               FixedPointScatter{fixed(source_normals_grad, gn.source_fixed), scale_n.data_ptr<double>()});
      } else {
        launch(FloatScatter<scalar_t>{source_depth_grad ? gd.source.data_ptr<scalar_t>() : nullptr},
               FloatScatter<scalar_t>{source_normals_grad ? gn.source.data_ptr<scalar_t>() : nullptr});
      }
    });
  }
  auto [grad_depth, unused, grad_source_d, grad_pose] = gd.finish(scale_d);
  return {grad_depth, grad_source_d, gn.normals, gn.finish_source(scale_n), grad_pose};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CUDA, m) {
  using Schemas = articu::detail::ConsistencySchemas<&articu::consistency_cuda, &articu::consistency_backward_cuda>;
  m.impl("depth_consistency", &Schemas::depth);
  m.impl("_depth_consistency_backward", &Schemas::depth_backward);
  m.impl("normal_consistency", &Schemas::normal);
  m.impl("_normal_consistency_backward", &Schemas::normal_backward);
  using Spatial =
      articu::detail::SpatialSchemas<&articu::spatial_consistency_cuda, &articu::spatial_consistency_backward_cuda>;
  m.impl("spatial_consistency", &Spatial::forward);
  m.impl("_spatial_consistency_backward", &Spatial::backward);
}
