#include "models/demo.h"

#include <cmath>

#include "graph/ops.h"
#include "models/nn.h"

namespace clg::models {

double demo_target(double x0, double x1) { return std::sin(1.5 * x0) * std::cos(1.5 * x1); }

DemoNet build_demo_net(Graph& g, int64_t batch, int64_t hidden, uint64_t seed) {
  DemoNet net;
  net.x = g.input("x", {batch, 2});
  net.target = g.input("target", {batch, 1});
  Tensor h;
  {
    Graph::Scope s(g, "mlp");
    h = tanh(nn::linear(net.x, "mlp.0", 2, hidden, seed));
    h = tanh(nn::linear(h, "mlp.2", hidden, hidden, seed));
    net.pred = nn::linear(h, "mlp.4", hidden, 1, seed);
  }
  Graph::Scope s(g, "loss");
  net.loss = mean(square(sub(net.pred, net.target)));
  return net;
}

}  // namespace clg::models
