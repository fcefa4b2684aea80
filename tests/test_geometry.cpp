// Geometry ops (graph/ops/geometry.h) against plain C++ references on odd,
// non-square, batched shapes; gradients by central differences in double;
// float against double; and the whole view-synthesis chain
// depth -> backproject -> transform -> project -> sample -> photometric error.
#include "graph/ops/geometry.h"

#include <array>
#include <cmath>

#include "graph/ops/loss.h"
#include "graph/ops/launch.h"
#include "op_reference.h"
#include "op_test_util.h"

namespace clg::test {
namespace {

Mat4 intrinsics(double fx, double fy, double cx, double cy) {
  return {fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0, 0, 0, 0, 1};
}
Mat4 inverse_intrinsics(const Mat4& K) {
  double fx = K[0], fy = K[5], cx = K[2], cy = K[6];
  return {1 / fx, 0, -cx / fx, 0, 0, 1 / fy, -cy / fy, 0, 0, 0, 1, 0, 0, 0, 0, 1};
}
std::vector<double> batch_of(const Mat4& m, int n) {
  std::vector<double> v;
  for (int i = 0; i < n; ++i) v.insert(v.end(), m.begin(), m.end());
  return v;
}

// F.interpolate(mode='bilinear', align_corners=False), as upsample_bilinear2d.
std::vector<double> resize_ref(const std::vector<double>& in, int planes, int Hi, int Wi, int Ho, int Wo) {
  std::vector<double> out(static_cast<size_t>(planes * Ho * Wo));
  double sh = double(Hi) / Ho, sw = double(Wi) / Wo;
  for (int p = 0; p < planes; ++p)
    for (int y = 0; y < Ho; ++y) {
      double sy = std::max(sh * (y + 0.5) - 0.5, 0.0);
      int y0 = static_cast<int>(sy), y1 = y0 + (y0 < Hi - 1);
      double ly = sy - y0;
      for (int x = 0; x < Wo; ++x) {
        double sx = std::max(sw * (x + 0.5) - 0.5, 0.0);
        int x0 = static_cast<int>(sx), x1 = x0 + (x0 < Wi - 1);
        double lx = sx - x0;
        const double* I = &in[static_cast<size_t>(p * Hi * Wi)];
        out[static_cast<size_t>((p * Ho + y) * Wo + x)] =
            (1 - ly) * ((1 - lx) * I[y0 * Wi + x0] + lx * I[y0 * Wi + x1]) +
            ly * ((1 - lx) * I[y1 * Wi + x0] + lx * I[y1 * Wi + x1]);
      }
    }
  return out;
}

void expect_close(const std::vector<double>& got, const std::vector<double>& want, double tol, const std::string& what) {
  ASSERT_EQ(got.size(), want.size()) << what;
  for (size_t i = 0; i < got.size(); ++i) ASSERT_NEAR(got[i], want[i], tol) << what << " at " << i;
}

// ---------------------------------------------------------------- depth

TEST(Geometry, DispToDepthAndFactorisations) {
  CLG_REQUIRE_FP64();
  const Shape s = {3, 1, 5, 7};
  auto sig = random_values(numel(s), 0, 1, 1);
  auto S = random_values(3, 2, 10, 2);
  auto dd = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return disp_to_depth(in[0], 0.1, 10).depth; }, {s}, {sig});
  auto disp = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return disp_to_depth(in[0], 0.1, 10).disp; }, {s}, {sig});
  auto fd = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return factorised_depth(in[0], in[1], 0.01); },
                   {s, {3}}, {sig, S});
  auto alt = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return disp_to_depth_scale_max(in[0], in[1], 0.1).depth; },
                    {s, {3, 1, 1, 1}}, {sig, S});
  for (size_t i = 0; i < sig.size(); ++i) {
    double n = S[i / 35];
    double d = 0.1 + (10 - 0.1) * sig[i];
    EXPECT_NEAR(disp[i], d, 1e-12);
    EXPECT_NEAR(dd[i], 1 / d, 1e-12);
    EXPECT_NEAR(fd[i], n / (1 + (100 - 1) * sig[i]), 1e-12);
    EXPECT_NEAR(alt[i], 1 / (1 / n + (10 - 1 / n) * sig[i]), 1e-12);
  }
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return factorised_depth(in[0], in[1]); },
                         {{s, 0, 1}, {{3}, 2, 10}});
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return disp_to_depth_scale_max(in[0], in[1], 0.1).depth; },
                         {{s, 0, 1}, {{3}, 2, 10}});
  EXPECT_THROW(disp_to_depth(Graph().input("x", s), 1.0, 0.5), GraphError);
}

