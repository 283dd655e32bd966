// Reads of a tensor by its strides, for upstream gradients: the gradient of a sum
// or mean arrives expanded (stride 0), and reading it in place saves a copy.
#pragma once

#include "articu/geometry.h"

#include <ATen/core/Tensor.h>

#include <cstdint>

namespace articu {

// An (N, 1, H, W) map; `data` nullptr when absent (a zero gradient).
template <typename T>
struct StridedMap {
  const T* data;
  int64_t sN, sH, sW;
  ARTICU_HD T at(int64_t b, int64_t v, int64_t u) const { return data[b * sN + v * sH + u * sW]; }
  ARTICU_HD explicit operator bool() const { return data != nullptr; }
};

// An (N,) vector; `data` nullptr when absent (zero).
template <typename T>
struct StridedVec {
  const T* data;
  int64_t s;
  ARTICU_HD T at(int64_t b) const { return data ? data[b * s] : T(0); }
};

// Host side: the views of a tensor (undefined or empty: absent).
template <typename T>
StridedMap<T> strided_map(const at::Tensor& t) {
  if (!t.defined() || t.numel() == 0) return {nullptr, 0, 0, 0};
  return {t.data_ptr<T>(), t.stride(0), t.stride(2), t.stride(3)};
}
template <typename T>
StridedVec<T> strided_vec(const at::Tensor& t) {
  if (!t.defined() || t.numel() == 0) return {nullptr, 0};
  return {t.data_ptr<T>(), t.stride(0)};
}
}  // namespace articu
