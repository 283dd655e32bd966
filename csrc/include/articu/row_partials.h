// Deterministic reduction of per-pixel parameter gradients (dL/dK, dL/dT):
// each image row writes its own partial sums into a (B, H, N) buffer, which
// is then summed over rows. No atomics, the same order on every run and on
// both backends.
#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/zeros.h>

namespace articu {

class RowPartials {
 public:
  RowPartials(int64_t B, int64_t H, int64_t n, at::TensorOptions options, bool enabled)
      : B_(B), n_(n), options_(options) {
    if (enabled) buffer_ = at::zeros({B, H, n}, options);
  }
  // nullptr when disabled: kernels then skip the parameter gradients.
  void* data() { return buffer_.defined() ? buffer_.data_ptr() : nullptr; }
  // Row sums (B, N); zeros when disabled.
  at::Tensor totals() const { return totals(0, n_); }
  // Row sums (B, count) of values first..first+count: a tensor of its own, so that
  // several op outputs can come from one buffer without copies.
  at::Tensor totals(int64_t first, int64_t count) const {
    return buffer_.defined() ? buffer_.narrow(2, first, count).sum(1) : at::zeros({B_, count}, options_);
  }

 private:
  int64_t B_, n_;
  at::TensorOptions options_;
  at::Tensor buffer_;
};

}  // namespace articu
