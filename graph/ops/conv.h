#pragma once
// 2-D convolution and reflection padding (graph/ops/conv.cpp, kernels/conv.cl).
#include <nlohmann/json.hpp>

#include <cstdint>
#include <string>
#include <vector>

#include "graph/graph.h"

namespace clg {

class Runtime;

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
// As above, with rt's device's tuning (graph/tuning.h) applied as the ops
// apply it.
ConvAlgorithmChoice conv_algorithms(Runtime& rt, const Shape& x, const Shape& w, int stride, int padding,
                                    PaddingMode mode, DType t = DType::F32);

// One choice a pass of a convolution can run with, for the tuner
// (graph/tuner.h): the pass ("forward", "input_grad", "weight_grad"), the
// shape class its tuning entry is cached under, a name for tables, and the
// entry's choice ({"algorithm": ..., "fp": ...}).
struct ConvTuningCandidate {
  std::string pass, key, name;
  nlohmann::json choice;
  bool is_default = false;
};
// Each pass's default first, then every other algorithm possible for these
// shapes (a forward one only where it keeps the gather the graph is built
// with: graph/ops/conv.cpp, keeps_forward_layout), with each of
// conv_fwd_t's pixel tiles unless `quick`. CLGRAPH_CONV_ALGORITHMS, where
// set, leaves its algorithms only.
std::vector<ConvTuningCandidate> conv_tuning_candidates(const Shape& x, const Shape& w, int stride, int padding,
                                                        PaddingMode mode, DType t, bool quick);

// Every algorithm's name: what CLGRAPH_CONV_ALGORITHMS may force.
std::vector<std::string> conv_algorithm_names();

// PyTorch's ReflectionPad2d on the last two axes (any rank >= 2): pad < H, W.
Tensor reflect_pad2d(Tensor x, int pad);

}  // namespace clg
