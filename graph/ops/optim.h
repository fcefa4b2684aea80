#pragma once
#include "graph/graph.h"

namespace clg {
// Layout of the hyper-parameter buffers read by kernels/optim.cl.
constexpr size_t kAdamHyperSize = 7;  // lr, beta1, beta2, eps, 1-beta1^t, 1-beta2^t, weight_decay
constexpr size_t kSgdHyperSize = 3;   // lr, momentum, weight_decay

// In-place updates of a parameter and its optimizer state.
void adam_update(Tensor param, Tensor grad, Tensor m, Tensor v, Tensor hyper);
void sgd_momentum_update(Tensor param, Tensor grad, Tensor momentum_buffer, Tensor hyper);
}  // namespace clg
