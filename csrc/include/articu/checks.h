// Host-side argument validation shared by every op: errors name the op, the
// argument and the expected shape / dtype / device.
#pragma once

#include <ATen/core/Tensor.h>
#include <c10/util/Exception.h>

#include <initializer_list>
#include <string>

namespace articu {

// `t` must have `shape.size()` dims with the given sizes (-1 = any), the
// dtype and device of `like`. `shape_names` is the human form, e.g. "(B, 3, 3)".
inline void check_arg(const char* op, const char* name, const at::Tensor& t, std::initializer_list<int64_t> shape,
                      const char* shape_names, const at::Tensor& like, const char* like_name) {
  TORCH_CHECK(t.defined(), op, ": argument '", name, "' is undefined; expected a tensor of shape ", shape_names);
  bool ok = t.dim() == static_cast<int64_t>(shape.size());
  if (ok) {
    int64_t i = 0;
    for (int64_t s : shape) {  // s < 0: any size; the index advances either way
      ok = ok && (s < 0 || t.size(i) == s);
      ++i;
    }
  }
  TORCH_CHECK(ok, op, ": argument '", name, "' must have shape ", shape_names, ", got ", t.sizes());
  TORCH_CHECK(t.scalar_type() == like.scalar_type(), op, ": argument '", name, "' must have dtype ", like.scalar_type(),
              " like '", like_name, "', got ", t.scalar_type());
  TORCH_CHECK(t.device() == like.device(), op, ": argument '", name, "' must be on device ", like.device(), " like '",
              like_name, "', got ", t.device());
}

inline void check_floating(const char* op, const char* name, const at::Tensor& t, bool allow_reduced_precision) {
  const auto st = t.scalar_type();
  const bool ok =
      st == at::kFloat || st == at::kDouble || (allow_reduced_precision && (st == at::kHalf || st == at::kBFloat16));
  TORCH_CHECK(ok, op, ": argument '", name, "' must be ",
              allow_reduced_precision ? "float32, float64, float16 or bfloat16" : "float32 or float64", ", got ", st);
}

// Kernels index with int: keep every image plane and the batch within range.
inline void check_index_range(const char* op, const at::Tensor& t) {
  TORCH_CHECK(t.numel() < (int64_t(1) << 31), op, ": tensors over 2^31 elements are not supported");
}

}  // namespace articu