// ---------------------------------------------------------------- backproject / project

const Mat4 kK = intrinsics(8.0, 7.0, 4.2, 2.7);

TEST(Geometry, BackprojectMatchesReference) {
  CLG_REQUIRE_FP64();
  const int N = 2, H = 5, W = 9;
  auto depth = random_values(N * H * W, 0.5, 3, 3);
  auto invK = batch_of(inverse_intrinsics(kK), N);
  invK[16 + 1] = 0.01;  // a skewed second camera: every entry of inv_K[:3,:3] is used
  invK[16 + 9] = 0.02;
  // Row tiles of 4 (the last one partial), and a pixel per work-item.
  for (bool per_pixel : {false, true}) {
    SCOPED_TRACE(per_pixel ? "a pixel per work-item" : "row tiles");
    ScopedPixelTiles pixel_tiles(per_pixel);
    auto out = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return backproject(in[0], in[1]); },
                      {{N, 1, H, W}, {N, 4, 4}}, {depth, invK});
    ASSERT_EQ(out.size(), size_t(N * 4 * H * W));
    for (int n = 0; n < N; ++n)
      for (int p = 0; p < H * W; ++p) {
        double u = p % W, v = p / W, d = depth[n * H * W + p];
        const double* k = &invK[n * 16];
        for (int c = 0; c < 3; ++c)
          EXPECT_NEAR(out[(n * 4 + c) * H * W + p], d * (k[c * 4] * u + k[c * 4 + 1] * v + k[c * 4 + 2]), 1e-12);
        EXPECT_EQ(out[(n * 4 + 3) * H * W + p], 1.0);
      }
  }
}

TEST(Geometry, BackprojectGradients) {
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return backproject(in[0], in[1]); },
                         {{{2, 1, 5, 9}, 0.5, 3}, {{2, 4, 4}, -1, 1}});
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return backproject(in[0], in[1]); },
                         {{{2, 1, 17, 23}, 0.5, 3}, {{2, 4, 4}, -1, 1}}, 1e-6);
}

// Points in front of the camera: a random perturbation of (0, 0, 3, 1).
Tensor lift_points(Graph& g, Tensor p) {
  int64_t N = p.dim(0), P = p.dim(2);
  std::vector<double> off(static_cast<size_t>(N * 4 * P));
  for (int64_t n = 0; n < N; ++n)
    for (int64_t i = 0; i < P; ++i) {
      off[static_cast<size_t>((n * 4 + 2) * P + i)] = 3.0;
      off[static_cast<size_t>((n * 4 + 3) * P + i)] = 1.0;
    }
  return add(p, g.constant("point_offset", p.shape(), off));
}
// A near-identity pose, or intrinsics near kK.
Tensor around(Graph& g, Tensor x, const Mat4& m, const char* name) {
  return add(x, g.constant(name, x.shape(), batch_of(m, static_cast<int>(x.dim(0)))));
}
const Mat4 kI = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};

