// Reductions and shape ops against plain C++ references on awkward shapes,
// with finite-difference gradients and float-versus-double checks.
#include <algorithm>
#include <cmath>
#include <numeric>

#include "graph/ops/launch.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

Tensor reduce_by(const std::string& kind, Tensor x, std::vector<int> axes, bool keep) {
  if (kind == "sum") return sum(x, axes, keep);
  if (kind == "mean") return mean(x, axes, keep);
  if (kind == "max") return max(x, axes, keep);
  return min(x, axes, keep);
}

const std::vector<std::pair<Shape, std::vector<int>>> kReductions = {
    {{3, 5, 7, 9}, {0, 2, 3}},  // bias gradient of NCHW
    {{2, 3, 33, 40}, {0, 2, 3}},  // the same, rows longer than a work-group
    {{3, 5, 7, 9}, {2, 3}},     // spatial mean
    {{3, 5, 7, 9}, {1}},        // over channels
    {{3, 5, 7, 9}, {}},         // everything
    {{1000, 3}, {0}},           // long reduction, strided
    {{2, 3001}, {1}},           // long contiguous reduction (work-group path)
    {{5, 100}, {1}},            // work-group path, fewer values than the group's 128 lanes
    {{7, 1, 13}, {1}},          // size-1 axis
};

TEST(Reduce, MatchesReference) {
  // Work-groups of 128 (other devices) and a work-item per output looping
  // over 16-lane vectors (CPUs).
  for (bool per_pixel : {false, true})
  for (std::string kind : {"sum", "mean", "max", "min"}) {
    ScopedPixelTiles pixel_tiles(per_pixel);
    for (const auto& [shape, axes] : kReductions) {
      for (bool keep : {false, true}) {
        auto x = random_values(numel(shape), -3, 3, 5);
        for (auto& v : x) v = static_cast<float>(v);
        Shape out;
        auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return reduce_by(kind, in[0], axes, keep); },
                        {shape}, {x}, &out);
        std::vector<int> all_axes = axes;
        if (all_axes.empty()) {
          all_axes.resize(shape.size());
          std::iota(all_axes.begin(), all_axes.end(), 0);
        }
        auto ref = reduce_ref(x, shape, all_axes, kind);
        EXPECT_EQ(numel(out), static_cast<int64_t>(ref.size()));
        if (keep) {
          Shape expect = shape;
          for (int a : all_axes) expect[static_cast<size_t>(a)] = 1;
          EXPECT_EQ(out, expect);
        }
        EXPECT_LE(max_rel_error(y, ref), 2e-6) << kind << " over " << shape_str(shape)
                                               << (per_pixel ? ", work-groups of 128" : "");
      }
    }
  }
}

TEST(Reduce, Gradients) {
  for (std::string kind : {"sum", "mean", "max", "min"}) {
    for (const auto& [shape, axes] : kReductions) {
      if (numel(shape) > 4000) continue;
      SCOPED_TRACE(kind + " over " + shape_str(shape));
      expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return reduce_by(kind, in[0], axes, false); },
                             {{shape, -3, 3}}, {1e-6, 1e-5, 1e-7, 24});
    }
  }
}

TEST(Reduce, FloatMatchesDouble) {
  for (std::string kind : {"sum", "mean", "max"}) {
    SCOPED_TRACE(kind);
    expect_f32_matches_f64([&](Graph&, const std::vector<Tensor>& in) { return reduce_by(kind, in[0], {0, 2, 3}, true); },
                           {{{3, 5, 7, 9}, -3, 3}}, 2e-6);
  }
}

TEST(Reduce, MaxGradientSharedByTies) {
  CLG_REQUIRE_FP64();
  Graph g(DType::F64);
  Tensor x = g.input("x", {2, 3});
  Tensor loss = sum(max(x, {1}));
  auto gr = backward(loss, {x});
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{gr[x]}});
  exe.set_input(x, std::vector<double>{1, 4, 4, 7, 2, 3});
  exe.run();
  EXPECT_EQ(exe.read(gr[x]), (std::vector<double>{0, 0.5, 0.5, 1, 0, 0}));
}

