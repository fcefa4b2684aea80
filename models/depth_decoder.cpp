#include "models/depth_decoder.h"

#include "graph/ops.h"
#include "graph/ops/resample.h"

namespace clg::models {

std::vector<Tensor> DepthDecoder::operator()(const std::vector<Tensor>& f) const {
  Graph& g = f.at(4).graph();
  Graph::Scope s(g, "depth_decoder");
  Tensor x = f[4];
  std::vector<Tensor> disps(4);
  for (int i = 4; i >= 0; --i) {
    x = elu(upconv[static_cast<size_t>(i)][0](x));
    x = upsample_nearest2x(x);
    if (i > 0) x = concat({x, f[static_cast<size_t>(i - 1)]}, 1);
    x = elu(upconv[static_cast<size_t>(i)][1](x));
    if (i < 4) disps[static_cast<size_t>(i)] = sigmoid(dispconv[static_cast<size_t>(i)](x));
  }
  return disps;
}

DepthDecoder make_depth_decoder(Graph& g, const std::string& prefix, const std::array<int64_t, 5>& enc,
                                uint64_t seed) {
  DepthDecoder d;
  const auto& dec = DepthDecoder::kDecChannels;
  int index = 0;
  auto conv3x3 = [&](const std::string& name, int64_t in, int64_t out) {
    return nn::make_conv2d(g, name, in, out, 3, 1, 1, true, PaddingMode::Reflect, nn::ConvInit::TorchDefault, seed);
  };
  for (int i = 4; i >= 0; --i) {
    int64_t in0 = i == 4 ? enc[4] : dec[static_cast<size_t>(i + 1)];
    d.upconv[static_cast<size_t>(i)][0] =
        conv3x3(prefix + "." + std::to_string(index++) + ".conv.conv", in0, dec[static_cast<size_t>(i)]);
    int64_t in1 = dec[static_cast<size_t>(i)] + (i > 0 ? enc[static_cast<size_t>(i - 1)] : 0);
    d.upconv[static_cast<size_t>(i)][1] =
        conv3x3(prefix + "." + std::to_string(index++) + ".conv.conv", in1, dec[static_cast<size_t>(i)]);
  }
  for (int s = 0; s < 4; ++s)
    d.dispconv[static_cast<size_t>(s)] = conv3x3(prefix + "." + std::to_string(index++) + ".conv", dec[static_cast<size_t>(s)], 1);
  return d;
}

}  // namespace clg::models
