// articu::normal_terms: schema, argument checks, C++ autograd, C++ API.
#include "articu/checks.h"
#include "articu/normal_terms_host.h"
#include "articu/ops.h"
#include "articu/row_partials.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/ne.h>
#include <ATen/ops/zeros.h>
#include <torch/autograd.h>
#include <torch/library.h>

namespace articu {
namespace {

constexpr const char* kOp = "articu::normal_terms";
using OptTensor = std::optional<at::Tensor>;
using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;
using Grads = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor>;
using detail::NormalTermsInputs;

bool given(const OptTensor& t) { return t.has_value() && t->defined(); }

Outputs call_forward(const at::Tensor& est, const OptTensor& prior, const OptTensor& nc_mask, const OptTensor& depth,
                     const OptTensor& K_inv, const OptTensor& ground, const OptTensor& h_gt) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::normal_terms", "")
                       .typed<Outputs(const at::Tensor&, const OptTensor&, const OptTensor&, const OptTensor&,
                                      const OptTensor&, const OptTensor&, const OptTensor&)>();
  return op.call(est, prior, nc_mask, depth, K_inv, ground, h_gt);
}

Grads call_backward(const at::Tensor& grad_nc, const at::Tensor& grad_ch, const at::Tensor& est, const OptTensor& prior,
                    const OptTensor& nc_mask, const OptTensor& depth, const OptTensor& K_inv, const OptTensor& ground,
                    const OptTensor& h_gt, bool need_prior_grad, bool need_param_grads) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::_normal_terms_backward", "")
          .typed<Grads(const at::Tensor&, const at::Tensor&, const at::Tensor&, const OptTensor&, const OptTensor&,
                       const OptTensor&, const OptTensor&, const OptTensor&, const OptTensor&, bool, bool)>();
  return op.call(grad_nc, grad_ch, est, prior, nc_mask, depth, K_inv, ground, h_gt, need_prior_grad, need_param_grads);
}

class NormalTermsFunction : public torch::autograd::Function<NormalTermsFunction> {
 public:
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx, const at::Tensor& est,
                                                const OptTensor& prior, const OptTensor& nc_mask,
                                                const OptTensor& depth, const OptTensor& K_inv, const OptTensor& ground,
                                                const OptTensor& h_gt) {
    at::AutoDispatchBelowADInplaceOrView guard;
    auto [nc, nc_valid, ch, ch_valid] = call_forward(est, prior, nc_mask, depth, K_inv, ground, h_gt);
    ctx->save_for_backward({est});
    const char* names[] = {"normals_prior", "nc_mask", "depth", "K_inv", "ground", "h_gt"};
    const OptTensor* optionals[] = {&prior, &nc_mask, &depth, &K_inv, &ground, &h_gt};
    for (int k = 0; k < 6; ++k) ctx->saved_data[names[k]] = *optionals[k];
    ctx->mark_non_differentiable({nc_valid, ch_valid});
    ctx->set_materialize_grads(false);  // no zero maps for a term without gradient
    return {nc, nc_valid, ch, ch_valid};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    torch::autograd::variable_list out(7);  // one per argument of forward
    const auto est = ctx->get_saved_variables()[0];
    const char* names[] = {"normals_prior", "nc_mask", "depth", "K_inv", "ground", "h_gt"};
    OptTensor opt[6];
    for (int k = 0; k < 6; ++k) opt[k] = ctx->saved_data[names[k]].toOptional<at::Tensor>();
    // needs_input_grad counts the tensors given (a None optional has no edge).
    int edge[7], next = 0;
    edge[0] = next++;
    for (int k = 0; k < 6; ++k) edge[k + 1] = given(opt[k]) ? next++ : -1;
    auto needs = [&](int arg) { return edge[arg] >= 0 && ctx->needs_input_grad(edge[arg]); };
    const bool need_params = needs(4) || needs(6);
    if (!(needs(0) || needs(1) || needs(3) || need_params)) return out;
    auto upstream = [&](const at::Tensor& g) { return g.defined() ? g : at::empty({0}, est.options()); };
    auto [g_est, g_prior, g_depth, g_K_inv, g_h_gt] =
        call_backward(upstream(grads[0]), upstream(grads[2]), est, opt[0], opt[1], opt[2], opt[3], opt[4], opt[5],
                      needs(1), need_params);
    if (needs(0)) out[0] = g_est;
    if (needs(1)) out[1] = g_prior;
    if (needs(3)) out[3] = g_depth;
    if (needs(4)) out[4] = g_K_inv;
    if (needs(6)) out[6] = g_h_gt;
    return out;
  }
};

