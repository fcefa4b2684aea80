#include "models/pose.h"

#include "graph/ops.h"

namespace clg::models {

PoseDecoder::Out PoseDecoder::operator()(Tensor f4) const {
  Graph& g = f4.graph();
  Graph::Scope s(g, "pose_decoder");
  Tensor x = relu(squeeze(f4));
  x = relu(pose0(x));
  x = relu(pose1(x));
  x = pose2(x);
  int64_t n = x.dim(0);
  Tensor out = reshape(mean(x, {2, 3}) * 0.01, {n, 2, 1, 6});
  Tensor first = reshape(slice(out, 1, 0, 1), {n, 1, 6});
  return {slice(first, 2, 0, 3), slice(first, 2, 3, 6)};
}

PoseDecoder make_pose_decoder(Graph& g, const std::string& prefix, int64_t in_channels, uint64_t seed) {
  auto conv = [&](int i, int64_t in, int64_t out, int k, int pad) {
    return nn::make_conv2d(g, prefix + ".net." + std::to_string(i), in, out, k, 1, pad, true, PaddingMode::Zeros,
                           nn::ConvInit::TorchDefault, seed);
  };
  PoseDecoder d;
  d.squeeze = conv(0, in_channels, 256, 1, 0);
  d.pose0 = conv(1, 256, 256, 3, 1);
  d.pose1 = conv(2, 256, 256, 3, 1);
  d.pose2 = conv(3, 256, 12, 1, 0);
  return d;
}

}  // namespace clg::models
