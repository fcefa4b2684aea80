#pragma once
// Spatial resampling and coordinate channels for NCHW tensors
// (graph/ops/resample.cpp, kernels/resample.cl).
#include <cstdint>

#include "graph/graph.h"

namespace clg {

// F.interpolate(x, scale_factor=f, mode="nearest") for an integer f >= 1.
Tensor upsample_nearest(Tensor x, int factor);
// The depth decoder's x2 nearest upsampling.
inline Tensor upsample_nearest2x(Tensor x) { return upsample_nearest(x, 2); }

// F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False): source
// coordinate (o + 0.5) * in/out - 0.5, negative values clamped to 0, upper
// tap clamped to the last pixel. Up- and down-sampling (no antialiasing).
Tensor resize_bilinear(Tensor x, int64_t height, int64_t width);

// CoordConv channels (spec 2.5): [N, 2, H, W], channel 0 the row index and
// channel 1 the column index, each scaled linearly to [-1, 1] (-1 on a size-1
// axis). Constant: no inputs, no gradient. dtype defaults to the graph's.
Tensor coord_channels(Graph& g, int64_t n, int64_t height, int64_t width);
Tensor coord_channels(Graph& g, int64_t n, int64_t height, int64_t width, DType dtype);

}  // namespace clg
