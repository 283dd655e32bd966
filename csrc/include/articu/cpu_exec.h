// The CPU's executor of the shared tile engines (photometric, consistency): one thread
// runs a tile's work items in order, so sync() has nothing to wait for; pose partials are
// plain sums.
#pragma once

#include "articu/photometric_loss.h"

namespace articu {

struct CpuExec {
  template <typename F>
  void for_each(int n, F&& f) const {
    for (int i = 0; i < n; ++i) f(i);
  }
  void sync() const {}
  int thread_rank() const { return 0; }
};

struct CpuPoseReduce {
  template <typename T>
  void operator()(const T (&acc)[photometric::kPoseGrads], T* out) const {
    for (int i = 0; i < photometric::kPoseGrads; ++i) out[i] += acc[i];
  }
};

}  // namespace articu
