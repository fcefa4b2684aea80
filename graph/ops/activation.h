#pragma once
// Softmax, log-softmax and dropout (graph/ops/activation.cpp,
// kernels/activation.cl). relu/sigmoid/elu/softplus/tanh are elementwise ops
// in graph/ops.h.
#include <cstdint>

#include "graph/graph.h"

namespace clg {

// torch.softmax / torch.log_softmax over `axis` (negative counts from the
// end), computed with the row maximum subtracted.
Tensor softmax(Tensor x, int axis = -1);
Tensor log_softmax(Tensor x, int axis = -1);

// torch.nn.functional.dropout. Training: each element is zeroed with
// probability p (0 <= p < 1) and the others are scaled by 1/(1-p); the
// gradient uses the same mask. Evaluation: the identity (x is returned).
//
// The mask is a pure function of (seed, step, element index): a 32-bit
// integer hash computed in the kernel. `step` is a [1] tensor read on the
// device:
//  - a State tensor is advanced by 1 by the op after every run, so a recorded
//    step replays without host involvement and draws a new mask each run,
//    reproducibly from the state's initial value;
//  - an Input or Const is only read (the host controls the step).
// When `step` is empty, the graph-wide State "dropout_step" ([1], zero
// initialised) is used (created on first use); every dropout op advances it,
// so two dropouts in one graph never see the same (seed, step) pair even
// with equal seeds. In float graphs the counter is exact for 2^24 runs.
Tensor dropout(Tensor x, double p, bool training, uint64_t seed, Tensor step = {});

// The mask a training-mode dropout(x, p, true, seed, step) draws for element
// `index` at the given step value: 0 or 1/(1-p). The host-side twin of the
// kernel, for references and for reproducing a run.
double dropout_mask_value(double p, uint64_t seed, uint32_t step, uint32_t index);

}  // namespace clg
