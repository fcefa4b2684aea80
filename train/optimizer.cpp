#include "train/optimizer.h"

#include <cmath>

#include "graph/ops/optim.h"

namespace clg {

Optimizer::Optimizer(OptimizerConfig cfg) : cfg_(std::move(cfg)) {
  if (cfg_.kind != "adam" && cfg_.kind != "sgd")
    throw GraphError("unknown optimizer '" + cfg_.kind + "' (expected adam or sgd)");
}

void Optimizer::build(Graph& g, const Gradients& grads) {
  bool adam = cfg_.kind == "adam";
  Tensor hyper = g.state(hyper_name_, {static_cast<int64_t>(adam ? kAdamHyperSize : kSgdHyperSize)}, Init::zeros());
  state_names_ = {hyper_name_};
  for (const auto& [pid, grad] : grads.of_param) {
    Tensor p(&g, pid);
    if (adam) {
      Tensor m = g.state("optimizer." + p.name() + ".exp_avg", p.shape(), Init::zeros());
      Tensor v = g.state("optimizer." + p.name() + ".exp_avg_sq", p.shape(), Init::zeros());
      adam_update(p, grad, m, v, hyper);
      state_names_.push_back(m.name());
      state_names_.push_back(v.name());
    } else {
      Tensor b = g.state("optimizer." + p.name() + ".momentum_buffer", p.shape(), Init::zeros());
      sgd_momentum_update(p, grad, b, hyper);
      state_names_.push_back(b.name());
    }
  }
}

void Optimizer::prepare_step(StateStore& store, int64_t step, double lr) const {
  if (step < 1) throw GraphError("optimizer steps count from 1, got " + std::to_string(step));
  if (cfg_.kind == "adam") {
    double t = static_cast<double>(step);
    store.write(hyper_name_, {lr, cfg_.beta1, cfg_.beta2, cfg_.eps, 1.0 - std::pow(cfg_.beta1, t),
                              1.0 - std::pow(cfg_.beta2, t), cfg_.weight_decay});
  } else {
    store.write(hyper_name_, {lr, cfg_.momentum, cfg_.weight_decay});
  }
}

}  // namespace clg