TEST(Geometry, ProjectMatchesReference) {
  CLG_REQUIRE_FP64();
  // 33 x 37 pixels: two chunks of launch_chunks, the second partial.
  for (const auto& [H, W] : {std::pair<int, int>{4, 7}, {33, 37}}) {
  SCOPED_TRACE(std::to_string(H) + "x" + std::to_string(W));
  const int N = 3, P = H * W;
  auto pts = random_values(N * 4 * P, -1, 1, 5);
  for (int n = 0; n < N; ++n)
    for (int i = 0; i < P; ++i) {
      pts[(n * 4 + 2) * P + i] += 3;
      pts[(n * 4 + 3) * P + i] = 1;
    }
  auto T = batch_of(kI, N);
  auto dT = random_values(N * 16, -0.2, 0.2, 6);
  for (int i = 0; i < N * 16; ++i) T[i] += (i % 16) < 12 ? dT[i] : 0;
  auto K = batch_of(kK, N);
  Shape ps = {N, 4, P}, ms = {N, 4, 4};
  auto coords = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) { return project(in[0], in[1], in[2], H, W); },
                       {ps, ms, ms}, {pts, K, T});
  auto z = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) { return project_with_depth(in[0], in[1], in[2], H, W).depth; },
                  {ps, ms, ms}, {pts, K, T});
  ASSERT_EQ(coords.size(), size_t(N * P * 2));
  for (int n = 0; n < N; ++n) {
    Mat4 Km, Tm;
    std::copy(K.begin() + n * 16, K.begin() + n * 16 + 16, Km.begin());
    std::copy(T.begin() + n * 16, T.begin() + n * 16 + 16, Tm.begin());
    Mat4 M = matmul4(Km, Tm);
    for (int i = 0; i < P; ++i) {
      double X[4], x[3];
      for (int c = 0; c < 4; ++c) X[c] = pts[(n * 4 + c) * P + i];
      for (int r = 0; r < 3; ++r) x[r] = M[r * 4] * X[0] + M[r * 4 + 1] * X[1] + M[r * 4 + 2] * X[2] + M[r * 4 + 3] * X[3];
      EXPECT_NEAR(coords[(n * P + i) * 2], x[0] / (x[2] + 1e-7), 1e-10);
      EXPECT_NEAR(coords[(n * P + i) * 2 + 1], x[1] / (x[2] + 1e-7), 1e-10);
      EXPECT_NEAR(z[n * P + i], Tm[8] * X[0] + Tm[9] * X[1] + Tm[10] * X[2] + Tm[11] * X[3], 1e-12);
    }
  }
  }
  const int N = 3, P = 4 * 7;
  Shape ps = {N, 4, P}, ms = {N, 4, 4};
  Graph g;
  EXPECT_THROW(project(g.input("p", ps), g.input("k", ms), g.input("t", ms), 5, 5), GraphError);
}

TEST(Geometry, ProjectGradientsToPointsAndPose) {
  const int H = 3, W = 5;
  auto build = [&](Graph& g, const std::vector<Tensor>& in) {
    Projection pr = project_with_depth(lift_points(g, in[0]), around(g, in[1], kK, "K0"), around(g, in[2], kI, "T0"), H, W);
    // Both outputs feed the loss, so the depth path's gradient is checked too.
    return add(mul_scalar(reshape(pr.coords, {2, H * W * 2}), 0.5), reshape(broadcast_to(pr.depth, {2, 2, H, W}), {2, H * W * 2}));
  };
  expect_gradients_match(build, {{{2, 4, H * W}, -1, 1}, {{2, 4, 4}, -0.2, 0.2}, {{2, 4, 4}, -0.2, 0.2}});
  // Coordinates alone (no depth output consumed).
  expect_gradients_match([&](Graph& g, const std::vector<Tensor>& in) {
    return project(lift_points(g, in[0]), around(g, in[1], kK, "K0"), around(g, in[2], kI, "T0"), H, W);
  }, {{{2, 4, H * W}, -1, 1}, {{2, 4, 4}, -0.2, 0.2}, {{2, 4, 4}, -0.2, 0.2}});
  expect_f32_matches_f64([&](Graph& g, const std::vector<Tensor>& in) {
    return project(lift_points(g, in[0]), around(g, in[1], kK, "K0"), around(g, in[2], kI, "T0"), 19, 27);
  }, {{{2, 4, 19 * 27}, -1, 1}, {{2, 4, 4}, -0.2, 0.2}, {{2, 4, 4}, -0.2, 0.2}}, 1e-5);
  // Points past the first chunk of 1024 (launch_chunks).
  expect_gradients_match([&](Graph& g, const std::vector<Tensor>& in) {
    return project(lift_points(g, in[0]), around(g, in[1], kK, "K0"), around(g, in[2], kI, "T0"), 33, 37);
  }, {{{1, 4, 33 * 37}, -1, 1}, {{1, 4, 4}, -0.2, 0.2}, {{1, 4, 4}, -0.2, 0.2}}, {1e-6, 1e-5, 1e-7, 64, 13});
}

// ---------------------------------------------------------------- pose algebra

