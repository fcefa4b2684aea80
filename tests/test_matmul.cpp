// matmul and linear against a plain C++ reference on shapes that are no
// multiple of the 6x32 register tile, batched and shared operands, both GEMM
// backends, float-versus-double agreement and finite-difference gradients.
#include <cmath>
#include <optional>
#include <string>

#include "graph/ops/matmul.h"
#include "op_test_util.h"
#include "runtime/cl_error.h"
#include "runtime/settings.h"

namespace clg::test {
namespace {

struct Case {
  int64_t batch_a, batch_b;  // 0: that operand is 2-D
  int64_t m, n, k;
  bool ta, tb;
};

Shape shape_a(const Case& c) {
  Shape s;
  if (c.batch_a) s.push_back(c.batch_a);
  s.push_back(c.ta ? c.k : c.m);
  s.push_back(c.ta ? c.m : c.k);
  return s;
}

Shape shape_b(const Case& c) {
  Shape s;
  if (c.batch_b) s.push_back(c.batch_b);
  s.push_back(c.tb ? c.n : c.k);
  s.push_back(c.tb ? c.k : c.n);
  return s;
}

// C[z] = op(A[z]) op(B[z]) in double, the operands rounded to float first
// when the device computes in float.
std::vector<double> reference(const Case& c, const std::vector<double>& a, const std::vector<double>& b, bool as_float) {
  const int64_t batch = std::max(c.batch_a, c.batch_b) ? std::max(c.batch_a, c.batch_b) : 1;
  auto rd = [&](double v) { return as_float ? static_cast<double>(static_cast<float>(v)) : v; };
  std::vector<double> out(static_cast<size_t>(batch * c.m * c.n));
  for (int64_t z = 0; z < batch; ++z) {
    const double* az = a.data() + (c.batch_a ? z * c.m * c.k : 0);
    const double* bz = b.data() + (c.batch_b ? z * c.k * c.n : 0);
    for (int64_t i = 0; i < c.m; ++i)
      for (int64_t j = 0; j < c.n; ++j) {
        double s = 0;
        for (int64_t q = 0; q < c.k; ++q) {
          double x = c.ta ? az[q * c.m + i] : az[i * c.k + q];
          double y = c.tb ? bz[j * c.k + q] : bz[q * c.n + j];
          s += rd(x) * rd(y);
        }
        out[static_cast<size_t>((z * c.m + i) * c.n + j)] = s;
      }
  }
  return out;
}

std::string describe(const Case& c, const std::string& backend) {
  return backend + " batch " + std::to_string(c.batch_a) + "/" + std::to_string(c.batch_b) + " M=" + std::to_string(c.m) +
         " N=" + std::to_string(c.n) + " K=" + std::to_string(c.k) + (c.ta ? " ta" : "") + (c.tb ? " tb" : "");
}

void expect_matches_reference(const Case& c, const std::string& backend, DType dtype) {
  SCOPED_TRACE(describe(c, backend));
  const Shape sa = shape_a(c), sb = shape_b(c);
  auto a = random_values(numel(sa), -1, 1, 11);
  auto b = random_values(numel(sb), -1, 1, 12);
  Shape out_shape;
  auto y = run_op(
      dtype, [&](Graph&, const std::vector<Tensor>& in) { return matmul(in[0], in[1], c.ta, c.tb, backend); }, {sa, sb},
      {a, b}, &out_shape);
  const bool f32 = dtype == DType::F32;
  auto ref = reference(c, a, b, f32);
  ASSERT_EQ(y.size(), ref.size());
  // Float accumulation error grows like sqrt(K) eps times |x||y|, |x|,|y| <= 1.
  const double tol = f32 ? 4e-6 * static_cast<double>(c.k) + 1e-6 : 1e-12 * static_cast<double>(c.k);
  for (size_t i = 0; i < y.size(); ++i) ASSERT_NEAR(y[i], ref[i], tol) << "element " << i;
}

// M, N, K around the 6x32 tile: 1, below, one past, several tiles plus a remainder.
const int64_t kAwkward[] = {1, 7, 33, 65, 97, 130};

TEST(Matmul, OwnKernelAwkwardShapes) {
  for (int64_t m : kAwkward)
    for (int64_t n : kAwkward) expect_matches_reference({0, 0, m, n, kAwkward[(m + n) % 6], false, false}, "own", DType::F32);
  for (int64_t k : kAwkward) expect_matches_reference({0, 0, 33, 65, k, false, false}, "own", DType::F32);
}

// Products of 8 MFLOP and more get K baked into their program; the small
// ones above share one program with K as an argument.
TEST(Matmul, OwnKernelWithBakedK) {
  expect_matches_reference({0, 0, 131, 97, 333, false, false}, "own", DType::F32);
  expect_matches_reference({0, 0, 131, 97, 333, true, true}, "own", DType::F32);
  expect_matches_reference({3, 0, 61, 97, 231, false, false}, "own", DType::F64);
}

TEST(Matmul, OwnKernelTransposes) {
  for (bool ta : {false, true})
    for (bool tb : {false, true}) {
      expect_matches_reference({0, 0, 97, 65, 33, ta, tb}, "own", DType::F32);
      expect_matches_reference({0, 0, 7, 130, 1, ta, tb}, "own", DType::F32);
    }
}

TEST(Matmul, OwnKernelBatchedAndShared) {
  expect_matches_reference({3, 3, 13, 33, 7, false, false}, "own", DType::F32);  // both batched
  expect_matches_reference({4, 0, 7, 65, 33, false, false}, "own", DType::F32);  // shared B, batch folds into M
  expect_matches_reference({4, 0, 7, 65, 33, true, false}, "own", DType::F32);   // shared B, no folding
  expect_matches_reference({0, 3, 33, 7, 65, false, true}, "own", DType::F32);   // shared A
  expect_matches_reference({2, 2, 65, 1, 97, true, true}, "own", DType::F32);
}

TEST(Matmul, OwnKernelDouble) {
  CLG_REQUIRE_FP64();
  expect_matches_reference({0, 0, 65, 97, 33, false, false}, "own", DType::F64);
  expect_matches_reference({2, 0, 7, 33, 130, true, true}, "own", DType::F64);
  expect_matches_reference({0, 0, 33, 5, 7, true, true}, "own", DType::F64);
}

TEST(Matmul, CLBlastBackend) {
  expect_matches_reference({0, 0, 65, 33, 97, false, false}, "clblast", DType::F32);
  expect_matches_reference({0, 0, 7, 130, 33, true, true}, "clblast", DType::F32);
  expect_matches_reference({3, 3, 13, 33, 7, false, true}, "clblast", DType::F32);
  expect_matches_reference({0, 2, 33, 7, 65, true, false}, "clblast", DType::F32);
}

TEST(Matmul, BackendsAgreeOnLargerProblem) {
  GemmDims d;
  d.m = 200;
  d.n = 160;
  d.k = 300;
  d.trans_b = true;
  auto own = time_gemm(runtime(), d, GemmBackend::Own, 1, true);
  auto blas = time_gemm(runtime(), d, GemmBackend::CLBlast, 1, true);
  ASSERT_EQ(own.c.size(), static_cast<size_t>(d.m * d.n));
  ASSERT_EQ(blas.c.size(), own.c.size());
  EXPECT_LT(max_rel_error(own.c, blas.c), 1e-5);
  EXPECT_GT(own.gflops, 0);
}

TEST(Matmul, Float32MatchesFloat64) {
  CLG_REQUIRE_FP64();
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return matmul(in[0], in[1]); },
                         {{{33, 65}}, {{65, 7}}}, 1e-5);
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return matmul(in[0], in[1], true, true); },
                         {{{2, 40, 9}}, {{2, 35, 40}}}, 1e-5);
}

