#include "models/nn.h"

#include <cmath>

#include "graph/ops.h"
#include "runtime/hash.h"

namespace clg::nn {

uint64_t param_seed(uint64_t seed, const std::string& name) { return fnv1a64(name) ^ (seed * 0x9e3779b97f4a7c15ull); }

Tensor Linear::operator()(Tensor x) const { return clg::linear(x, weight, bias); }

Linear make_linear(Graph& g, const std::string& prefix, int64_t in, int64_t out, uint64_t seed, bool bias) {
  double bound = 1.0 / std::sqrt(static_cast<double>(in));
  std::string wname = prefix + ".weight", bname = prefix + ".bias";
  Linear l;
  l.weight = g.param(wname, {out, in}, Init::uniform(-bound, bound, param_seed(seed, wname)));
  if (bias) l.bias = g.param(bname, {out}, Init::uniform(-bound, bound, param_seed(seed, bname)));
  return l;
}

Tensor linear(Tensor x, const std::string& prefix, int64_t in, int64_t out, uint64_t seed, bool bias) {
  return make_linear(x.graph(), prefix, in, out, seed, bias)(x);
}

Tensor Conv2d::operator()(Tensor x) const { return conv2d(x, weight, bias, stride, padding, mode); }

Conv2d make_conv2d(Graph& g, const std::string& prefix, int64_t in, int64_t out, int kernel, int stride, int padding,
                   bool bias, PaddingMode mode, ConvInit init, uint64_t seed) {
  Conv2d c;
  c.stride = stride;
  c.padding = padding;
  c.mode = mode;
  std::string wname = prefix + ".weight", bname = prefix + ".bias";
  double fan_in = static_cast<double>(in * kernel * kernel);
  double fan_out = static_cast<double>(out * kernel * kernel);
  Shape ws = {out, in, kernel, kernel};
  if (init == ConvInit::KaimingNormalOut) {
    c.weight = g.param(wname, ws, Init::normal(0.0, std::sqrt(2.0 / fan_out), param_seed(seed, wname)));
    if (bias) c.bias = g.param(bname, {out}, Init::zeros());
  } else {
    double bound = 1.0 / std::sqrt(fan_in);
    c.weight = g.param(wname, ws, Init::uniform(-bound, bound, param_seed(seed, wname)));
    if (bias) c.bias = g.param(bname, {out}, Init::uniform(-bound, bound, param_seed(seed, bname)));
  }
  return c;
}

}  // namespace clg::nn
