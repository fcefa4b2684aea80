// Softmax, log-softmax and dropout against plain C++ references, gradients by
// central differences in double and float-versus-double agreement; dropout's
// mask reproducibility across steps and state stores.
#include <cmath>

#include "graph/ops/activation.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

const Shape kShape = {3, 5, 7, 11};

TEST(Softmax, MatchesReferenceOnEveryAxis) {
  // Large logits: without the maximum subtracted, exp overflows in float.
  auto x = random_values(numel(kShape), -60, 90, 1);
  for (auto& v : x) v = static_cast<float>(v);
  for (bool log_mode : {false, true})
    for (int axis = 0; axis < 4; ++axis) {
      SCOPED_TRACE((log_mode ? "log_softmax axis " : "softmax axis ") + std::to_string(axis));
      auto y = run_op(DType::F32,
                      [&](Graph&, const std::vector<Tensor>& in) {
                        return log_mode ? log_softmax(in[0], axis) : softmax(in[0], axis);
                      },
                      {kShape}, {x});
      auto ref = ref_softmax(x, kShape, axis, log_mode);
      for (const auto& v : y) ASSERT_TRUE(std::isfinite(v));
      EXPECT_LE(max_rel_error(y, ref), 2e-6);
    }
}

TEST(Softmax, NegativeAxisCountsFromTheEnd) {
  auto x = random_values(2 * 80 * 80, -3, 3, 2);
  auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return softmax(in[0], -1); }, {{2, 80, 80}},
                  {x});
  EXPECT_LE(max_rel_error(y, ref_softmax(x, {2, 80, 80}, 2, false)), 1e-6);
}

TEST(Softmax, Gradients) {
  for (bool log_mode : {false, true})
    for (int axis : {0, 1, 2}) {
      SCOPED_TRACE((log_mode ? "log_softmax axis " : "softmax axis ") + std::to_string(axis));
      expect_gradients_match(
          [&](Graph&, const std::vector<Tensor>& in) {
            return log_mode ? log_softmax(in[0], axis) : softmax(in[0], axis);
          },
          {{{3, 7, 5}, -2, 2}}, {1e-6, 1e-5, 1e-8, 32});
    }
}

TEST(Softmax, FloatMatchesDouble) {
  for (bool log_mode : {false, true})
    expect_f32_matches_f64(
        [&](Graph&, const std::vector<Tensor>& in) { return log_mode ? log_softmax(in[0], 1) : softmax(in[0], 1); },
        {{kShape, -4, 4}}, 3e-6);
}

TEST(Softmax, BadAxisNamesTheOp) {
  Graph g;
  Tensor x = g.input("x", {2, 3});
  try {
    softmax(x, 2);
    FAIL() << "axis 2 of a rank-2 tensor was accepted";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("softmax"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,3]"), std::string::npos) << msg;
  }
}

// --- dropout ----------------------------------------------------------------

TEST(Dropout, MaskMatchesHostTwinAndRate) {
  const double p = 0.3;
  const uint64_t seed = 0x123456789abcdefull;
  const Shape s = {7, 13, 1031};  // 93821 elements, not a multiple of the group
  auto x = random_values(numel(s), 0.5, 2, 3);
  for (auto& v : x) v = static_cast<float>(v);
  Graph g(DType::F32);
  Tensor xi = g.input("x", s);
  Tensor step = g.input("step", {1});
  Tensor y = dropout(xi, p, true, seed, step);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{y}});
  exe.set_input(xi, x);
  for (uint32_t st : {0u, 17u}) {
    exe.set_input(step, std::vector<double>{static_cast<double>(st)});
    exe.run();
    auto out = exe.read(y);
    int64_t dropped = 0, mismatched = 0;
    for (size_t i = 0; i < x.size(); ++i) {
      double m = dropout_mask_value(p, seed, st, static_cast<uint32_t>(i));
      if (m == 0) ++dropped;
      if (std::fabs(out[i] - x[i] * m) > 1e-6 * std::fabs(x[i] * m) + 1e-30) ++mismatched;
    }
    EXPECT_EQ(mismatched, 0) << "step " << st;
    // Binomial: the standard deviation of the rate is ~0.0015 here.
    double rate = static_cast<double>(dropped) / static_cast<double>(x.size());
    EXPECT_NEAR(rate, p, 0.01) << "step " << st;
  }
}

