#include "train/memory_report.h"

#include <cstdio>

namespace clg {

namespace {
constexpr double kMiB = 1024.0 * 1024.0;
constexpr const char* kOptimizerPrefix = "optimizer.";  // train/optimizer.cpp names its state so
}  // namespace

MemoryBreakdown memory_breakdown(const Graph& g, const MemoryPlan& plan, const Executable* exe) {
  MemoryBreakdown m;
  for (const TensorInfo& t : g.tensors()) {
    const double b = static_cast<double>(t.bytes());
    switch (t.kind) {
      case TensorKind::Param: m.weights += b; break;
      case TensorKind::State:
        (t.name.rfind(kOptimizerPrefix, 0) == 0 ? m.optimizer_state : m.statistics) += b;
        break;
      case TensorKind::Input:
      case TensorKind::Const: m.inputs += b; break;
      default: break;
    }
  }
  m.gradients = static_cast<double>(plan.grad_bytes);
  m.activations = static_cast<double>(plan.arena_bytes);
  if (exe) {
    m.compiled = true;
    m.packed = static_cast<double>(exe->kept_added_bytes());
    m.packed_all = static_cast<double>(exe->kept_bytes());
    m.workspace = static_cast<double>(exe->scratch_bytes());
  }
  return m;
}

nlohmann::json MemoryBreakdown::to_json() const {
  nlohmann::json j = {{"weights_bytes", weights},
                      {"statistics_bytes", statistics},
                      {"gradient_bytes", gradients},
                      {"optimizer_state_bytes", optimizer_state},
                      {"activation_bytes", activations},
                      {"input_bytes", inputs}};
  if (compiled) {
    j["packed_weight_bytes"] = packed;
    j["packed_weight_all_bytes"] = packed_all;
    j["workspace_bytes"] = workspace;
  }
  j["total_bytes"] = total();
  return j;
}

std::string MemoryBreakdown::to_text() const {
  char buf[512];
  std::snprintf(buf, sizeof buf,
                "weights %.1f MiB, BatchNorm statistics %.1f MiB, gradients %.1f MiB, optimizer state %.1f MiB, "
                "activations %.1f MiB, inputs %.1f MiB",
                weights / kMiB, statistics / kMiB, gradients / kMiB, optimizer_state / kMiB, activations / kMiB,
                inputs / kMiB);
  std::string s = buf;
  if (compiled) {
    std::snprintf(buf, sizeof buf,
                  ", packed weights %.1f MiB (of %.1f MiB, the rest between activations), workspace %.1f MiB",
                  packed / kMiB, packed_all / kMiB, workspace / kMiB);
    s += buf;
  } else {
    s += " (packed weights and workspace: known once compiled, as train reports them)";
  }
  std::snprintf(buf, sizeof buf, "; total %.1f MiB", total() / kMiB);
  return s + buf;
}

}  // namespace clg
