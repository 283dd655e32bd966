// The group plan of a batch of context rows, shared by every context op (photometric,
// depth and normal consistency) and both backends: the (contexts, mvrc, groups) index
// rows flattened into CSR lists of one int32 buffer on the inputs' device. Built and
// checked on the host (articu/context_plan_host.h, csrc/context_plan.cpp), once per call
// or once for good by the articu::context_plan op.
//
// Buffer: a header of kPlanHeader words, then the kPlanArrays arrays in Plan's field
// order. Every context and MVRC row is a member of exactly one group and every group
// belongs to one target, so the array lengths, and with them the offsets and the total
// length, follow from C, R, G and N alone: the host forms the views of a prebuilt plan
// without reading it.
#pragma once

#include "articu/geometry.h"

namespace articu {
namespace context {

// Views into the buffer. A group member m >= 0 is context row m; m < 0 is MVRC row -(m + 1).
struct Plan {
  const int* group_offsets;   // (G + 1)
  const int* group_members;   // rows of each group, in order
  const int* group_target;    // (G)
  const int* group_reduce;    // (G) photometric::Reduce
  const int* group_automask;  // (G) 0/1, min groups only
  const int* group_padding;   // (G) photometric::Padding
  const int* target_offsets;  // (N + 1) groups of each target
  const int* target_groups;
  const int* ctx_target;  // (C)
  const int* ctx_source;  // (C)
  const int* mvrc_a;      // (R)
  const int* mvrc_b;      // (R)
};

// Number of arrays in the buffer, in Plan's field order.
constexpr int kPlanArrays = 12;

// The header words.
enum PlanHeader : int {
  kPlanLayout = 0,  // kPlanLayoutVersion
  kPlanContexts,    // C
  kPlanMvrc,        // R
  kPlanGroups,      // G
  kPlanTargets,     // N
  kPlanSources,     // M
  kPlanAutomask,    // 1: built allowing auto-mask groups (photometric only)
  kPlanLength,      // total words, header included
  kPlanHeader
};
constexpr int kPlanLayoutVersion = 1;

// Offsets of the arrays for C context rows, R MVRC rows, G groups and N targets; returns
// the buffer's length.
inline long plan_layout(long C, long R, long G, long N, long (&offsets)[kPlanArrays]) {
  const long lengths[kPlanArrays] = {G + 1, C + R, G, G, G, G, N + 1, G, C, C, R, R};
  long at = kPlanHeader;
  for (int f = 0; f < kPlanArrays; ++f) {
    offsets[f] = at;
    at += lengths[f];
  }
  return at;
}

ARTICU_HD Plan plan_from_buffer(const int* base, const long (&offsets)[kPlanArrays]) {
  return Plan{base + offsets[0], base + offsets[1], base + offsets[2],  base + offsets[3],
              base + offsets[4], base + offsets[5], base + offsets[6],  base + offsets[7],
              base + offsets[8], base + offsets[9], base + offsets[10], base + offsets[11]};
}

}  // namespace context
}  // namespace articu