// A State counter advances on the device: masks differ per run, and a fresh
// store replays the same sequence.
TEST(Dropout, StateCounterGivesReproducibleSequence) {
  const Shape s = {4, 257};
  auto x = std::vector<double>(static_cast<size_t>(numel(s)), 1.0);
  auto run_steps = [&](int steps, std::vector<std::vector<double>>& outs, std::vector<double>& counter) {
    Graph g(DType::F32);
    Tensor xi = g.input("x", s);
    Tensor y = dropout(xi, 0.5, true, 99);
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{y}});
    exe.set_input(xi, x);
    for (int i = 0; i < steps; ++i) {
      exe.run();
      outs.push_back(exe.read(y));
    }
    counter = store.read("dropout_step");
  };
  std::vector<std::vector<double>> a, b;
  std::vector<double> ca, cb;
  run_steps(3, a, ca);
  run_steps(3, b, cb);
  EXPECT_EQ(ca, std::vector<double>{3.0});
  EXPECT_EQ(a, b);
  EXPECT_NE(a[0], a[1]);
  EXPECT_NE(a[1], a[2]);
  for (int st = 0; st < 3; ++st)
    for (size_t i = 0; i < x.size(); i += 37)
      EXPECT_EQ(a[static_cast<size_t>(st)][i], dropout_mask_value(0.5, 99, static_cast<uint32_t>(st), static_cast<uint32_t>(i)));
}

// Two dropouts sharing the graph-wide counter with the same seed still draw
// different masks, and each advances the counter.
TEST(Dropout, SharedCounterSeparatesOps) {
  Graph g(DType::F32);
  Tensor xi = g.input("x", {1000});
  Tensor y1 = dropout(xi, 0.5, true, 5);
  Tensor y2 = dropout(xi, 0.5, true, 5);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{y1, y2}});
  exe.set_input(xi, std::vector<double>(1000, 1.0));
  exe.run();
  EXPECT_NE(exe.read(y1), exe.read(y2));
  EXPECT_EQ(store.read("dropout_step"), std::vector<double>{2.0});
}

TEST(Dropout, EvaluationIsIdentity) {
  Graph g;
  Tensor x = g.input("x", {3, 5});
  EXPECT_EQ(dropout(x, 0.5, false, 1), x);
  EXPECT_THROW(dropout(x, 1.0, true, 1), GraphError);
  EXPECT_THROW(dropout(x, -0.1, true, 1), GraphError);
}

TEST(Dropout, ZeroProbabilityKeepsEverything) {
  auto x = random_values(301, -1, 1, 4);
  auto y = run_op(DType::F32,
                  [&](Graph& g, const std::vector<Tensor>& in) {
                    return dropout(in[0], 0.0, true, 3, g.constant("st", {1}, {4}));
                  },
                  {{301}}, {x});
  for (size_t i = 0; i < x.size(); ++i) EXPECT_FLOAT_EQ(static_cast<float>(y[i]), static_cast<float>(x[i]));
}

// A constant step fixes the mask, so the finite differences see the same
// function as the analytic gradient.
BuildFn fixed_dropout() {
  return [](Graph& g, const std::vector<Tensor>& in) {
    return dropout(in[0], 0.4, true, 1234, g.constant("step", {1}, {7}));
  };
}

TEST(Dropout, GradientUsesTheMask) { expect_gradients_match(fixed_dropout(), {{{5, 3, 7, 9}, -1, 1}}); }

TEST(Dropout, FloatMatchesDouble) { expect_f32_matches_f64(fixed_dropout(), {{{3, 5, 7, 11}, -1, 1}}, 1e-6); }

}  // namespace
}  // namespace clg::test
