// Loss ops (graph/ops/loss.h) against plain C++ references on odd,
// non-square, batched shapes; gradients by central differences in double;
// float against double.
#include "graph/ops/loss.h"

#include <cmath>
#include <cstdint>
#include <cstring>

#include "graph/ops/geometry.h"
#include "graph/ops/launch.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

TEST(Loss, SsimMatchesReference) {
  CLG_REQUIRE_FP64();
  for (Shape s : {Shape{2, 3, 5, 7}, Shape{1, 2, 9, 4}, Shape{3, 1, 2, 3}}) {
    auto x = random_values(numel(s), 0, 1, 1), y = random_values(numel(s), 0, 1, 2);
    for (size_t i = 0; i < x.size(); i += 3) y[i] = x[i] + 0.05 * y[i];  // partly similar images
    auto out = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return ssim(in[0], in[1]); }, {s, s}, {x, y});
    auto ref = ssim_ref(x, y, static_cast<int>(s[0] * s[1]), static_cast<int>(s[2]), static_cast<int>(s[3]));
    ASSERT_EQ(out.size(), ref.size());
    for (size_t i = 0; i < ref.size(); ++i) ASSERT_NEAR(out[i], ref[i], 1e-12) << shape_str(s) << " at " << i;
  }
}

TEST(Loss, SsimGradients) {
  auto f = [](Graph&, const std::vector<Tensor>& in) { return ssim(in[0], in[1]); };
  // 2 x 3 exercises both reflections of every index; 5 x 7 the interior.
  for (Shape s : {Shape{2, 3, 5, 7}, Shape{1, 1, 2, 3}, Shape{1, 2, 4, 2}})
    expect_gradients_match(f, {{s, 0, 1}, {s, 0, 1}}, {1e-6, 1e-5, 1e-8, 64, 7});
  // Every element of a map whose rows have inner columns (2 to W - 3, summed
  // without per-tap weights) and border columns, in tiles of two rows with a
  // partial last one, and with a pixel per work-item (other devices).
  for (bool per_pixel : {false, true}) {
    SCOPED_TRACE(per_pixel ? "a pixel per work-item" : "row tiles");
    ScopedPixelTiles pixel_tiles(per_pixel);
    expect_gradients_match(f, {{{1, 2, 7, 9}, 0, 1}, {{1, 2, 7, 9}, 0, 1}}, {1e-6, 1e-5, 1e-8, 256, 9});
  }
  expect_f32_matches_f64(f, {{{2, 3, 17, 23}, 0, 1}, {{2, 3, 17, 23}, 0, 1}}, 1e-5);
}

// The clamp cannot bind for real inputs (SSIM lies in [-1, 1]); the ends of
// the range are checked instead: identical images give 0 (to rounding) with a zero
// gradient (the maximum of SSIM), opposite ones the largest values.
TEST(Loss, SsimAtIdenticalAndOppositeImages) {
  CLG_REQUIRE_FP64();
  Graph g(DType::F64);
  Tensor x = g.input("x", {1, 1, 3, 4}), y = g.input("y", {1, 1, 3, 4});
  Tensor out = ssim(x, y);
  auto gr = backward(sum(out), {x, y});
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{out, gr[x], gr[y]}});
  auto a = random_values(12, 0, 1, 5);
  exe.set_input(x, a);
  exe.set_input(y, a);
  exe.run();
  for (double v : exe.read(out)) EXPECT_NEAR(v, 0.0, 1e-15);
  for (double v : exe.read(gr[x])) EXPECT_NEAR(v, 0.0, 1e-12);
  for (double v : exe.read(gr[y])) EXPECT_NEAR(v, 0.0, 1e-12);
  std::vector<double> c = {1, 0, 1, 0, 0, 1, 0, 1, 1, 0, 1, 0}, d(12);
  for (int i = 0; i < 12; ++i) d[i] = 1 - c[i];
  exe.set_input(x, c);
  exe.set_input(y, d);
  exe.run();
  auto o = exe.read(out);
  auto ref = ssim_ref(c, d, 1, 3, 4);
  for (int i = 0; i < 12; ++i) {
    EXPECT_NEAR(o[i], ref[i], 1e-12);
    EXPECT_GT(o[i], 0.5);
    EXPECT_LE(o[i], 1.0);
  }
}