TEST(Geometry, AxisAngleMatchesRodrigues) {
  CLG_REQUIRE_FP64();
  const int N = 5;
  auto v = random_values(N * 3, -1.5, 1.5, 8);
  v[3] = v[4] = v[5] = 0;  // the zero rotation
  auto R = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) { return axisangle_to_rotation(in[0]); }, {{N, 1, 3}}, {v});
  for (int n = 0; n < N; ++n) {
    Mat4 ref = rodrigues_ref(v[n * 3], v[n * 3 + 1], v[n * 3 + 2]);
    for (int i = 0; i < 16; ++i) EXPECT_NEAR(R[n * 16 + i], ref[i], 1e-14) << n << "," << i;
    // Orthonormal up to the 1e-7 of the spec's normalisation.
    Mat4 Rm;
    std::copy(R.begin() + n * 16, R.begin() + n * 16 + 16, Rm.begin());
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        double d = 0;
        for (int k = 0; k < 3; ++k) d += Rm[k * 4 + i] * Rm[k * 4 + j];
        EXPECT_NEAR(d, i == j ? 1 : 0, 1e-6);
      }
  }
  auto R32 = run_op(DType::F32, [](Graph&, const std::vector<Tensor>& in) { return axisangle_to_rotation(in[0]); }, {{N, 3}}, {v});
  EXPECT_LE(max_rel_error(R32, R), 1e-6);
}

TEST(Geometry, AxisAngleGradients) {
  auto f = [](Graph&, const std::vector<Tensor>& in) { return axisangle_to_rotation(in[0]); };
  expect_gradients_match(f, {{{4, 1, 3}, -1.5, 1.5}});
  // Near zero (theta ~ 1e-4 and ~ 1e-6, both far above the 1e-7 of the
  // normalisation): a step well below theta keeps the difference quotient valid.
  expect_gradients_match(f, {{{4, 1, 3}, -1e-4, 1e-4}}, {1e-8, 1e-5, 1e-7, 48, 7});
  expect_gradients_match(f, {{{4, 1, 3}, -1e-6, 1e-6}}, {1e-9, 1e-4, 1e-5, 48, 7});
  expect_f32_matches_f64(f, {{{4, 1, 3}, -1.5, 1.5}}, 1e-5);
}

// At exactly theta = 0, R - I = O(theta^2 / 1e-7): the derivative is 0, the
// limit of the difference quotient as the step shrinks below 1e-7.
TEST(Geometry, AxisAngleGradientAtZeroIsFiniteAndTheLimit) {
  CLG_REQUIRE_FP64();
  Graph g(DType::F64);
  Tensor v = g.input("v", {2, 1, 3});
  Tensor t = g.input("t", {2, 1, 3});
  auto w = random_values(32, -1, 1, 9);
  Tensor loss = sum(mul(transformation_from_parameters(v, t, true), g.constant("w", {2, 4, 4}, w)));
  auto gr = backward(loss, {v, t});
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{loss, gr[v], gr[t]}});
  std::vector<double> zero(6, 0.0), tv = random_values(6, -1, 1, 10);
  exe.set_input(v, zero);
  exe.set_input(t, tv);
  exe.run();
  auto gv = exe.read(gr[v]);
  for (double x : gv) {
    EXPECT_TRUE(std::isfinite(x));
    EXPECT_EQ(x, 0.0);
  }
  // The translation gradient at zero rotation is finite and exact: -sum_i w_i3 R_ki with R = I.
  auto gt = exe.read(gr[t]);
  for (int n = 0; n < 2; ++n)
    for (int k = 0; k < 3; ++k) EXPECT_NEAR(gt[n * 3 + k], -w[n * 16 + k * 4 + 3], 1e-12);
  for (double h : {1e-9, 1e-10}) {
    for (int k = 0; k < 6; ++k) {
      std::vector<double> vp = zero, vm = zero;
      vp[k] = h;
      vm[k] = -h;
      exe.set_input(v, vp);
      exe.run();
      double fp = exe.read(loss)[0];
      exe.set_input(v, vm);
      exe.run();
      double fm = exe.read(loss)[0];
      // sin(h) h / (h + 1e-7) / h -> h / 1e-7 times O(|w|) at most.
      EXPECT_LE(std::fabs((fp - fm) / (2 * h)), 8 * h / 1e-7 + 1e-4) << "step " << h;
    }
  }
}

