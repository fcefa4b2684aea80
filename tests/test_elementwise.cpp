// Elementwise ops against plain C++ references, broadcasting, gradients by
// central differences (double) and float-versus-double agreement.
#include <cmath>
#include <cstring>
#include <functional>

#include "graph/ops/launch.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

using Ref1 = std::function<double(double)>;
using Ref2 = std::function<double(double, double)>;

struct UnaryCase {
  const char* name;
  std::function<Tensor(Tensor)> op;
  Ref1 ref;
  double lo, hi;  // input range the op is defined (and smooth) on
};

std::vector<UnaryCase> unary_cases() {
  return {
      {"neg", [](Tensor x) { return neg(x); }, [](double x) { return -x; }, -2, 2},
      {"exp", [](Tensor x) { return exp(x); }, [](double x) { return std::exp(x); }, -2, 2},
      {"log", [](Tensor x) { return log(x); }, [](double x) { return std::log(x); }, 0.2, 3},
      {"abs", [](Tensor x) { return abs(x); }, [](double x) { return std::fabs(x); }, -2, 2},
      {"sqrt", [](Tensor x) { return sqrt(x); }, [](double x) { return std::sqrt(x); }, 0.2, 3},
      {"square", [](Tensor x) { return square(x); }, [](double x) { return x * x; }, -2, 2},
      {"clamp", [](Tensor x) { return clamp(x, -0.5, 0.7); }, [](double x) { return std::min(std::max(x, -0.5), 0.7); }, -2, 2},
      {"add_scalar", [](Tensor x) { return x + 1.25; }, [](double x) { return x + 1.25; }, -2, 2},
      {"mul_scalar", [](Tensor x) { return x * -3.0; }, [](double x) { return -3 * x; }, -2, 2},
      {"rsub_scalar", [](Tensor x) { return 2.0 - x; }, [](double x) { return 2 - x; }, -2, 2},
      {"pow_scalar", [](Tensor x) { return pow_scalar(x, 2.5); }, [](double x) { return std::pow(x, 2.5); }, 0.2, 2},
      {"pown_scalar", [](Tensor x) { return pow_scalar(x, 3.0); }, [](double x) { return x * x * x; }, -2, 2},
      {"pown_negative", [](Tensor x) { return pow_scalar(x, -2.0); }, [](double x) { return 1 / (x * x); }, 0.5, 2},
      {"reciprocal", [](Tensor x) { return reciprocal(x); }, [](double x) { return 1 / x; }, 0.3, 3},
      {"relu", [](Tensor x) { return relu(x); }, [](double x) { return x > 0 ? x : 0; }, -2, 2},
      {"sigmoid", [](Tensor x) { return sigmoid(x); }, [](double x) { return 1 / (1 + std::exp(-x)); }, -4, 4},
      {"tanh", [](Tensor x) { return tanh(x); }, [](double x) { return std::tanh(x); }, -3, 3},
      {"elu", [](Tensor x) { return elu(x, 1.0); }, [](double x) { return x > 0 ? x : std::exp(x) - 1; }, -3, 3},
      {"softplus", [](Tensor x) { return softplus(x); }, [](double x) { return std::log1p(std::exp(x)); }, -4, 4},
  };
}

// Odd sizes that are no multiple of the work-group size (256).
const Shape kAwkward = {3, 5, 7, 11};

TEST(Elementwise, UnaryMatchesReference) {
  for (const auto& c : unary_cases()) {
    auto x = random_values(numel(kAwkward), c.lo, c.hi, 1);
    auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return c.op(in[0]); }, {kAwkward}, {x});
    ASSERT_EQ(y.size(), x.size()) << c.name;
    for (size_t i = 0; i < x.size(); ++i)
      ASSERT_NEAR(y[i], c.ref(static_cast<float>(x[i])), 2e-6 * std::max(1.0, std::fabs(c.ref(x[i])))) << c.name << " at " << i;
  }
}

TEST(Elementwise, UnaryGradients) {
  for (const auto& c : unary_cases()) {
    SCOPED_TRACE(c.name);
    // Kinks (relu, abs, clamp) are avoided by the finite-difference step being
    // far smaller than the typical distance of a random value to the kink.
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return c.op(in[0]); },
                           {{{7, 13}, c.lo, c.hi}});
  }
}

