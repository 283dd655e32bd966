// articu::smoothness: schema, argument checks, C++ autograd, C++ API.
#include "articu/checks.h"
#include "articu/ops.h"
#include "articu/smoothness.h"
#include "articu/smoothness_host.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/zeros.h>
#include <torch/autograd.h>
#include <torch/library.h>

#include <cmath>

namespace articu {
namespace {

constexpr const char* kOp = "articu::smoothness";
using OptTensor = std::optional<at::Tensor>;
using detail::SmoothnessInputs;
using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor>;

Outputs call_forward(const at::Tensor& disp, const OptTensor& image, const OptTensor& prior_disp, double edge_scale) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::smoothness", "")
                       .typed<Outputs(const at::Tensor&, const OptTensor&, const OptTensor&, double)>();
  return op.call(disp, image, prior_disp, edge_scale);
}

at::Tensor call_backward(const at::Tensor& grad_smoothness, const at::Tensor& grad_dsc, const at::Tensor& disp,
                         const OptTensor& image, const OptTensor& prior_disp, const at::Tensor& stats,
                         double edge_scale) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::_smoothness_backward", "")
                       .typed<at::Tensor(const at::Tensor&, const at::Tensor&, const at::Tensor&, const OptTensor&,
                                         const OptTensor&, const at::Tensor&, double)>();
  return op.call(grad_smoothness, grad_dsc, disp, image, prior_disp, stats, edge_scale);
}

bool given(const OptTensor& t) { return t.has_value() && t->defined(); }

class SmoothnessFunction : public torch::autograd::Function<SmoothnessFunction> {
 public:
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx, const at::Tensor& disp,
                                                const OptTensor& image, const OptTensor& prior_disp,
                                                double edge_scale) {
    // The edge detectors are data: a gradient into them would be silently dropped.
    for (const auto& [name, t] :
         {std::pair<const char*, const OptTensor*>{"image", &image}, {"prior_disp", &prior_disp}})
      TORCH_CHECK(!given(*t) || !(*t)->requires_grad(), kOp, ": argument '", name,
                  "' requires grad, but it only gates the smoothness here; pass it detached");
    at::AutoDispatchBelowADInplaceOrView guard;
    auto [smooth, dsc, stats] = call_forward(disp, image, prior_disp, edge_scale);
    ctx->save_for_backward({disp, stats});
    ctx->saved_data["image"] = image;
    ctx->saved_data["prior_disp"] = prior_disp;
    ctx->saved_data["edge_scale"] = edge_scale;
    ctx->mark_non_differentiable({stats});
    ctx->set_materialize_grads(false);  // a term without gradient costs nothing in the backward
    return {smooth, dsc, stats};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    torch::autograd::variable_list out(4);
    if ((!grads[0].defined() && !grads[1].defined()) || !ctx->needs_input_grad(0)) return out;
    const auto s = ctx->get_saved_variables();
    const at::Tensor &disp = s[0], &stats = s[1];
    const auto image = ctx->saved_data["image"].toOptional<at::Tensor>();
    const auto prior = ctx->saved_data["prior_disp"].toOptional<at::Tensor>();
    auto upstream = [&](const at::Tensor& g) { return g.defined() ? g : at::empty({0}, disp.options()); };
    out[0] = call_backward(upstream(grads[0]), upstream(grads[1]), disp, image, prior, stats,
                           ctx->saved_data["edge_scale"].toDouble());
    return out;
  }
};

Outputs smoothness_autograd(const at::Tensor& disp, const OptTensor& image, const OptTensor& prior_disp,
                            double edge_scale) {
  auto out = SmoothnessFunction::apply(disp, image, prior_disp, edge_scale);
  return {out[0], out[1], out[2]};
}

}  // namespace

