#pragma once
// Layer helpers shared by the models: parameters named as in PyTorch
// state_dicts, initialised as PyTorch's defaults, seeded per parameter name so
// that initial weights do not depend on the order layers are built in.
#include <cstdint>
#include <string>

#include "graph/graph.h"
#include "graph/ops/conv.h"

namespace clg::nn {

uint64_t param_seed(uint64_t seed, const std::string& name);

// nn.Linear(in, out): weight [out, in] and bias [out], both U(-1/sqrt(in), 1/sqrt(in)).
struct Linear {
  Tensor weight, bias;
  Tensor operator()(Tensor x) const;
};
Linear make_linear(Graph& g, const std::string& prefix, int64_t in, int64_t out, uint64_t seed, bool bias = true);
Tensor linear(Tensor x, const std::string& prefix, int64_t in, int64_t out, uint64_t seed, bool bias = true);

enum class ConvInit {
  TorchDefault,      // nn.Conv2d: kaiming_uniform(a=sqrt(5)), i.e. U(+-1/sqrt(fan_in)), bias likewise
  KaimingNormalOut,  // torchvision ResNet: N(0, sqrt(2 / fan_out)), no bias
};

struct Conv2d {
  Tensor weight, bias;
  int stride = 1, padding = 0;
  PaddingMode mode = PaddingMode::Zeros;
  Tensor operator()(Tensor x) const;
};
Conv2d make_conv2d(Graph& g, const std::string& prefix, int64_t in, int64_t out, int kernel, int stride, int padding,
                   bool bias, PaddingMode mode, ConvInit init, uint64_t seed);

}  // namespace clg::nn
