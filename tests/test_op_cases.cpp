// The op case table (tests/op_cases.cpp) in every mode, each case with
// guard bytes around every tensor (CompileOptions::guard_bytes), so that an
// op writing outside its outputs fails its case:
// - OpCaseReference: the float build against the plain C++ reference;
// - OpCaseGradient: gradients against central differences in double;
// - OpCaseFloatDouble: the float build against the double one, forward
//   and gradients;
// - OpCasesPerfLong (labelled long, outside the default suite): each case
//   run repeatedly, with its time, GFLOP/s and GB/s from the ops' counts;
// - OpCases.EveryRegisteredOpHasACase: every registered op appears in some
//   case's forward or gradient graph.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <map>
#include <set>

#include "graph/op.h"
#include "op_cases.h"

namespace clg::test {
namespace {

// More than any kernel's vector store past an output's end (16 doubles).
constexpr size_t kCaseGuardBytes = 256;

class GuardBytesForEveryCase : public ::testing::Environment {
 public:
  void SetUp() override { set_guard_bytes(kCaseGuardBytes); }
  void TearDown() override { set_guard_bytes(0); }
};
::testing::Environment* const kGuardEnvironment = ::testing::AddGlobalTestEnvironment(new GuardBytesForEveryCase);

std::vector<OpCase> cases_where(bool (*keep)(const OpCase&)) {
  std::vector<OpCase> out;
  for (const auto& c : op_cases())
    if (keep(c)) out.push_back(c);
  return out;
}

std::string case_name(const ::testing::TestParamInfo<OpCase>& info) { return info.param.name; }

std::vector<Shape> shapes_of(const OpCase& c) {
  std::vector<Shape> shapes;
  for (const auto& in : c.inputs) shapes.push_back(in.shape);
  return shapes;
}

// Random inputs in each spec's range, exactly representable in float so that
// the reference sees what the float build sees.
std::vector<std::vector<double>> float_inputs(const OpCase& c) {
  std::vector<std::vector<double>> values;
  for (size_t i = 0; i < c.inputs.size(); ++i) {
    auto v = random_values(numel(c.inputs[i].shape), c.inputs[i].lo, c.inputs[i].hi, 1 + i);
    for (auto& x : v) x = static_cast<float>(x);
    values.push_back(std::move(v));
  }
  return values;
}

class OpCaseReference : public ::testing::TestWithParam<OpCase> {};
class OpCaseGradient : public ::testing::TestWithParam<OpCase> {};
class OpCaseFloatDouble : public ::testing::TestWithParam<OpCase> {};

TEST_P(OpCaseReference, FloatMatchesReference) {
  const OpCase& c = GetParam();
  const auto values = float_inputs(c);
  const std::vector<double> out = run_op(DType::F32, c.build, shapes_of(c), values);
  const std::vector<double> ref = c.reference(values);
  ASSERT_EQ(out.size(), ref.size()) << c.op;
  EXPECT_LE(max_rel_error(out, ref), c.reference_rtol) << c.op;
}

TEST_P(OpCaseGradient, MatchesFiniteDifferences) {
  const OpCase& c = GetParam();
  expect_gradients_match(c.build, c.inputs, c.grad);
}

TEST_P(OpCaseFloatDouble, FloatMatchesDouble) {
  const OpCase& c = GetParam();
  expect_f32_matches_f64(c.build, c.inputs, c.f64_rtol, c.differentiable);
}

INSTANTIATE_TEST_SUITE_P(Table, OpCaseReference,
                         ::testing::ValuesIn(cases_where([](const OpCase& c) { return bool(c.reference); })), case_name);
INSTANTIATE_TEST_SUITE_P(Table, OpCaseGradient,
                         ::testing::ValuesIn(cases_where([](const OpCase& c) { return c.differentiable; })), case_name);
INSTANTIATE_TEST_SUITE_P(Table, OpCaseFloatDouble, ::testing::ValuesIn(op_cases()), case_name);

// The ops of a case's forward graph and, where it is differentiable, of the
// gradient graph that the gradient mode runs (without the forward nodes of
// its loss, sum(out * w), whose own ops have their own cases).
std::set<std::string> ops_run_by(const OpCase& c) {
  Graph g(DType::F64);
  std::vector<Tensor> ins;
  for (size_t i = 0; i < c.inputs.size(); ++i) ins.push_back(g.input("x" + std::to_string(i), c.inputs[i].shape));
  Tensor out = c.build(g, ins);
  std::set<std::string> ops;
  for (const Node& n : g.nodes()) ops.insert(n.op);
  if (c.differentiable) {
    Tensor w = g.constant("loss_weights", out.shape(), std::vector<double>(static_cast<size_t>(out.numel()), 1.0));
    backward(sum(mul(out, w)), ins);
    for (const Node& n : g.nodes())
      if (n.is_grad) ops.insert(n.op);
  }
  return ops;
}

TEST(OpCases, EveryRegisteredOpHasACase) {
  std::set<std::string> covered;
  for (const auto& c : op_cases()) {
    const std::set<std::string> ops = ops_run_by(c);
    EXPECT_TRUE(ops.count(c.op)) << "case " << c.name << " is for op " << c.op << " but its graphs never apply it";
    covered.insert(ops.begin(), ops.end());
  }
  std::string uncovered;
  int missing = 0;
  const std::vector<std::string> registered = registered_ops();
  std::printf("%zu registered ops; the cases apply %zu distinct ops\n", registered.size(), covered.size());
  for (const std::string& op : registered)
    if (!covered.count(op)) {
      uncovered += (uncovered.empty() ? "" : ", ") + op;
      ++missing;
    }
  EXPECT_EQ(missing, 0) << "registered ops that no case of tests/op_cases.cpp runs (in a forward or gradient graph): "
                        << uncovered;
}

TEST(OpCases, NamesAreUnique) {
  std::set<std::string> names;
  for (const auto& c : op_cases()) EXPECT_TRUE(names.insert(c.name).second) << "two cases are named " << c.name;
}

// Not a timed assertion: each case's float build runs repeatedly (without
// guard bytes, which read memory back after every node), on its perf
// inputs where it has them, and its time per run and the rates from the
// ops' FLOP and byte counts (Launch::flops, Launch::bytes) are printed.
// What is checked: the results are finite, and every case that launches
// anything counts the bytes it moves.
TEST(OpCasesPerfLong, EveryCaseTimeAndRates) {
  set_guard_bytes(0);
  std::printf("%-40s %-30s %-16s %10s %9s %8s\n", "case", "op", "inputs", "us/run", "GFLOP/s", "GB/s");
  double all_flops = 0;
  for (const auto& c : op_cases()) {
    SCOPED_TRACE(c.name);
    OpCase perf = c;
    if (!c.perf_inputs.empty()) perf.inputs = c.perf_inputs;
    Graph g(DType::F32);
    std::vector<Tensor> ins;
    for (size_t i = 0; i < perf.inputs.size(); ++i)
      ins.push_back(g.input("x" + std::to_string(i), perf.inputs[i].shape));
    Tensor out = c.build(g, ins);
    StateStore store(runtime());
    Executable exe(runtime(), g, store, test_compile_options({out}));
    const auto values = float_inputs(perf);
    for (size_t i = 0; i < ins.size(); ++i) exe.set_input(ins[i], values[i]);
    exe.run();  // the first run compiles what the build helper has not
    exe.finish();
    double flops = 0, bytes = 0;
    for (const Launch& l : exe.launches()) {
      flops += l.flops;
      bytes += l.bytes;
    }
    int runs = 0;
    const auto t0 = std::chrono::steady_clock::now();
    double seconds = 0;
    while (seconds < 0.05 && runs < 1000) {
      exe.run();
      exe.finish();
      ++runs;
      seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    }
    const double per_run = seconds / runs;
    const std::string first_input = perf.inputs.empty() ? "-" : shape_str(perf.inputs[0].shape);
    std::printf("%-40s %-30s %-16s %10.1f %9.3f %8.3f\n", c.name.c_str(), c.op.c_str(), first_input.c_str(),
                per_run * 1e6, flops / per_run * 1e-9, bytes / per_run * 1e-9);
    const std::vector<double> result = exe.read(out);
    EXPECT_TRUE(std::all_of(result.begin(), result.end(), [](double v) { return std::isfinite(v); }));
    if (!exe.launches().empty()) {
      EXPECT_GT(bytes, 0) << "launches that move no bytes";
    }
    all_flops += flops;
  }
  EXPECT_GT(all_flops, 0);
  set_guard_bytes(kCaseGuardBytes);
}

}  // namespace
}  // namespace clg::test