TEST(Matmul, GradientsAllTransposes) {
  CLG_REQUIRE_FP64();
  for (bool ta : {false, true})
    for (bool tb : {false, true}) {
      Case c{0, 0, 7, 33, 5, ta, tb};
      SCOPED_TRACE(describe(c, "own"));
      expect_gradients_match(
          [&](Graph&, const std::vector<Tensor>& in) { return matmul(in[0], in[1], ta, tb, "own"); },
          {{shape_a(c)}, {shape_b(c)}});
    }
}

TEST(Matmul, GradientsBatchedAndShared) {
  CLG_REQUIRE_FP64();
  const Case cases[] = {
      {2, 2, 7, 9, 5, false, false},  // both batched
      {3, 0, 7, 9, 5, false, false},  // shared B: folded dB
      {3, 0, 7, 9, 5, false, true},   // shared B transposed: folded dB
      {3, 0, 7, 9, 5, true, false},   // shared B, transposed A: reduced dB
      {0, 3, 7, 9, 5, false, false},  // shared A: reduced dA
      {0, 2, 7, 9, 5, true, true},
  };
  for (const Case& c : cases) {
    SCOPED_TRACE(describe(c, "own"));
    expect_gradients_match(
        [&](Graph&, const std::vector<Tensor>& in) { return matmul(in[0], in[1], c.ta, c.tb, "own"); },
        {{shape_a(c)}, {shape_b(c)}});
  }
}

TEST(Matmul, GradientsThroughCLBlast) {
  CLG_REQUIRE_FP64();
  expect_gradients_match(
      [](Graph&, const std::vector<Tensor>& in) { return matmul(in[0], in[1], false, true, "clblast"); },
      {{{6, 4}}, {{5, 4}}});
}

