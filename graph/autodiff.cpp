#include "graph/autodiff.h"

#include <memory>

#include "graph/op.h"
#include "graph/ops.h"

namespace clg {

Tensor Gradients::operator[](Tensor p) const {
  auto it = of_param.find(p.id());
  return it == of_param.end() ? Tensor() : it->second;
}

Gradients backward(Tensor loss, const std::vector<Tensor>& wrt_in) {
  Graph& g = loss.graph();
  if (loss.numel() != 1)
    throw GraphError("backward: the loss '" + loss.name() + "' must have one element, it has shape " +
                     shape_str(loss.shape()));
  std::vector<Tensor> wrt = wrt_in;
  if (wrt.empty()) wrt = g.params(true);

  // Only nodes on a path from a wanted tensor to the loss need gradients.
  size_t nt = g.num_tensors();
  std::vector<char> from_wrt(nt, 0);
  for (const auto& t : wrt) from_wrt[static_cast<size_t>(t.id())] = 1;
  for (const auto& n : g.nodes()) {
    if (!n.def->differentiable() || n.is_grad) continue;
    bool any = false;
    for (int in : n.inputs) any = any || from_wrt[static_cast<size_t>(in)];
    if (any)
      for (int o : n.outputs) from_wrt[static_cast<size_t>(o)] = 1;
  }
  if (!from_wrt[static_cast<size_t>(loss.id())]) return {};

  std::vector<std::vector<Tensor>> contributions(nt);
  std::vector<Tensor> total(nt);
  g.set_building_gradient(true);
  struct Reset {
    Graph& g;
    ~Reset() { g.set_building_gradient(false); }
  } reset{g};

  auto gather = [&](int id) -> Tensor {
    auto& parts = contributions[static_cast<size_t>(id)];
    if (parts.empty()) return {};
    if (!total[static_cast<size_t>(id)].valid()) total[static_cast<size_t>(id)] = sum_of(parts);
    return total[static_cast<size_t>(id)];
  };

  {
    Graph::Scope scope(g, "grad");
    contributions[static_cast<size_t>(loss.id())].push_back(ones_like(loss));
  }
  int last_forward = g.tensor(loss.id()).producer;
  for (int nid = last_forward; nid >= 0; --nid) {
    const Node& n = g.node(nid);
    if (n.is_grad || !n.def->differentiable()) continue;
    std::vector<Tensor> gouts;
    bool any = false;
    for (int o : n.outputs) {
      Tensor go = from_wrt[static_cast<size_t>(o)] ? gather(o) : Tensor();
      any = any || go.valid();
      gouts.push_back(go);
    }
    if (!any) continue;
    std::vector<bool> needs;
    bool need_any = false;
    for (int in : n.inputs) {
      bool need = from_wrt[static_cast<size_t>(in)] != 0;
      needs.push_back(need);
      need_any = need_any || need;
    }
    if (!need_any) continue;
    // Copy: the node reference may move when gradient nodes are appended.
    Node node_copy = n;
    GradContext ctx(g, node_copy, gouts, needs);
    {
      // Gradient nodes are named after the forward node's scope, under grad/.
      std::vector<std::unique_ptr<Graph::Scope>> scopes;
      scopes.push_back(std::make_unique<Graph::Scope>(g, "grad"));
      std::string path = node_copy.label;
      for (size_t pos = path.find('/'); pos != std::string::npos; pos = path.find('/')) {
        scopes.push_back(std::make_unique<Graph::Scope>(g, path.substr(0, pos)));
        path = path.substr(pos + 1);
      }
      std::vector<Tensor> gins = node_copy.def->gradient(ctx);
      if (gins.size() != node_copy.inputs.size())
        throw GraphError("gradient of op " + node_copy.op + " (" + node_copy.label + ") returned " +
                         std::to_string(gins.size()) + " tensors for " + std::to_string(node_copy.inputs.size()) +
                         " inputs");
      for (size_t i = 0; i < gins.size(); ++i) {
        if (!needs[i] || !gins[i].valid()) continue;
        const auto& in = g.tensor(node_copy.inputs[i]);
        if (gins[i].shape() != in.shape)
          throw GraphError("gradient of op " + node_copy.op + " (" + node_copy.label + ") for input " +
                           std::to_string(i) + " has shape " + shape_str(gins[i].shape()) + ", expected " +
                           shape_str(in.shape));
        contributions[static_cast<size_t>(node_copy.inputs[i])].push_back(gins[i]);
      }
    }
  }

  Gradients out;
  std::vector<char> claimed(g.num_tensors() + 1024, 0);
  for (const auto& p : wrt) {
    Tensor gr = gather(p.id());
    if (!gr.valid()) continue;
    if (g.tensor(p.id()).kind == TensorKind::Param) {
      // A parameter gradient must own its memory in the gradient arena: copy
      // it when it is a view, a persistent tensor or shared with another.
      const auto& info = g.tensor(gr.id());
      bool is_view = info.producer >= 0 && g.node(info.producer).def->alias_input() >= 0;
      if (claimed.size() <= static_cast<size_t>(gr.id())) claimed.resize(static_cast<size_t>(gr.id()) * 2 + 1, 0);
      if (info.kind != TensorKind::Intermediate || is_view || claimed[static_cast<size_t>(gr.id())] ||
          info.grad_of >= 0) {
        Graph::Scope scope(g, "grad");
        gr = copy(gr);
      }
      if (claimed.size() <= static_cast<size_t>(gr.id())) claimed.resize(static_cast<size_t>(gr.id()) * 2 + 1, 0);
      claimed[static_cast<size_t>(gr.id())] = 1;
      g.tensor_mut(gr.id()).grad_of = p.id();
    }
    out.of_param[p.id()] = gr;
  }
  return out;
}

}  // namespace clg
