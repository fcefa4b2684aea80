#pragma once
// Pooling over NCHW tensors (graph/ops/pool.cpp, kernels/pool.cl). Output
// sizes use floor: (H + 2p - k) / s + 1, as PyTorch with ceil_mode=False.
#include "graph/graph.h"

namespace clg {

// F.max_pool2d(x, k, s, p): padding is -inf (never wins); the gradient goes to
// the first maximum of each window in row-major scan order, as PyTorch.
// Requires p <= k/2 (PyTorch's rule: no window lies wholly in the padding).
Tensor max_pool2d(Tensor x, int k = 3, int s = 2, int p = 1);

// F.avg_pool2d(x, k, s, p) with count_include_pad=True (divisor k*k). The
// SSIM pools are avg_pool2d(x, 3, 1, 0).
Tensor avg_pool2d(Tensor x, int k = 3, int s = 1, int p = 0);

// F.adaptive_avg_pool2d(x, 1): [N,C,H,W] -> [N,C,1,1], the mean over H and W.
Tensor global_avg_pool(Tensor x);

}  // namespace clg
