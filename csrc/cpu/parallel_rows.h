// Grain for at::parallel_for over image rows: enough pixels per task that
// scheduling stays cheap, independent of the thread count.
#pragma once

#include <algorithm>
#include <cstdint>

namespace articu {
inline int64_t row_grain(int64_t width) { return std::max<int64_t>(1, 16384 / std::max<int64_t>(width, 1)); }
}  // namespace articu