TEST(Elementwise, UnaryFloatMatchesDouble) {
  for (const auto& c : unary_cases()) {
    SCOPED_TRACE(c.name);
    expect_f32_matches_f64([&](Graph&, const std::vector<Tensor>& in) { return c.op(in[0]); }, {{{5, 67}, c.lo, c.hi}},
                           2e-6);
  }
}

struct BinaryCase {
  const char* name;
  std::function<Tensor(Tensor, Tensor)> op;
  Ref2 ref;
};

std::vector<BinaryCase> binary_cases() {
  return {
      {"add", [](Tensor a, Tensor b) { return a + b; }, [](double a, double b) { return a + b; }},
      {"sub", [](Tensor a, Tensor b) { return a - b; }, [](double a, double b) { return a - b; }},
      {"mul", [](Tensor a, Tensor b) { return a * b; }, [](double a, double b) { return a * b; }},
      {"div", [](Tensor a, Tensor b) { return a / b; }, [](double a, double b) { return a / b; }},
      {"maximum", [](Tensor a, Tensor b) { return maximum(a, b); }, [](double a, double b) { return std::max(a, b); }},
      {"minimum", [](Tensor a, Tensor b) { return minimum(a, b); }, [](double a, double b) { return std::min(a, b); }},
  };
}

const std::vector<std::pair<Shape, Shape>> kBroadcastPairs = {
    {{3, 5, 7, 9}, {3, 5, 7, 9}},  // same shape
    {{3, 5, 7, 9}, {1, 5, 1, 1}},  // NCHW with a per-channel operand
    {{3, 5, 7, 9}, {5, 1, 1}},     // channel operand of lower rank
    {{3, 5, 7, 9}, {1}},           // scalar
    {{1, 5, 1, 9}, {3, 1, 7, 1}},  // both stretched
    {{2, 1, 33}, {2, 17, 1}},
};

// Rows longer than a work-item's 4096-element chunk (launch_broadcast_rows)
// and not a multiple of it, a broadcast first operand, and an output of one
// element.
const std::vector<std::pair<Shape, Shape>> kBroadcastRowPairs = {
    {{2, 3, 67, 71}, {2, 1, 67, 71}},  // per-pixel operand: rows of 4757
    {{5, 1, 1}, {3, 5, 7, 9}},         // the first operand broadcast
    {{2, 3, 9000}, {3, 1}},            // three chunks a row, the last partial
    {{1, 1}, {1}},
};

TEST(Elementwise, BinaryBroadcastMatchesReference) {
  std::vector<std::pair<Shape, Shape>> pairs = kBroadcastPairs;
  pairs.insert(pairs.end(), kBroadcastRowPairs.begin(), kBroadcastRowPairs.end());
  for (bool per_element : {false, true})
  for (const auto& c : binary_cases()) {
    ScopedPixelTiles pixel_tiles(per_element);
    for (const auto& [sa, sb] : pairs) {
      auto a = random_values(numel(sa), -2, 2, 3);
      auto b = random_values(numel(sb), 0.5, 2, 4);  // positive: division is safe
      for (auto& v : a) v = static_cast<float>(v);
      for (auto& v : b) v = static_cast<float>(v);
      Shape so;
      auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return c.op(in[0], in[1]); }, {sa, sb},
                      {a, b}, &so);
      EXPECT_EQ(so, broadcast_shapes(sa, sb, "test"));
      auto ref = broadcast_ref(c.ref, a, sa, b, sb, so);
      EXPECT_LE(max_rel_error(y, ref), 1e-6) << c.name << " " << shape_str(sa) << " with " << shape_str(sb)
                                              << (per_element ? ", an element per work-item" : "");
    }
  }
}

TEST(Elementwise, BinaryGradientsWithBroadcasting) {
  for (const auto& c : binary_cases()) {
    for (const auto& [sa, sb] : kBroadcastPairs) {
      SCOPED_TRACE(std::string(c.name) + " " + shape_str(sa) + " with " + shape_str(sb));
      expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return c.op(in[0], in[1]); },
                             {{sa, -2, 2}, {sb, 0.5, 2}}, {1e-6, 1e-5, 1e-7, 24});
    }
  }
}