TEST(Reduce, SumToAndBroadcastTo) {
  Shape s = {3, 1, 5};
  auto x = random_values(15, -1, 1, 2);
  auto y = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return broadcast_to(in[0], {2, 3, 4, 5}); },
                  {s}, {x});
  ASSERT_EQ(y.size(), 120u);
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 3; ++b)
      for (int c = 0; c < 4; ++c)
        for (int d = 0; d < 5; ++d)
          EXPECT_FLOAT_EQ(y[static_cast<size_t>(((a * 3 + b) * 4 + c) * 5 + d)], x[static_cast<size_t>(b * 5 + d)]);
  auto z = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return sum_to(in[0], {3, 1, 5}); },
                  {{2, 3, 4, 5}}, {y});
  for (size_t i = 0; i < 15; ++i) EXPECT_NEAR(z[i], 8 * x[i], 1e-5);
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return broadcast_to(in[0], {2, 3, 4, 5}); },
                         {{s}});
  // Rows of 4133 (two chunks of launch_broadcast_rows), the source read along
  // them, and the same with an element per work-item (other devices).
  for (bool per_element : {false, true}) {
    ScopedPixelTiles pixel_tiles(per_element);
    auto v = random_values(3 * 4133, -1, 1, 3);
    auto w = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return broadcast_to(in[0], {2, 3, 2, 4133}); },
                    {{3, 1, 4133}}, {v});
    ASSERT_EQ(w.size(), 2u * 3 * 2 * 4133);
    size_t wrong = 0;
    for (size_t a = 0; a < 2; ++a)
      for (size_t b = 0; b < 3; ++b)
        for (size_t c = 0; c < 2; ++c)
          for (size_t d = 0; d < 4133; ++d)
            wrong += static_cast<float>(w[((a * 3 + b) * 2 + c) * 4133 + d]) != static_cast<float>(v[b * 4133 + d]);
    EXPECT_EQ(wrong, 0u) << (per_element ? "an element per work-item" : "rows");
  }
  Graph g;
  EXPECT_THROW(sum_to(g.input("a", {2, 3}), {4}), GraphError);
  EXPECT_THROW(sum(g.input("b", {2, 3}), {2}), GraphError);
}

TEST(Shape, TransposeMatchesReference) {
  Shape s = {2, 3, 5, 7};
  std::vector<int> perm = {0, 2, 3, 1};
  auto x = random_values(numel(s), -1, 1, 9);
  Shape out;
  auto y = run_op(DType::F32, [&](Graph&, const std::vector<Tensor>& in) { return transpose(in[0], perm); }, {s}, {x},
                  &out);
  EXPECT_EQ(out, (Shape{2, 5, 7, 3}));
  for (int a = 0; a < 2; ++a)
    for (int b = 0; b < 3; ++b)
      for (int c = 0; c < 5; ++c)
        for (int d = 0; d < 7; ++d)
          EXPECT_FLOAT_EQ(y[static_cast<size_t>(((a * 5 + c) * 7 + d) * 3 + b)],
                          x[static_cast<size_t>(((a * 3 + b) * 5 + c) * 7 + d)]);
  expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return transpose(in[0], perm); }, {{s}});
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return transpose(in[0], 0, 1); }, {{{13, 17}}});
  // By rows (launch_broadcast_rows): a strided row of 70 and a contiguous one
  // of 5000 (two chunks, the second partial, and an axis of extent 1 that
  // drops out), each also with an element per work-item (other devices).
  for (bool per_element : {false, true}) {
    ScopedPixelTiles pixel_tiles(per_element);
    SCOPED_TRACE(per_element ? "an element per work-item" : "rows");
    auto a = random_values(3 * 90 * 70, -1, 1, 10);
    auto ya = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return transpose(in[0], {0, 2, 1}); },
                     {{3, 90, 70}}, {a});
    size_t wrong = 0;
    for (size_t i = 0; i < 3; ++i)
      for (size_t j = 0; j < 90; ++j)
        for (size_t k = 0; k < 70; ++k)
          wrong += static_cast<float>(ya[(i * 70 + k) * 90 + j]) != static_cast<float>(a[(i * 90 + j) * 70 + k]);
    EXPECT_EQ(wrong, 0u);
    auto b = random_values(2 * 3 * 5000, -1, 1, 11);
    auto yb = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return transpose(in[0], {2, 1, 0, 3}); },
                     {{2, 3, 1, 5000}}, {b});
    wrong = 0;
    for (size_t i = 0; i < 2; ++i)
      for (size_t j = 0; j < 3; ++j)
        for (size_t k = 0; k < 5000; ++k)
          wrong += static_cast<float>(yb[(j * 2 + i) * 5000 + k]) != static_cast<float>(b[(i * 3 + j) * 5000 + k]);
    EXPECT_EQ(wrong, 0u);
  }
}

