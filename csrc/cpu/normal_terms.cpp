// CPU kernels of articu::normal_terms: at::parallel_for over image rows; the
// parameter gradients (K^-1, h_gt) go through per-row partials summed in row order.
#include "articu/normal_terms.h"
#include "articu/normal_terms_host.h"
#include "articu/row_partials.h"
#include "articu/strided.h"
#include "cpu/parallel_rows.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

namespace articu {
namespace {

using detail::NormalTermsInputs;

template <typename T>
struct NormalTermsData {
  const T *est, *prior, *depth, *K_inv, *h_gt;
  const bool *nc_mask, *ground;
};

template <typename T>
NormalTermsData<T> data_of(const NormalTermsInputs& in) {
  auto ptr = [](const at::Tensor& t) { return t.defined() ? t.data_ptr<T>() : nullptr; };
  auto mask = [](const at::Tensor& t) { return t.defined() ? t.data_ptr<bool>() : nullptr; };
  return {ptr(in.est), ptr(in.prior), ptr(in.depth), ptr(in.K_inv), ptr(in.h_gt), mask(in.nc_mask), mask(in.ground)};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normal_terms_cpu(
    const at::Tensor& est_in, const std::optional<at::Tensor>& prior_in, const std::optional<at::Tensor>& nc_mask_in,
    const std::optional<at::Tensor>& depth_in, const std::optional<at::Tensor>& K_inv_in,
    const std::optional<at::Tensor>& ground_in, const std::optional<at::Tensor>& h_gt_in) {
  const auto in = detail::normal_terms_inputs(est_in, prior_in, nc_mask_in, depth_in, K_inv_in, ground_in, h_gt_in);
  auto outputs = detail::empty_normal_terms_outputs(in);
  at::Tensor &nc = std::get<0>(outputs), &nc_valid = std::get<1>(outputs), &ch = std::get<2>(outputs),
             &ch_valid = std::get<3>(outputs);
  const int64_t H = in.H, W = in.W, plane = H * W;
  if (in.est.numel() == 0) return outputs;
  AT_DISPATCH_FLOATING_TYPES(in.est.scalar_type(), "normal_terms_cpu", [&] {
    using T = scalar_t;
    const auto x = data_of<T>(in);
    T* nc_out = in.nc ? nc.data_ptr<T>() : nullptr;
    T* ch_out = in.ch ? ch.data_ptr<T>() : nullptr;
    bool* nc_ok = in.nc ? nc_valid.data_ptr<bool>() : nullptr;
    bool* ch_ok = in.ch ? ch_valid.data_ptr<bool>() : nullptr;
    at::parallel_for(0, in.N * H, row_grain(W), [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / H;
        const int v = static_cast<int>(row % H);
        const T* est = x.est + b * 3 * plane;
        for (int u = 0; u < W; ++u) {
          const int64_t p = int64_t(v) * W + u, i = row * W + u;
          if (nc_out)
            nc_out[i] = target_nc_pixel(est, x.prior + b * 3 * plane, plane, p, !x.nc_mask || x.nc_mask[i], nc_ok[i]);
          if (ch_out)
            ch_out[i] = camera_height_pixel(x.depth + b * plane, est, x.K_inv + b * 9, plane, p, u, v, x.ground[i],
                                            x.h_gt[b], ch_ok[i]);
        }
      }
    });
  });
  return outputs;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> normal_terms_backward_cpu(
    const at::Tensor& grad_nc, const at::Tensor& grad_ch, const at::Tensor& est_in,
    const std::optional<at::Tensor>& prior_in, const std::optional<at::Tensor>& nc_mask_in,
    const std::optional<at::Tensor>& depth_in, const std::optional<at::Tensor>& K_inv_in,
    const std::optional<at::Tensor>& ground_in, const std::optional<at::Tensor>& h_gt_in, bool need_prior_grad,
    bool need_param_grads) {
  const auto in = detail::normal_terms_backward_inputs(grad_nc, grad_ch, est_in, prior_in, nc_mask_in, depth_in,
                                                       K_inv_in, ground_in, h_gt_in);
  auto grads = detail::empty_normal_terms_grads(in, need_prior_grad);
  at::Tensor &g_est = std::get<0>(grads), &g_prior = std::get<1>(grads), &g_depth = std::get<2>(grads);
  const int64_t N = in.N, H = in.H, W = in.W, plane = H * W;
  RowPartials partials(N, H, kNormalTermsParamGrads, in.est.options(),
                       need_param_grads && in.ch && in.grad_ch.defined() && in.est.numel() > 0);
  if (in.est.numel() > 0) {
    AT_DISPATCH_FLOATING_TYPES(in.est.scalar_type(), "normal_terms_backward_cpu", [&] {
      using T = scalar_t;
      const auto x = data_of<T>(in);
      const auto gnc = strided_map<T>(in.grad_nc), gch = strided_map<T>(in.grad_ch);
      T *ge = g_est.data_ptr<T>(), *gp = g_prior.numel() ? g_prior.data_ptr<T>() : nullptr,
        *gd = in.ch ? g_depth.data_ptr<T>() : nullptr;
      T* part = static_cast<T*>(partials.data());
      at::parallel_for(0, N * H, row_grain(W), [&](int64_t begin, int64_t end) {
        for (int64_t row = begin; row < end; ++row) {
          const int64_t b = row / H;
          const int v = static_cast<int>(row % H);
          const T* est = x.est + b * 3 * plane;
          T* acc = part ? part + row * kNormalTermsParamGrads : nullptr;
          for (int u = 0; u < W; ++u) {
            const int64_t p = int64_t(v) * W + u, i = row * W + u;
            NormalTermsGrads<T> g{};
            bool valid;
            if (gnc)
              target_nc_pixel(est, x.prior + b * 3 * plane, plane, p, !x.nc_mask || x.nc_mask[i], valid,
                              gnc.at(b, v, u), &g);
            if (gch)
              camera_height_pixel(x.depth + b * plane, est, x.K_inv + b * 9, plane, p, u, v, x.ground[i], x.h_gt[b],
                                  valid, gch.at(b, v, u), &g);
            const int64_t e = b * 3 * plane + p;
            ge[e] = g.est.x, ge[e + plane] = g.est.y, ge[e + 2 * plane] = g.est.z;
            if (gp) gp[e] = g.prior.x, gp[e + plane] = g.prior.y, gp[e + 2 * plane] = g.prior.z;
            if (gd) gd[i] = g.depth;
            if (acc) {
              for (int k = 0; k < 9; ++k) acc[k] += g.K_inv[k];
              acc[9] += g.h_gt;
            }
          }
        }
      });
    });
  }
  auto [g_K_inv, g_h_gt] = detail::normal_terms_param_grads(partials, in.ch, in.est.options());
  return {g_est, g_prior, g_depth, g_K_inv, g_h_gt};
}

}  // namespace
}  // namespace articu

TORCH_LIBRARY_IMPL(articu, CPU, m) {
  m.impl("normal_terms", &articu::normal_terms_cpu);
  m.impl("_normal_terms_backward", &articu::normal_terms_backward_cpu);
}