TEST(Loss, PhotometricErrorMatchesReference) {
  CLG_REQUIRE_FP64();
  const Shape s = {2, 3, 7, 11};  // row tiles of two, the last one partial
  auto x = random_values(numel(s), 0, 1, 3), y = random_values(numel(s), 0, 1, 4);
  auto ss = ssim_ref(x, y, 6, 7, 11);
  for (bool per_pixel : {false, true}) {
    SCOPED_TRACE(per_pixel ? "a pixel per work-item" : "row tiles");
    ScopedPixelTiles pixel_tiles(per_pixel);
    auto out = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return photometric_error(in[0], in[1]); },
                      {s, s}, {x, y});
    ASSERT_EQ(out.size(), size_t(2 * 77));
    for (int n = 0; n < 2; ++n)
      for (int p = 0; p < 77; ++p) {
        double a = 0, l1 = 0;
        for (int c = 0; c < 3; ++c) {
          size_t i = static_cast<size_t>((n * 3 + c) * 77 + p);
          a += ss[i] / 3;
          l1 += std::fabs(x[i] - y[i]) / 3;
        }
        EXPECT_NEAR(out[n * 77 + p], 0.85 * a + 0.15 * l1, 1e-12);
      }
  }
  auto f = [](Graph&, const std::vector<Tensor>& in) { return photometric_error(in[0], in[1]); };
  expect_gradients_match(f, {{s, 0, 1}, {s, 0, 1}}, {1e-6, 1e-5, 1e-8, 64, 7});
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return photometric_error(in[0], in[1], 0.3); },
                  {{{1, 2, 3, 2}, 0, 1}, {{1, 2, 3, 2}, 0, 1}}, {1e-6, 1e-5, 1e-8, 64, 7});
  expect_f32_matches_f64(f, {{{2, 3, 33, 41}, 0, 1}, {{2, 3, 33, 41}, 0, 1}}, 1e-5);
}

// ---------------------------------------------------------------- auto-mask minimum

uint32_t murmur3_fmix32(uint32_t h) {
  h ^= h >> 16;
  h *= 0x85ebca6bu;
  h ^= h >> 13;
  h *= 0xc2b2ae35u;
  h ^= h >> 16;
  return h;
}
// The kernel's noise, in double: the same polynomials for the logarithm
// and the cosine (kernels/loss.cl).
double noise_log_ref(uint32_t k) {
  int e = 31 - __builtin_clz(k);
  double m = double(k) / double(1u << e);
  if (m > 1.4142135623730951) m *= 0.5, ++e;
  double s = (m - 1) / (m + 1), s2 = s * s;
  double series = 1.0 / 13;
  for (double a : {1.0 / 11, 1.0 / 9, 1.0 / 7, 1.0 / 5, 1.0 / 3, 1.0}) series = a + s2 * series;
  return 2 * s * series + (e - 24) * 0.6931471805599453;
}
double noise_cos_ref(uint32_t j) {
  uint32_t q = j >> 22, r = j & 0x3FFFFFu;
  bool folded = r > 0x200000u;
  double t = double(folded ? 0x400000u - r : r) * (6.283185307179586 / 16777216.0), t2 = t * t;
  double c = 1 - t2 * (1.0 / 132);
  for (double a : {1.0 / 90, 1.0 / 56, 1.0 / 30, 1.0 / 12, 1.0 / 2}) c = 1 - t2 * a * c;
  double sn = 1 - t2 * (1.0 / 156);
  for (double a : {1.0 / 110, 1.0 / 72, 1.0 / 42, 1.0 / 20, 1.0 / 6}) sn = 1 - t2 * a * sn;
  sn *= t;
  double cos_r = folded ? sn : c, sin_r = folded ? c : sn;
  double v = (q & 1u) ? sin_r : cos_r;
  return ((q + 1u) & 2u) ? -v : v;
}
double gauss_ref(uint32_t seed, uint32_t counter, uint32_t index) {
  uint32_t base = murmur3_fmix32(seed ^ murmur3_fmix32(counter + 0x9e3779b9u));
  uint32_t h1 = murmur3_fmix32(base ^ (index * 2u + 1u)), h2 = murmur3_fmix32(base ^ (index * 2u + 2u));
  return std::sqrt(-2 * noise_log_ref((h1 >> 8) + 1)) * noise_cos_ref(h2 >> 8);
}

