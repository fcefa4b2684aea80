#include "train/demo.h"

#include <chrono>
#include <cstdio>
#include <random>

#include "graph/autodiff.h"
#include "graph/executor.h"
#include "models/demo.h"
#include "train/optimizer.h"

namespace clg {

DemoResult run_demo(Runtime& rt, const DemoOptions& opts, std::ostream* log) {
  Graph g;
  auto net = models::build_demo_net(g, opts.batch, opts.hidden, opts.seed);
  Gradients grads = backward(net.loss);
  Optimizer optim({"adam", opts.lr});
  optim.build(g, grads);
  StateStore store(rt);
  Executable step(rt, g, store, {{net.loss}});

  DemoResult res;
  res.compile_seconds = step.compile_seconds();
  std::mt19937_64 rng(opts.seed);
  std::uniform_real_distribution<double> unif(-2.0, 2.0);
  std::vector<double> x(static_cast<size_t>(opts.batch * 2)), y(static_cast<size_t>(opts.batch));
  auto t0 = std::chrono::steady_clock::now();
  for (int s = 1; s <= opts.steps; ++s) {
    for (int64_t i = 0; i < opts.batch; ++i) {
      double a = unif(rng), b = unif(rng);
      x[static_cast<size_t>(2 * i)] = a;
      x[static_cast<size_t>(2 * i + 1)] = b;
      y[static_cast<size_t>(i)] = models::demo_target(a, b);
    }
    step.set_input(net.x, x);
    step.set_input(net.target, y);
    optim.prepare_step(store, s, opts.lr);
    step.run();
    double loss = step.read(net.loss)[0];
    res.losses.push_back(loss);
    if (log && (s == 1 || s % opts.print_every == 0 || s == opts.steps)) {
      char line[128];
      std::snprintf(line, sizeof line, "step %4d  loss %.6f\n", s, loss);
      *log << line << std::flush;
    }
  }
  res.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  res.first_loss = res.losses.front();
  res.final_loss = res.losses.back();
  return res;
}

}  // namespace clg
