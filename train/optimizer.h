#pragma once
// Device-side optimizers: one in-place update node per parameter, with the
// hyper-parameters in a small state buffer rewritten before each step.
#include <map>
#include <string>
#include <vector>

#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/graph.h"

namespace clg {

// Parameters whose names start with one of `prefixes` share a learning rate
// of their own (prepare_step's group_lr), e.g. a network held still while
// another finds its footing.
struct ParamGroup {
  std::string name;
  std::vector<std::string> prefixes;
};

struct OptimizerConfig {
  std::string kind = "adam";  // adam | sgd
  double lr = 1e-4;
  double beta1 = 0.9, beta2 = 0.999, eps = 1e-8;  // adam
  double momentum = 0.9;                          // sgd
  double weight_decay = 0.0;
  std::vector<ParamGroup> groups{};  // the rest of the parameters follow prepare_step's lr
};

class Optimizer {
 public:
  explicit Optimizer(OptimizerConfig cfg);
  // Adds the update nodes for every parameter that has a gradient.
  void build(Graph& g, const Gradients& grads);
  // Writes the hyper-parameters of step `step` (1-based) at learning rate lr;
  // a group named in group_lr takes its rate from there instead.
  void prepare_step(StateStore& store, int64_t step, double lr,
                    const std::map<std::string, double>& group_lr = {}) const;
  const OptimizerConfig& config() const { return cfg_; }
  // Names of the optimizer's state tensors (for checkpoints).
  const std::vector<std::string>& state_names() const { return state_names_; }

 private:
  OptimizerConfig cfg_;
  std::string hyper_name_ = "optimizer.hyper";
  std::string group_hyper_name(const std::string& group) const { return hyper_name_ + "." + group; }
  void write_hyper(StateStore& store, const std::string& name, int64_t step, double lr) const;
  std::vector<std::string> state_names_;
};

}  // namespace clg