struct AutomaskRef {
  std::vector<double> min, mask;
  std::vector<int> arg;
};
AutomaskRef automask_ref(const std::vector<double>& id, const std::vector<double>& rp, int N, int Ki, int Kr, int P,
                         double std_, uint32_t seed, uint32_t counter) {
  AutomaskRef r;
  for (int n = 0; n < N; ++n)
    for (int p = 0; p < P; ++p) {
      int best = -1;
      double bv = 0;
      for (int k = 0; k < Ki + Kr; ++k) {
        double v;
        if (k < Ki) {
          int i = (n * Ki + k) * P + p;
          v = id[i] + (std_ != 0 ? std_ * gauss_ref(seed, counter, uint32_t(i)) : 0);
        } else {
          v = rp[(n * Kr + k - Ki) * P + p];
        }
        if (best < 0 || v < bv) best = k, bv = v;
      }
      r.min.push_back(bv);
      r.mask.push_back(best >= Ki ? 1 : 0);
      r.arg.push_back(best);
    }
  return r;
}

TEST(Loss, NoisePolynomialsMatchTheLibraryFunctions) {
  // Every 24-bit input's neighbourhood at a stride, and the ends.
  double worst_log = 0, worst_cos = 0;
  for (uint32_t k = 1; k <= (1u << 24); k += k < 4096 ? 1 : 4093) {
    worst_log = std::max(worst_log, std::fabs(noise_log_ref(k) - std::log(k / 16777216.0)));
    uint32_t j = k - 1;
    worst_cos = std::max(worst_cos, std::fabs(noise_cos_ref(j) - std::cos(6.283185307179586 * (j / 16777216.0))));
  }
  EXPECT_LE(worst_log, 1e-12);
  EXPECT_LE(worst_cos, 1e-12);
  EXPECT_EQ(noise_log_ref(1u << 24), 0.0);
  EXPECT_NEAR(noise_log_ref(1), -24 * std::log(2.0), 1e-14);
  EXPECT_EQ(noise_cos_ref(0), 1.0);
  EXPECT_NEAR(noise_cos_ref(1u << 22), 0.0, 1e-15);  // a quarter turn
  EXPECT_NEAR(noise_cos_ref(1u << 23), -1.0, 1e-15);
}

TEST(Loss, NoiseIsStandardNormal) {
  // The reference noise itself: mean 0, variance 1 over many draws.
  double s = 0, s2 = 0;
  const int n = 200000;
  for (int i = 0; i < n; ++i) {
    double z = gauss_ref(3, 0, uint32_t(i));
    s += z;
    s2 += z * z;
  }
  EXPECT_NEAR(s / n, 0.0, 0.01);
  EXPECT_NEAR(s2 / n, 1.0, 0.01);
}