TEST(Elementwise, BinaryFloatMatchesDouble) {
  for (const auto& c : binary_cases()) {
    SCOPED_TRACE(c.name);
    expect_f32_matches_f64([&](Graph&, const std::vector<Tensor>& in) { return c.op(in[0], in[1]); },
                           {{{3, 5, 7, 9}, -2, 2}, {{5, 1, 1}, 0.5, 2}}, 3e-6);
  }
}

TEST(Elementwise, MaximumTiesSplitTheGradient) {
  Graph g(DType::F64);
  Tensor a = g.input("a", {4});
  Tensor b = g.input("b", {4});
  Tensor loss = sum(maximum(a, b));
  auto gr = backward(loss, {a, b});
  StateStore store(runtime());
  if (!device_has_fp64()) GTEST_SKIP() << "device has no fp64 support";
  Executable exe(runtime(), g, store, {{loss, gr[a], gr[b]}});
  exe.set_input(a, std::vector<double>{1, 2, 3, 4});
  exe.set_input(b, std::vector<double>{1, 5, 0, 4});
  exe.run();
  EXPECT_EQ(exe.read(gr[a]), (std::vector<double>{0.5, 0, 1, 0.5}));
  EXPECT_EQ(exe.read(gr[b]), (std::vector<double>{0.5, 1, 0, 0.5}));
  EXPECT_DOUBLE_EQ(exe.read(loss)[0], 1 + 5 + 3 + 4);
}

// sum_of adds left to right, up to four tensors a pass: the same values,
// bit for bit, as the chain of adds it replaces in gradient accumulation,
// for 1 to 9 parts (sum3, sum4 and add passes), on sizes that are no
// multiple of the work-group, folded into rows or not.
TEST(Elementwise, SumOfMatchesAChainOfAdds) {
  const size_t default_width = flat_launch_width();
  for (size_t width : {default_width, size_t{512}})
    for (int64_t n : {int64_t{1}, int64_t{255}, int64_t{1000}, int64_t{66001}})
      for (size_t k = 1; k <= 9; ++k) {
        ScopedFlatLaunchWidth folded(width);
        std::vector<Shape> shapes(k, Shape{n});
        std::vector<std::vector<double>> vals;
        for (size_t i = 0; i < k; ++i) {
          vals.push_back(random_values(n, -3, 3, 11 + i));
          for (auto& v : vals.back()) v = static_cast<float>(v);
        }
        auto got = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return sum_of(in); }, shapes, vals);
        auto chain = run_op(DType::F32,
                            [](Graph&, const std::vector<Tensor>& in) {
                              Tensor t = in[0];
                              for (size_t i = 1; i < in.size(); ++i) t = add(t, in[i]);
                              return t;
                            },
                            shapes, vals);
        ASSERT_EQ(got.size(), static_cast<size_t>(n));
        for (int64_t i = 0; i < n; ++i) {
          float ref = static_cast<float>(vals[0][static_cast<size_t>(i)]);
          for (size_t j = 1; j < k; ++j) ref += static_cast<float>(vals[j][static_cast<size_t>(i)]);
          ASSERT_EQ(got[static_cast<size_t>(i)], chain[static_cast<size_t>(i)]) << k << " parts, element " << i;
          ASSERT_EQ(got[static_cast<size_t>(i)], static_cast<double>(ref)) << k << " parts, element " << i;
        }
      }
}