namespace detail {

SmoothnessInputs smoothness_inputs(const at::Tensor& disp, const OptTensor& image, const OptTensor& prior_disp,
                                   double edge_scale) {
  TORCH_CHECK(disp.defined() && disp.dim() == 4 && disp.size(1) == 1, kOp,
              ": argument 'disp' must have shape (N, 1, H, W), got ",
              disp.defined() ? c10::str(disp.sizes()) : "undefined");
  check_floating(kOp, "disp", disp, /*allow_reduced_precision=*/false);
  check_index_range(kOp, disp);
  const int64_t N = disp.size(0), H = disp.size(2), W = disp.size(3);
  TORCH_CHECK(given(image) || given(prior_disp), kOp,
              ": give 'image' (edge-aware smoothness), 'prior_disp' (DSC) or both; got neither");
  TORCH_CHECK(std::isfinite(edge_scale) && edge_scale >= 0, kOp,
              ": argument 'edge_scale' must be finite and >= 0, got ", edge_scale);
  SmoothnessInputs in;
  in.disp = disp.contiguous();
  in.N = N, in.H = H, in.W = W, in.C = 0;
  in.edge_scale = edge_scale;
  if (given(image)) {
    // (check_arg's "any size" skips the index of the dims after it, so C is checked here.)
    const int64_t C = image->dim() == 4 ? image->size(1) : -1;
    check_arg(kOp, "image", *image, {N, C, H, W}, "(N, C, H, W) with N, H, W of 'disp'", disp, "disp");
    TORCH_CHECK(C > 0, kOp, ": argument 'image' must have at least one channel, got ", image->sizes());
    check_index_range(kOp, *image);
    in.image = image->contiguous();
    in.C = image->size(1);
  }
  if (given(prior_disp)) {
    check_arg(kOp, "prior_disp", *prior_disp, {N, 1, H, W}, "(N, 1, H, W) like 'disp'", disp, "disp");
    in.prior = prior_disp->contiguous();
  }
  return in;
}

SmoothnessInputs smoothness_backward_inputs(const at::Tensor& grad_smoothness, const at::Tensor& grad_dsc,
                                            const at::Tensor& disp, const OptTensor& image, const OptTensor& prior_disp,
                                            const at::Tensor& stats, double edge_scale) {
  auto in = smoothness_inputs(disp, image, prior_disp, edge_scale);
  const char* op = "articu::_smoothness_backward";
  auto check_grad = [&](const char* name, const at::Tensor& g, bool on) {
    TORCH_CHECK(g.dim() == 1 && (g.size(0) == 0 || (on && g.size(0) == in.N)), op, ": argument '", name,
                "' must have shape ", on ? "(N,) with N of 'disp', or (0,) for no gradient" : "(0,) (term off)",
                ", got ", g.sizes());
    return g.to(disp.scalar_type());  // any stride (read by StridedVec)
  };
  in.grad_smoothness = check_grad("grad_smoothness", grad_smoothness, in.image.defined());
  in.grad_dsc = check_grad("grad_dsc", grad_dsc, in.prior.defined());
  check_arg(op, "stats", stats, {in.N, kNumSmoothnessStats}, "(N, 10) from articu::smoothness", disp, "disp");
  in.stats = stats.contiguous();
  return in;
}

Outputs empty_smoothness_outputs(const SmoothnessInputs& in) {
  const auto opt = in.disp.options();
  auto stats = at::zeros({in.N, kNumSmoothnessStats}, opt);
  stats.select(1, kStatScale).fill_(kSmoothnessMeanEps);
  stats.select(1, kStatPriorSpread).fill_(1.0);
  return {at::zeros({in.image.defined() ? in.N : 0}, opt), at::zeros({in.prior.defined() ? in.N : 0}, opt), stats};
}

}  // namespace detail

Outputs smoothness(const at::Tensor& disp, const OptTensor& image, const OptTensor& prior_disp, double edge_scale) {
  return call_forward(disp, image, prior_disp, edge_scale);
}

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "smoothness(Tensor disp, Tensor? image, Tensor? prior_disp=None, float edge_scale=1.0) "
      "-> (Tensor smoothness, Tensor dsc, Tensor stats)");
  m.def(
      "_smoothness_backward(Tensor grad_smoothness, Tensor grad_dsc, Tensor disp, Tensor? image, "
      "Tensor? prior_disp, Tensor stats, float edge_scale) -> Tensor grad_disp");
}

TORCH_LIBRARY_IMPL(articu, Autograd, m) { m.impl("smoothness", &articu::smoothness_autograd); }
