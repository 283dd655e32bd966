// Host-side views of the photometric op's checked inputs, shared by both backends.
#pragma once

#include "articu/ops.h"
#include "articu/photometric_loss.h"

namespace articu {
namespace detail {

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
