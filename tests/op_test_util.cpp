#include "op_test_util.h"

#include <sys/wait.h>

#include <algorithm>
#include <array>
#include <filesystem>
#include <chrono>
#include <cstdio>
#include <cmath>
#include <cstdlib>
#include <string>

namespace clg::test {

Runtime& runtime() {
  static Runtime rt;
  return rt;
}

bool device_has_fp64() { return runtime().device().has_fp64; }

namespace {
size_t g_guard_bytes = 0;
}  // namespace

void set_guard_bytes(size_t bytes) { g_guard_bytes = bytes; }
size_t guard_bytes() { return g_guard_bytes; }

CompileOptions test_compile_options(std::vector<Tensor> outputs) {
  CompileOptions opts;
  opts.outputs = std::move(outputs);
  opts.guard_bytes = g_guard_bytes;
  return opts;
}

std::string source_dir() {
  if (const char* s = std::getenv("CLGRAPH_SOURCE_DIR")) return s;
  return CLGRAPH_TEST_SOURCE_DIR;
}

bool python_has_torch() {
  static const bool ok =
      std::system((std::string(kPython) + " -c 'import torch, torchvision' >/dev/null 2>&1").c_str()) == 0;
  return ok;
}

std::vector<double> random_values(int64_t n, double lo, double hi, uint64_t seed) {
  return Init::uniform(lo, hi, seed).materialise(n);
}

double max_rel_error(const std::vector<double>& a, const std::vector<double>& b) {
  if (a.size() != b.size()) return INFINITY;
  double scale = 1.0, err = 0.0;
  for (double v : b) scale = std::max(scale, std::fabs(v));
  for (size_t i = 0; i < a.size(); ++i) {
    double d = std::fabs(a[i] - b[i]);
    if (std::isnan(d)) return INFINITY;
    err = std::max(err, d);
  }
  return err / scale;
}

std::vector<double> run_op(DType dtype, const BuildFn& build, const std::vector<Shape>& shapes,
                           const std::vector<std::vector<double>>& values, Shape* out_shape) {
  Graph g(dtype);
  std::vector<Tensor> ins;
  for (size_t i = 0; i < shapes.size(); ++i) ins.push_back(g.input("x" + std::to_string(i), shapes[i]));
  Tensor out = build(g, ins);
  if (out_shape) *out_shape = out.shape();
  StateStore store(runtime());
  Executable exe(runtime(), g, store, test_compile_options({out}));
  for (size_t i = 0; i < ins.size(); ++i) exe.set_input(ins[i], values[i]);
  exe.run();
  return exe.read(out);
}

namespace {

struct GradProgram {
  Graph g;
  std::vector<Tensor> ins;
  Tensor out, loss;
  std::vector<Tensor> grads;
  std::vector<double> weights;
  explicit GradProgram(DType t) : g(t) {}
};

// loss = sum(out * w) for a fixed random w, so every output element matters.
void build_grad_program(GradProgram& p, const BuildFn& build, const std::vector<InputSpec>& inputs, uint64_t seed) {
  for (size_t i = 0; i < inputs.size(); ++i) p.ins.push_back(p.g.input("x" + std::to_string(i), inputs[i].shape));
  p.out = build(p.g, p.ins);
  p.weights = random_values(p.out.numel(), -1.0, 1.0, seed + 1000);
  Tensor w = p.g.constant("loss_weights", p.out.shape(), p.weights);
  p.loss = sum(mul(p.out, w));
  Gradients gr = backward(p.loss, p.ins);
  for (auto& t : p.ins) p.grads.push_back(gr[t]);
}

}  // namespace

void expect_gradients_match(const BuildFn& build, const std::vector<InputSpec>& inputs, const GradCheckOptions& opts) {
  if (!device_has_fp64()) GTEST_SKIP() << "device has no fp64 support: finite-difference checks need double";
  GradProgram p(DType::F64);
  build_grad_program(p, build, inputs, opts.seed);
  std::vector<std::vector<double>> values;
  for (size_t i = 0; i < inputs.size(); ++i)
    values.push_back(random_values(numel(inputs[i].shape), inputs[i].lo, inputs[i].hi, opts.seed + i));
  std::vector<Tensor> outs = {p.loss};
  for (auto& gt : p.grads)
    if (gt.valid()) outs.push_back(gt);
  StateStore store(runtime());
  Executable exe(runtime(), p.g, store, test_compile_options(outs));
  for (size_t i = 0; i < p.ins.size(); ++i) exe.set_input(p.ins[i], values[i]);
  exe.run();
  // Every analytic gradient is read before any input is perturbed.
  std::vector<std::vector<double>> analytic_all;
  for (size_t i = 0; i < p.ins.size(); ++i) {
    ASSERT_TRUE(p.grads[i].valid()) << "input " << i << " received no gradient";
    analytic_all.push_back(exe.read(p.grads[i]));
  }
  std::mt19937_64 rng(opts.seed);
  int checked = 0;
  for (size_t i = 0; i < p.ins.size(); ++i) {
    const std::vector<double>& analytic = analytic_all[i];
    int64_t n = p.ins[i].numel();
    std::vector<int64_t> idx(static_cast<size_t>(n));
    for (int64_t k = 0; k < n; ++k) idx[static_cast<size_t>(k)] = k;
    std::shuffle(idx.begin(), idx.end(), rng);
    if (static_cast<int64_t>(idx.size()) > opts.max_checks) idx.resize(static_cast<size_t>(opts.max_checks));
    for (int64_t k : idx) {
      std::vector<double> v = values[i];
      double x0 = v[static_cast<size_t>(k)];
      v[static_cast<size_t>(k)] = x0 + opts.eps;
      exe.set_input(p.ins[i], v);
      exe.run();
      double fp = exe.read(p.loss)[0];
      v[static_cast<size_t>(k)] = x0 - opts.eps;
      exe.set_input(p.ins[i], v);
      exe.run();
      double fm = exe.read(p.loss)[0];
      double numeric = (fp - fm) / (2 * opts.eps);
      double a = analytic[static_cast<size_t>(k)];
      EXPECT_NEAR(a, numeric, opts.atol + opts.rtol * std::max(std::fabs(a), std::fabs(numeric)))
          << "d loss / d input" << i << "[" << k << "] of shape " << shape_str(inputs[i].shape);
      ++checked;
    }
    exe.set_input(p.ins[i], values[i]);
  }
  EXPECT_GT(checked, 0);
}

void expect_f32_matches_f64(const BuildFn& build, const std::vector<InputSpec>& inputs, double rtol,
                            bool check_gradients) {
  if (!device_has_fp64()) GTEST_SKIP() << "device has no fp64 support";
  std::vector<std::vector<double>> values;
  for (size_t i = 0; i < inputs.size(); ++i) {
    auto v = random_values(numel(inputs[i].shape), inputs[i].lo, inputs[i].hi, 11 + i);
    // Values exactly representable in float, so both builds see the same input.
    for (auto& x : v) x = static_cast<float>(x);
    values.push_back(v);
  }
  std::vector<std::vector<double>> results[2];
  for (int d = 0; d < 2; ++d) {
    GradProgram p(d ? DType::F64 : DType::F32);
    if (check_gradients) {
      build_grad_program(p, build, inputs, 3);
    } else {
      for (size_t i = 0; i < inputs.size(); ++i) p.ins.push_back(p.g.input("x" + std::to_string(i), inputs[i].shape));
      p.out = build(p.g, p.ins);
    }
    std::vector<Tensor> outs = {p.out};
    for (auto& gt : p.grads)
      if (gt.valid()) outs.push_back(gt);
    StateStore store(runtime());
    Executable exe(runtime(), p.g, store, test_compile_options(outs));
    for (size_t i = 0; i < p.ins.size(); ++i) exe.set_input(p.ins[i], values[i]);
    exe.run();
    for (auto& t : outs) results[d].push_back(exe.read(t));
  }
  ASSERT_EQ(results[0].size(), results[1].size());
  for (size_t i = 0; i < results[0].size(); ++i)
    EXPECT_LE(max_rel_error(results[0][i], results[1][i]), rtol)
        << (i == 0 ? "forward output" : "gradient of input " + std::to_string(i - 1));
}

std::string clgraph_binary() {
  const char* dir = std::getenv("CLGRAPH_BINARY_DIR");
  return std::string(dir ? dir : ".") + "/clgraph";
}

std::string shared_data_dir() {
  if (const char* s = std::getenv("CLGRAPH_SHARED_DIR")) return std::string(s) + "/data";
  const std::string src = std::getenv("CLGRAPH_SOURCE_DIR") ? std::getenv("CLGRAPH_SOURCE_DIR")
                                                            : std::filesystem::path(__FILE__).parent_path().parent_path().string();
  return src + "/../shared/data";
}

CommandResult run_command(const std::string& command) {
  CommandResult r;
  const auto t0 = std::chrono::steady_clock::now();
  FILE* p = popen((command + " 2>&1").c_str(), "r");
  if (!p) return r;
  std::array<char, 4096> buf;
  size_t n;
  while ((n = fread(buf.data(), 1, buf.size(), p)) > 0) r.out.append(buf.data(), n);
  const int status = pclose(p);
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
  r.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return r;
}

}  // namespace clg::test
