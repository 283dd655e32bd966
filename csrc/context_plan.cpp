// Host side of the context rows shared by every context op (photometric, depth and
// normal consistency): reading and checking the (contexts, mvrc, groups) index rows and
// flattening them into the group plan (context::Plan) on the inputs' device, checking a
// prebuilt plan, and the articu::context_plan op that builds one.
#include "articu/context_plan_host.h"
#include "articu/ops.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <vector>

namespace articu {
namespace detail {

namespace {

constexpr const char* kContextsColumns = "(target, source, group)";
constexpr const char* kMvrcColumns = "(context_a, context_b, group)";
constexpr const char* kGroupsColumns = "(reduce 0=min 1=mean, automask 0/1, padding 0=zeros 1=border)";

// Index tensor (rows, 3) of integers.
void check_index_rows(const char* op, const char* name, const char* rows, const at::Tensor& t, const char* columns) {
  TORCH_CHECK(t.defined() && t.dim() == 2 && t.size(1) == 3, op, ": argument '", name, "' must have shape (", rows,
              ", 3) with columns ", columns, ", got ", t.defined() ? c10::str(t.sizes()) : "undefined");
  TORCH_CHECK(t.scalar_type() == at::kLong || t.scalar_type() == at::kInt, op, ": argument '", name,
              "' must be int64 or int32, got ", t.scalar_type());
}

// The same, read on the host.
std::vector<int64_t> read_index_rows(const char* op, const char* name, const char* rows, const at::Tensor& t,
                                     const char* columns) {
  check_index_rows(op, name, rows, t, columns);
  const auto host = t.to(at::kCPU, at::kLong).contiguous();
  const int64_t* p = host.data_ptr<int64_t>();
  return std::vector<int64_t>(p, p + host.numel());
}

}  // namespace

ContextPlan build_context_plan(const char* op, const at::Tensor& contexts, const at::Tensor& mvrc,
                               const at::Tensor& groups, int64_t N, int64_t M, at::Device device, bool allow_automask) {
  const auto ctx_rows = read_index_rows(op, "contexts", "C", contexts, kContextsColumns);
  const auto mvrc_rows = read_index_rows(op, "mvrc", "R", mvrc, kMvrcColumns);
  const auto group_rows = read_index_rows(op, "groups", "G", groups, kGroupsColumns);
  const int64_t C = contexts.size(0), R = mvrc.size(0), G = groups.size(0);
  std::vector<std::vector<int>> members(G);
  std::vector<int> group_target(G, -1), reduce(G), automask(G), padding(G);
  for (int64_t g = 0; g < G; ++g) {
    // Checked as read (int64): a flag such as 2^32 + 1 must not pass by wrapping to 1 in an int.
    const int64_t r = group_rows[3 * g], a = group_rows[3 * g + 1], p = group_rows[3 * g + 2];
    TORCH_CHECK(r == 0 || r == 1, op, ": groups[", g, ", 0] (reduce) must be 0 (min) or 1 (mean), got ", r);
    if (allow_automask) {
      TORCH_CHECK(a == 0 || (a == 1 && r == 0), op, ": groups[", g,
                  ", 1] (automask) must be 0, or 1 on a min group, got ", a);
    } else {
      TORCH_CHECK(a == 0, op, ": groups[", g, ", 1] (automask) must be 0: the auto-mask is photometric only");
    }
    TORCH_CHECK(p == 0 || p == 1, op, ": groups[", g, ", 2] (padding) must be 0 (zeros) or 1 (border), got ", p);
    reduce[g] = static_cast<int>(r);
    automask[g] = static_cast<int>(a);
    padding[g] = static_cast<int>(p);
  }
  auto join_group = [&](int64_t g, int member, int64_t target, const char* what, int64_t row) {
    TORCH_CHECK(g >= 0 && g < G, op, ": ", what, "[", row, ", 2] (group) must be in [0, ", G, "), got ", g);
    TORCH_CHECK(group_target[g] < 0 || group_target[g] == target, op, ": group ", g, " mixes targets ", group_target[g],
                " and ", target, " (", what, " row ", row,
                "); all candidates of a group must reconstruct the same target");
    group_target[g] = static_cast<int>(target);
    members[g].push_back(member);
  };
  std::vector<int> ctx_target(C), ctx_source(C), mvrc_a(R), mvrc_b(R);
  for (int64_t k = 0; k < C; ++k) {
    const int64_t t = ctx_rows[3 * k], s = ctx_rows[3 * k + 1];
    TORCH_CHECK(t >= 0 && t < N, op, ": contexts[", k, ", 0] (target) must be in [0, ", N, "), got ", t);
    TORCH_CHECK(s >= 0 && s < M, op, ": contexts[", k, ", 1] (source) must be in [0, ", M, "), got ", s);
    ctx_target[k] = static_cast<int>(t);
    ctx_source[k] = static_cast<int>(s);
    join_group(ctx_rows[3 * k + 2], static_cast<int>(k), t, "contexts", k);
  }
  for (int64_t r = 0; r < R; ++r) {
    const int64_t a = mvrc_rows[3 * r], b = mvrc_rows[3 * r + 1];
    TORCH_CHECK(a >= 0 && a < C && b >= 0 && b < C, op, ": mvrc[", r, "] contexts must be in [0, ", C, "), got (", a,
                ", ", b, ")");
    TORCH_CHECK(ctx_target[a] == ctx_target[b], op, ": mvrc[", r, "] compares contexts ", a, " and ", b,
                " of different targets (", ctx_target[a], ", ", ctx_target[b], ")");
    mvrc_a[r] = static_cast<int>(a);
    mvrc_b[r] = static_cast<int>(b);
    join_group(mvrc_rows[3 * r + 2], -static_cast<int>(r) - 1, ctx_target[a], "mvrc", r);
  }
  std::vector<std::vector<int>> target_groups(N);
  for (int64_t g = 0; g < G; ++g) {
    TORCH_CHECK(!members[g].empty(), op, ": group ", g, " has no context or mvrc row");
    target_groups[group_target[g]].push_back(static_cast<int>(g));
  }
  // One int32 buffer: the header, then the arrays in context::Plan field order.
  ContextPlan out;
  const long length = context::plan_layout(C, R, G, N, out.offsets);
  std::vector<int> buffer(context::kPlanHeader);
  buffer[context::kPlanLayout] = context::kPlanLayoutVersion;
  buffer[context::kPlanContexts] = static_cast<int>(C);
  buffer[context::kPlanMvrc] = static_cast<int>(R);
  buffer[context::kPlanGroups] = static_cast<int>(G);
  buffer[context::kPlanTargets] = static_cast<int>(N);
  buffer[context::kPlanSources] = static_cast<int>(M);
  buffer[context::kPlanAutomask] = allow_automask ? 1 : 0;
  buffer[context::kPlanLength] = static_cast<int>(length);
  auto append = [&](int field, const std::vector<int>& values) {
    TORCH_INTERNAL_ASSERT(out.offsets[field] == static_cast<long>(buffer.size()), "plan layout out of sync");
    buffer.insert(buffer.end(), values.begin(), values.end());
  };
  std::vector<int> group_offsets{0}, group_members, target_offsets{0}, target_list;
  for (const auto& m : members) {
    group_members.insert(group_members.end(), m.begin(), m.end());
    group_offsets.push_back(static_cast<int>(group_members.size()));
  }
  for (const auto& t : target_groups) {
    target_list.insert(target_list.end(), t.begin(), t.end());
    target_offsets.push_back(static_cast<int>(target_list.size()));
  }
  const std::vector<int>* fields[context::kPlanArrays] = {&group_offsets, &group_members, &group_target,   &reduce,
                                                          &automask,      &padding,       &target_offsets, &target_list,
                                                          &ctx_target,    &ctx_source,    &mvrc_a,         &mvrc_b};
  for (int f = 0; f < context::kPlanArrays; ++f) append(f, *fields[f]);
  TORCH_INTERNAL_ASSERT(static_cast<long>(buffer.size()) == length, "plan layout out of sync");
  out.buffer = at::from_blob(buffer.data(), {static_cast<int64_t>(buffer.size())}, at::kInt)
                   .to(device, /*non_blocking=*/false, /*copy=*/true);
  out.C = C;
  out.R = R;
  out.G = G;
  return out;
}

void check_context_mask(const char* op, const char* name, const at::Tensor& mask, int64_t count, const char* count_name,
                        const char* like_name, const at::Tensor& like) {
  TORCH_CHECK(mask.dim() == 4 && mask.size(0) == count && mask.size(1) == 1 && mask.size(2) == like.size(2) &&
                  mask.size(3) == like.size(3),
              op, ": argument '", name, "' must have shape (", count_name, ", 1, H, W) like '", like_name, "', got ",
              mask.sizes());
  TORCH_CHECK(mask.device() == like.device(), op, ": argument '", name, "' must be on device ", like.device(), ", got ",
              mask.device());
  TORCH_CHECK(
      mask.scalar_type() == at::kBool || at::isFloatingType(mask.scalar_type()) || mask.scalar_type() == at::kByte, op,
      ": argument '", name, "' must be bool, uint8 or floating (nonzero = visible), got ", mask.scalar_type());
}

ContextPlan context_plan_of(const char* op, const std::optional<at::Tensor>& plan, const at::Tensor& contexts,
                            const at::Tensor& mvrc, const at::Tensor& groups, int64_t N, int64_t M, at::Device device,
                            bool allow_automask) {
  if (!plan.has_value() || !plan->defined())
    return build_context_plan(op, contexts, mvrc, groups, N, M, device, allow_automask);
  check_index_rows(op, "contexts", "C", contexts, kContextsColumns);
  check_index_rows(op, "mvrc", "R", mvrc, kMvrcColumns);
  check_index_rows(op, "groups", "G", groups, kGroupsColumns);
  const auto& p = *plan;
  TORCH_CHECK(p.dim() == 1 && p.scalar_type() == at::kInt, op,
              ": argument 'plan' must be a 1-D int32 tensor from articu_ops.context_plan, got ", p.scalar_type(),
              " of shape ", p.sizes());
  TORCH_CHECK(p.device() == device, op, ": argument 'plan' must be on device ", device, " like the inputs, got ",
              p.device());
  ContextPlan out;
  out.C = contexts.size(0);
  out.R = mvrc.size(0);
  out.G = groups.size(0);
  const long length = context::plan_layout(out.C, out.R, out.G, N, out.offsets);
  TORCH_CHECK(p.numel() == length, op, ": argument 'plan' has ", p.numel(), " entries, but the plan of ", out.C,
              " contexts, ", out.R, " mvrc rows and ", out.G, " groups for ", N, " targets has ", length,
              ": it was built for other rows or sizes (build it with articu_ops.context_plan from this call's "
              "contexts, mvrc and groups)");
  if (p.device().is_cpu()) {
    // Reading host memory costs nothing: compare the header too.
    const auto c = p.contiguous();
    const int* h = c.data_ptr<int>();
    TORCH_CHECK(h[context::kPlanLayout] == context::kPlanLayoutVersion, op, ": argument 'plan' has layout version ",
                h[context::kPlanLayout], ", this build reads ", context::kPlanLayoutVersion,
                ": build it again with articu_ops.context_plan");
    TORCH_CHECK(h[context::kPlanContexts] == out.C && h[context::kPlanMvrc] == out.R &&
                    h[context::kPlanGroups] == out.G && h[context::kPlanTargets] == N,
                op, ": argument 'plan' was built for ", h[context::kPlanContexts], " contexts, ", h[context::kPlanMvrc],
                " mvrc rows, ", h[context::kPlanGroups], " groups and ", h[context::kPlanTargets], " targets, not ",
                out.C, ", ", out.R, ", ", out.G, " and ", N, ": it was built for other rows or sizes");
    TORCH_CHECK(h[context::kPlanSources] == M, op, ": argument 'plan' was built for ", h[context::kPlanSources],
                " sources, this call has ", M);
    TORCH_CHECK(allow_automask || h[context::kPlanAutomask] == 0, op,
                ": argument 'plan' was built with allow_automask=True, but the auto-mask is photometric only");
    out.buffer = c;
  } else {
    out.buffer = p.contiguous();
  }
  return out;
}

context::Plan plan_view(const ContextPlan& plan) {
  return context::plan_from_buffer(plan.buffer.data_ptr<int>(), plan.offsets);
}

at::Tensor pose_grad_from_partials(const at::Tensor& partials, int64_t C) {
  auto grad = at::zeros({C, 4, 4}, partials.options());
  grad.narrow(1, 0, 3).copy_(partials.sum(1).view({C, 3, 4}));
  return grad;
}

}  // namespace detail

at::Tensor context_plan(const at::Tensor& contexts, const at::Tensor& mvrc, const at::Tensor& groups, int64_t n_targets,
                        int64_t n_sources, bool allow_automask) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::context_plan", "")
          .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&, int64_t, int64_t, bool)>();
  return op.call(contexts, mvrc, groups, n_targets, n_sources, allow_automask);
}