TEST(Geometry, TransformationFromParameters) {
  CLG_REQUIRE_FP64();
  const int N = 3;
  auto v = random_values(N * 3, -1, 1, 11), t = random_values(N * 3, -2, 2, 12);
  for (bool inv : {false, true}) {
    auto M = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) { return transformation_from_parameters(in[0], in[1], inv); },
                    {{N, 1, 3}, {N, 1, 3}}, {v, t});
    for (int n = 0; n < N; ++n) {
      Mat4 ref = transform_ref(&v[n * 3], &t[n * 3], inv);
      for (int i = 0; i < 16; ++i) EXPECT_NEAR(M[n * 16 + i], ref[i], 1e-13) << inv << " " << n << "," << i;
    }
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return transformation_from_parameters(in[0], in[1], inv); },
                           {{{N, 1, 3}, -1, 1}, {{N, 1, 3}, -2, 2}});
    expect_f32_matches_f64([&](Graph&, const std::vector<Tensor>& in) { return transformation_from_parameters(in[0], in[1], inv); },
                           {{{N, 1, 3}, -1, 1}, {{N, 1, 3}, -2, 2}}, 1e-5);
  }
  // invert=True is the exact inverse: M(v,t,true) M(v,t,false) = I (up to the 1e-7 normalisation).
  auto P = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) {
    return compose(transformation_from_parameters(in[0], in[1], true), transformation_from_parameters(in[0], in[1], false));
  }, {{N, 1, 3}, {N, 1, 3}}, {v, t});
  for (int n = 0; n < N; ++n)
    for (int i = 0; i < 16; ++i) EXPECT_NEAR(P[n * 16 + i], kI[i], 1e-6);
}

TEST(Geometry, Mat4MulAndRigidInverse) {
  CLG_REQUIRE_FP64();
  const int N = 3;
  auto a = random_values(N * 16, -1, 1, 13), b = random_values(N * 16, -1, 1, 14), s = random_values(16, -1, 1, 15);
  for (int ta = 0; ta < 2; ++ta)
    for (int tb = 0; tb < 2; ++tb) {
      auto c = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) { return mat4_mul(in[0], in[1], ta, tb); },
                      {{N, 4, 4}, {4, 4}}, {a, s});
      for (int n = 0; n < N; ++n)
        for (int i = 0; i < 4; ++i)
          for (int j = 0; j < 4; ++j) {
            double r = 0;
            for (int k = 0; k < 4; ++k)
              r += (ta ? a[n * 16 + k * 4 + i] : a[n * 16 + i * 4 + k]) * (tb ? s[j * 4 + k] : s[k * 4 + j]);
            EXPECT_NEAR(c[n * 16 + i * 4 + j], r, 1e-13);
          }
      expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return mat4_mul(in[0], in[1], ta, tb); },
                             {{{N, 4, 4}, -1, 1}, {{N, 4, 4}, -1, 1}});
      expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return mat4_mul(in[0], in[1], ta, tb); },
                             {{{4, 4}, -1, 1}, {{N, 4, 4}, -1, 1}});
    }
  // Second order: the gradient of mat4_mul is mat4_mul, itself differentiable.
  auto v = random_values(N * 3, -1, 1, 16), t = random_values(N * 3, -1, 1, 17);
  auto inv = run_op(DType::F64, [](Graph&, const std::vector<Tensor>& in) {
    return rigid_inverse(transformation_from_parameters(in[0], in[1], false));
  }, {{N, 1, 3}, {N, 1, 3}}, {v, t});
  for (int n = 0; n < N; ++n) {
    Mat4 ref = transform_ref(&v[n * 3], &t[n * 3], true);
    for (int i = 0; i < 16; ++i) EXPECT_NEAR(inv[n * 16 + i], ref[i], 1e-13);
  }
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) { return rigid_inverse(in[0]); }, {{{N, 4, 4}, -1, 1}});
  expect_gradients_match([](Graph&, const std::vector<Tensor>& in) {
    return rigid_inverse(transformation_from_parameters(in[0], in[1], false));
  }, {{{N, 1, 3}, -1, 1}, {{N, 1, 3}, -1, 1}});
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return compose(rigid_inverse(in[0]), in[1]); },
                         {{{N, 4, 4}, -1, 1}, {{N, 4, 4}, -1, 1}}, 1e-6);
}

// ---------------------------------------------------------------- bilinear sampling

