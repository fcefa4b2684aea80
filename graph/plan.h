#pragma once
// Schedule and memory plan of a graph.
#include <cstdint>
#include <set>
#include <vector>

#include "graph/graph.h"

namespace clg {

// The nodes to run, in order: every node that the outputs need, plus every
// node that updates persistent state (optimizer steps, running statistics),
// plus, with `gradients`, every parameter gradient (they feed optimizers and
// cross-process reductions that may live outside the graph).
std::vector<int> schedule_nodes(const Graph& g, const std::vector<int>& outputs, bool gradients = true);

// Memory that nodes keep between them outside any tensor (weights packed
// by the first conv that reads them, read by later ones), live from the
// first node that uses it to the last, in schedule steps.
struct ArenaExtra {
  size_t bytes = 0;
  int first = 0, last = 0;
};

struct MemoryPlan {
  // Per tensor id: byte offset in the activation arena, or -1 when the tensor
  // is not planned there (persistent, gradient arena, alias).
  std::vector<int64_t> arena_offset;
  // Per tensor id: byte offset in the parameter-gradient arena, or -1.
  std::vector<int64_t> grad_offset;
  // Per tensor id: the tensor whose memory it shares (itself when none).
  std::vector<int> alias_root;
  size_t arena_bytes = 0;   // planned peak of intermediates
  size_t naive_bytes = 0;   // sum of all planned intermediates, no reuse
  // The largest sum of the bytes of the arena's tensors live at one step:
  // no placement of these lifetimes needs less than this (arena_bytes is
  // at least this; what lies above it is fragmentation).
  size_t peak_live_bytes = 0;
  // Per extra (plan_memory's `extras`): its byte offset in the activation
  // arena, which grows by extra_bytes beyond arena_bytes to hold them.
  std::vector<int64_t> extra_offset;
  size_t extra_bytes = 0;
  size_t grad_bytes = 0;    // gradient arena size
  size_t alignment = 0;
  // Bytes of guard (a multiple of the alignment) before and after every
  // tensor of both arenas; 0 when the plan has none (plan_memory's guard).
  size_t guard_bytes = 0;
  int planned_tensors = 0;
  // b rounded up to the alignment.
  size_t aligned(size_t b) const { return (b + alignment - 1) / alignment * alignment; }
};

// Liveness-based offset assignment: tensors whose lifetimes overlap never
// share bytes; the rest reuse memory (largest first, lowest fitting offset).
// Outputs stay live to the end of the step. The extras are placed after
// the tensors, in the bytes that no tensor live at the same steps uses.
// guard > 0: every tensor of both arenas gets its own bytes (no reuse, so
// that nothing may legitimately write between tensors), with guard bytes,
// rounded up to the alignment, before the first and after each one.
MemoryPlan plan_memory(const Graph& g, const std::vector<int>& schedule, const std::vector<int>& outputs,
                       size_t alignment, bool reuse = true, size_t guard = 0,
                       const std::vector<ArenaExtra>& extras = {});

}  // namespace clg
