#pragma once
// The op case table: one entry per op variant, on awkward shapes (odd sizes,
// sizes of 1, no multiple of a vector width or tile), which
// tests/test_op_cases.cpp runs in every mode: against the plain C++
// reference (float), gradients against central differences (double),
// float against double, and a performance run (OpCasesPerfLong). Adding an
// op means adding its case here (docs/writing_ops.md).
#include <functional>
#include <ostream>
#include <string>
#include <vector>

#include "op_test_util.h"

namespace clg::test {

// The op's output from the inputs' values (each in the case's input order).
using ReferenceFn = std::function<std::vector<double>(const std::vector<std::vector<double>>& inputs)>;

struct OpCase {
  std::string name;  // unique, letters, digits and '_': the test's parameter
  std::string op;    // the registered op the case is for
  BuildFn build;
  std::vector<InputSpec> inputs;
  // Forward ops: the plain C++ result, against which the float build must
  // stay within reference_rtol (max_rel_error); empty where the op's
  // result is checked only through gradient and float-against-double.
  ReferenceFn reference;
  double reference_rtol = 3e-6;
  // Whether gradients flow from the output to the inputs; false for ops
  // that are not differentiable (masks, comparisons, optimizer updates).
  bool differentiable = true;
  GradCheckOptions grad = {1e-6, 1e-5, 1e-8, 12, 7};
  double f64_rtol = 1e-5;  // float against double, forward and gradients
  // The perf mode's inputs: sizes a model runs the op at, for the cases
  // whose builder takes any size; empty: the case's own inputs.
  std::vector<InputSpec> perf_inputs;
};

// The whole table, built once.
const std::vector<OpCase>& op_cases();
// gtest prints a case's parameter by its name and op.
void PrintTo(const OpCase& c, std::ostream* os);

}  // namespace clg::test