// 1 and 3 channels take the unrolled kernel, 6 the one for any count.
TEST(Geometry, BilinearSampleMatchesGridSampleBorder) {
  CLG_REQUIRE_FP64();
  // 37 x 41 outputs: two chunks of launch_chunks, the second partial; also
  // with a pixel per work-item (other devices).
  for (bool per_pixel : {false, true})
  for (const auto& [Ho, Wo] : {std::pair<int, int>{6, 7}, {37, 41}})
  for (const int C : {1, 3, 6}) {
  SCOPED_TRACE("channels " + std::to_string(C) + ", " + std::to_string(Ho) + "x" + std::to_string(Wo) +
               (per_pixel ? ", a pixel per work-item" : ""));
  ScopedPixelTiles pixel_tiles(per_pixel);
  const int N = 2, Hs = 5, Ws = 8;
  auto img = random_values(N * C * Hs * Ws, -1, 1, 20);
  // Coordinates reaching 3 pixels past every border: many samples are clamped.
  auto co = random_values(N * Ho * Wo * 2, -3, 10, 21);
  co[0] = 0;       // exactly on the borders
  co[3] = Hs - 1;
  co[4] = 2;       // exactly on a pixel
  co[5] = 3;
  for (DType t : {DType::F64, DType::F32}) {
    auto out = run_op(t, [](Graph&, const std::vector<Tensor>& in) { return bilinear_sample(in[0], in[1]); },
                      {{N, C, Hs, Ws}, {N, Ho, Wo, 2}}, {img, co});
    ASSERT_EQ(out.size(), size_t(N * C * Ho * Wo));
    for (int n = 0; n < N; ++n)
      for (int c = 0; c < C; ++c)
        for (int p = 0; p < Ho * Wo; ++p) {
          double u = co[(n * Ho * Wo + p) * 2], v = co[(n * Ho * Wo + p) * 2 + 1];
          if (t == DType::F32) u = static_cast<float>(u), v = static_cast<float>(v);
          double ref = grid_sample_border_ref(&img[(n * C + c) * Hs * Ws], Hs, Ws, u, v);
          ASSERT_NEAR(out[(n * C + c) * Ho * Wo + p], ref, t == DType::F64 ? 1e-13 : 2e-6) << n << "," << c << "," << p;
        }
  }
  }
}

TEST(Geometry, BilinearSampleGradients) {
  auto f = [](Graph&, const std::vector<Tensor>& in) { return bilinear_sample(in[0], in[1]); };
  // Gradient to the image (scatter) and to the coordinates, sub-pixel and
  // outside the image.
  expect_gradients_match(f, {{{2, 3, 5, 8}, -1, 1}, {{2, 6, 7, 2}, -2, 9}});
  expect_gradients_match(f, {{{1, 6, 4, 5}, -1, 1}, {{1, 3, 4, 2}, -2, 7}});  // the kernels for any channel count
  // Several bands: the deterministic two-pass image gradient.
  auto banded = [](Graph& g, const std::vector<Tensor>& in) {
    return g.apply1("bilinear_sample", {in[0], in[1]}, {{"bands", int64_t{3}}});
  };
  expect_gradients_match(banded, {{{2, 2, 5, 8}, -1, 1}, {{2, 6, 7, 2}, -2, 9}});
  expect_f32_matches_f64(f, {{{2, 3, 13, 17}, -1, 1}, {{2, 11, 19, 2}, -2, 18}}, 2e-6);
  expect_f32_matches_f64(banded, {{{2, 3, 13, 17}, -1, 1}, {{2, 11, 19, 2}, -2, 18}}, 2e-6);
  // Coordinates past the first chunk of 1024 pixels (launch_chunks), with 3
  // and 6 channels (the unrolled and the _any coordinate-gradient kernels).
  expect_gradients_match(f, {{{1, 3, 6, 9}, -1, 1}, {{1, 37, 41, 2}, -2, 10}}, {1e-6, 1e-5, 1e-7, 64, 11});
  expect_gradients_match(f, {{{1, 6, 6, 9}, -1, 1}, {{1, 37, 41, 2}, -2, 10}}, {1e-6, 1e-5, 1e-7, 64, 12});
}

