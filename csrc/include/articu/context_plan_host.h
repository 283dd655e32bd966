// Host side shared by every context op: the checked group plan of the
// (contexts, mvrc, groups) rows, the visibility-mask check and the pose gradient
// of the context rows.
#pragma once

#include "articu/context_plan.h"

#include <ATen/core/Tensor.h>

#include <optional>

namespace articu {
namespace detail {

// The plan's int32 buffer on the inputs' device, with the host-side offsets of its
// arrays (in context::Plan's field order) and the row counts.
struct ContextPlan {
  at::Tensor buffer;
  long offsets[context::kPlanArrays];
  int64_t C, R, G;
};
// Checks the (C,3) contexts, (R,3) mvrc and (G,3) groups rows against N targets and
// M sources and builds the plan; errors name `op` and the row. Reads the rows on the
// host: a device-to-host copy (and sync) when they are on a GPU.
ContextPlan build_context_plan(const char* op, const at::Tensor& contexts, const at::Tensor& mvrc,
                               const at::Tensor& groups, int64_t N, int64_t M, at::Device device, bool allow_automask);
// The plan of an op's rows: `plan` (built by articu::context_plan) when given, checked
// against the rows' shapes, N, M and `device` without reading device memory (its length
// on the device; on the CPU its header too); else built from the rows as above.
ContextPlan context_plan_of(const char* op, const std::optional<at::Tensor>& plan, const at::Tensor& contexts,
                            const at::Tensor& mvrc, const at::Tensor& groups, int64_t N, int64_t M, at::Device device,
                            bool allow_automask);
// Device pointers into plan.buffer.
context::Plan plan_view(const ContextPlan& plan);
// A visibility mask (count, 1, H, W) with the H, W and device of `like`.
void check_context_mask(const char* op, const char* name, const at::Tensor& mask, int64_t count, const char* count_name,
                        const char* like_name, const at::Tensor& like);
// (C, tiles, 12) per-tile partials of dL/d(top 3x4 of src_T_tgt) -> (C, 4, 4), summed in tile order.
at::Tensor pose_grad_from_partials(const at::Tensor& partials, int64_t C);

}  // namespace detail
}  // namespace articu
