#include "train/optimizer.h"

#include <algorithm>
#include <cmath>

#include "graph/ops/optim.h"

namespace clg {

Optimizer::Optimizer(OptimizerConfig cfg) : cfg_(std::move(cfg)) {
  if (cfg_.kind != "adam" && cfg_.kind != "sgd")
    throw GraphError("unknown optimizer '" + cfg_.kind + "' (expected adam or sgd)");
  for (const auto& grp : cfg_.groups)
    if (grp.name.empty() || grp.prefixes.empty())
      throw GraphError("optimizer: a parameter group needs a name and at least one name prefix");
}

void Optimizer::build(Graph& g, const Gradients& grads) {
  bool adam = cfg_.kind == "adam";
  const int64_t hyper_size = static_cast<int64_t>(adam ? kAdamHyperSize : kSgdHyperSize);
  Tensor hyper = g.state(hyper_name_, {hyper_size}, Init::zeros());
  state_names_ = {hyper_name_};
  std::vector<Tensor> group_hyper;
  for (const auto& grp : cfg_.groups) {
    group_hyper.push_back(g.state(group_hyper_name(grp.name), {hyper_size}, Init::zeros()));
    state_names_.push_back(group_hyper_name(grp.name));
  }
  auto hyper_of = [&](const std::string& param) {
    for (size_t i = 0; i < cfg_.groups.size(); ++i)
      for (const auto& prefix : cfg_.groups[i].prefixes)
        if (param.compare(0, prefix.size(), prefix) == 0) return group_hyper[i];
    return hyper;
  };
  for (const auto& [pid, grad] : grads.of_param) {
    Tensor p(&g, pid);
    Tensor h = hyper_of(p.name());
    if (adam) {
      Tensor m = g.state("optimizer." + p.name() + ".exp_avg", p.shape(), Init::zeros());
      Tensor v = g.state("optimizer." + p.name() + ".exp_avg_sq", p.shape(), Init::zeros());
      adam_update(p, grad, m, v, h);
      state_names_.push_back(m.name());
      state_names_.push_back(v.name());
    } else {
      Tensor b = g.state("optimizer." + p.name() + ".momentum_buffer", p.shape(), Init::zeros());
      sgd_momentum_update(p, grad, b, h);
      state_names_.push_back(b.name());
    }
  }
}

void Optimizer::write_hyper(StateStore& store, const std::string& name, int64_t step, double lr) const {
  if (cfg_.kind == "adam") {
    double t = static_cast<double>(step);
    store.write(name, {lr, cfg_.beta1, cfg_.beta2, cfg_.eps, 1.0 - std::pow(cfg_.beta1, t), 1.0 - std::pow(cfg_.beta2, t),
                       cfg_.weight_decay});
  } else {
    store.write(name, {lr, cfg_.momentum, cfg_.weight_decay});
  }
}

void Optimizer::prepare_step(StateStore& store, int64_t step, double lr,
                             const std::map<std::string, double>& group_lr) const {
  if (step < 1) throw GraphError("optimizer steps count from 1, got " + std::to_string(step));
  write_hyper(store, hyper_name_, step, lr);
  for (const auto& [name, rate] : group_lr)
    if (std::none_of(cfg_.groups.begin(), cfg_.groups.end(), [&](const ParamGroup& grp) { return grp.name == name; }))
      throw GraphError("optimizer: no parameter group '" + name + "'");
  for (const auto& grp : cfg_.groups) {
    auto it = group_lr.find(grp.name);
    write_hyper(store, group_hyper_name(grp.name), step, it == group_lr.end() ? lr : it->second);
  }
}

}  // namespace clg
