// Batch normalisation against a plain C++ reference (forward in both modes,
// running-statistic updates over several steps), gradients by central
// differences in double and float-versus-double agreement.
#include <cmath>

#include "graph/ops/launch.h"
#include "graph/ops/norm.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

struct RefBn {
  std::vector<double> y, mean, var_biased, var_unbiased;
};

RefBn ref_bn_train(const std::vector<double>& x, const Shape& s, const std::vector<double>& w,
                   const std::vector<double>& b, double eps) {
  int64_t N = s[0], C = s[1], HW = s[2] * s[3];
  double M = static_cast<double>(N * HW);
  RefBn r;
  r.y.resize(x.size());
  for (int64_t c = 0; c < C; ++c) {
    double sum = 0;
    for (int64_t n = 0; n < N; ++n)
      for (int64_t i = 0; i < HW; ++i) sum += x[static_cast<size_t>((n * C + c) * HW + i)];
    double mean = sum / M, sq = 0;
    for (int64_t n = 0; n < N; ++n)
      for (int64_t i = 0; i < HW; ++i) {
        double d = x[static_cast<size_t>((n * C + c) * HW + i)] - mean;
        sq += d * d;
      }
    r.mean.push_back(mean);
    r.var_biased.push_back(sq / M);
    r.var_unbiased.push_back(sq / (M - 1));
    double inv = 1 / std::sqrt(sq / M + eps);
    for (int64_t n = 0; n < N; ++n)
      for (int64_t i = 0; i < HW; ++i) {
        size_t o = static_cast<size_t>((n * C + c) * HW + i);
        r.y[o] = (x[o] - mean) * inv * w[static_cast<size_t>(c)] + b[static_cast<size_t>(c)];
      }
  }
  return r;
}

// Odd sizes, batch > 1, non-square; H*W (77) is no multiple of any group size.
const Shape kShape = {3, 5, 7, 11};
// A feature map larger than the reduction group, so work-items loop.
const Shape kLarge = {2, 4, 37, 41};

TEST(BatchNorm, TrainingForwardAndRunningStatsMatchReference) {
  for (bool per_pixel : {false, true})
  for (const Shape& s : {kShape, kLarge}) {
    SCOPED_TRACE(shape_str(s) + (per_pixel ? " a pixel per work-item" : ""));
    ScopedPixelTiles pixel_tiles(per_pixel);
    int64_t C = s[1];
    // An offset mean: a one-pass variance would lose digits in float.
    auto x = random_values(numel(s), 2.0, 4.0, 21);
    auto w = random_values(C, 0.5, 1.5, 22);
    auto b = random_values(C, -1, 1, 23);
    auto rm0 = random_values(C, -0.5, 0.5, 24);
    auto rv0 = random_values(C, 0.5, 2.0, 25);
    for (auto* v : {&x, &w, &b, &rm0, &rv0})
      for (auto& e : *v) e = static_cast<float>(e);
    const double momentum = 0.1, eps = 1e-5;
    Graph g(DType::F32);
    Tensor xi = g.input("x", s), wi = g.input("w", {C}), bi = g.input("b", {C});
    Tensor rm = g.state("bn.running_mean", {C}, Init::values(rm0));
    Tensor rv = g.state("bn.running_var", {C}, Init::values(rv0));
    Tensor y = batch_norm2d(xi, wi, bi, rm, rv, true, momentum, eps);
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{y}});
    exe.set_input(xi, x);
    exe.set_input(wi, w);
    exe.set_input(bi, b);
    RefBn ref = ref_bn_train(x, s, w, b, eps);
    // With M = N*H*W values the unbiased variance is the biased one times
    // M/(M-1): at momentum 0.1 that is >= 1e-4 relative in running_var, well
    // above the tolerance, so a biased update fails the check.
    std::vector<double> erm = rm0, erv = rv0;
    for (int step = 0; step < 3; ++step) {
      exe.run();
      EXPECT_LE(max_rel_error(exe.read(y), ref.y), 2e-5) << "step " << step;
      for (int64_t c = 0; c < C; ++c) {
        size_t k = static_cast<size_t>(c);
        erm[k] = (1 - momentum) * erm[k] + momentum * ref.mean[k];
        erv[k] = (1 - momentum) * erv[k] + momentum * ref.var_unbiased[k];
      }
      auto grm = store.read("bn.running_mean"), grv = store.read("bn.running_var");
      for (int64_t c = 0; c < C; ++c) {
        size_t k = static_cast<size_t>(c);
        EXPECT_NEAR(grm[k], erm[k], 1e-5 * std::max(1.0, std::fabs(erm[k]))) << "running_mean[" << c << "] step " << step;
        EXPECT_NEAR(grv[k], erv[k], 1e-5 * std::max(1.0, std::fabs(erv[k]))) << "running_var[" << c << "] step " << step;
      }
    }
  }
}

TEST(BatchNorm, TrainingWithoutRunningStats) {
  int64_t C = kShape[1];
  auto x = random_values(numel(kShape), -1, 1, 31);
  auto w = random_values(C, 0.5, 1.5, 32);
  auto b = random_values(C, -1, 1, 33);
  auto y = run_op(DType::F32,
                  [&](Graph&, const std::vector<Tensor>& in) { return batch_norm2d(in[0], in[1], in[2], {}, {}, true); },
                  {kShape, {C}, {C}}, {x, w, b});
  EXPECT_LE(max_rel_error(y, ref_bn_train(x, kShape, w, b, 1e-5).y), 2e-5);
}

