// articu::depth_to_normals: schema, argument checks, C++ autograd, C++ API.
#include "articu/checks.h"
#include "articu/depth_to_normals_host.h"
#include "articu/ops.h"

#include <ATen/OpMathType.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/autograd.h>
#include <torch/library.h>

namespace articu {
namespace {

constexpr const char* kOp = "articu::depth_to_normals";

at::Tensor call_forward(const at::Tensor& depth, const at::Tensor& K_inv) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::depth_to_normals", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&)>();
  return op.call(depth, K_inv);
}

std::tuple<at::Tensor, at::Tensor> call_backward(const at::Tensor& grad, const at::Tensor& depth,
                                                 const at::Tensor& K_inv, bool need_K_inv_grad) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::_depth_to_normals_backward", "")
          .typed<std::tuple<at::Tensor, at::Tensor>(const at::Tensor&, const at::Tensor&, const at::Tensor&, bool)>();
  return op.call(grad, depth, K_inv, need_K_inv_grad);
}

class DepthToNormalsFunction : public torch::autograd::Function<DepthToNormalsFunction> {
 public:
  static at::Tensor forward(torch::autograd::AutogradContext* ctx, const at::Tensor& depth, const at::Tensor& K_inv) {
    at::AutoDispatchBelowADInplaceOrView guard;
    // Recompute from depth in backward rather than keep the normals alive.
    ctx->save_for_backward({depth, K_inv});
    return call_forward(depth, K_inv);
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    const auto saved = ctx->get_saved_variables();
    const bool need_K = ctx->needs_input_grad(1);
    if (!grads[0].defined()) return {at::Tensor(), at::Tensor()};
    auto [grad_depth, grad_K_inv] = call_backward(grads[0], saved[0], saved[1], need_K);
    return {ctx->needs_input_grad(0) ? grad_depth : at::Tensor(), need_K ? grad_K_inv : at::Tensor()};
  }
};

at::Tensor depth_to_normals_autograd(const at::Tensor& depth, const at::Tensor& K_inv) {
  return DepthToNormalsFunction::apply(depth, K_inv);
}

}  // namespace

namespace detail {
NormalsInputs depth_to_normals_inputs(const at::Tensor& depth, const at::Tensor& K_inv) {
  TORCH_CHECK(depth.defined() && depth.dim() == 4 && depth.size(1) == 1, kOp,
              ": argument 'depth' must have shape (B, 1, H, W), got ",
              depth.defined() ? c10::str(depth.sizes()) : "undefined");
  check_floating(kOp, "depth", depth, /*allow_reduced_precision=*/true);
  check_arg(kOp, "K_inv", K_inv, {depth.size(0), 3, 3}, "(B, 3, 3) with B of 'depth'", depth, "depth");
  check_index_range(kOp, depth);
  return {depth.contiguous(), K_inv.to(at::toOpMathType(depth.scalar_type())).contiguous(),
          at::Tensor(),       depth.size(0),
          depth.size(2),      depth.size(3)};
}

NormalsInputs depth_to_normals_backward_inputs(const at::Tensor& grad_normals, const at::Tensor& depth,
                                               const at::Tensor& K_inv) {
  auto in = depth_to_normals_inputs(depth, K_inv);
  TORCH_CHECK(grad_normals.sizes() == at::IntArrayRef({in.B, 3, in.H, in.W}),
              "articu::_depth_to_normals_backward: 'grad_normals' must have shape (B, 3, H, W), got ",
              grad_normals.sizes());
  in.grad_normals = grad_normals.to(depth.scalar_type()).contiguous();
  return in;
}
}  // namespace detail

at::Tensor depth_to_normals(const at::Tensor& depth, const at::Tensor& K_inv) { return call_forward(depth, K_inv); }

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def("depth_to_normals(Tensor depth, Tensor K_inv) -> Tensor");
  m.def(
      "_depth_to_normals_backward(Tensor grad_normals, Tensor depth, Tensor K_inv, "
      "bool need_K_inv_grad) -> (Tensor grad_depth, Tensor grad_K_inv)");
}

TORCH_LIBRARY_IMPL(articu, Autograd, m) { m.impl("depth_to_normals", &articu::depth_to_normals_autograd); }