namespace {

at::Tensor context_plan_kernel(const at::Tensor& contexts, const at::Tensor& mvrc, const at::Tensor& groups,
                               int64_t n_targets, int64_t n_sources, bool allow_automask) {
  constexpr const char* kOp = "articu::context_plan";
  TORCH_CHECK(n_targets >= 0, kOp, ": argument 'n_targets' must be >= 0, got ", n_targets);
  TORCH_CHECK(n_sources >= 0, kOp, ": argument 'n_sources' must be >= 0, got ", n_sources);
  TORCH_CHECK(contexts.defined(), kOp, ": argument 'contexts' is undefined");
  return detail::build_context_plan(kOp, contexts, mvrc, groups, n_targets, n_sources, contexts.device(),
                                    allow_automask)
      .buffer;
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "context_plan(Tensor contexts, Tensor mvrc, Tensor groups, int n_targets, int n_sources, "
      "bool allow_automask=True) -> Tensor");
}

// One host implementation for both devices: the rows are read on the host, the plan is
// copied to the contexts' device.
TORCH_LIBRARY_IMPL(articu, CPU, m) { m.impl("context_plan", &articu::context_plan_kernel); }

#ifdef ARTICU_WITH_CUDA
TORCH_LIBRARY_IMPL(articu, CUDA, m) { m.impl("context_plan", &articu::context_plan_kernel); }
#endif
