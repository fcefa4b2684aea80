#pragma once
// 2-D convolution and reflection padding (graph/ops/conv.cpp, kernels/conv.cl).
#include <cstdint>

#include "graph/graph.h"

namespace clg {

enum class PaddingMode { Zeros, Reflect };

// PyTorch's conv2d: x [N,C,H,W], weight [K,C,kh,kw], optional bias [K];
// output [N,K,Hout,Wout] with Hout = floor((H + 2*padding - kh)/stride) + 1.
// Reflect padding is that of ReflectionPad2d (needs padding < H and < W).
Tensor conv2d(Tensor x, Tensor weight, Tensor bias = {}, int stride = 1, int padding = 0,
              PaddingMode mode = PaddingMode::Zeros);

// PyTorch's ReflectionPad2d on the last two axes (any rank >= 2): pad < H, W.
Tensor reflect_pad2d(Tensor x, int pad);

}  // namespace clg