TEST(Linear, MatchesReferenceWithBias) {
  const Shape sx = {2, 3, 40}, sw = {33, 40}, sb = {33};
  auto x = random_values(numel(sx), -1, 1, 3);
  auto w = random_values(numel(sw), -1, 1, 4);
  auto b = random_values(numel(sb), -1, 1, 5);
  Shape out_shape;
  auto y = run_op(
      DType::F32, [](Graph&, const std::vector<Tensor>& in) { return linear(in[0], in[1], in[2]); }, {sx, sw, sb},
      {x, w, b}, &out_shape);
  EXPECT_EQ(out_shape, (Shape{2, 3, 33}));
  for (int64_t r = 0; r < 6; ++r) {
    std::vector<double> xr(x.begin() + r * 40, x.begin() + (r + 1) * 40);
    auto ref = reference({0, 0, 1, 33, 40, false, true}, xr, w, true);
    for (int64_t j = 0; j < 33; ++j)
      ASSERT_NEAR(y[static_cast<size_t>(r * 33 + j)], ref[static_cast<size_t>(j)] + static_cast<float>(b[static_cast<size_t>(j)]), 1e-4);
  }
}

TEST(Linear, VectorInput) {
  auto y = run_op(
      DType::F32, [](Graph&, const std::vector<Tensor>& in) { return linear(in[0], in[1]); }, {{3}, {2, 3}},
      {{1, 2, 3}, {1, 0, 0, 0.5, 0.5, 1}});
  ASSERT_EQ(y.size(), 2u);
  EXPECT_NEAR(y[0], 1.0, 1e-6);
  EXPECT_NEAR(y[1], 4.5, 1e-6);
}

TEST(Linear, Gradients) {
  CLG_REQUIRE_FP64();
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return linear(in[0], in[1], in[2]); },
                         {{{2, 3, 7}}, {{5, 7}}, {{5}}});
}

TEST(Matmul, ShapeErrorsNameTheProblem) {
  Graph g;
  Tensor a = g.input("a", {3, 4}), b = g.input("b", {5, 6}), v = g.input("v", {4});
  Tensor b3 = g.input("b3", {2, 4, 6}), a3 = g.input("a3", {3, 3, 4});
  auto message = [](const std::function<void()>& f) {
    try {
      f();
    } catch (const GraphError& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  EXPECT_NE(message([&] { matmul(a, b); }).find("inner dimensions differ"), std::string::npos);
  EXPECT_NE(message([&] { matmul(a, v); }).find("rank >= 2"), std::string::npos);
  EXPECT_NE(message([&] { matmul(a3, b3); }).find("batch dimensions"), std::string::npos);
  EXPECT_NE(message([&] { linear(a, b); }).find("in_features"), std::string::npos);
  EXPECT_NE(message([&] { matmul(a, g.input("c", {4, 2}), false, false, "fast"); }).find("unknown GEMM backend"),
            std::string::npos);
  EXPECT_EQ(matmul(a, g.input("w", {5, 4}), false, true).shape(), (Shape{3, 5}));
  EXPECT_EQ(matmul(a3, g.input("w3", {4, 2})).shape(), (Shape{3, 3, 2}));
}

TEST(Matmul, GlobalBackendSetting) {
  EXPECT_EQ(parse_gemm_backend("own"), GemmBackend::Own);
  EXPECT_EQ(parse_gemm_backend("clblast"), GemmBackend::CLBlast);
  EXPECT_THROW(parse_gemm_backend("cublas"), GraphError);
  std::optional<ScopedSetting> backend(std::in_place, "CLGRAPH_GEMM", "clblast");
  EXPECT_EQ(gemm_backend(), GemmBackend::CLBlast);
  // The op follows the global setting: a CLBlast launch is a host step.
  Graph g;
  Tensor a = g.input("a", {8, 8}), b = g.input("b", {8, 8});
  Tensor c = matmul(a, b);
  StateStore store(runtime());
  CompileOptions opts;
  opts.outputs = {c};
  {
    Executable exe(runtime(), g, store, opts);
    bool host = false;
    for (const auto& l : exe.launches()) host = host || l.kind == Launch::Host;
    EXPECT_TRUE(host);
  }
  backend.emplace("CLGRAPH_GEMM", "own");
  {
    Executable exe(runtime(), g, store, opts);
    for (const auto& l : exe.launches()) EXPECT_NE(l.kind, Launch::Host) << l.name;
  }
  backend.reset();
  EXPECT_THROW(ScopedSetting("CLGRAPH_GEMM", "cublas"), Error) << "a setting's value is checked like the environment's";
}

}  // namespace
}  // namespace clg::test
