#pragma once
// Layer helpers shared by the models: parameters named as in PyTorch
// state_dicts, initialised as PyTorch's defaults, seeded per parameter name so
// that initial weights do not depend on the order layers are built in.
#include <cstdint>
#include <string>

#include "graph/graph.h"

namespace clg::nn {

uint64_t param_seed(uint64_t seed, const std::string& name);

// nn.Linear(in, out): weight [out, in] and bias [out], both U(-1/sqrt(in), 1/sqrt(in)).
Tensor linear(Tensor x, const std::string& prefix, int64_t in, int64_t out, uint64_t seed, bool bias = true);

}  // namespace clg::nn
