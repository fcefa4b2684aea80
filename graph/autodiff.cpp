#include "graph/autodiff.h"

#include <memory>

#include "graph/op.h"
#include "graph/ops.h"

namespace clg {

Tensor Gradients::operator[](Tensor p) const {
  auto it = of_param.find(p.id());
  return it == of_param.end() ? Tensor() : it->second;
}

namespace {

// Which tensors lie on a path from a wanted tensor (only their producers need
// gradients).
std::vector<char> reachable_from(const Graph& g, const std::vector<Tensor>& wrt) {
  std::vector<char> from_wrt(g.num_tensors(), 0);
  for (const auto& t : wrt) from_wrt[static_cast<size_t>(t.id())] = 1;
  for (const auto& n : g.nodes()) {
    if (!n.def->differentiable() || n.is_grad) continue;
    bool any = false;
    for (int in : n.inputs) any = any || from_wrt[static_cast<size_t>(in)];
    if (any)
      for (int o : n.outputs) from_wrt[static_cast<size_t>(o)] = 1;
  }
  return from_wrt;
}

// The reverse sweep's state: every tensor's gradient contributions, summed
// (sum_of) the first time the gradient is read.
class GradientSweep {
 public:
  GradientSweep(Graph& g, std::vector<char> from_wrt)
      : g_(g), from_wrt_(std::move(from_wrt)), contributions_(g.num_tensors()), total_(g.num_tensors()) {}

  void seed(Tensor loss) {
    Graph::Scope scope(g_, "grad");
    contributions_[static_cast<size_t>(loss.id())].push_back(ones_like(loss));
  }

  Tensor gradient(int id) {
    auto& parts = contributions_[static_cast<size_t>(id)];
    if (parts.empty()) return {};
    if (!total_[static_cast<size_t>(id)].valid()) total_[static_cast<size_t>(id)] = sum_of(parts);
    return total_[static_cast<size_t>(id)];
  }

  // Builds node nid's input gradients from its output gradients, where any
  // output has one and any input needs one.
  void visit(int nid) {
    const Node& n = g_.node(nid);
    if (n.is_grad || !n.def->differentiable()) return;
    std::vector<Tensor> gouts;
    bool any = false;
    for (int o : n.outputs) {
      Tensor go = from_wrt_[static_cast<size_t>(o)] ? gradient(o) : Tensor();
      any = any || go.valid();
      gouts.push_back(go);
    }
    if (!any) return;
    std::vector<bool> needs;
    bool need_any = false;
    for (int in : n.inputs) {
      bool need = from_wrt_[static_cast<size_t>(in)] != 0;
      needs.push_back(need);
      need_any = need_any || need;
    }
    if (!need_any) return;
    // Copy: the node reference may move when gradient nodes are appended.
    Node node_copy = n;
    add_contributions(node_copy, gouts, needs);
  }

 private:
  void add_contributions(const Node& node, const std::vector<Tensor>& gouts, const std::vector<bool>& needs) {
    GradContext ctx(g_, node, gouts, needs);
    // Gradient nodes are named after the forward node's scope, under grad/.
    std::vector<std::unique_ptr<Graph::Scope>> scopes;
    scopes.push_back(std::make_unique<Graph::Scope>(g_, "grad"));
    std::string path = node.label;
    for (size_t pos = path.find('/'); pos != std::string::npos; pos = path.find('/')) {
      scopes.push_back(std::make_unique<Graph::Scope>(g_, path.substr(0, pos)));
      path = path.substr(pos + 1);
    }
    std::vector<Tensor> gins = node.def->gradient(ctx);
    if (gins.size() != node.inputs.size())
      throw GraphError("gradient of op " + node.op + " (" + node.label + ") returned " + std::to_string(gins.size()) +
                       " tensors for " + std::to_string(node.inputs.size()) + " inputs");
    for (size_t i = 0; i < gins.size(); ++i) {
      if (!needs[i] || !gins[i].valid()) continue;
      const auto& in = g_.tensor(node.inputs[i]);
      if (gins[i].shape() != in.shape)
        throw GraphError("gradient of op " + node.op + " (" + node.label + ") for input " + std::to_string(i) +
                         " has shape " + shape_str(gins[i].shape()) + ", expected " + shape_str(in.shape));
      contributions_[static_cast<size_t>(node.inputs[i])].push_back(gins[i]);
    }
  }

  Graph& g_;
  std::vector<char> from_wrt_;
  std::vector<std::vector<Tensor>> contributions_;
  std::vector<Tensor> total_;
};

// A parameter gradient must own its memory in the gradient arena: a copy
// where it is a view, a persistent tensor or shared with another.
Tensor owned_parameter_gradient(Graph& g, Tensor gr, int param, std::vector<char>& claimed) {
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
  g.tensor_mut(gr.id()).grad_of = param;
  return gr;
}

}  // namespace

Gradients backward(Tensor loss, const std::vector<Tensor>& wrt_in) {
  Graph& g = loss.graph();
  if (loss.numel() != 1)
    throw GraphError("backward: the loss '" + loss.name() + "' must have one element, it has shape " +
                     shape_str(loss.shape()));
  std::vector<Tensor> wrt = wrt_in;
  if (wrt.empty()) wrt = g.params(true);
  std::vector<char> from_wrt = reachable_from(g, wrt);
  if (!from_wrt[static_cast<size_t>(loss.id())]) return {};

  g.set_building_gradient(true);
  struct Reset {
    Graph& g;
    ~Reset() { g.set_building_gradient(false); }
  } reset{g};
  GradientSweep sweep(g, std::move(from_wrt));
  sweep.seed(loss);
  for (int nid = g.tensor(loss.id()).producer; nid >= 0; --nid) sweep.visit(nid);

  Gradients out;
  std::vector<char> claimed(g.num_tensors() + 1024, 0);
  for (const auto& p : wrt) {
    Tensor gr = sweep.gradient(p.id());
    if (!gr.valid()) continue;
    if (g.tensor(p.id()).kind == TensorKind::Param) gr = owned_parameter_gradient(g, gr, p.id(), claimed);
    out.of_param[p.id()] = gr;
  }
  return out;
}

}  // namespace clg