TEST(Geometry, BilinearSampleCoordinateGradientIsZeroWhereClamped) {
  CLG_REQUIRE_FP64();
  const int Hs = 4, Ws = 6;
  Graph g(DType::F64);
  Tensor img = g.input("img", {1, 1, Hs, Ws});
  Tensor co = g.input("co", {1, 1, 5, 2});
  Tensor loss = sum(bilinear_sample(img, co));
  auto gr = backward(loss, {img, co});
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{loss, gr[co], gr[img]}});
  std::vector<double> im(Hs * Ws);
  for (int i = 0; i < Hs * Ws; ++i) im[i] = 0.1 * i * i;  // non-constant slope in both axes
  exe.set_input(img, im);
  // u: left of, on the left border, inside, on the right border, right of;
  // v inside except for the last two (above, on the bottom border).
  exe.set_input(co, std::vector<double>{-1.5, 1.5, 0.0, 1.5, 2.25, 1.5, Ws - 1.0, -0.5, Ws + 2.0, Hs - 1.0});
  exe.run();
  auto gc = exe.read(gr[co]);
  EXPECT_EQ(gc[0], 0.0);
  EXPECT_EQ(gc[2], 0.0);
  EXPECT_NE(gc[4], 0.0);
  EXPECT_NE(gc[5], 0.0);
  EXPECT_EQ(gc[6], 0.0);
  EXPECT_EQ(gc[7], 0.0);
  EXPECT_EQ(gc[8], 0.0);
  EXPECT_EQ(gc[9], 0.0);
  // Interior coordinate: the analytic slope of the bilinear patch.
  double x = 2.25, y = 1.5;
  auto I = [&](int r, int c) { return im[r * Ws + c]; };
  double du = (1 - (y - 1)) * (I(1, 3) - I(1, 2)) + (y - 1) * (I(2, 3) - I(2, 2));
  double dv = (1 - (x - 2)) * (I(2, 2) - I(1, 2)) + (x - 2) * (I(2, 3) - I(1, 3));
  EXPECT_NEAR(gc[4], du, 1e-12);
  EXPECT_NEAR(gc[5], dv, 1e-12);
  // The image gradient sums the bilinear weights: 1 per sample in total.
  double total = 0;
  for (double v : exe.read(gr[img])) total += v;
  EXPECT_NEAR(total, 5.0, 1e-12);
}

// ---------------------------------------------------------------- upsampling and masks

TEST(Geometry, UpsampleBilinearMatchesAlignCornersFalse) {
  CLG_REQUIRE_FP64();
  struct Case {
    int Hi, Wi, Ho, Wo;
  };
  for (Case c : {Case{4, 5, 16, 20}, Case{3, 5, 13, 11}, Case{8, 10, 3, 7}, Case{1, 1, 4, 3}}) {
    const int planes = 2 * 3;
    auto x = random_values(planes * c.Hi * c.Wi, -1, 1, 22);
    auto y = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) { return upsample_bilinear_to(in[0], c.Ho, c.Wo); },
                    {{2, 3, c.Hi, c.Wi}}, {x});
    expect_close(y, resize_ref(x, planes, c.Hi, c.Wi, c.Ho, c.Wo), 1e-12,
                 "resize " + std::to_string(c.Hi) + "x" + std::to_string(c.Wi) + " -> " + std::to_string(c.Ho) + "x" +
                     std::to_string(c.Wo));
    expect_gradients_match([&](Graph&, const std::vector<Tensor>& in) { return upsample_bilinear_to(in[0], c.Ho, c.Wo); },
                           {{{2, 3, c.Hi, c.Wi}, -1, 1}}, {1e-6, 1e-6, 1e-8, 64, 7});
  }
  expect_f32_matches_f64([](Graph&, const std::vector<Tensor>& in) { return upsample_bilinear_to(in[0], 64, 80); },
                         {{{2, 1, 8, 10}, 0, 1}}, 1e-6);
}

TEST(Geometry, InsideImageMask) {
  CLG_REQUIRE_FP64();
  auto co = random_values(2 * 3 * 5 * 2, -2, 8, 23);
  auto z = random_values(2 * 3 * 5, -1, 2, 24);
  for (bool use_z : {false, true}) {
    auto m = run_op(DType::F64, [&](Graph&, const std::vector<Tensor>& in) {
      return inside_image_mask(in[0], 4, 6, use_z ? in[1] : Tensor());
    }, {{2, 3, 5, 2}, {2, 1, 3, 5}}, {co, z});
    for (int i = 0; i < 30; ++i) {
      bool in = co[2 * i] >= 0 && co[2 * i] <= 5 && co[2 * i + 1] >= 0 && co[2 * i + 1] <= 3 && (!use_z || z[i] > 0);
      EXPECT_EQ(m[i], in ? 1.0 : 0.0) << i;
    }
  }
}

// ---------------------------------------------------------------- the whole chain

struct ChainSetup {
  static constexpr int N = 2, C = 3, H = 6, W = 9;
  std::vector<double> source = random_values(N * C * H * W, 0, 1, 30);
  std::vector<double> target = random_values(N * C * H * W, 0, 1, 31);
  // fx = 8 px per unit: translations of up to 0.5 at depth 1-3 move pixels by
  // several pixels, past the borders, at sub-pixel positions.
  Mat4 K = intrinsics(8.0, 7.5, 4.3, 2.6);
};

