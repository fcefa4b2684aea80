#pragma once
// ResNet-18 in torchvision's layout (conv1, bn1, layer1..layer4 of two
// BasicBlocks each, with downsample on the first block of layers 2-4),
// without the classifier: Monodepth2's encoder (spec 1.2, 1.3).
#include <array>
#include <string>
#include <vector>

#include "graph/ops/norm.h"
#include "models/nn.h"

namespace clg::models {

// Batch norm over a batch that stacks `groups` independent calls along the
// batch axis: each group is normalised with its own statistics (and updates
// the running statistics in turn), exactly as separate calls would, so that
// the convolutions between can run on the whole batch at once.
Tensor grouped_batch_norm(const BatchNorm2d& bn, Tensor x, int groups, bool training);

struct BasicBlock {
  nn::Conv2d conv1, conv2, downsample;
  BatchNorm2d bn1, bn2, downsample_bn;
  bool has_downsample = false;
  Tensor operator()(Tensor x, bool training, int groups = 1) const;
};

struct ResNet18 {
  nn::Conv2d conv1;
  BatchNorm2d bn1;
  std::array<BasicBlock, 8> blocks;  // layer1.0, layer1.1, ..., layer4.1
  int64_t in_channels = 3;
  static constexpr std::array<int64_t, 5> kChannels = {64, 64, 128, 256, 512};
  // Features f0..f4 (spec 1.2 table). The input is used as given: callers
  // apply the (x - 0.45) / 0.225 normalisation.
  // With groups > 1, x stacks that many independent inputs along the batch
  // axis (see grouped_batch_norm).
  std::vector<Tensor> operator()(Tensor x, bool training, int groups = 1) const;
};

// Parameters are named <prefix>.conv1.weight, <prefix>.bn1.*,
// <prefix>.layerL.B.{conv1,bn1,conv2,bn2,downsample.0,downsample.1}.*,
// exactly the keys of a torchvision resnet18 state_dict under the prefix.
ResNet18 make_resnet18(Graph& g, const std::string& prefix, int64_t in_channels, uint64_t seed);

}  // namespace clg::models