TEST(Shape, SliceAndConcat) {
  Shape s = {3, 10, 7};
  auto x = random_values(numel(s), -1, 1, 4);
  Shape out;
  auto y = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return slice(in[0], 1, 2, -3); }, {s}, {x},
                  &out);
  EXPECT_EQ(out, (Shape{3, 5, 7}));
  for (int a = 0; a < 3; ++a)
    for (int b = 0; b < 5; ++b)
      for (int c = 0; c < 7; ++c)
        EXPECT_FLOAT_EQ(y[static_cast<size_t>((a * 5 + b) * 7 + c)], x[static_cast<size_t>((a * 10 + b + 2) * 7 + c)]);
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return slice(in[0], 2, 1, 6); }, {{s}});

  Shape sa = {2, 3, 4, 5}, sb = {2, 1, 4, 5}, sc = {2, 6, 4, 5};
  auto a = random_values(numel(sa), -1, 1, 1), b = random_values(numel(sb), -1, 1, 2), c = random_values(numel(sc), -1, 1, 3);
  auto cat = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return concat(in, 1); }, {sa, sb, sc},
                    {a, b, c}, &out);
  EXPECT_EQ(out, (Shape{2, 10, 4, 5}));
  for (int n = 0; n < 2; ++n)
    for (int ch = 0; ch < 10; ++ch)
      for (int i = 0; i < 20; ++i) {
        double expect = ch < 3 ? a[static_cast<size_t>((n * 3 + ch) * 20 + i)]
                               : ch < 4 ? b[static_cast<size_t>(n * 20 + i)]
                                        : c[static_cast<size_t>((n * 6 + ch - 4) * 20 + i)];
        EXPECT_FLOAT_EQ(cat[static_cast<size_t>((n * 10 + ch) * 20 + i)], expect);
      }
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return concat(in, 1); }, {{sa}, {sb}, {sc}});
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return concat(in, -1); },
                         {{{3, 2}}, {{3, 5}}});
}

TEST(Shape, ReshapeIsAViewWithGradient) {
  Graph g;
  Tensor x = g.input("x", {4, 6});
  Tensor r = reshape(x, {3, -1});
  EXPECT_EQ(r.shape(), (Shape{3, 8}));
  EXPECT_THROW(reshape(x, {5, -1}), GraphError);
  EXPECT_THROW(reshape(x, {-1, -1}), GraphError);
  expect_gradients_match(
      [](Graph&, const std::vector<Tensor>& in) { return mul(reshape(in[0], {6, 4}), reshape(in[1], {6, 4})); },
      {{{4, 6}}, {{2, 12}}});
}

TEST(Shape, BadArgumentsNameTheProblem) {
  Graph g;
  Tensor x = g.input("x", {2, 3});
  EXPECT_THROW(transpose(x, std::vector<int>{0, 0}), GraphError);
  EXPECT_THROW(slice(x, 1, 2, 2), GraphError);
  EXPECT_THROW(slice(x, 3, 0, 1), GraphError);
  EXPECT_THROW(concat({x, g.input("y", {3, 3})}, 1), GraphError);
  try {
    concat({x, g.input("z", {3, 4})}, 1);
    FAIL();
  } catch (const GraphError& e) {
    EXPECT_NE(std::string(e.what()).find("op concat"), std::string::npos) << e.what();
  }
}

}  // namespace
}  // namespace clg::test
