#pragma once
// Trains the demo MLP (models/demo.h) and reports the falling loss.
#include <cstdint>
#include <ostream>
#include <vector>

#include "runtime/runtime.h"

namespace clg {

struct DemoOptions {
  int steps = 300;
  int64_t batch = 256;
  int64_t hidden = 64;
  double lr = 1e-2;
  uint64_t seed = 1;
  int print_every = 25;
};

struct DemoResult {
  std::vector<double> losses;  // one per step
  double first_loss = 0, final_loss = 0;
  double seconds = 0;
  double compile_seconds = 0;
};

DemoResult run_demo(Runtime& rt, const DemoOptions& opts, std::ostream* log);

}  // namespace clg
