#pragma once
// MonoIndoor++'s transformer-based scale regressor with the probabilistic
// head (spec 2.3, exact form 2.8): one global depth scale per image from the
// depth encoder's last feature map.
#include <array>
#include <string>
#include <vector>

#include "graph/ops/attention.h"
#include "graph/ops/norm.h"
#include "models/nn.h"

namespace clg::models {

struct ScaleRegressorOptions {
  bool attention = true;       // ablation: the self-attention block
  bool probabilistic = true;   // ablation: soft-argmin over bins; off = softplus regression
  double d_max = 10;           // [DECISION] 10 indoors, 20 for EuRoC
  int64_t bins = 11;           // [DECISION] bins 0, 1, ..., d_max
  int heads = 1;               // [DECISION]
  int64_t key_dim = 64;        // [DECISION] D/8
  bool scale_logits = false;   // [DECISION] no 1/sqrt(dk)
  double dropout = 0.5;
  double min_scale_fraction = 0.05;  // [DECISION] S >= 0.05 d_max
};

struct ScaleRegressor {
  ScaleRegressorOptions opts;
  AttentionParams attention;
  struct ResBlock {
    nn::Conv2d conv1, conv2;
    BatchNorm2d bn1, bn2;
  };
  std::array<ResBlock, 2> blocks;
  nn::Linear fc1, fc2, fc3;
  // f4 [N,512,h,w] -> S [N,1,1,1]
  Tensor operator()(Tensor f4, bool training, uint64_t dropout_seed) const;
};

// Parameters <prefix>.attention.*, <prefix>.res.{0,1}.{conv1,bn1,conv2,bn2}.*,
// <prefix>.fc.{0,3,6}.{weight,bias} (an nn.Sequential of Linear, ReLU,
// Dropout, Linear, ReLU, Dropout, Linear).
ScaleRegressor make_scale_regressor(Graph& g, const std::string& prefix, int64_t channels, int64_t h_max,
                                    int64_t w_max, const ScaleRegressorOptions& opts, uint64_t seed);

// Whether a tensor is an attention's relative-position table
// (<prefix>.attention.rel_h or .rel_w): its row count, 2m - 1 for a map m
// cells long, follows the resolution the model was built for.
bool is_relative_position_table(const std::string& name);

// A relative-position table [rows, cols] (rows = 2m - 1) for a map of
// another length: [rows_out, cols], resampled linearly along the offsets
// with half-cell centres and clamped ends, as PyTorch's
// interpolate(mode="linear", align_corners=False) does and as vision
// transformers resize their tables for another input size. Offset o of the
// new map reads offset o (2m - 1) / (rows_out) of the old one: about the same
// fraction of the image, which is what a cell offset means once the image is
// resized to the network input.
std::vector<double> resample_relative_position_table(const std::vector<double>& table, int64_t rows, int64_t cols,
                                                     int64_t rows_out);

}  // namespace clg::models
