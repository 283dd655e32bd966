// articu::reproject: schema, argument checks, C++ autograd, C++ API.
#include "articu/checks.h"
#include "articu/ops.h"
#include "articu/reproject.h"
#include "articu/reproject_host.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/zeros.h>
#include <torch/autograd.h>
#include <torch/library.h>

namespace articu {
namespace {

constexpr const char* kOp = "articu::reproject";
using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor>;

Outputs call_forward(const at::Tensor& depth, const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                     const at::Tensor& K_src, double eps) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::reproject", "")
          .typed<Outputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, double)>();
  return op.call(depth, K_tgt_inv, src_T_tgt, K_src, eps);
}

using Grads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

Grads call_backward(const at::Tensor& grad_coords, const at::Tensor& grad_z, const at::Tensor& depth,
                    const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt, const at::Tensor& K_src, double eps,
                    bool need_param_grads) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::_reproject_backward", "")
                       .typed<Grads(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                    const at::Tensor&, const at::Tensor&, double, bool)>();
  return op.call(grad_coords, grad_z, depth, K_tgt_inv, src_T_tgt, K_src, eps, need_param_grads);
}

class ReprojectFunction : public torch::autograd::Function<ReprojectFunction> {
 public:
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx, const at::Tensor& depth,
                                                const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                                                const at::Tensor& K_src, double eps) {
    at::AutoDispatchBelowADInplaceOrView guard;
    auto [coords, z_src, valid] = call_forward(depth, K_tgt_inv, src_T_tgt, K_src, eps);
    ctx->save_for_backward({depth, K_tgt_inv, src_T_tgt, K_src});
    ctx->saved_data["eps"] = eps;
    ctx->mark_non_differentiable({valid});
    return {coords, z_src, valid};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto s = ctx->get_saved_variables();
    const at::Tensor& depth = s[0];
    if (!grads[0].defined() && !grads[1].defined())
      return {at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor(), at::Tensor()};
    const auto B = depth.size(0), H = depth.size(2), W = depth.size(3);
    auto grad_coords = grads[0].defined() ? grads[0] : at::zeros({B, H, W, 2}, depth.options());
    auto grad_z = grads[1].defined() ? grads[1] : at::zeros({B, 1, H, W}, depth.options());
    const bool need_params = ctx->needs_input_grad(1) || ctx->needs_input_grad(2) || ctx->needs_input_grad(3);
    auto [g_depth, g_K_tgt_inv, g_pose, g_K_src] =
        call_backward(grad_coords, grad_z, depth, s[1], s[2], s[3], ctx->saved_data["eps"].toDouble(), need_params);
    auto keep = [&](int i, const at::Tensor& g) { return ctx->needs_input_grad(i) ? g : at::Tensor(); };
    return {keep(0, g_depth), keep(1, g_K_tgt_inv), keep(2, g_pose), keep(3, g_K_src), at::Tensor()};
  }
};

Outputs reproject_autograd(const at::Tensor& depth, const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                           const at::Tensor& K_src, double eps) {
  auto out = ReprojectFunction::apply(depth, K_tgt_inv, src_T_tgt, K_src, eps);
  return {out[0], out[1], out[2]};
}

}  // namespace

namespace detail {
ReprojectInputs reproject_inputs(const at::Tensor& depth, const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                                 const at::Tensor& K_src, double eps) {
  TORCH_CHECK(depth.defined() && depth.dim() == 4 && depth.size(1) == 1, kOp,
              ": argument 'depth' must have shape (B, 1, H, W), got ",
              depth.defined() ? c10::str(depth.sizes()) : "undefined");
  // Pixel coordinates in half precision lose sub-pixel accuracy past ~1000 px.
  check_floating(kOp, "depth", depth, /*allow_reduced_precision=*/false);
  const int64_t B = depth.size(0);
  check_arg(kOp, "K_tgt_inv", K_tgt_inv, {B, 3, 3}, "(B, 3, 3) with B of 'depth'", depth, "depth");
  check_arg(kOp, "src_T_tgt", src_T_tgt, {B, 4, 4}, "(B, 4, 4) with B of 'depth'", depth, "depth");
  check_arg(kOp, "K_src", K_src, {B, 3, 3}, "(B, 3, 3) with B of 'depth'", depth, "depth");
  TORCH_CHECK(eps >= 0, kOp, ": argument 'eps' must be >= 0, got ", eps);
  check_index_range(kOp, depth);
  return {depth.contiguous(),
          K_tgt_inv.contiguous(),
          src_T_tgt.contiguous(),
          K_src.contiguous(),
          at::Tensor(),
          at::Tensor(),
          B,
          depth.size(2),
          depth.size(3)};
}

ReprojectInputs reproject_backward_inputs(const at::Tensor& grad_coords, const at::Tensor& grad_z,
                                          const at::Tensor& depth, const at::Tensor& K_tgt_inv,
                                          const at::Tensor& src_T_tgt, const at::Tensor& K_src, double eps) {
  auto in = reproject_inputs(depth, K_tgt_inv, src_T_tgt, K_src, eps);
  TORCH_CHECK(grad_coords.sizes() == at::IntArrayRef({in.B, in.H, in.W, 2}) && grad_z.sizes() == depth.sizes(),
              "articu::_reproject_backward: 'grad_coords' and 'grad_z_src' must have shapes (B, H, W, 2) and "
              "(B, 1, H, W), got ",
              grad_coords.sizes(), " and ", grad_z.sizes());
  in.grad_coords = grad_coords.to(depth.scalar_type()).contiguous();
  in.grad_z = grad_z.to(depth.scalar_type()).contiguous();
  return in;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_reproject_outputs(const ReprojectInputs& in) {
  return {at::empty({in.B, in.H, in.W, 2}, in.depth.options()), at::empty_like(in.depth),
          at::empty({in.B, 1, in.H, in.W}, in.depth.options().dtype(at::kBool))};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> split_reproject_param_grads(const at::Tensor& totals,
                                                                           at::ScalarType dtype) {
  const int64_t B = totals.size(0);
  auto t = totals.to(dtype);
  auto grad_pose = at::zeros({B, 4, 4}, t.options());
  grad_pose.narrow(1, 0, 3).copy_(t.narrow(1, kReprojectGradPose, 12).view({B, 3, 4}));
  // Clones: outputs of an op must not share storage.
  return {t.narrow(1, kReprojectGradKtgtInv, 9).reshape({B, 3, 3}).clone(), grad_pose,
          t.narrow(1, kReprojectGradKsrc, 9).reshape({B, 3, 3}).clone()};
}
}  // namespace detail

Outputs reproject(const at::Tensor& depth, const at::Tensor& K_tgt_inv, const at::Tensor& src_T_tgt,
                  const at::Tensor& K_src, double eps) {
  return call_forward(depth, K_tgt_inv, src_T_tgt, K_src, eps);
}

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "reproject(Tensor depth, Tensor K_tgt_inv, Tensor src_T_tgt, Tensor K_src, float eps=1e-3) "
      "-> (Tensor coords, Tensor z_src, Tensor valid)");
  m.def(
      "_reproject_backward(Tensor grad_coords, Tensor grad_z_src, Tensor depth, Tensor K_tgt_inv, "
      "Tensor src_T_tgt, Tensor K_src, float eps, bool need_param_grads) "
      "-> (Tensor grad_depth, Tensor grad_K_tgt_inv, Tensor grad_src_T_tgt, Tensor grad_K_src)");
}

TORCH_LIBRARY_IMPL(articu, Autograd, m) { m.impl("reproject", &articu::reproject_autograd); }
