// articu::photometric_loss: schema, argument checks, C++ autograd, C++ API.
#include "articu/checks.h"
#include "articu/ops.h"
#include "articu/photometric_host.h"

#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/autograd.h>
#include <torch/library.h>

namespace articu {
namespace {

constexpr const char* kOp = "articu::photometric_loss";
using Outputs = std::tuple<at::Tensor, at::Tensor, at::Tensor>;
using Grads = std::tuple<at::Tensor, at::Tensor>;

Outputs call_forward(const at::Tensor& target_images, const at::Tensor& target_depth, const at::Tensor& source_images,
                     const at::Tensor& contexts, const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                     const at::Tensor& K_tgt_inv, const at::Tensor& mvrc, const at::Tensor& groups,
                     const std::optional<at::Tensor>& target_mask, const std::optional<at::Tensor>& source_mask,
                     double eps, const std::optional<at::Tensor>& plan) {
  static auto op = c10::Dispatcher::singleton()
                       .findSchemaOrThrow("articu::photometric_loss", "")
                       .typed<Outputs(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                      const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                                      const at::Tensor&, const std::optional<at::Tensor>&,
                                      const std::optional<at::Tensor>&, double, const std::optional<at::Tensor>&)>();
  return op.call(target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                 target_mask, source_mask, eps, plan);
}

Grads call_backward(const at::Tensor& grad_loss, const at::Tensor& selection, const at::Tensor& target_images,
                    const at::Tensor& target_depth, const at::Tensor& source_images, const at::Tensor& contexts,
                    const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                    const at::Tensor& mvrc, const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
                    const std::optional<at::Tensor>& source_mask, double eps, const std::optional<at::Tensor>& plan) {
  static auto op =
      c10::Dispatcher::singleton()
          .findSchemaOrThrow("articu::_photometric_loss_backward", "")
          .typed<Grads(const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                       const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&, const at::Tensor&,
                       const at::Tensor&, const std::optional<at::Tensor>&, const std::optional<at::Tensor>&, double,
                       const std::optional<at::Tensor>&)>();
  return op.call(grad_loss, selection, target_images, target_depth, source_images, contexts, src_T_tgt, K_src,
                 K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, plan);
}

class PhotometricLossFunction : public torch::autograd::Function<PhotometricLossFunction> {
 public:
  static torch::autograd::variable_list forward(torch::autograd::AutogradContext* ctx, const at::Tensor& target_images,
                                                const at::Tensor& target_depth, const at::Tensor& source_images,
                                                const at::Tensor& contexts, const at::Tensor& src_T_tgt,
                                                const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                                const at::Tensor& mvrc, const at::Tensor& groups,
                                                const std::optional<at::Tensor>& target_mask,
                                                const std::optional<at::Tensor>& source_mask, double eps,
                                                const std::optional<at::Tensor>& plan) {
    const std::pair<const char*, const at::Tensor*> data_args[] = {{"target_images", &target_images},
                                                                   {"source_images", &source_images},
                                                                   {"K_src", &K_src},
                                                                   {"K_tgt_inv", &K_tgt_inv}};
    for (const auto& [name, t] : data_args)
      TORCH_CHECK(!t->requires_grad(), kOp, ": argument '", name,
                  "' requires grad, but images and intrinsics are data here (gradients flow to 'target_depth' "
                  "and 'src_T_tgt' only); pass it detached");
    at::AutoDispatchBelowADInplaceOrView guard;
    auto [loss, valid, selection] = call_forward(target_images, target_depth, source_images, contexts, src_T_tgt, K_src,
                                                 K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, plan);
    // The selection (argmin / valid count) replaces every warped image in backward.
    ctx->save_for_backward(
        {target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups, selection});
    // Optional masks are no autograd inputs: kept as plain values.
    ctx->saved_data["target_mask"] = target_mask;
    ctx->saved_data["source_mask"] = source_mask;
    ctx->saved_data["eps"] = eps;
    // The backward takes the same plan: it never reads the rows either.
    ctx->saved_data["plan"] = plan;
    ctx->mark_non_differentiable({valid, selection});
    return {loss, valid, selection};
  }

  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    torch::autograd::variable_list out(13);
    if (!grads[0].defined()) return out;
    const auto s = ctx->get_saved_variables();
    auto [grad_depth, grad_pose] =
        call_backward(grads[0], s[9], s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8],
                      ctx->saved_data["target_mask"].toOptional<at::Tensor>(),
                      ctx->saved_data["source_mask"].toOptional<at::Tensor>(), ctx->saved_data["eps"].toDouble(),
                      ctx->saved_data["plan"].toOptional<at::Tensor>());
    if (ctx->needs_input_grad(1)) out[1] = grad_depth;
    if (ctx->needs_input_grad(4)) out[4] = grad_pose;
    return out;
  }
};

