#include "models/resnet.h"

#include "graph/ops.h"
#include "graph/ops/pool.h"

namespace clg::models {

Tensor grouped_batch_norm(const BatchNorm2d& bn, Tensor x, int groups, bool training) {
  if (groups <= 1 || !training) return bn(x, training);
  int64_t n = x.dim(0);
  if (n % groups) throw GraphError("grouped batch norm: batch " + std::to_string(n) + " is not divisible by " + std::to_string(groups));
  int64_t per = n / groups;
  std::vector<Tensor> parts;
  for (int gi = 0; gi < groups; ++gi) parts.push_back(bn(slice(x, 0, gi * per, (gi + 1) * per), training));
  return concat(parts, 0);
}

Tensor BasicBlock::operator()(Tensor x, bool training, int groups) const {
  Tensor out = relu(grouped_batch_norm(bn1, conv1(x), groups, training));
  out = grouped_batch_norm(bn2, conv2(out), groups, training);
  Tensor identity = has_downsample ? grouped_batch_norm(downsample_bn, downsample(x), groups, training) : x;
  return relu(out + identity);
}

std::vector<Tensor> ResNet18::operator()(Tensor x, bool training, int groups) const {
  Graph& g = x.graph();
  std::vector<Tensor> f;
  {
    Graph::Scope s(g, "stem");
    f.push_back(relu(grouped_batch_norm(bn1, conv1(x), groups, training)));
  }
  Tensor h = max_pool2d(f[0], 3, 2, 1);
  for (int layer = 0; layer < 4; ++layer) {
    Graph::Scope s(g, "layer" + std::to_string(layer + 1));
    h = blocks[static_cast<size_t>(2 * layer)](h, training, groups);
    h = blocks[static_cast<size_t>(2 * layer + 1)](h, training, groups);
    f.push_back(h);
  }
  return f;
}

ResNet18 make_resnet18(Graph& g, const std::string& prefix, int64_t in_channels, uint64_t seed) {
  using nn::ConvInit;
  ResNet18 r;
  r.in_channels = in_channels;
  r.conv1 = nn::make_conv2d(g, prefix + ".conv1", in_channels, 64, 7, 2, 3, false, PaddingMode::Zeros,
                            ConvInit::KaimingNormalOut, seed);
  r.bn1 = make_batch_norm2d(g, prefix + ".bn1", 64);
  int64_t in = 64;
  for (int layer = 0; layer < 4; ++layer) {
    int64_t out = ResNet18::kChannels[static_cast<size_t>(layer + 1)];
    for (int b = 0; b < 2; ++b) {
      std::string p = prefix + ".layer" + std::to_string(layer + 1) + "." + std::to_string(b);
      int stride = (layer > 0 && b == 0) ? 2 : 1;
      BasicBlock& blk = r.blocks[static_cast<size_t>(2 * layer + b)];
      blk.conv1 = nn::make_conv2d(g, p + ".conv1", in, out, 3, stride, 1, false, PaddingMode::Zeros,
                                  ConvInit::KaimingNormalOut, seed);
      blk.bn1 = make_batch_norm2d(g, p + ".bn1", out);
      blk.conv2 = nn::make_conv2d(g, p + ".conv2", out, out, 3, 1, 1, false, PaddingMode::Zeros,
                                  ConvInit::KaimingNormalOut, seed);
      blk.bn2 = make_batch_norm2d(g, p + ".bn2", out);
      if (stride != 1 || in != out) {
        blk.has_downsample = true;
        blk.downsample = nn::make_conv2d(g, p + ".downsample.0", in, out, 1, stride, 0, false, PaddingMode::Zeros,
                                         ConvInit::KaimingNormalOut, seed);
        blk.downsample_bn = make_batch_norm2d(g, p + ".downsample.1", out);
      }
      in = out;
    }
  }
  return r;
}

}  // namespace clg::models
