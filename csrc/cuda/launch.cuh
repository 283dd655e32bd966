// Launch helpers shared by the CUDA kernels.
#pragma once

#include <ATen/cuda/CUDAContext.h>

#include <algorithm>
#include <cstdint>

namespace articu {
namespace cuda {

constexpr int kThreads = 256;

// Blocks for a grid-stride loop over n items; capped, since each thread loops.
inline unsigned int grid_for(int64_t n) {
  const int64_t blocks = (n + kThreads - 1) / kThreads;
  return static_cast<unsigned int>(std::max<int64_t>(1, std::min<int64_t>(blocks, 65535 * 4)));
}

// Blocks for one-block-per-row kernels (grid-stride over rows).
inline unsigned int grid_for_rows(int64_t rows) {
  return static_cast<unsigned int>(std::max<int64_t>(1, std::min<int64_t>(rows, 65535 * 4)));
}

// Sums acc[0..N) over the block in a fixed order (warp shuffles, then warps in
// index order) and writes (or, with accumulate, adds) the result to out[0..N).
// Deterministic: no atomics. Must be reached by every thread of the block.
template <int N, typename T>
__device__ void block_sum_to(const T (&acc)[N], T* out, bool accumulate = false) {
  __shared__ T warp_sums[kThreads / 32][N];
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
#pragma unroll
  for (int k = 0; k < N; ++k) {
    T v = acc[k];
    for (int offset = 16; offset > 0; offset /= 2) v += __shfl_down_sync(0xffffffffu, v, offset);
    if (lane == 0) warp_sums[warp][k] = v;
  }
  __syncthreads();
  for (int k = threadIdx.x; k < N; k += blockDim.x) {
    T total = 0;
    for (int w = 0; w < static_cast<int>(blockDim.x / 32); ++w) total += warp_sums[w][k];
    out[k] = accumulate ? out[k] + total : total;
  }
  __syncthreads();  // warp_sums is reused by the next row
}

}  // namespace cuda
}  // namespace articu