Outputs photometric_loss_autograd(const at::Tensor& target_images, const at::Tensor& target_depth,
                                  const at::Tensor& source_images, const at::Tensor& contexts,
                                  const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                  const at::Tensor& mvrc, const at::Tensor& groups,
                                  const std::optional<at::Tensor>& target_mask,
                                  const std::optional<at::Tensor>& source_mask, double eps,
                                  const std::optional<at::Tensor>& plan) {
  auto out = PhotometricLossFunction::apply(target_images, target_depth, source_images, contexts, src_T_tgt, K_src,
                                            K_tgt_inv, mvrc, groups, target_mask, source_mask, eps, plan);
  return {out[0], out[1], out[2]};
}

}  // namespace

namespace detail {

PhotometricInputs photometric_inputs(const at::Tensor& target_images, const at::Tensor& target_depth,
                                     const at::Tensor& source_images, const at::Tensor& contexts,
                                     const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                     const at::Tensor& mvrc, const at::Tensor& groups,
                                     const std::optional<at::Tensor>& target_mask_opt,
                                     const std::optional<at::Tensor>& source_mask_opt, double eps,
                                     const std::optional<at::Tensor>& plan) {
  TORCH_CHECK(target_images.defined() && target_images.dim() == 4 && target_images.size(1) == 3, kOp,
              ": argument 'target_images' must have shape (N, 3, H, W), got ",
              target_images.defined() ? c10::str(target_images.sizes()) : "undefined");
  check_floating(kOp, "target_images", target_images, /*allow_reduced_precision=*/false);
  const int64_t N = target_images.size(0), H = target_images.size(2), W = target_images.size(3);
  TORCH_CHECK(H >= 2 && W >= 2, kOp, ": images must be at least 2x2 (the SSIM window is reflection-padded), got ", H,
              "x", W);
  check_arg(kOp, "target_depth", target_depth, {N, 1, H, W}, "(N, 1, H, W) like 'target_images'", target_images,
            "target_images");
  TORCH_CHECK(source_images.defined() && source_images.dim() == 4, kOp,
              ": argument 'source_images' must have shape (M, 3, H, W)");
  const int64_t M = source_images.size(0);
  check_arg(kOp, "source_images", source_images, {M, 3, H, W}, "(M, 3, H, W) with H, W of 'target_images'",
            target_images, "target_images");
  PhotometricInputs in;
  in.plan = context_plan_of(kOp, plan, contexts, mvrc, groups, N, M, target_images.device(), /*allow_automask=*/true);
  const int64_t C = in.plan.C, R = in.plan.R, G = in.plan.G;
  check_arg(kOp, "src_T_tgt", src_T_tgt, {C, 4, 4}, "(C, 4, 4), one per row of 'contexts'", target_images,
            "target_images");
  check_arg(kOp, "K_src", K_src, {C, 3, 3}, "(C, 3, 3), one per row of 'contexts'", target_images, "target_images");
  check_arg(kOp, "K_tgt_inv", K_tgt_inv, {C, 3, 3}, "(C, 3, 3), one per row of 'contexts'", target_images,
            "target_images");
  TORCH_CHECK(eps >= 0, kOp, ": argument 'eps' must be >= 0, got ", eps);
  check_index_range(kOp, source_images);
  check_index_range(kOp, target_images);

  auto to_mask = [&](const std::optional<at::Tensor>& m, const char* name, int64_t count, const char* count_name) {
    if (!m.has_value() || !m->defined()) return at::Tensor();
    check_context_mask(kOp, name, *m, count, count_name, count_name[0] == 'N' ? "target_images" : "source_images",
                       target_images);
    return m->ne(0).to(at::kByte).contiguous();
  };
  in.target_images = target_images.contiguous();
  in.target_depth = target_depth.contiguous();
  in.source_images = source_images.contiguous();
  in.src_T_tgt = src_T_tgt.contiguous();
  in.K_src = K_src.contiguous();
  in.K_tgt_inv = K_tgt_inv.contiguous();
  in.target_mask = to_mask(target_mask_opt, "target_mask", N, "N");
  in.source_mask = to_mask(source_mask_opt, "source_mask", M, "M");
  in.N = N;
  in.M = M;
  in.C = C;
  in.R = R;
  in.G = G;
  in.H = H;
  in.W = W;
  in.eps = eps;
  return in;
}

PhotometricInputs photometric_backward_inputs(const at::Tensor& grad_loss, const at::Tensor& selection,
                                              const at::Tensor& target_images, const at::Tensor& target_depth,
                                              const at::Tensor& source_images, const at::Tensor& contexts,
                                              const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                              const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                                              const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
                                              const std::optional<at::Tensor>& source_mask, double eps,
                                              const std::optional<at::Tensor>& plan) {
  auto in = photometric_inputs(target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc,
                               groups, target_mask, source_mask, eps, plan);
  TORCH_CHECK(grad_loss.sizes() == at::IntArrayRef({in.G, 1, in.H, in.W}), kOp,
              "_backward: 'grad_loss' must have shape (G, 1, H, W), got ", grad_loss.sizes());
  TORCH_CHECK(selection.sizes() == at::IntArrayRef({in.G, 1, in.H, in.W}) && selection.scalar_type() == at::kInt, kOp,
              "_backward: 'selection' must be int32 of shape (G, 1, H, W) (the forward's third output)");
  in.grad_loss = grad_loss.to(target_images.scalar_type()).contiguous();
  in.selection = selection.contiguous();
  return in;
}

}  // namespace detail