TEST(Elementwise, SumOfGradients) {
  for (size_t k : {3, 4, 6}) {
    SCOPED_TRACE(std::to_string(k) + " parts");
    std::vector<InputSpec> ins(k, InputSpec{{3, 5, 7}, -2, 2});
    auto build = [](Graph&, const std::vector<Tensor>& in) { return sum_of(in); };
    expect_gradients_match(build, ins);
    expect_f32_matches_f64(build, ins, 3e-6);
  }
  Graph g;
  Tensor a = g.input("a", {2, 3}), b = g.input("b", {2, 3}), c = g.input("c", {3});
  try {
    sum_of({a, b, c});
    FAIL() << "sum_of accepted a [3] beside [2,3]";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("sum_of"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[3]"), std::string::npos) << msg;
  }
  EXPECT_THROW(sum_of({}), GraphError);
}

// Staged builds (a cold start): the first run launches the _switch kernels
// (one per kind, switching on the op code, graph/ops/elementwise.cpp reads
// from kernels/elementwise.cl's lists), the second the stamped kernel of
// each op, swapped in between. Every unary and binary op, contiguous and
// broadcast: the first run matches the references, the second gives the
// same bits.
TEST(Elementwise, StagedSwitchKernelsGiveTheSameBitsAsTheStampedOnes) {
  RuntimeOptions o;
  o.staging = Staging::Always;  // no helper: the swap comes at the second run
  Runtime rt(o);
  Graph g(DType::F32);
  const Shape sb = {1, 5, 1, 11};
  struct Out {
    std::string name;
    Tensor t;
    std::vector<double> ref;
  };
  std::vector<Out> outs;
  std::vector<std::pair<Tensor, std::vector<double>>> inputs;
  for (const auto& c : unary_cases()) {
    Tensor x = g.input(std::string("x_") + c.name, kAwkward);
    auto v = random_values(numel(kAwkward), c.lo, c.hi, 1);
    for (auto& e : v) e = static_cast<float>(e);
    inputs.emplace_back(x, v);
    std::vector<double> ref(v.size());
    for (size_t i = 0; i < v.size(); ++i) ref[i] = c.ref(v[i]);
    outs.push_back({c.name, c.op(x), ref});
  }
  for (const auto& c : binary_cases()) {
    Tensor a = g.input(std::string("a_") + c.name, kAwkward), b = g.input(std::string("b_") + c.name, kAwkward);
    Tensor bb = g.input(std::string("bb_") + c.name, sb);
    auto av = random_values(numel(kAwkward), -2, 2, 3), bv = random_values(numel(kAwkward), 0.5, 2, 4);
    auto bbv = random_values(numel(sb), 0.5, 2, 5);
    for (auto* vec : {&av, &bv, &bbv})
      for (auto& e : *vec) e = static_cast<float>(e);
    inputs.emplace_back(a, av);
    inputs.emplace_back(b, bv);
    inputs.emplace_back(bb, bbv);
    std::vector<double> ref(av.size());
    for (size_t i = 0; i < av.size(); ++i) ref[i] = c.ref(av[i], bv[i]);
    outs.push_back({c.name, c.op(a, b), ref});
    outs.push_back({std::string(c.name) + " broadcast", c.op(a, bb), broadcast_ref(c.ref, av, kAwkward, bbv, sb, kAwkward)});
  }
  std::vector<Tensor> ts;
  for (const auto& out : outs) ts.push_back(out.t);
  StateStore store(rt);
  Executable exe(rt, g, store, {ts, true, false});
  ASSERT_TRUE(exe.staged());
  for (const auto& [t, v] : inputs) exe.set_input(t, v);
  exe.run();
  std::vector<std::vector<double>> first;
  for (const auto& out : outs) {
    first.push_back(exe.read(out.t));
    EXPECT_LE(max_rel_error(first.back(), out.ref), 2e-6) << out.name;
  }
  exe.run();
  EXPECT_FALSE(exe.staged());
  EXPECT_GE(exe.specialised_swaps(), static_cast<long>(outs.size()));
  for (size_t i = 0; i < outs.size(); ++i) {
    auto again = exe.read(outs[i].t);
    size_t differ = 0;
    for (size_t j = 0; j < again.size(); ++j) differ += std::memcmp(&again[j], &first[i][j], sizeof(double)) != 0;
    EXPECT_EQ(differ, 0u) << outs[i].name;
  }
}

TEST(Elementwise, ShapeErrorsNameTheOpAndShapes) {
  Graph g;
  Tensor a = g.input("a", {2, 3});
  Tensor b = g.input("b", {4, 3});
  try {
    add(a, b);
    FAIL() << "mismatched shapes were accepted";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("op add"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,3]"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[4,3]"), std::string::npos) << msg;
  }
  EXPECT_THROW(clamp(a, 1.0, 0.0), GraphError);
}

}  // namespace
}  // namespace clg::test
