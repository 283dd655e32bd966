// Host side of articu::photometric_loss: the checked inputs and their device views,
// shared by both backends.
#pragma once

#include "articu/context_plan_host.h"
#include "articu/photometric_loss.h"

#include <ATen/core/Tensor.h>

#include <optional>

namespace articu {
namespace detail {

struct PhotometricInputs {
  at::Tensor target_images, target_depth, source_images, src_T_tgt, K_src, K_tgt_inv;
  at::Tensor target_mask, source_mask;  // uint8 (N|M, 1, H, W) or undefined
  ContextPlan plan;
  at::Tensor grad_loss, selection;  // backward only
  int64_t N, M, C, R, G, H, W;
  double eps;
};
PhotometricInputs photometric_inputs(const at::Tensor& target_images, const at::Tensor& target_depth,
                                     const at::Tensor& source_images, const at::Tensor& contexts,
                                     const at::Tensor& src_T_tgt, const at::Tensor& K_src, const at::Tensor& K_tgt_inv,
                                     const at::Tensor& mvrc, const at::Tensor& groups,
                                     const std::optional<at::Tensor>& target_mask,
                                     const std::optional<at::Tensor>& source_mask, double eps,
                                     const std::optional<at::Tensor>& plan);
PhotometricInputs photometric_backward_inputs(const at::Tensor& grad_loss, const at::Tensor& selection,
                                              const at::Tensor& target_images, const at::Tensor& target_depth,
                                              const at::Tensor& source_images, const at::Tensor& contexts,
                                              const at::Tensor& src_T_tgt, const at::Tensor& K_src,
                                              const at::Tensor& K_tgt_inv, const at::Tensor& mvrc,
                                              const at::Tensor& groups, const std::optional<at::Tensor>& target_mask,
                                              const std::optional<at::Tensor>& source_mask, double eps,
                                              const std::optional<at::Tensor>& plan);

template <typename scalar_t>
photometric::Data<scalar_t> photometric_data(const PhotometricInputs& in) {
  return {in.target_images.data_ptr<scalar_t>(),
          in.target_depth.data_ptr<scalar_t>(),
          in.source_images.data_ptr<scalar_t>(),
          in.src_T_tgt.data_ptr<scalar_t>(),
          in.K_src.data_ptr<scalar_t>(),
          in.K_tgt_inv.data_ptr<scalar_t>(),
          in.target_mask.defined() ? in.target_mask.data_ptr<unsigned char>() : nullptr,
          in.source_mask.defined() ? in.source_mask.data_ptr<unsigned char>() : nullptr,
          static_cast<int>(in.H),
          static_cast<int>(in.W),
          static_cast<scalar_t>(in.eps)};
}

}  // namespace detail
}  // namespace articu
