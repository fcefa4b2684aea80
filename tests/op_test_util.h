#pragma once
// Shared test harness: run a small graph, compare an op with a plain C++
// reference, check gradients against central finite differences in double
// precision, and check the float build against the double one.
#include <gtest/gtest.h>

#include <functional>
#include <random>
#include <string>
#include <vector>

#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/graph.h"
#include "graph/ops.h"
#include "runtime/runtime.h"

namespace clg::test {

// One runtime per test process (device from $CLGRAPH_DEVICE, else default).
Runtime& runtime();
bool device_has_fp64();
// Skips the calling test with a message when the device lacks fp64.
#define CLG_REQUIRE_FP64()                                                              \
  do {                                                                                  \
    if (!::clg::test::device_has_fp64()) GTEST_SKIP() << "device has no fp64 support"; \
  } while (0)

using BuildFn = std::function<Tensor(Graph&, const std::vector<Tensor>&)>;

// Guard bytes (CompileOptions::guard_bytes) of every executable that the
// helpers below compile: 0, the default, leaves the check off; the op case
// table (tests/test_op_cases.cpp) turns it on for all of its cases.
void set_guard_bytes(size_t bytes);
size_t guard_bytes();
// The options the helpers compile with: these outputs, the guard bytes.
CompileOptions test_compile_options(std::vector<Tensor> outputs);

struct InputSpec {
  Shape shape;
  double lo = -1.0, hi = 1.0;  // uniform range of the random values
};

std::vector<double> random_values(int64_t n, double lo, double hi, uint64_t seed);

// Builds the graph with inputs of the given shapes and dtype, runs it with
// the given values, and returns the output.
std::vector<double> run_op(DType dtype, const BuildFn& build, const std::vector<Shape>& shapes,
                           const std::vector<std::vector<double>>& values, Shape* out_shape = nullptr);

// Gradients of sum(out * w) with respect to each input, w random, compared
// with central differences (double precision). Checks up to max_checks
// elements per input, chosen at random.
struct GradCheckOptions {
  double eps = 1e-6;
  double rtol = 1e-5;
  double atol = 1e-7;
  int max_checks = 48;
  uint64_t seed = 7;
};
void expect_gradients_match(const BuildFn& build, const std::vector<InputSpec>& inputs,
                            const GradCheckOptions& opts = {});

// The float build of the graph agrees with the double one (relative to the
// largest magnitude of the double result), forward and gradients.
void expect_f32_matches_f64(const BuildFn& build, const std::vector<InputSpec>& inputs, double rtol = 1e-5,
                            bool check_gradients = true);

// The Python that runs the PyTorch reference and tools/ (Debian's python3-torch).
inline constexpr const char* kPython = "/usr/bin/python3";
// The repository root ($CLGRAPH_SOURCE_DIR, set by CTest).
std::string source_dir();
// Whether kPython can import torch and torchvision (checked once).
bool python_has_torch();
#define CLG_REQUIRE_TORCH(what)                                                                            \
  do {                                                                                                     \
    if (!::clg::test::python_has_torch())                                                                  \
      GTEST_SKIP() << ::clg::test::kPython                                                                 \
                   << " cannot import torch and torchvision (Debian: apt install python3-torch "          \
                      "python3-torchvision): "                                                             \
                   << what << " is not checked";                                                           \
  } while (0)

// build/clgraph ($CLGRAPH_BINARY_DIR, set by CTest).
std::string clgraph_binary();
// ../shared/data beside the source tree: $CLGRAPH_SHARED_DIR/data, else
// $CLGRAPH_SOURCE_DIR/../shared/data (CTest sets it), else this file's
// source tree's. Tests that use it skip, naming the path, where it is absent.
std::string shared_data_dir();
// A shell command's exit status (128 + the signal where one ended it), its
// stdout and stderr together, and its wall time.
struct CommandResult {
  int code = -1;
  std::string out;
  double seconds = 0;
};
CommandResult run_command(const std::string& command);

// max |a - b| / max(1, max |b|)
double max_rel_error(const std::vector<double>& a, const std::vector<double>& b);

}  // namespace clg::test