TEST(Loss, MinReprojectionMatchesReference) {
  CLG_REQUIRE_FP64();
  const int N = 2, Ki = 2, Kr = 2, H = 5, W = 7, P = H * W;
  auto id = random_values(N * Ki * P, 0, 1, 5), rp = random_values(N * Kr * P, 0, 1, 6);
  // Exact ties between an identity and a reprojection term at a few pixels.
  for (int p = 0; p < 6; ++p) rp[p] = id[p];
  for (double std_ : {0.0, 1e-5, 0.3}) {
    for (int counter : {-1, 0, 17}) {
      auto build = [&](Graph& g, const std::vector<Tensor>& in, bool mask) {
        AutomaskOptions o;
        o.noise_std = std_;
        o.seed = 1234;
        if (counter >= 0) o.counter = g.constant("counter", {1}, {double(counter)});
        auto r = min_reprojection(in[0], in[1], o);
        return mask ? r.mask : r.min;
      };
      auto mn = run_op(DType::F64, [&](Graph& g, const std::vector<Tensor>& in) { return build(g, in, false); },
                       {{N, Ki, H, W}, {N, Kr, H, W}}, {id, rp});
      auto mk = run_op(DType::F64, [&](Graph& g, const std::vector<Tensor>& in) { return build(g, in, true); },
                       {{N, Ki, H, W}, {N, Kr, H, W}}, {id, rp});
      auto ref = automask_ref(id, rp, N, Ki, Kr, P, std_, 1234, counter < 0 ? 0u : uint32_t(counter));
      for (int i = 0; i < N * P; ++i) {
        ASSERT_NEAR(mn[i], ref.min[i], 1e-12) << "std " << std_ << " counter " << counter << " at " << i;
        ASSERT_EQ(mk[i], ref.mask[i]) << "std " << std_ << " counter " << counter << " at " << i;
      }
      if (std_ == 0) {  // ties go to the first candidate: an identity term
        for (int p = 0; p < 6; ++p) EXPECT_EQ(mk[p], 0.0) << p;
      }
    }
  }
  // The counter changes the noise; the same counter reproduces it.
  auto r0 = automask_ref(id, rp, N, Ki, Kr, P, 0.3, 1234, 0), r1 = automask_ref(id, rp, N, Ki, Kr, P, 0.3, 1234, 1);
  EXPECT_NE(r0.min, r1.min);
  // Without identity terms: a plain minimum, every pixel masked in.
  auto plain = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) { return min_reprojection({}, in[0]).min; },
                      {{N, Kr, H, W}}, {rp});
  for (int n = 0; n < N; ++n)
    for (int p = 0; p < P; ++p) EXPECT_EQ(plain[n * P + p], std::min(rp[(n * 2) * P + p], rp[(n * 2 + 1) * P + p]));
}

// The kernel is built for its numbers of terms: other counts than the
// model's two and two.
TEST(Loss, MinReprojectionWithOtherTermCounts) {
  CLG_REQUIRE_FP64();
  const int N = 2, H = 3, W = 5, P = H * W;
  for (auto [Ki, Kr] : {std::pair<int, int>{3, 1}, {1, 4}, {5, 2}}) {
    auto id = random_values(N * Ki * P, 0, 1, 11), rp = random_values(N * Kr * P, 0, 1, 12);
    AutomaskOptions o;
    o.noise_std = 0.3;
    o.seed = 77;
    auto mn = run_op(DType::F64,
                     [&](Graph&, const std::vector<Tensor>& in) { return min_reprojection(in[0], in[1], o).min; },
                     {{N, Ki, H, W}, {N, Kr, H, W}}, {id, rp});
    auto ref = automask_ref(id, rp, N, Ki, Kr, P, 0.3, 77, 0);
    for (int i = 0; i < N * P; ++i) ASSERT_NEAR(mn[i], ref.min[i], 1e-12) << Ki << " identity, " << Kr << " at " << i;
  }
}

