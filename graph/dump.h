#pragma once
// Graph dumps: DOT for pictures (dot -Tsvg) and JSON for tools.
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "graph/graph.h"
#include "graph/plan.h"

namespace clg {

struct DumpOptions {
  bool include_gradients = true;  // false: forward nodes only
  bool cluster_scopes = true;     // DOT: one box per top-level scope
};

// The nodes a dump shows: all, or only those not created by autodiff.
std::vector<int> dump_nodes(const Graph& g, const DumpOptions& opts);

std::string to_dot(const Graph& g, const DumpOptions& opts = {});
// With a plan, every tensor gets its buffer assignment and the totals the
// planned peak; `outputs` are the tensors kept alive to the end.
nlohmann::json to_json(const Graph& g, const DumpOptions& opts = {}, const MemoryPlan* plan = nullptr);

}  // namespace clg