Outputs normal_terms_autograd(const at::Tensor& est, const OptTensor& prior, const OptTensor& nc_mask,
                              const OptTensor& depth, const OptTensor& K_inv, const OptTensor& ground,
                              const OptTensor& h_gt) {
  auto out = NormalTermsFunction::apply(est, prior, nc_mask, depth, K_inv, ground, h_gt);
  return {out[0], out[1], out[2], out[3]};
}

// A mask (N, 1, H, W) of any dtype, nonzero = set, as a contiguous bool tensor.
at::Tensor bool_mask(const char* name, const at::Tensor& mask, const at::Tensor& like) {
  TORCH_CHECK(mask.dim() == 4 && mask.size(0) == like.size(0) && mask.size(1) == 1 && mask.size(2) == like.size(2) &&
                  mask.size(3) == like.size(3),
              kOp, ": argument '", name, "' must have shape (N, 1, H, W) with N, H, W of 'normals_est', got ",
              mask.sizes());
  TORCH_CHECK(mask.device() == like.device(), kOp, ": argument '", name, "' must be on device ", like.device(),
              " like 'normals_est', got ", mask.device());
  return mask.scalar_type() == at::kBool ? mask.contiguous() : at::ne(mask, 0).contiguous();
}

}  // namespace

namespace detail {

NormalTermsInputs normal_terms_inputs(const at::Tensor& est, const OptTensor& prior, const OptTensor& nc_mask,
                                      const OptTensor& depth, const OptTensor& K_inv, const OptTensor& ground,
                                      const OptTensor& h_gt) {
  TORCH_CHECK(est.defined() && est.dim() == 4 && est.size(1) == 3, kOp,
              ": argument 'normals_est' must have shape (N, 3, H, W), got ",
              est.defined() ? c10::str(est.sizes()) : "undefined");
  check_floating(kOp, "normals_est", est, /*allow_reduced_precision=*/false);
  check_index_range(kOp, est);
  const int64_t N = est.size(0), H = est.size(2), W = est.size(3);
  NormalTermsInputs in;
  in.N = N, in.H = H, in.W = W;
  in.est = est.contiguous();
  in.nc = given(prior);
  const bool any_ch = given(depth) || given(K_inv) || given(ground) || given(h_gt);
  in.ch = given(depth) && given(K_inv) && given(ground) && given(h_gt);
  TORCH_CHECK(in.ch || !any_ch, kOp,
              ": the camera height term needs all of 'depth', 'K_inv', 'ground' and 'h_gt'; got only some");
  TORCH_CHECK(in.nc || in.ch, kOp,
              ": give 'normals_prior' (normal consistency), 'depth'/'K_inv'/'ground'/'h_gt' (camera height) or both");
  TORCH_CHECK(in.nc || !given(nc_mask), kOp, ": argument 'nc_mask' needs 'normals_prior'");
  if (in.nc) {
    check_arg(kOp, "normals_prior", *prior, {N, 3, H, W}, "(N, 3, H, W) like 'normals_est'", est, "normals_est");
    in.prior = prior->contiguous();
    if (given(nc_mask)) in.nc_mask = bool_mask("nc_mask", *nc_mask, est);
  }
  if (in.ch) {
    check_arg(kOp, "depth", *depth, {N, 1, H, W}, "(N, 1, H, W) with N, H, W of 'normals_est'", est, "normals_est");
    check_arg(kOp, "K_inv", *K_inv, {N, 3, 3}, "(N, 3, 3) with N of 'normals_est'", est, "normals_est");
    check_arg(kOp, "h_gt", *h_gt, {N}, "(N,) with N of 'normals_est'", est, "normals_est");
    in.depth = depth->contiguous();
    in.K_inv = K_inv->contiguous();
    in.h_gt = h_gt->contiguous();
    in.ground = bool_mask("ground", *ground, est);
  }
  return in;
}

NormalTermsInputs normal_terms_backward_inputs(const at::Tensor& grad_nc, const at::Tensor& grad_ch,
                                               const at::Tensor& est, const OptTensor& prior, const OptTensor& nc_mask,
                                               const OptTensor& depth, const OptTensor& K_inv, const OptTensor& ground,
                                               const OptTensor& h_gt) {
  auto in = normal_terms_inputs(est, prior, nc_mask, depth, K_inv, ground, h_gt);
  auto check_grad = [&](const char* name, const at::Tensor& g, bool on) {
    TORCH_CHECK(g.numel() == 0 || (on && g.sizes() == at::IntArrayRef({in.N, 1, in.H, in.W})),
                "articu::_normal_terms_backward: argument '", name,
                "' must be empty (no gradient) or (N, 1, H, W) for a term that is on, got ", g.sizes());
    return g.numel() == 0 ? at::Tensor() : g.to(est.scalar_type());  // any strides (read by StridedMap)
  };
  in.grad_nc = check_grad("grad_nc", grad_nc, in.nc);
  in.grad_ch = check_grad("grad_ch", grad_ch, in.ch);
  return in;
}

Outputs empty_normal_terms_outputs(const NormalTermsInputs& in) {
  const auto opt = in.est.options();
  auto map = [&](bool on, at::TensorOptions o) { return on ? at::empty({in.N, 1, in.H, in.W}, o) : at::empty({0}, o); };
  return {map(in.nc, opt), map(in.nc, opt.dtype(at::kBool)), map(in.ch, opt), map(in.ch, opt.dtype(at::kBool))};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> empty_normal_terms_grads(const NormalTermsInputs& in, bool prior) {
  const auto opt = in.est.options();
  return {at::empty({in.N, 3, in.H, in.W}, opt),
          in.nc && prior ? at::empty({in.N, 3, in.H, in.W}, opt) : at::empty({0}, opt),
          in.ch ? at::empty({in.N, 1, in.H, in.W}, opt) : at::empty({0}, opt)};
}

std::tuple<at::Tensor, at::Tensor> normal_terms_param_grads(const RowPartials& partials, bool ch,
                                                            const at::TensorOptions& options) {
  if (!ch) return {at::empty({0}, options), at::empty({0}, options)};
  const auto K_inv = partials.totals(0, 9), h_gt = partials.totals(9, 1);
  return {K_inv.view({K_inv.size(0), 3, 3}), h_gt.view({h_gt.size(0)})};
}

}  // namespace detail

Outputs normal_terms(const at::Tensor& est, const OptTensor& prior, const OptTensor& nc_mask, const OptTensor& depth,
                     const OptTensor& K_inv, const OptTensor& ground, const OptTensor& h_gt) {
  return call_forward(est, prior, nc_mask, depth, K_inv, ground, h_gt);
}

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "normal_terms(Tensor normals_est, Tensor? normals_prior=None, Tensor? nc_mask=None, Tensor? depth=None, "
      "Tensor? K_inv=None, Tensor? ground=None, Tensor? h_gt=None) "
      "-> (Tensor nc, Tensor nc_valid, Tensor ch, Tensor ch_valid)");
  m.def(
      "_normal_terms_backward(Tensor grad_nc, Tensor grad_ch, Tensor normals_est, Tensor? normals_prior, "
      "Tensor? nc_mask, Tensor? depth, Tensor? K_inv, Tensor? ground, Tensor? h_gt, bool need_prior_grad, "
      "bool need_param_grads) "
      "-> (Tensor grad_normals_est, Tensor grad_normals_prior, Tensor grad_depth, Tensor grad_K_inv, "
      "Tensor grad_h_gt)");
}

TORCH_LIBRARY_IMPL(articu, Autograd, m) { m.impl("normal_terms", &articu::normal_terms_autograd); }
