// Nearest and bilinear resampling and the coordinate channels against plain
// C++ references (bilinear: a port of PyTorch's align_corners=False CPU
// kernel, plus small cases worked by hand), gradients by central differences
// in double, the bilinear adjoint checked element by element, and
// float-versus-double agreement.
#include <cmath>

#include "graph/ops/launch.h"
#include "graph/ops/resample.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

// Both launch shapes: whole planes per work-item (CPUs) and a pixel per
// work-item (other devices).
TEST(UpsampleNearest, MatchesReference) {
  for (bool per_pixel : {false, true})
  for (int f : {2, 3}) {
    ScopedPixelTiles pixel_tiles(per_pixel);
    Shape s = {2, 3, 5, 7};
    auto x = random_values(numel(s), -1, 1, 1);
    Shape os;
    auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return upsample_nearest(in[0], f); }, {s},
                    {x}, &os);
    EXPECT_EQ(os, (Shape{2, 3, 5 * f, 7 * f}));
    EXPECT_LE(max_rel_error(y, ref_nearest(x, s, f)), 1e-7) << "factor " << f << (per_pixel ? ", per pixel" : "");
  }
}

TEST(UpsampleNearest, GradientsAndPrecision) {
  for (bool per_pixel : {false, true}) {
    ScopedPixelTiles pixel_tiles(per_pixel);
    expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return upsample_nearest2x(in[0]); },
                           {{{2, 3, 5, 7}, -1, 1}});
    expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return upsample_nearest(in[0], 3); },
                           {{{1, 2, 3, 4}, -1, 1}});
  }
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return upsample_nearest2x(in[0]); },
                         {{{2, 3, 5, 7}, -1, 1}}, 1e-6);
}

// F.interpolate(torch.arange(4.).view(1,1,2,2), size=(4,4), mode="bilinear",
// align_corners=False) (the well-known 0, .25, .75, 1 rows), and the same to
// size (3, 5), worked by hand from the source-index rule.
TEST(ResizeBilinear, MatchesPyTorchValues) {
  auto y = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return resize_bilinear(in[0], 4, 4); },
                  {{1, 1, 2, 2}}, {{0, 1, 2, 3}});
  std::vector<double> expect = {0.0, 0.25, 0.75, 1.0, 0.5, 0.75, 1.25, 1.5, 1.5, 1.75, 2.25, 2.5, 2.0, 2.25, 2.75, 3.0};
  EXPECT_LE(max_rel_error(y, expect), 1e-7);
  // Row taps for 2 -> 3: sources 0 (clamped from -1/6), 0.5, 1.1667 -> rows
  // 0, 0.5, 1 (the last clamped). Column taps for 2 -> 5: 0, 0.1, 0.5, 0.9, 1.
  auto z = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return resize_bilinear(in[0], 3, 5); },
                  {{1, 1, 2, 2}}, {{0, 1, 2, 3}});
  std::vector<double> expect2 = {0.0, 0.1, 0.5, 0.9, 1.0, 1.0, 1.1, 1.5, 1.9, 2.0, 2.0, 2.1, 2.5, 2.9, 3.0};
  EXPECT_LE(max_rel_error(z, expect2), 1e-6);
}

struct ResizeCase {
  Shape in;
  int64_t oh, ow;
};

const std::vector<ResizeCase> kResizes = {
    {{2, 3, 4, 5}, 8, 10},    // x2
    {{2, 2, 5, 3}, 17, 11},   // non-integer ratios, non-square
    {{1, 3, 16, 20}, 7, 9},   // downsampling
    {{2, 1, 4, 5}, 32, 40},   // x8: disp_3 to full resolution
    {{1, 2, 6, 7}, 6, 13},    // one axis unchanged
};

TEST(ResizeBilinear, MatchesReference) {
  for (const auto& c : kResizes) {
    SCOPED_TRACE(shape_str(c.in) + " -> " + std::to_string(c.oh) + "x" + std::to_string(c.ow));
    auto x = random_values(numel(c.in), -1, 1, 2);
    for (auto& v : x) v = static_cast<float>(v);
    auto y = run_op(DType::F32,
                    [&](Graph&, const std::vector<Tensor>& in) { return resize_bilinear(in[0], c.oh, c.ow); }, {c.in},
                    {x});
    EXPECT_LE(max_rel_error(y, ref_bilinear(x, c.in, c.oh, c.ow, false)), 2e-6);
  }
}