TEST(Loss, MinReprojectionGradientGoesToTheWinner) {
  CLG_REQUIRE_FP64();
  const int N = 2, Ki = 2, Kr = 2, P = 3 * 4;
  Graph g(DType::F64);
  Tensor id = g.input("id", {N, Ki, 3, 4}), rp = g.input("rp", {N, Kr, 3, 4});
  AutomaskOptions o;
  o.seed = 99;
  auto r = min_reprojection(id, rp, o);
  auto w = random_values(N * P, -1, 1, 7);
  auto gr = backward(sum(mul(r.min, g.constant("w", {N, 1, 3, 4}, w))), {id, rp});
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{r.min, gr[id], gr[rp]}});
  auto a = random_values(N * Ki * P, 0, 1, 8), b = random_values(N * Kr * P, 0, 1, 9);
  b[1] = a[1];  // a tie between identity 0 and reprojection 0 at pixel 1 (broken by the noise)
  b[2] = b[P + 2] = -1;  // a tie between the two reprojection terms: the first wins
  exe.set_input(id, a);
  exe.set_input(rp, b);
  exe.run();
  auto ref = automask_ref(a, b, N, Ki, Kr, P, 1e-5, 99, 0);
  auto gi = exe.read(gr[id]), gp = exe.read(gr[rp]);
  for (int n = 0; n < N; ++n)
    for (int p = 0; p < P; ++p) {
      int k = ref.arg[n * P + p];
      for (int j = 0; j < Ki; ++j) EXPECT_EQ(gi[(n * Ki + j) * P + p], j == k ? w[n * P + p] : 0.0);
      for (int j = 0; j < Kr; ++j) EXPECT_EQ(gp[(n * Kr + j) * P + p], Ki + j == k ? w[n * P + p] : 0.0);
    }
  EXPECT_EQ(ref.arg[2], Ki);
  // And by finite differences, away from ties.
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return min_reprojection(in[0], in[1]).min; },
                  {{{2, 2, 3, 5}, 0, 1}, {{2, 3, 3, 5}, 0, 1}});
  // Without identity terms (the gradient's first output is a placeholder).
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return min_reprojection({}, in[0]).min; },
                  {{{2, 3, 3, 5}, 0, 1}});
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return min_reprojection(in[0], in[1]).min; },
                         {{{2, 2, 13, 17}, 0, 1}, {{2, 2, 13, 17}, 0, 1}}, 1e-6);
}

// ---------------------------------------------------------------- smoothness

TEST(Loss, SmoothnessMatchesReference) {
  CLG_REQUIRE_FP64();
  struct Case {
    int N, C, H, W;
  };
  // Row tiles of 4 (5 and 9 rows: the last tile partial), 6 channels (the
  // _any kernels), 2 columns (no inner column), and a pixel per work-item.
  for (bool per_pixel : {false, true})
  for (Case c : {Case{2, 3, 5, 7}, Case{3, 1, 4, 9}, Case{1, 3, 9, 10}, Case{2, 6, 5, 6}, Case{1, 2, 3, 2}}) {
    SCOPED_TRACE(std::to_string(c.C) + " channels, " + std::to_string(c.H) + "x" + std::to_string(c.W) +
                 (per_pixel ? ", a pixel per work-item" : ""));
    ScopedPixelTiles pixel_tiles(per_pixel);
    Shape ds = {c.N, 1, c.H, c.W}, is = {c.N, c.C, c.H, c.W};
    auto d = random_values(numel(ds), 0.01, 1, 10), im = random_values(numel(is), 0, 1, 11);
    auto out = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return edge_aware_smoothness(in[0], in[1]); },
                      {ds, is}, {d, im});
    ASSERT_EQ(out.size(), 1u);
    EXPECT_NEAR(out[0], smoothness_ref(d, im, c.N, c.C, c.H, c.W), 1e-12);
    expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return edge_aware_smoothness(in[0], in[1]); },
                    {{ds, 0.01, 1}, {is, 0, 1}}, {1e-6, 1e-5, 1e-9, 128, 7});
  }
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return edge_aware_smoothness(in[0], in[1]); },
                         {{{2, 1, 32, 40}, 0.01, 1}, {{2, 3, 32, 40}, 0, 1}}, 1e-5);
}

// ---------------------------------------------------------------- depth consistency