// depth -> backproject -> transformation_from_parameters -> project ->
// bilinear_sample -> photometric error.
Tensor chain(Graph& g, Tensor depth, Tensor axisangle, Tensor translation, const ChainSetup& s, bool invert) {
  const int N = ChainSetup::N, C = ChainSetup::C, H = ChainSetup::H, W = ChainSetup::W;
  Tensor K = g.constant("K", {N, 4, 4}, batch_of(s.K, N));
  Tensor invK = g.constant("invK", {N, 4, 4}, batch_of(inverse_intrinsics(s.K), N));
  Tensor src = g.constant("source", {N, C, H, W}, s.source);
  Tensor tgt = g.constant("target", {N, C, H, W}, s.target);
  Tensor T = transformation_from_parameters(axisangle, translation, invert);
  Tensor warped = warp(src, depth, K, invK, T);
  return photometric_error(warped, tgt);
}

TEST(Geometry, ChainGradientsDepthAxisAngleTranslation) {
  ChainSetup s;
  const Shape ds = {ChainSetup::N, 1, ChainSetup::H, ChainSetup::W}, vs = {ChainSetup::N, 1, 3};
  for (bool invert : {false, true}) {
    SCOPED_TRACE(invert ? "inverted pose" : "pose as is");
    expect_gradients_match([&](Graph& g, const std::vector<Tensor>& in) { return chain(g, in[0], in[1], in[2], s, invert); },
                           {{ds, 1, 3}, {vs, -0.1, 0.1}, {vs, -0.5, 0.5}}, {1e-6, 1e-4, 1e-7, 48, 7});
  }
  expect_f32_matches_f64([&](Graph& g, const std::vector<Tensor>& in) { return chain(g, in[0], in[1], in[2], s, false); },
                         {{ds, 1, 3}, {vs, -0.1, 0.1}, {vs, -0.5, 0.5}}, 2e-4);
}

TEST(Geometry, ChainGradientsAtZeroRotation) {
  ChainSetup s;
  const Shape ds = {ChainSetup::N, 1, ChainSetup::H, ChainSetup::W}, vs = {ChainSetup::N, 1, 3};
  // Axis-angle exactly zero (a constant), gradients to depth and translation.
  expect_gradients_match([&](Graph& g, const std::vector<Tensor>& in) {
    return chain(g, in[0], g.constant("zero_rotation", vs, std::vector<double>(6, 0.0)), in[1], s, false);
  }, {{ds, 1, 3}, {vs, -0.5, 0.5}}, {1e-6, 1e-4, 1e-7, 48, 7});
  // Axis-angle near zero (|v| ~ 1e-5): the rotation gradient is the
  // small-angle one, checked with a step far below |v|.
  expect_gradients_match([&](Graph& g, const std::vector<Tensor>& in) {
    return chain(g, g.constant("depth", ds, random_values(numel(ds), 1, 3, 40)), in[0],
                 g.constant("translation", vs, random_values(6, -0.5, 0.5, 41)), s, false);
  }, {{vs, -1e-5, 1e-5}}, {1e-9, 1e-4, 1e-5, 48, 7});
}

TEST(Geometry, ErrorsNameTheOpAndShapes) {
  Graph g;
  try {
    bilinear_sample(g.input("img", {2, 3, 4, 5}), g.input("co", {3, 4, 5, 2}));
    FAIL() << "a batch mismatch was accepted";
  } catch (const GraphError& e) {
    std::string m = e.what();
    EXPECT_NE(m.find("bilinear_sample"), std::string::npos) << m;
    EXPECT_NE(m.find("[2,3,4,5]"), std::string::npos) << m;
    EXPECT_NE(m.find("[3,4,5,2]"), std::string::npos) << m;
  }
  EXPECT_THROW(backproject(g.input("d", {2, 2, 4, 5}), g.input("k", {2, 4, 4})), GraphError);
  EXPECT_THROW(transformation_from_parameters(g.input("v", {2, 1, 3}), g.input("t", {3, 1, 3}), false), GraphError);
  EXPECT_THROW(mat4_mul(g.input("a", {2, 4, 4}), g.input("b", {3, 4, 4})), GraphError);
  EXPECT_THROW(axisangle_to_rotation(g.input("w", {2, 4})), GraphError);
}

}  // namespace
}  // namespace clg::test
