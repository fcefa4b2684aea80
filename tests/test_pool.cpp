// Max, average and global average pooling against plain C++ references,
// PyTorch's tie rule for the max-pool gradient, gradients by central
// differences in double and float-versus-double agreement.
#include <cmath>

#include "graph/ops/launch.h"
#include "graph/ops/pool.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

const std::vector<std::pair<Shape, PoolWindow>> kCases = {
    {{2, 3, 13, 17}, {3, 2, 1}},  // the ResNet stem pool on odd sizes
    {{3, 2, 12, 9}, {3, 2, 1}},   // even height
    {{2, 2, 11, 8}, {2, 2, 0}},
    {{1, 3, 9, 10}, {3, 1, 1}},
    {{3, 2, 11, 8}, {5, 3, 2}},
    {{2, 3, 10, 13}, {3, 1, 0}},  // the SSIM pool
    {{2, 3, 5, 1}, {3, 2, 1}},    // one column: every window reaches past the row
    {{1, 2, 9, 2}, {3, 2, 1}},
    {{1, 2, 9, 70}, {3, 2, 1}},   // 34 inner columns: two 16-wide blocks and a tail
};

TEST(MaxPool, MatchesReference) {
  for (bool per_pixel : {false, true})
  for (const auto& [s, w] : kCases) {
    SCOPED_TRACE(shape_str(s) + " k" + std::to_string(w.k) + " s" + std::to_string(w.s) + " p" + std::to_string(w.p) +
                 (per_pixel ? ", a pixel per work-item" : ""));
    ScopedPixelTiles pixel_tiles(per_pixel);
    auto x = random_values(numel(s), -1, 1, 1);
    for (auto& v : x) v = static_cast<float>(v);
    Shape os;
    auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return max_pool2d(in[0], w.k, w.s, w.p); },
                    {s}, {x}, &os);
    auto ref = ref_pool(x, s, w, true);
    ASSERT_EQ(static_cast<size_t>(numel(os)), ref.size());
    EXPECT_EQ(y, ref);
  }
}

// A NaN in a window makes its maximum NaN, in the vectorised inner columns
// of the stem pool as at the row ends (PyTorch's rule).
TEST(MaxPool, NaNPropagates) {
  const Shape s = {1, 2, 9, 70};
  const PoolWindow w{3, 2, 1};
  auto x = random_values(numel(s), -1, 1, 7);
  for (size_t i : {0ul, 75ul, 200ul, 417ul, 639ul, 700ul, 1259ul}) x[i] = std::nan("");
  auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return max_pool2d(in[0], 3, 2, 1); }, {s},
                  {x});
  const int64_t OH = 5, OW = 35;
  ASSERT_EQ(static_cast<int64_t>(y.size()), 2 * OH * OW);
  int nans = 0;
  for (int64_t c = 0; c < 2; ++c)
    for (int64_t oh = 0; oh < OH; ++oh)
      for (int64_t ow = 0; ow < OW; ++ow) {
        bool has_nan = false;
        for (int64_t h = oh * w.s - w.p; h < oh * w.s - w.p + w.k; ++h)
          for (int64_t col = ow * w.s - w.p; col < ow * w.s - w.p + w.k; ++col)
            if (h >= 0 && h < 9 && col >= 0 && col < 70) has_nan |= std::isnan(x[static_cast<size_t>((c * 9 + h) * 70 + col)]);
        const double v = y[static_cast<size_t>((c * OH + oh) * OW + ow)];
        EXPECT_EQ(std::isnan(v), has_nan) << "channel " << c << " output " << oh << "," << ow;
        nans += has_nan;
      }
  EXPECT_GT(nans, 10);
}

// Zero padding must not win against negative inputs.
TEST(MaxPool, PaddingNeverWins) {
  Shape s = {1, 2, 5, 6};
  auto x = random_values(numel(s), -3, -1, 2);
  auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return max_pool2d(in[0], 3, 2, 1); }, {s}, {x});
  for (double v : y) EXPECT_LT(v, -0.5);
}

