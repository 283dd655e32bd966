// Host side of articu::render_cameras and articu::render_lidar: the checked scene and view inputs.
#pragma once

#include <ATen/core/Tensor.h>

namespace articu {
namespace detail {

struct RenderSceneInputs {
  at::Tensor boxes, cylinders, spheres, info, road;  // contiguous float64 / int64
};
// Checks the scene tensors of `op` (road may be undefined: no road).
RenderSceneInputs render_scene_inputs(const char* op, const at::Tensor& boxes, const at::Tensor& cylinders,
                                      const at::Tensor& spheres, const at::Tensor& info, const at::Tensor& road);
// Checks `poses` (N,4,4) float64 named `name` and `skip_tag` (N,) int64 on the CPU.
void render_view_inputs(const char* op, const char* name, const at::Tensor& poses, const at::Tensor& skip_tag);

}  // namespace detail
}  // namespace articu