// Staged builds (a cold start): the first run launches the _any kernels of
// edge-aware smoothness and bilinear sampling (loops over the channels) and
// the SSIM gradient with every column through its checked sums, the second
// their specialised kernels, swapped in between: the loss and every
// gradient are bit-identical across the swap.
TEST(Loss, StagedLossKernelsGiveTheSameBitsBeforeAndAfterTheSwap) {
  RuntimeOptions o;
  o.staging = Staging::Always;  // no helper: the swap comes at the second run
  Runtime rt(o);
  Graph g(DType::F32);
  Tensor disp = g.input("disp", {2, 1, 9, 13}), image = g.input("image", {2, 3, 9, 13});
  Tensor coords = g.input("coords", {2, 7, 11, 2}), target = g.input("target", {2, 3, 7, 11});
  Tensor loss = add(edge_aware_smoothness(disp, image),
                    sum(photometric_error(bilinear_sample(image, coords), target)));
  Gradients gr = backward(loss, {disp, image, coords});
  std::vector<Tensor> outs = {loss, gr[disp], gr[image], gr[coords]};
  StateStore store(rt);
  Executable exe(rt, g, store, {outs});
  ASSERT_TRUE(exe.staged());
  auto generic_launches = [&] {
    long n = 0;
    for (const auto& l : exe.launches())
      n += l.name.find("_any") != std::string::npos || l.name.find("_checked") != std::string::npos;
    return n;
  };
  EXPECT_GE(generic_launches(), 5);
  exe.set_input(disp, random_values(2 * 9 * 13, 0.1, 1, 1));
  exe.set_input(image, random_values(2 * 3 * 9 * 13, 0, 1, 2));
  exe.set_input(coords, random_values(2 * 7 * 11 * 2, -1.2, 1.2, 3));
  exe.set_input(target, random_values(2 * 3 * 7 * 11, 0, 1, 4));
  exe.run();
  std::vector<std::vector<double>> first;
  for (Tensor t : outs) first.push_back(exe.read(t));
  exe.run();
  EXPECT_FALSE(exe.staged());
  EXPECT_EQ(generic_launches(), 0) << "launches (and profile rows) are named after the kernels they run";
  EXPECT_GE(exe.specialised_swaps(), 5)
      << "smoothness, its disparity gradient, sampling, its coordinate gradient, the SSIM gradient";
  for (size_t i = 0; i < outs.size(); ++i) {
    auto again = exe.read(outs[i]);
    ASSERT_EQ(again.size(), first[i].size());
    size_t differ = 0;
    for (size_t j = 0; j < again.size(); ++j) differ += std::memcmp(&again[j], &first[i][j], sizeof(double)) != 0;
    EXPECT_EQ(differ, 0u) << outs[i].name();
  }
}

TEST(Loss, DepthConsistencyMapAndMask) {
  CLG_REQUIRE_FP64();
  const Shape s = {2, 1, 3, 5};
  auto z = random_values(30, 0.5, 3, 12), d = random_values(30, 0.5, 3, 13), m = random_values(30, 0, 1, 14);
  for (auto& v : m) v = v > 0.4 ? 1 : 0;
  z[0] = -d[0];  // z + s = 0 where masked out must still give 0, not NaN
  m[0] = 0;
  auto out = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return depth_consistency_map(in[0], in[1], in[2]); },
                    {s, s, s}, {z, d, m});
  for (int i = 0; i < 30; ++i) EXPECT_NEAR(out[i], m[i] ? std::fabs(z[i] - d[i]) / (z[i] + d[i]) : 0.0, 1e-14) << i;
  auto f = [&](Graph& g, const std::vector<Tensor>& in) { return depth_consistency_map(in[0], in[1], g.constant("m", s, m)); };
  expect_gradients_match(f, {{s, 0.5, 3}, {s, 0.5, 3}});
}