// With many ties, the whole gradient lands on the first maximum in scan
// order, as PyTorch's CPU kernel does.
TEST(MaxPool, TiesRouteGradientToFirstMaximum) {
  for (bool per_pixel : {false, true})
  for (const auto& [s, w] : kCases) {
    SCOPED_TRACE(shape_str(s) + " k" + std::to_string(w.k) + (per_pixel ? ", a pixel per work-item" : ""));
    ScopedPixelTiles pixel_tiles(per_pixel);
    auto x = random_values(numel(s), 0, 3, 3);
    for (auto& v : x) v = std::floor(v);  // values 0, 1, 2: ties everywhere
    std::vector<int64_t> argmax;
    auto ref_y = ref_pool(x, s, w, true, &argmax);
    auto gy = random_values(static_cast<int64_t>(ref_y.size()), -1, 1, 4);
    std::vector<double> ref_dx(x.size(), 0.0);
    for (size_t o = 0; o < argmax.size(); ++o) ref_dx[static_cast<size_t>(argmax[o])] += gy[o];
    Graph g(DType::F32);
    Tensor xi = g.input("x", s);
    Tensor y = max_pool2d(xi, w.k, w.s, w.p);
    Tensor wts = g.constant("w", y.shape(), gy);
    Tensor loss = sum(mul(y, wts));
    Tensor dx = backward(loss, {xi})[xi];
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{dx}});
    exe.set_input(xi, x);
    exe.run();
    EXPECT_LE(max_rel_error(exe.read(dx), ref_dx), 1e-6);
  }
}

TEST(MaxPool, Gradients) {
  for (const auto& [s, w] : kCases) {
    SCOPED_TRACE(shape_str(s) + " k" + std::to_string(w.k));
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return max_pool2d(in[0], w.k, w.s, w.p); },
                           {{s, -1, 1}}, {1e-6, 1e-5, 1e-7, 24});
  }
}

TEST(MaxPool, FloatMatchesDouble) {
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return max_pool2d(in[0], 3, 2, 1); },
                         {{{2, 3, 13, 17}, -1, 1}}, 1e-7);
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return max_pool2d(in[0], 3, 2, 1); },
                         {{{1, 2, 9, 70}, -1, 1}}, 1e-7);
}

TEST(AvgPool, MatchesReference) {
  for (const auto& [s, w] : kCases) {
    SCOPED_TRACE(shape_str(s) + " k" + std::to_string(w.k) + " s" + std::to_string(w.s) + " p" + std::to_string(w.p));
    auto x = random_values(numel(s), -1, 1, 5);
    auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return avg_pool2d(in[0], w.k, w.s, w.p); },
                    {s}, {x});
    EXPECT_LE(max_rel_error(y, ref_pool(x, s, w, false)), 1e-6);
  }
}

TEST(AvgPool, Gradients) {
  for (const auto& [s, w] : kCases) {
    SCOPED_TRACE(shape_str(s) + " k" + std::to_string(w.k));
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return avg_pool2d(in[0], w.k, w.s, w.p); },
                           {{s, -1, 1}}, {1e-6, 1e-5, 1e-7, 24});
  }
}

TEST(AvgPool, FloatMatchesDouble) {
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return avg_pool2d(in[0], 3, 1, 0); },
                         {{{2, 3, 10, 13}, -1, 1}}, 1e-6);
}

TEST(GlobalAvgPool, MatchesReferenceAndGradients) {
  Shape s = {3, 5, 7, 11};
  auto x = random_values(numel(s), -1, 1, 6);
  Shape os;
  auto y = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return global_avg_pool(in[0]); }, {s}, {x}, &os);
  EXPECT_EQ(os, (Shape{3, 5, 1, 1}));
  std::vector<double> ref(15, 0.0);
  for (size_t i = 0; i < x.size(); ++i) ref[i / 77] += x[i] / 77;
  EXPECT_LE(max_rel_error(y, ref), 1e-6);
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return global_avg_pool(in[0]); }, {{s, -1, 1}});
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return global_avg_pool(in[0]); }, {{s, -1, 1}}, 1e-6);
}

TEST(Pool, BadWindowsNameTheOp) {
  Graph g;
  Tensor x = g.input("x", {2, 3, 4, 4});
  try {
    max_pool2d(x, 3, 2, 2);
    FAIL() << "padding above half the kernel was accepted";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("max_pool2d"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,3,4,4]"), std::string::npos) << msg;
  }
  EXPECT_THROW(avg_pool2d(x, 5, 1, 0), GraphError);  // window larger than the input
  EXPECT_THROW(avg_pool2d(x, 3, 0, 0), GraphError);
  Tensor x3 = g.input("x3", {3, 4, 4});
  EXPECT_THROW(max_pool2d(x3), GraphError);
  EXPECT_THROW(global_avg_pool(x3), GraphError);
}

}  // namespace
}  // namespace clg::test

