// Relative-position logits and the spatial self-attention block (spec 2.3,
// 2.8) against plain C++ references, gradients by central differences in
// double, float-versus-double agreement.
#include <cmath>

#include "graph/ops/attention.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

// Tables larger than the map (Hm > H, Wm > W): only the central rows are used.
const RelPosGeometry kRel = {3, 3, 5, 4, 7, 6};

// expect_gradients_match reads the analytic gradient of input i > 0 after the
// finite-difference runs of input i-1 without re-running at the unperturbed
// point (tests/op_test_util.cpp), which is off by eps times a second
// derivative: ~3e-7 on the attention block, above its tolerance. So each
// input is checked on its own, the others entering as constants of the same
// values.
void expect_gradients_match_each(const BuildFn& build, const std::vector<InputSpec>& inputs,
                                 const GradCheckOptions& opts = {}) {
  for (size_t k = 0; k < inputs.size(); ++k) {
    SCOPED_TRACE("input " + std::to_string(k));
    GradCheckOptions o = opts;
    o.seed = opts.seed + k;  // the free input draws the values the constants would have
    expect_gradients_match(
        [&, k](Graph& g, const std::vector<Tensor>& in) {
          std::vector<Tensor> all;
          for (size_t j = 0; j < inputs.size(); ++j)
            all.push_back(j == k ? in[0]
                                 : g.constant("fixed" + std::to_string(j), inputs[j].shape,
                                              random_values(numel(inputs[j].shape), inputs[j].lo, inputs[j].hi,
                                                            opts.seed + j)));
          return build(g, all);
        },
        {inputs[k]}, o);
  }
}

BuildFn rel_build(const RelPosGeometry& g) {
  return [g](Graph&, const std::vector<Tensor>& in) { return rel_pos_logits(in[0], in[1], in[2], g.H, g.W); };
}

std::vector<InputSpec> rel_inputs(const RelPosGeometry& g) {
  return {{{g.B, g.H * g.W, g.dk}, -1, 1}, {{2 * g.Hm - 1, g.dk}, -1, 1}, {{2 * g.Wm - 1, g.dk}, -1, 1}};
}

TEST(RelPosLogits, MatchesReference) {
  for (const RelPosGeometry& g : {kRel, RelPosGeometry{2, 4, 4, 4, 4, 8}, RelPosGeometry{1, 1, 6, 2, 6, 3}}) {
    SCOPED_TRACE("H=" + std::to_string(g.H) + " W=" + std::to_string(g.W));
    auto q = random_values(g.B * g.H * g.W * g.dk, -1, 1, 1);
    auto rh = random_values((2 * g.Hm - 1) * g.dk, -1, 1, 2);
    auto rw = random_values((2 * g.Wm - 1) * g.dk, -1, 1, 3);
    for (auto* v : {&q, &rh, &rw})
      for (auto& e : *v) e = static_cast<float>(e);
    auto y = run_op(DType::F32, rel_build(g), {{g.B, g.H * g.W, g.dk}, {2 * g.Hm - 1, g.dk}, {2 * g.Wm - 1, g.dk}},
                    {q, rh, rw});
    EXPECT_LE(max_rel_error(y, ref_rel(q, rh, rw, g)), 2e-6);
  }
}

TEST(RelPosLogits, Gradients) {
  expect_gradients_match_each(rel_build(kRel), rel_inputs(kRel));
  // Every table row, used or not, is checked here: the unused ones must be 0.
  RelPosGeometry small = {2, 2, 3, 3, 4, 2};
  expect_gradients_match_each(rel_build(small), rel_inputs(small), {1e-6, 1e-5, 1e-7, 64});
}

TEST(RelPosLogits, FloatMatchesDouble) { expect_f32_matches_f64(rel_build(kRel), rel_inputs(kRel), 2e-6); }

