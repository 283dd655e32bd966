// The articu op library: its build info op. Each op's schema lives in its own
// csrc/<op>.cpp as a TORCH_LIBRARY_FRAGMENT.
#include "articu/ops.h"

#include <torch/headeronly/version.h>
#include <torch/library.h>

#ifdef ARTICU_WITH_CUDA
#include <cuda_runtime_api.h>
#endif

namespace articu {

std::string build_info() {
  std::string info = "torch=" + std::to_string(TORCH_VERSION_MAJOR) + "." + std::to_string(TORCH_VERSION_MINOR) + "." +
                     std::to_string(TORCH_VERSION_PATCH);
#ifdef ARTICU_WITH_CUDA
  info += ";cuda=" + std::to_string(CUDART_VERSION / 1000) + "." + std::to_string((CUDART_VERSION % 1000) / 10);
#else
  info += ";cuda=none";
#endif
  return info;
}

}  // namespace articu

TORCH_LIBRARY(articu, m) {
  m.def("_build_info() -> str", [] { return articu::build_info(); });
}
