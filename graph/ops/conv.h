#pragma once
// 2-D convolution and reflection padding (graph/ops/conv.cpp, kernels/conv.cl).
#include <cstdint>
#include <string>
#include <vector>

#include "graph/graph.h"

namespace clg {

enum class PaddingMode { Zeros, Reflect };

// PyTorch's conv2d: x [N,C,H,W], weight [K,C,kh,kw], optional bias [K];
// output [N,K,Hout,Wout] with Hout = floor((H + 2*padding - kh)/stride) + 1.
// Reflect padding is that of ReflectionPad2d (needs padding < H and < W).
Tensor conv2d(Tensor x, Tensor weight, Tensor bias = {}, int stride = 1, int padding = 0,
              PaddingMode mode = PaddingMode::Zeros);

// The algorithm each pass of such a convolution runs (graph/ops/conv.cpp:
// kCoreAlgorithms, kInputGradAlgorithms, kWeightGradAlgorithms), with
// CLGRAPH_CONV_ALGORITHMS as it is set now.
struct ConvAlgorithmChoice {
  std::string forward, input_grad, weight_grad;
};
ConvAlgorithmChoice conv_algorithms(const Shape& x, const Shape& w, int stride, int padding, PaddingMode mode,
                                    DType t = DType::F32);
// Every algorithm's name: what CLGRAPH_CONV_ALGORITHMS may force.
std::vector<std::string> conv_algorithm_names();

// PyTorch's ReflectionPad2d on the last two axes (any rank >= 2): pad < H, W.
Tensor reflect_pad2d(Tensor x, int pad);

}  // namespace clg
