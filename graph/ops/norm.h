#pragma once
// Batch normalisation (graph/ops/norm.cpp, kernels/norm.cl).
#include <string>

#include "graph/graph.h"

namespace clg {

// torch.nn.functional.batch_norm on an NCHW tensor; weight, bias and the
// running statistics are [C].
// training: normalises with the batch mean and biased variance over (N,H,W)
//   and, when running_mean/running_var are given (State tensors), updates them
//   in place each run: r <- (1 - momentum) r + momentum * batch statistic,
//   with the UNBIASED batch variance for running_var. They may be left empty
//   (track_running_stats=False).
// evaluation: normalises with the running statistics (both required).
// Gradients flow to x, weight and bias (in training through the batch
// statistics), never to the running statistics.
Tensor batch_norm2d(Tensor x, Tensor weight, Tensor bias, Tensor running_mean, Tensor running_var, bool training,
                    double momentum = 0.1, double eps = 1e-5);

// The parameters and state of one nn.BatchNorm2d(C), named as in a PyTorch
// state_dict (<prefix>.weight, .bias, .running_mean, .running_var) and
// initialised as PyTorch does (1, 0, 0, 1).
struct BatchNorm2d {
  Tensor weight, bias, running_mean, running_var;
  double momentum = 0.1, eps = 1e-5;
  Tensor operator()(Tensor x, bool training) const {
    return batch_norm2d(x, weight, bias, running_mean, running_var, training, momentum, eps);
  }
};
BatchNorm2d make_batch_norm2d(Graph& g, const std::string& prefix, int64_t channels);

}  // namespace clg