TEST(Loss, DepthConsistencyWholeChain) {
  CLG_REQUIRE_FP64();
  const int N = 2, H = 6, W = 9;
  const Shape ds = {N, 1, H, W}, vs = {N, 1, 3};
  std::vector<double> K = {8, 0, 4.3, 0, 0, 7.5, 2.6, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  std::vector<double> iK = {1 / 8.0, 0, -4.3 / 8, 0, 0, 1 / 7.5, -2.6 / 7.5, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  std::vector<double> Kb, iKb;
  for (int n = 0; n < N; ++n) Kb.insert(Kb.end(), K.begin(), K.end()), iKb.insert(iKb.end(), iK.begin(), iK.end());
  auto loss_of = [&](bool positive_z) {
    return [&, positive_z](Graph& g, const std::vector<Tensor>& in) {
      Tensor T = transformation_from_parameters(in[2], in[3], false);
      DepthConsistencyOptions o;
      o.require_positive_z = positive_z;
      return depth_consistency(in[0], in[1], g.constant("K", {N, 4, 4}, Kb), g.constant("iK", {N, 4, 4}, iKb), T, o).loss;
    };
  };
  // Reference: the same chain on the host.
  auto dt = random_values(N * H * W, 1, 3, 20), dsrc = random_values(N * H * W, 1, 3, 21);
  auto v = random_values(6, -0.1, 0.1, 22), t = random_values(6, -0.5, 0.5, 23);
  auto got = run_op(DType::F64, loss_of(false), {ds, ds, vs, vs}, {dt, dsrc, v, t});
  double sum = 0, count = 0;
  for (int n = 0; n < N; ++n) {
    double th = std::sqrt(v[n * 3] * v[n * 3] + v[n * 3 + 1] * v[n * 3 + 1] + v[n * 3 + 2] * v[n * 3 + 2]), s = th + 1e-7;
    double a[3] = {v[n * 3] / s, v[n * 3 + 1] / s, v[n * 3 + 2] / s}, ca = std::cos(th), sa = std::sin(th), C = 1 - ca;
    double R[9] = {a[0] * a[0] * C + ca,        a[0] * a[1] * C - a[2] * sa, a[0] * a[2] * C + a[1] * sa,
                   a[1] * a[0] * C + a[2] * sa, a[1] * a[1] * C + ca,        a[1] * a[2] * C - a[0] * sa,
                   a[2] * a[0] * C - a[1] * sa, a[2] * a[1] * C + a[0] * sa, a[2] * a[2] * C + ca};
    for (int p = 0; p < H * W; ++p) {
      double D = dt[n * H * W + p], X[3] = {D * (p % W - 4.3) / 8, D * (p / W - 2.6) / 7.5, D}, Y[3];
      for (int i = 0; i < 3; ++i) Y[i] = R[i * 3] * X[0] + R[i * 3 + 1] * X[1] + R[i * 3 + 2] * X[2] + t[n * 3 + i];
      double u = (8 * Y[0] + 4.3 * Y[2]) / (Y[2] + 1e-7), w = (7.5 * Y[1] + 2.6 * Y[2]) / (Y[2] + 1e-7);
      if (!(u >= 0 && u <= W - 1 && w >= 0 && w <= H - 1)) continue;
      int x0 = int(std::floor(u)), y0 = int(std::floor(w)), x1 = std::min(x0 + 1, W - 1), y1 = std::min(y0 + 1, H - 1);
      double fx = u - x0, fy = w - y0;
      auto S = [&](int r, int c) { return dsrc[n * H * W + r * W + c]; };
      double sd = (1 - fy) * ((1 - fx) * S(y0, x0) + fx * S(y0, x1)) + fy * ((1 - fx) * S(y1, x0) + fx * S(y1, x1));
      sum += std::fabs(Y[2] - sd) / (Y[2] + sd);
      count += 1;
    }
  }
  ASSERT_GT(count, 10);
  ASSERT_LT(count, N * H * W) << "some pixels must project outside for the mask to matter";
  EXPECT_NEAR(got[0], sum / count, 1e-12);
  expect_gradients_match(loss_of(false), {{ds, 1, 3}, {ds, 1, 3}, {vs, -0.1, 0.1}, {vs, -0.5, 0.5}}, {1e-6, 1e-5, 1e-9, 48, 7});
  expect_gradients_match(loss_of(true), {{ds, 1, 3}, {ds, 1, 3}, {vs, -0.1, 0.1}, {vs, -0.5, 0.5}}, {1e-6, 1e-5, 1e-9, 48, 7});
  expect_f32_matches_f64(loss_of(false), {{ds, 1, 3}, {ds, 1, 3}, {vs, -0.1, 0.1}, {vs, -0.5, 0.5}}, 1e-4);
}

// The whole photometric objective of one scale: warp, photometric error,
// identity terms, per-pixel minimum with the auto-mask, plus smoothness.
TEST(Loss, ScaleLossGradientThroughEverything) {
  const int N = 2, C = 3, H = 6, W = 8;
  const Shape ds = {N, 1, H, W}, vs = {N, 1, 3};
  std::vector<double> K = {7, 0, 3.6, 0, 0, 6.5, 2.4, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  std::vector<double> iK = {1 / 7.0, 0, -3.6 / 7, 0, 0, 1 / 6.5, -2.4 / 6.5, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  std::vector<double> Kb, iKb;
  for (int n = 0; n < N; ++n) Kb.insert(Kb.end(), K.begin(), K.end()), iKb.insert(iKb.end(), iK.begin(), iK.end());
  auto tgt = random_values(N * C * H * W, 0, 1, 30), sm = random_values(N * C * H * W, 0, 1, 31),
       sp = random_values(N * C * H * W, 0, 1, 32);
  auto build = [&](Graph& g, const std::vector<Tensor>& in) {
    Tensor Kt = g.constant("K", {N, 4, 4}, Kb), iKt = g.constant("iK", {N, 4, 4}, iKb);
    Tensor I0 = g.constant("I0", {N, C, H, W}, tgt), Im = g.constant("Im", {N, C, H, W}, sm),
           Ip = g.constant("Ip", {N, C, H, W}, sp);
    Tensor depth = disp_to_depth(in[0], 0.1, 10).depth;
    Tensor Tm = transformation_from_parameters(in[1], in[2], true), Tp = transformation_from_parameters(in[1], in[2], false);
    Tensor rep = concat({photometric_error(warp(Im, depth, Kt, iKt, Tm), I0), photometric_error(warp(Ip, depth, Kt, iKt, Tp), I0)}, 1);
    Tensor idn = concat({photometric_error(Im, I0), photometric_error(Ip, I0)}, 1);
    Tensor l = mean(min_reprojection(idn, rep).min);
    return add(l, mul_scalar(edge_aware_smoothness(in[0], I0), 1e-3));
  };
  expect_gradients_match(build, {{ds, 0.05, 0.3}, {vs, -0.1, 0.1}, {vs, -0.3, 0.3}}, {1e-6, 1e-4, 1e-9, 48, 7});
}

TEST(Loss, ErrorsNameTheOpAndShapes) {
  Graph g;
  try {
    ssim(g.input("a", {2, 3, 4, 5}), g.input("b", {2, 3, 4, 6}));
    FAIL() << "mismatched images were accepted";
  } catch (const GraphError& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("ssim"), std::string::npos) << m;
    EXPECT_NE(m.find("[2,3,4,6]"), std::string::npos) << m;
  }
  EXPECT_THROW(ssim(g.input("c", {1, 1, 1, 5}), g.input("d", {1, 1, 1, 5})), GraphError);
  EXPECT_THROW(min_reprojection(g.input("e", {2, 2, 4, 5}), g.input("f", {2, 2, 4, 6})), GraphError);
  EXPECT_THROW(edge_aware_smoothness(g.input("h", {2, 2, 4, 5}), g.input("i", {2, 3, 4, 5})), GraphError);
  EXPECT_THROW(photometric_error(g.input("j", {2, 3, 4, 5}), g.input("k", {2, 3, 4, 5}), 1.5), GraphError);
  // The gradient's own shape rule: winner and gradient of one [N,1,H,W].
  try {
    g.apply("automask_min_grad", {g.input("win", {2, 1, 4, 5}), g.input("gm", {2, 1, 4, 6})},
            {{"identity_channels", int64_t{2}}, {"reprojection_channels", int64_t{2}}});
    FAIL() << "mismatched winner and gradient were accepted";
  } catch (const GraphError& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("automask_min_grad"), std::string::npos) << m;
    EXPECT_NE(m.find("[2,1,4,6]"), std::string::npos) << m;
  }
}

}  // namespace
}  // namespace clg::test
