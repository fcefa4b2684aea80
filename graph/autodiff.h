#pragma once
// Reverse-mode automatic differentiation: gradients are built as more graph.
#include <map>
#include <vector>

#include "graph/graph.h"

namespace clg {

struct Gradients {
  // Parameter tensor id -> its gradient tensor (bound to the gradient arena).
  std::map<int, Tensor> of_param;
  Tensor operator[](Tensor p) const;
};

// Adds gradient nodes of a scalar `loss` with respect to every trainable
// parameter it depends on (or the listed tensors). Contributions of tensors
// that fan out are summed; branches needing no gradient are skipped. Listed
// tensors that are not parameters (inputs, intermediates) are returned too,
// but only parameter gradients are bound to the gradient arena.
Gradients backward(Tensor loss, const std::vector<Tensor>& wrt = {});

}  // namespace clg
