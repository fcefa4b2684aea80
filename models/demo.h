#pragma once
// The engine demo: a small MLP regressing a smooth 2-D function. It exercises
// matmul, broadcasting, activations, reductions, autodiff and the optimizer.
#include <cstdint>

#include "graph/graph.h"

namespace clg::models {

struct DemoNet {
  Tensor x;       // [batch, 2]
  Tensor target;  // [batch, 1]
  Tensor pred;    // [batch, 1]
  Tensor loss;    // [1], mean squared error
};

DemoNet build_demo_net(Graph& g, int64_t batch, int64_t hidden, uint64_t seed);

// The function the demo learns.
double demo_target(double x0, double x1);

}  // namespace clg::models
