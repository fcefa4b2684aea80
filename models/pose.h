#pragma once
// Monodepth2's pose decoder (spec 1.6) and the pose encoder input (spec 1.3,
// 2.5).
#include <string>

#include "models/nn.h"

namespace clg::models {

struct PoseDecoder {
  nn::Conv2d squeeze, pose0, pose1, pose2;
  struct Out {
    Tensor axisangle;    // [N,1,3], prediction 0 (the second one is computed and ignored, as Monodepth2)
    Tensor translation;  // [N,1,3]
  };
  Out operator()(Tensor f4) const;
};

// Parameters <prefix>.net.{0,1,2,3}.{weight,bias}: the keys of Monodepth2's
// pose.pth (squeeze, pose_0, pose_1, pose_2 in its ModuleList).
PoseDecoder make_pose_decoder(Graph& g, const std::string& prefix, int64_t in_channels, uint64_t seed);

}  // namespace clg::models