// The separable input gradient (rows, then columns) equals R^T g at every
// element, not only at the sampled finite-difference points, in work-groups
// of one (CPUs) and of 64 work-items (other devices).
TEST(ResizeBilinear, BackwardIsTheAdjoint) {
  if (!device_has_fp64()) GTEST_SKIP() << "device has no fp64 support";
  for (bool per_pixel : {false, true})
  for (const auto& c : kResizes) {
    SCOPED_TRACE(shape_str(c.in) + " -> " + std::to_string(c.oh) + "x" + std::to_string(c.ow) +
                 (per_pixel ? ", a pixel per work-item" : ""));
    ScopedPixelTiles pixel_tiles(per_pixel);
    Graph g(DType::F64);
    Tensor xi = g.input("x", c.in);
    Tensor y = resize_bilinear(xi, c.oh, c.ow);
    auto w = random_values(y.numel(), -1, 1, 3);
    Tensor loss = sum(mul(y, g.constant("w", y.shape(), w)));
    Tensor dx = backward(loss, {xi})[xi];
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{dx}});
    exe.set_input(xi, random_values(numel(c.in), -1, 1, 4));
    exe.run();
    EXPECT_LE(max_rel_error(exe.read(dx), ref_bilinear(w, c.in, c.oh, c.ow, true)), 1e-12);
  }
}

TEST(ResizeBilinear, Gradients) {
  for (const auto& c : kResizes) {
    SCOPED_TRACE(shape_str(c.in) + " -> " + std::to_string(c.oh) + "x" + std::to_string(c.ow));
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return resize_bilinear(in[0], c.oh, c.ow); },
                           {{c.in, -1, 1}}, {1e-6, 1e-5, 1e-7, 24});
  }
}

// Non-dyadic ratios (5/17, 3/11) put the tap weights themselves a few float
// ulps off, as in PyTorch's float kernel, hence 5e-6.
TEST(ResizeBilinear, FloatMatchesDouble) {
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return resize_bilinear(in[0], 17, 11); },
                         {{{2, 2, 5, 3}, -1, 1}}, 5e-6);
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return resize_bilinear(in[0], 7, 9); },
                         {{{1, 3, 16, 20}, -1, 1}}, 5e-6);
}

TEST(CoordChannels, RowAndColumnScaledToUnitRange) {
  for (auto [H, W] : {std::pair<int64_t, int64_t>{5, 8}, {1, 3}, {7, 1}}) {
    Graph g(DType::F32);
    Tensor c = coord_channels(g, 3, H, W);
    ASSERT_EQ(c.shape(), (Shape{3, 2, H, W}));
    StateStore store(runtime());
    Executable exe(runtime(), g, store, {{c}});
    exe.run();
    auto v = exe.read(c);
    for (int64_t n = 0; n < 3; ++n)
      for (int64_t h = 0; h < H; ++h)
        for (int64_t w = 0; w < W; ++w) {
          double ei = H > 1 ? -1.0 + 2.0 * h / (H - 1) : -1.0;
          double ej = W > 1 ? -1.0 + 2.0 * w / (W - 1) : -1.0;
          EXPECT_NEAR(v[static_cast<size_t>(((n * 2 + 0) * H + h) * W + w)], ei, 1e-7);
          EXPECT_NEAR(v[static_cast<size_t>(((n * 2 + 1) * H + h) * W + w)], ej, 1e-7);
        }
  }
}

TEST(Resample, BadShapesNameTheOp) {
  Graph g;
  Tensor x3 = g.input("x3", {2, 3, 4});
  try {
    upsample_nearest2x(x3);
    FAIL() << "a rank-3 tensor was accepted";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("upsample_nearest"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,3,4]"), std::string::npos) << msg;
  }
  Tensor x = g.input("x", {1, 1, 4, 4});
  EXPECT_THROW(resize_bilinear(x, 0, 3), GraphError);
  EXPECT_THROW(upsample_nearest(x, 0), GraphError);
  EXPECT_THROW(coord_channels(g, 0, 3, 3), GraphError);
}

}  // namespace
}  // namespace clg::test
