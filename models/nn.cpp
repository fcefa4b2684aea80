#include "models/nn.h"

#include <cmath>

#include "graph/ops.h"
#include "runtime/hash.h"

namespace clg::nn {

uint64_t param_seed(uint64_t seed, const std::string& name) { return fnv1a64(name) ^ (seed * 0x9e3779b97f4a7c15ull); }

Tensor linear(Tensor x, const std::string& prefix, int64_t in, int64_t out, uint64_t seed, bool bias) {
  Graph& g = x.graph();
  double bound = 1.0 / std::sqrt(static_cast<double>(in));
  std::string wname = prefix + ".weight", bname = prefix + ".bias";
  Tensor w = g.param(wname, {out, in}, Init::uniform(-bound, bound, param_seed(seed, wname)));
  Tensor b = bias ? g.param(bname, {out}, Init::uniform(-bound, bound, param_seed(seed, bname))) : Tensor();
  return clg::linear(x, w, b);
}

}  // namespace clg::nn
