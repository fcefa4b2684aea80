#pragma once
// Where a training step's device memory goes, part by part: the numbers
// behind `dump --summary` and the line `train` prints after compiling.
#include <nlohmann/json.hpp>
#include <string>

#include "graph/executor.h"
#include "graph/graph.h"
#include "graph/plan.h"

namespace clg {

struct MemoryBreakdown {
  double weights = 0;          // parameters
  double statistics = 0;       // other persistent state: BatchNorm's running statistics, counters
  double gradients = 0;        // the gradient arena
  double optimizer_state = 0;  // the optimizer's moments and buffers ("optimizer." state)
  double activations = 0;      // the planned activation arena
  double inputs = 0;           // inputs and constants
  // Memory kept between nodes (packed weights), after compiling: what it
  // adds to the device memory, and all of it (in the activation arena the
  // difference lies in bytes that no tensor uses while it lives).
  double packed = 0;
  double packed_all = 0;
  double workspace = 0;        // node-private scratch, shared over time; after compiling
  bool compiled = false;       // whether packed and workspace are known

  double total() const {
    return weights + statistics + gradients + optimizer_state + activations + inputs + packed + workspace;
  }
  nlohmann::json to_json() const;
  // One line: "weights 151.7 MiB, ..., total 3071.2 MiB".
  std::string to_text() const;
};

// From the graph and its memory plan; with the compiled step, its packed
// weights and workspace too.
MemoryBreakdown memory_breakdown(const Graph& g, const MemoryPlan& plan, const Executable* exe = nullptr);

}  // namespace clg