TEST(BatchNorm, EvaluationUsesRunningStats) {
  int64_t C = kShape[1];
  auto x = random_values(numel(kShape), -2, 2, 41);
  auto w = random_values(C, 0.5, 1.5, 42);
  auto b = random_values(C, -1, 1, 43);
  auto rm = random_values(C, -0.5, 0.5, 44);
  auto rv = random_values(C, 0.5, 2.0, 45);
  const double eps = 1e-3;
  auto y = run_op(DType::F32,
                  [&](Graph&, const std::vector<Tensor>& in) {
                    return batch_norm2d(in[0], in[1], in[2], in[3], in[4], false, 0.1, eps);
                  },
                  {kShape, {C}, {C}, {C}, {C}}, {x, w, b, rm, rv});
  std::vector<double> ref(x.size());
  int64_t HW = kShape[2] * kShape[3];
  for (size_t i = 0; i < x.size(); ++i) {
    size_t c = static_cast<size_t>((static_cast<int64_t>(i) / HW) % C);
    ref[i] = (x[i] - rm[c]) / std::sqrt(rv[c] + eps) * w[c] + b[c];
  }
  EXPECT_LE(max_rel_error(y, ref), 2e-6);
}

// Evaluation mode must not touch the running statistics.
TEST(BatchNorm, EvaluationLeavesStateUnchanged) {
  Graph g(DType::F32);
  Tensor x = g.input("x", kShape);
  BatchNorm2d bn = make_batch_norm2d(g, "bn1", kShape[1]);
  Tensor y = bn(x, false);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{y}});
  exe.set_input(x, random_values(numel(kShape), -1, 1, 51));
  exe.run();
  exe.run();
  EXPECT_EQ(store.read("bn1.running_mean"), std::vector<double>(5, 0.0));
  EXPECT_EQ(store.read("bn1.running_var"), std::vector<double>(5, 1.0));
}

BuildFn train_bn() {
  return [](Graph& g, const std::vector<Tensor>& in) {
    int64_t C = in[0].dim(1);
    Tensor rm = g.state("rm", {C}, Init::zeros());
    Tensor rv = g.state("rv", {C}, Init::constant(1.0));
    return batch_norm2d(in[0], in[1], in[2], rm, rv, true);
  };
}

// In both launch shapes of the elementwise passes: a channel plane per
// work-item (CPUs) and a pixel per work-item (other devices).
TEST(BatchNorm, TrainingGradients) {
  for (bool per_pixel : {false, true}) {
    ScopedPixelTiles pixel_tiles(per_pixel);
    expect_gradients_match(train_bn(), {{{2, 3, 5, 7}, -1, 1}, {{3}, 0.5, 1.5}, {{3}, -1, 1}});
  }
}

// Gradients depend on the batch statistics through every element: a
// follow-on nonlinearity makes the incoming gradient non-uniform per channel.
TEST(BatchNorm, TrainingGradientsThroughNonlinearity) {
  expect_gradients_match(
      [](Graph& g, const std::vector<Tensor>& in) {
        Tensor y = batch_norm2d(in[0], in[1], in[2], {}, {}, true);
        (void)g;
        return tanh(y);
      },
      {{{3, 2, 4, 5}, -1, 1}, {{2}, 0.5, 1.5}, {{2}, -1, 1}});
}

// Running statistics are buffers, not differentiable inputs (as in PyTorch):
// here they are State tensors with random values.
BuildFn eval_bn() {
  return [](Graph& g, const std::vector<Tensor>& in) {
    int64_t C = in[0].dim(1);
    Tensor rm = g.state("rm", {C}, Init::uniform(-0.5, 0.5, 5));
    Tensor rv = g.state("rv", {C}, Init::uniform(0.5, 2.0, 6));
    return batch_norm2d(in[0], in[1], in[2], rm, rv, false);
  };
}

TEST(BatchNorm, EvaluationGradients) {
  for (bool per_pixel : {false, true}) {
    ScopedPixelTiles pixel_tiles(per_pixel);
    expect_gradients_match(eval_bn(), {{{2, 3, 5, 7}, -1, 1}, {{3}, 0.5, 1.5}, {{3}, -1, 1}});
  }
}

TEST(BatchNorm, FloatMatchesDouble) {
  expect_f32_matches_f64(train_bn(), {{kLarge, -1, 1}, {{4}, 0.5, 1.5}, {{4}, -1, 1}}, 2e-5);
  expect_f32_matches_f64(eval_bn(), {{kShape, -1, 1}, {{5}, 0.5, 1.5}, {{5}, -1, 1}}, 2e-6);
}

TEST(BatchNorm, ShapeErrorsNameTheOp) {
  Graph g;
  Tensor x = g.input("x", {2, 3, 4, 4});
  Tensor w = g.input("w", {4}), b = g.input("b", {3});
  try {
    batch_norm2d(x, w, b, {}, {}, true);
    FAIL() << "a weight of the wrong channel count was accepted";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("batch_norm2d"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,3,4,4]"), std::string::npos) << msg;
    EXPECT_NE(msg.find("weight"), std::string::npos) << msg;
  }
  Tensor w3 = g.input("w3", {3});
  EXPECT_THROW(batch_norm2d(x, w3, b, {}, {}, false), GraphError);  // eval without running stats
  Tensor one = g.input("one", {1, 3, 1, 1});
  EXPECT_THROW(batch_norm2d(one, w3, b, {}, {}, true), GraphError);  // one value per channel
  Tensor x3 = g.input("x3", {2, 3, 4});
  EXPECT_THROW(batch_norm2d(x3, w3, b, {}, {}, true), GraphError);
}

}  // namespace
}  // namespace clg::test