Outputs photometric_loss(const at::Tensor& target_images, const at::Tensor& target_depth,
                         const at::Tensor& source_images, const at::Tensor& contexts, const at::Tensor& src_T_tgt,
                         const at::Tensor& K_src, const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                         const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
                         const std::optional<at::Tensor>& source_mask, double eps,
                         const std::optional<at::Tensor>& plan) {
  return call_forward(target_images, target_depth, source_images, contexts, src_T_tgt, K_src, K_tgt_inv, mvrc, groups,
                      target_mask, source_mask, eps, plan);
}

}  // namespace articu

TORCH_LIBRARY_FRAGMENT(articu, m) {
  m.def(
      "photometric_loss(Tensor target_images, Tensor target_depth, Tensor source_images, Tensor contexts, "
      "Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, Tensor groups, Tensor? target_mask=None, "
      "Tensor? source_mask=None, float eps=1e-3, Tensor? plan=None) -> (Tensor loss, Tensor valid, Tensor selection)");
  m.def(
      "_photometric_loss_backward(Tensor grad_loss, Tensor selection, Tensor target_images, Tensor target_depth, "
      "Tensor source_images, Tensor contexts, Tensor src_T_tgt, Tensor K_src, Tensor K_tgt_inv, Tensor mvrc, "
      "Tensor groups, Tensor? target_mask=None, Tensor? source_mask=None, float eps=1e-3, Tensor? plan=None) "
      "-> (Tensor grad_target_depth, Tensor grad_src_T_tgt)");
}

TORCH_LIBRARY_IMPL(articu, Autograd, m) { m.impl("photometric_loss", &articu::photometric_loss_autograd); }