TEST(RelPosLogits, MapLargerThanTablesIsAnError) {
  Graph g;
  Tensor q = g.input("q", {1, 20, 4});
  Tensor rh = g.input("rh", {5, 4});  // Hm = 3
  Tensor rw = g.input("rw", {9, 4});  // Wm = 5
  try {
    rel_pos_logits(q, rh, rw, 4, 5);
    FAIL() << "a 4x5 map with tables for 3x5 was accepted";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("rel_pos_logits"), std::string::npos) << msg;
    EXPECT_NE(msg.find("at most 3x5"), std::string::npos) << msg;
  }
  Tensor q15 = g.input("q15", {1, 15, 4});
  EXPECT_EQ(rel_pos_logits(q15, rh, rw, 3, 5).shape(), (Shape{1, 15, 15}));
  EXPECT_THROW(rel_pos_logits(q15, rh, rw, 5, 3), GraphError);   // W fits, H does not
  Tensor rh_even = g.input("rh_even", {4, 4});
  EXPECT_THROW(rel_pos_logits(q15, rh_even, rw, 3, 5), GraphError);
}

// --- the whole block ----------------------------------------------------------

struct Block {
  int64_t N, D, dk, H, W, Hm, Wm;
  int heads;
  bool scale;
};

// Inputs: F, wq, bq, wk, bk, wv, bv, wo, bo, r_h, r_w.
std::vector<Shape> block_shapes(const Block& b) {
  int64_t dkh = b.dk / b.heads;
  return {{b.N, b.D, b.H, b.W}, {b.dk, b.D}, {b.dk}, {b.dk, b.D}, {b.dk}, {b.D, b.D}, {b.D}, {b.D, b.D}, {b.D},
          {2 * b.Hm - 1, dkh}, {2 * b.Wm - 1, dkh}};
}

std::vector<InputSpec> block_inputs(const Block& b) {
  std::vector<InputSpec> out;
  auto shapes = block_shapes(b);
  for (size_t i = 0; i < shapes.size(); ++i) out.push_back({shapes[i], i == 0 ? -1.0 : -0.5, i == 0 ? 1.0 : 0.5});
  return out;
}

BuildFn block_build(const Block& b) {
  return [b](Graph&, const std::vector<Tensor>& in) {
    AttentionParams p{in[1], in[2], in[3], in[4], in[5], in[6], in[7], in[8], in[9], in[10]};
    return spatial_self_attention(in[0], p, {b.heads, b.scale});
  };
}

// Spec 2.8 written out directly, one token and one head at a time.
std::vector<double> ref_block(const std::vector<std::vector<double>>& v, const Block& b) {
  const auto &F = v[0], &wq = v[1], &bq = v[2], &wk = v[3], &bk = v[4], &wv = v[5], &bv = v[6], &wo = v[7],
             &bo = v[8], &rh = v[9], &rw = v[10];
  int64_t T = b.H * b.W, dkh = b.dk / b.heads, dvh = b.D / b.heads;
  auto at = [](const std::vector<double>& a, int64_t i) { return a[static_cast<size_t>(i)]; };
  std::vector<double> out(F.size());
  for (int64_t n = 0; n < b.N; ++n) {
    auto x = [&](int64_t t, int64_t c) { return at(F, (n * b.D + c) * T + t); };
    auto proj = [&](const std::vector<double>& w, const std::vector<double>& bias, int64_t rows) {
      std::vector<double> r(static_cast<size_t>(T * rows));
      for (int64_t t = 0; t < T; ++t)
        for (int64_t o = 0; o < rows; ++o) {
          double acc = at(bias, o);
          for (int64_t c = 0; c < b.D; ++c) acc += at(w, o * b.D + c) * x(t, c);
          r[static_cast<size_t>(t * rows + o)] = acc;
        }
      return r;
    };
    auto q = proj(wq, bq, b.dk), k = proj(wk, bk, b.dk), val = proj(wv, bv, b.D);
    std::vector<double> G(static_cast<size_t>(T * b.D), 0.0);
    for (int h = 0; h < b.heads; ++h)
      for (int64_t i = 0; i < T; ++i) {
        std::vector<double> logit(static_cast<size_t>(T));
        int64_t yi = i / b.W, xi = i % b.W;
        double m = -INFINITY;
        for (int64_t j = 0; j < T; ++j) {
          int64_t yj = j / b.W, xj = j % b.W;
          double acc = 0;
          for (int64_t d = 0; d < dkh; ++d) {
            double qd = at(q, i * b.dk + h * dkh + d);
            acc += qd * at(k, j * b.dk + h * dkh + d);
            acc += qd * at(rh, (yj - yi + b.Hm - 1) * dkh + d);
            acc += qd * at(rw, (xj - xi + b.Wm - 1) * dkh + d);
          }
          if (b.scale) acc /= std::sqrt(static_cast<double>(dkh));
          logit[static_cast<size_t>(j)] = acc;
          m = std::max(m, acc);
        }
        double z = 0;
        for (auto& l : logit) z += (l = std::exp(l - m));
        for (int64_t j = 0; j < T; ++j)
          for (int64_t e = 0; e < dvh; ++e)
            G[static_cast<size_t>(i * b.D + h * dvh + e)] += logit[static_cast<size_t>(j)] / z * at(val, j * b.D + h * dvh + e);
      }
    for (int64_t t = 0; t < T; ++t)
      for (int64_t c = 0; c < b.D; ++c) {
        double acc = at(bo, c) + x(t, c);
        for (int64_t e = 0; e < b.D; ++e) acc += at(wo, c * b.D + e) * G[static_cast<size_t>(t * b.D + e)];
        out[static_cast<size_t>((n * b.D + c) * T + t)] = acc;
      }
  }
  return out;
}

