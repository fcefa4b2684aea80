#pragma once
// Monodepth2's depth decoder (spec 1.4): disparity (sigmoid) at 4 scales.
#include <array>
#include <string>
#include <vector>

#include "models/nn.h"

namespace clg::models {

struct DepthDecoder {
  static constexpr std::array<int64_t, 5> kDecChannels = {16, 32, 64, 128, 256};
  std::array<std::array<nn::Conv2d, 2>, 5> upconv;  // [i][j], Monodepth2's ("upconv", i, j)
  std::array<nn::Conv2d, 4> dispconv;
  // features f0..f4 of the encoder -> {disp_0, disp_1, disp_2, disp_3}, disp_s at H/2^s.
  std::vector<Tensor> operator()(const std::vector<Tensor>& features) const;
};

// Parameters decoder.N.conv.conv.{weight,bias} for the upconvs and
// decoder.N.conv.{weight,bias} for the dispconvs, N in Monodepth2's order:
// upconv(4,0), upconv(4,1), ..., upconv(0,1), dispconv(0..3).
DepthDecoder make_depth_decoder(Graph& g, const std::string& prefix, const std::array<int64_t, 5>& enc_channels,
                                uint64_t seed);

}  // namespace clg::models
