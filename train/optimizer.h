#pragma once
// Device-side optimizers: one in-place update node per parameter, with the
// hyper-parameters in a small state buffer rewritten before each step.
#include <string>

#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/graph.h"

namespace clg {

struct OptimizerConfig {
  std::string kind = "adam";  // adam | sgd
  double lr = 1e-4;
  double beta1 = 0.9, beta2 = 0.999, eps = 1e-8;  // adam
  double momentum = 0.9;                          // sgd
  double weight_decay = 0.0;
};

class Optimizer {
 public:
  explicit Optimizer(OptimizerConfig cfg);
  // Adds the update nodes for every parameter that has a gradient.
  void build(Graph& g, const Gradients& grads);
  // Writes the hyper-parameters of step `step` (1-based) at learning rate lr.
  void prepare_step(StateStore& store, int64_t step, double lr) const;
  const OptimizerConfig& config() const { return cfg_; }
  // Names of the optimizer's state tensors (for checkpoints).
  const std::vector<std::string>& state_names() const { return state_names_; }

 private:
  OptimizerConfig cfg_;
  std::string hyper_name_ = "optimizer.hyper";
  std::vector<std::string> state_names_;
};

}  // namespace clg