const Block kBlock = {2, 8, 4, 3, 5, 4, 6, 1, false};       // spec defaults, tables larger than the map
const Block kHeads = {2, 8, 4, 3, 5, 3, 5, 2, true};        // two heads sharing the tables, scaled logits

TEST(SpatialSelfAttention, MatchesReference) {
  for (const Block& b : {kBlock, kHeads, Block{3, 6, 6, 2, 7, 2, 8, 3, false}}) {
    SCOPED_TRACE("heads=" + std::to_string(b.heads) + " scale=" + std::to_string(b.scale));
    auto shapes = block_shapes(b);
    std::vector<std::vector<double>> vals;
    for (size_t i = 0; i < shapes.size(); ++i) {
      auto v = random_values(numel(shapes[i]), i == 0 ? -1 : -0.5, i == 0 ? 1 : 0.5, 10 + i);
      for (auto& e : v) e = static_cast<float>(e);
      vals.push_back(v);
    }
    Shape os;
    auto y = run_op(DType::F32, block_build(b), shapes, vals, &os);
    EXPECT_EQ(os, shapes[0]);
    EXPECT_LE(max_rel_error(y, ref_block(vals, b)), 3e-6);
  }
}

TEST(SpatialSelfAttention, Gradients) {
  for (const Block& b : {kBlock, kHeads}) {
    SCOPED_TRACE("heads=" + std::to_string(b.heads));
    expect_gradients_match_each(block_build(b), block_inputs(b), {1e-6, 1e-5, 1e-7, 16});
  }
}

TEST(SpatialSelfAttention, FloatMatchesDouble) {
  expect_f32_matches_f64(block_build(kBlock), block_inputs(kBlock), 1e-5);
}

TEST(SpatialSelfAttention, ParamsHaveSpecShapesAndNames) {
  Graph g;
  AttentionParams p = make_attention_params(g, "scale_net.attn", 512, 64, 8, 10, 1, 3);
  EXPECT_EQ(p.wq.shape(), (Shape{64, 512}));
  EXPECT_EQ(p.wv.shape(), (Shape{512, 512}));
  EXPECT_EQ(p.wo.shape(), (Shape{512, 512}));
  EXPECT_EQ(p.r_h.shape(), (Shape{15, 64}));
  EXPECT_EQ(p.r_w.shape(), (Shape{19, 64}));
  EXPECT_EQ(p.r_h.name(), "scale_net.attn.rel_h");
  EXPECT_EQ(p.r_h.info().init.kind, Init::Normal);
  EXPECT_DOUBLE_EQ(p.r_h.info().init.b, 1.0 / 8.0);  // N(0, 1/dk): std 1/sqrt(64)
  Tensor f = g.input("f", {1, 512, 8, 10});
  EXPECT_EQ(spatial_self_attention(f, p).shape(), f.shape());
  Tensor big = g.input("big", {1, 512, 9, 10});
  EXPECT_THROW(spatial_self_attention(big, p), GraphError);  // larger than the training map
  EXPECT_THROW(make_attention_params(g, "bad", 512, 64, 8, 10, 3, 3), GraphError);
}

}  // namespace
}  // namespace clg::test
