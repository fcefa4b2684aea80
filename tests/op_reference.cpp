#include "op_reference.h"

#include <algorithm>
#include <cmath>

namespace clg::test {

int64_t reflect_index(int64_t i, int64_t n) { return i < 0 ? -i : (i >= n ? 2 * n - 2 - i : i); }

// Reference broadcasting: index of the output mapped into an operand.
std::vector<double> broadcast_ref(const BinaryFn& f, const std::vector<double>& a, const Shape& sa,
                                  const std::vector<double>& b, const Shape& sb, const Shape& so) {
  auto at = [&](const std::vector<double>& v, const Shape& s, int64_t flat) {
    int64_t off = 0, stride = 1;
    int r = static_cast<int>(so.size()), rs = static_cast<int>(s.size());
    for (int k = r - 1; k >= 0; --k) {
      int64_t c = flat % so[static_cast<size_t>(k)];
      flat /= so[static_cast<size_t>(k)];
      int j = k - (r - rs);
      if (j < 0) continue;
      int64_t d = s[static_cast<size_t>(j)];
      if (d != 1) off += c * stride;
      stride *= d;
    }
    return v[static_cast<size_t>(off)];
  };
  std::vector<double> out(static_cast<size_t>(numel(so)));
  for (int64_t i = 0; i < numel(so); ++i) out[static_cast<size_t>(i)] = f(at(a, sa, i), at(b, sb, i));
  return out;
}

// Reference reduction over `axes` with keepdims layout.
std::vector<double> reduce_ref(const std::vector<double>& x, const Shape& s, const std::vector<int>& axes,
                               const std::string& kind) {
  Shape out = s;
  for (int a : axes) out[static_cast<size_t>(a)] = 1;
  int64_t n_out = numel(out);
  std::vector<double> acc(static_cast<size_t>(n_out),
                          kind == "max" ? -INFINITY : (kind == "min" ? INFINITY : 0.0));
  std::vector<int64_t> count(static_cast<size_t>(n_out), 0);
  int r = static_cast<int>(s.size());
  for (int64_t i = 0; i < numel(s); ++i) {
    int64_t rem = i, o = 0, stride = 1;
    for (int k = r - 1; k >= 0; --k) {
      int64_t c = rem % s[static_cast<size_t>(k)];
      rem /= s[static_cast<size_t>(k)];
      if (out[static_cast<size_t>(k)] != 1) o += c * stride;
      stride *= out[static_cast<size_t>(k)];
    }
    double v = x[static_cast<size_t>(i)];
    auto& a = acc[static_cast<size_t>(o)];
    if (kind == "max") a = std::max(a, v);
    else if (kind == "min") a = std::min(a, v);
    else a += v;
    count[static_cast<size_t>(o)]++;
  }
  if (kind == "mean")
    for (size_t i = 0; i < acc.size(); ++i) acc[i] /= static_cast<double>(count[i]);
  return acc;
}

// Reference pooling; for max also the argmax (first maximum in scan order)
// of every output as a flat index into x.
std::vector<double> ref_pool(const std::vector<double>& x, const Shape& in, PoolWindow w, bool is_max,
                             std::vector<int64_t>* argmax) {
  int64_t P = in[0] * in[1], H = in[2], W = in[3];
  int64_t OH = (H + 2 * w.p - w.k) / w.s + 1, OW = (W + 2 * w.p - w.k) / w.s + 1;
  std::vector<double> y;
  for (int64_t pl = 0; pl < P; ++pl)
    for (int64_t oh = 0; oh < OH; ++oh)
      for (int64_t ow = 0; ow < OW; ++ow) {
        double best = -INFINITY, sum = 0;
        int64_t bi = -1;
        for (int64_t dh = 0; dh < w.k; ++dh)
          for (int64_t dw = 0; dw < w.k; ++dw) {
            int64_t h = oh * w.s - w.p + dh, ww = ow * w.s - w.p + dw;
            if (h < 0 || h >= H || ww < 0 || ww >= W) continue;
            int64_t idx = (pl * H + h) * W + ww;
            double v = x[static_cast<size_t>(idx)];
            sum += v;
            if (v > best) {
              best = v;
              bi = idx;
            }
          }
        y.push_back(is_max ? best : sum / (w.k * w.k));
        if (argmax) argmax->push_back(bi);
      }
  return y;
}

std::vector<double> ref_softmax(const std::vector<double>& x, const Shape& s, int axis, bool log_mode) {
  int64_t outer = 1, inner = 1, L = s[static_cast<size_t>(axis)];
  for (int i = 0; i < axis; ++i) outer *= s[static_cast<size_t>(i)];
  for (size_t i = static_cast<size_t>(axis) + 1; i < s.size(); ++i) inner *= s[i];
  std::vector<double> y(x.size());
  for (int64_t o = 0; o < outer; ++o)
    for (int64_t in = 0; in < inner; ++in) {
      auto at = [&](int64_t k) { return static_cast<size_t>((o * L + k) * inner + in); };
      double m = -INFINITY, sum = 0;
      for (int64_t k = 0; k < L; ++k) m = std::max(m, x[at(k)]);
      for (int64_t k = 0; k < L; ++k) sum += std::exp(x[at(k)] - m);
      for (int64_t k = 0; k < L; ++k)
        y[at(k)] = log_mode ? x[at(k)] - m - std::log(sum) : std::exp(x[at(k)] - m) / sum;
    }
  return y;
}

std::vector<double> ref_nearest(const std::vector<double>& x, const Shape& s, int f) {
  int64_t P = s[0] * s[1], H = s[2], W = s[3];
  std::vector<double> y;
  for (int64_t p = 0; p < P; ++p)
    for (int64_t oh = 0; oh < H * f; ++oh)
      for (int64_t ow = 0; ow < W * f; ++ow) y.push_back(x[static_cast<size_t>((p * H + oh / f) * W + ow / f)]);
  return y;
}

// upsample_bilinear2d, align_corners=False: area_pixel_compute_source_index.
BilinearTaps ref_taps(int64_t o, int64_t in, int64_t out) {
  double scale = static_cast<double>(in) / static_cast<double>(out);
  double src = std::max(scale * (static_cast<double>(o) + 0.5) - 0.5, 0.0);
  int64_t i0 = static_cast<int64_t>(src);
  int64_t i1 = i0 + (i0 < in - 1 ? 1 : 0);
  return {i0, i1, src - static_cast<double>(i0)};
}

// y = R x for one resize; `adjoint` applies R^T to an output-shaped g instead.
std::vector<double> ref_bilinear(const std::vector<double>& v, const Shape& in, int64_t OH, int64_t OW, bool adjoint) {
  int64_t P = in[0] * in[1], H = in[2], W = in[3];
  std::vector<double> out(static_cast<size_t>(adjoint ? P * H * W : P * OH * OW), 0.0);
  for (int64_t p = 0; p < P; ++p)
    for (int64_t oh = 0; oh < OH; ++oh)
      for (int64_t ow = 0; ow < OW; ++ow) {
        BilinearTaps th = ref_taps(oh, H, OH), tw = ref_taps(ow, W, OW);
        const int64_t hs[2] = {th.i0, th.i1}, ws[2] = {tw.i0, tw.i1};
        const double wh[2] = {1 - th.l, th.l}, wwt[2] = {1 - tw.l, tw.l};
        size_t o = static_cast<size_t>((p * OH + oh) * OW + ow);
        for (int a = 0; a < 2; ++a)
          for (int b = 0; b < 2; ++b) {
            size_t i = static_cast<size_t>((p * H + hs[a]) * W + ws[b]);
            if (adjoint)
              out[i] += wh[a] * wwt[b] * v[o];
            else
              out[o] += wh[a] * wwt[b] * v[i];
          }
      }
  return out;
}

// Monodepth2's SSIM module, per plane: ReflectionPad2d(1), AvgPool2d(3, 1).
std::vector<double> ssim_ref(const std::vector<double>& x, const std::vector<double>& y, int planes, int H, int W) {
  std::vector<double> out(x.size());
  const double C1 = 0.01 * 0.01, C2 = 0.03 * 0.03;
  for (int p = 0; p < planes; ++p)
    for (int r = 0; r < H; ++r)
      for (int c = 0; c < W; ++c) {
        double mx = 0, my = 0, xx = 0, yy = 0, xy = 0;
        for (int dr = -1; dr <= 1; ++dr)
          for (int dc = -1; dc <= 1; ++dc) {
            size_t i = static_cast<size_t>((p * H + reflect_index(r + dr, H)) * W + reflect_index(c + dc, W));
            mx += x[i] / 9;
            my += y[i] / 9;
            xx += x[i] * x[i] / 9;
            yy += y[i] * y[i] / 9;
            xy += x[i] * y[i] / 9;
          }
        double sx = xx - mx * mx, sy = yy - my * my, sxy = xy - mx * my;
        double n = (2 * mx * my + C1) * (2 * sxy + C2), d = (mx * mx + my * my + C1) * (sx + sy + C2);
        out[static_cast<size_t>((p * H + r) * W + c)] = std::min(std::max((1 - n / d) / 2, 0.0), 1.0);
      }
  return out;
}

double smoothness_ref(const std::vector<double>& d, const std::vector<double>& im, int N, int C, int H, int W) {
  double gx = 0, gy = 0;
  for (int n = 0; n < N; ++n) {
    double m = 0;
    for (int p = 0; p < H * W; ++p) m += d[n * H * W + p] / (H * W);
    auto dn = [&](int r, int c) { return d[(n * H + r) * W + c] / (m + 1e-7); };
    auto edge = [&](int r0, int c0, int r1, int c1) {
      double s = 0;
      for (int c = 0; c < C; ++c) s += std::fabs(im[((n * C + c) * H + r0) * W + c0] - im[((n * C + c) * H + r1) * W + c1]);
      return std::exp(-s / C);
    };
    for (int r = 0; r < H; ++r)
      for (int c = 0; c + 1 < W; ++c) gx += std::fabs(dn(r, c) - dn(r, c + 1)) * edge(r, c, r, c + 1);
    for (int r = 0; r + 1 < H; ++r)
      for (int c = 0; c < W; ++c) gy += std::fabs(dn(r, c) - dn(r + 1, c)) * edge(r, c, r + 1, c);
  }
  return gx / (N * H * (W - 1)) + gy / (N * (H - 1) * W);
}

std::vector<double> ref_rel(const std::vector<double>& q, const std::vector<double>& rh, const std::vector<double>& rw,
                            const RelPosGeometry& g) {
  int64_t T = g.H * g.W;
  std::vector<double> out(static_cast<size_t>(g.B * T * T));
  for (int64_t b = 0; b < g.B; ++b)
    for (int64_t i = 0; i < T; ++i)
      for (int64_t j = 0; j < T; ++j) {
        int64_t yi = i / g.W, xi = i % g.W, yj = j / g.W, xj = j % g.W;
        int64_t ry = yj - yi + g.Hm - 1, rx = xj - xi + g.Wm - 1;
        double acc = 0;
        for (int64_t d = 0; d < g.dk; ++d) {
          double qd = q[static_cast<size_t>((b * T + i) * g.dk + d)];
          acc += qd * (rh[static_cast<size_t>(ry * g.dk + d)] + rw[static_cast<size_t>(rx * g.dk + d)]);
        }
        out[static_cast<size_t>((b * T + i) * T + j)] = acc;
      }
  return out;
}

std::vector<double> ref_reflect_pad(const std::vector<double>& x, int64_t planes, int64_t H, int64_t W, int p) {
  int64_t Hp = H + 2 * p, Wp = W + 2 * p;
  std::vector<double> y(static_cast<size_t>(planes * Hp * Wp));
  for (int64_t q = 0; q < planes; ++q)
    for (int64_t Y = 0; Y < Hp; ++Y)
      for (int64_t X = 0; X < Wp; ++X)
        y[static_cast<size_t>((q * Hp + Y) * Wp + X)] =
            x[static_cast<size_t>((q * H + reflect_index(Y - p, H)) * W + reflect_index(X - p, W))];
  return y;
}

double grid_sample_border_ref(const double* img, int H, int W, double u, double v) {
  double gx = 2 * u / (W - 1) - 1, gy = 2 * v / (H - 1) - 1;
  double ix = (gx + 1) / 2 * (W - 1), iy = (gy + 1) / 2 * (H - 1);
  ix = std::min(std::max(ix, 0.0), double(W - 1));
  iy = std::min(std::max(iy, 0.0), double(H - 1));
  int x0 = static_cast<int>(std::floor(ix)), y0 = static_cast<int>(std::floor(iy)), x1 = x0 + 1, y1 = y0 + 1;
  auto at = [&](int y, int x) { return (x >= 0 && x < W && y >= 0 && y < H) ? img[y * W + x] : 0.0; };
  double nw = (x1 - ix) * (y1 - iy), ne = (ix - x0) * (y1 - iy), sw = (x1 - ix) * (iy - y0), se = (ix - x0) * (iy - y0);
  return at(y0, x0) * nw + at(y0, x1) * ne + at(y1, x0) * sw + at(y1, x1) * se;
}


std::vector<double> bilinear_sample_ref(const std::vector<double>& image, const Shape& image_shape,
                                        const std::vector<double>& coords, const Shape& coords_shape) {
  const int64_t N = image_shape[0], C = image_shape[1], H = image_shape[2], W = image_shape[3];
  const int64_t P = coords_shape[1] * coords_shape[2];
  std::vector<double> out(static_cast<size_t>(N * C * P));
  for (int64_t n = 0; n < N; ++n)
    for (int64_t c = 0; c < C; ++c)
      for (int64_t p = 0; p < P; ++p) {
        const double u = coords[static_cast<size_t>((n * P + p) * 2)], v = coords[static_cast<size_t>((n * P + p) * 2 + 1)];
        out[static_cast<size_t>((n * C + c) * P + p)] = grid_sample_border_ref(
            &image[static_cast<size_t>((n * C + c) * H * W)], static_cast<int>(H), static_cast<int>(W), u, v);
      }
  return out;
}

Mat4 matmul4(const Mat4& a, const Mat4& b) {
  Mat4 c{};
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j)
      for (int k = 0; k < 4; ++k) c[i * 4 + j] += a[i * 4 + k] * b[k * 4 + j];
  return c;
}

Mat4 rodrigues_ref(double vx, double vy, double vz) {
  double th = std::sqrt(vx * vx + vy * vy + vz * vz), s = th + 1e-7;
  double x = vx / s, y = vy / s, z = vz / s, ca = std::cos(th), sa = std::sin(th), C = 1 - ca;
  return {x * x * C + ca,     x * y * C - z * sa, x * z * C + y * sa, 0,  //
          y * x * C + z * sa, y * y * C + ca,     y * z * C - x * sa, 0,  //
          z * x * C - y * sa, z * y * C + x * sa, z * z * C + ca,     0,  //
          0,                  0,                  0,                  1};
}

Mat4 transform_ref(const double* v, const double* t, bool invert) {
  Mat4 R = rodrigues_ref(v[0], v[1], v[2]);
  Mat4 M = R;
  if (!invert) {
    for (int i = 0; i < 3; ++i) M[i * 4 + 3] = t[i];
    return M;
  }
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) M[i * 4 + j] = R[j * 4 + i];
  for (int i = 0; i < 3; ++i) M[i * 4 + 3] = -(M[i * 4 + 0] * t[0] + M[i * 4 + 1] * t[1] + M[i * 4 + 2] * t[2]);
  return M;
}

std::vector<double> matmul_ref(const std::vector<double>& a, const std::vector<double>& b, int64_t batch, int64_t m,
                               int64_t k, int64_t n, bool b_batched) {
  std::vector<double> out(static_cast<size_t>(batch * m * n));
  for (int64_t z = 0; z < batch; ++z)
    for (int64_t i = 0; i < m; ++i)
      for (int64_t j = 0; j < n; ++j) {
        double s = 0;
        for (int64_t q = 0; q < k; ++q)
          s += a[static_cast<size_t>((z * m + i) * k + q)] * b[static_cast<size_t>(((b_batched ? z : 0) * k + q) * n + j)];
        out[static_cast<size_t>((z * m + i) * n + j)] = s;
      }
  return out;
}

std::vector<double> conv2d_ref(const std::vector<double>& x, const Shape& xs, const std::vector<double>& w,
                               const Shape& ws, const std::vector<double>& bias, int stride, int pad) {
  const int64_t N = xs[0], C = xs[1], H = xs[2], W = xs[3], O = ws[0], K = ws[2];
  const int64_t OH = (H + 2 * pad - K) / stride + 1, OW = (W + 2 * pad - K) / stride + 1;
  std::vector<double> y(static_cast<size_t>(N * O * OH * OW));
  for (int64_t b = 0; b < N; ++b)
    for (int64_t o = 0; o < O; ++o)
      for (int64_t oh = 0; oh < OH; ++oh)
        for (int64_t ow = 0; ow < OW; ++ow) {
          double s = bias.empty() ? 0.0 : bias[static_cast<size_t>(o)];
          for (int64_t c = 0; c < C; ++c)
            for (int64_t kh = 0; kh < K; ++kh)
              for (int64_t kw = 0; kw < K; ++kw) {
                const int64_t h = oh * stride - pad + kh, ww = ow * stride - pad + kw;
                if (h < 0 || h >= H || ww < 0 || ww >= W) continue;
                s += x[static_cast<size_t>(((b * C + c) * H + h) * W + ww)] *
                     w[static_cast<size_t>(((o * C + c) * K + kh) * K + kw)];
              }
          y[static_cast<size_t>(((b * O + o) * OH + oh) * OW + ow)] = s;
        }
  return y;
}

std::vector<double> transpose_ref(const std::vector<double>& x, const Shape& s, const std::vector<int>& perm) {
  const size_t r = s.size();
  Shape out(r);
  for (size_t k = 0; k < r; ++k) out[k] = s[static_cast<size_t>(perm[k])];
  std::vector<int64_t> in_stride(r, 1);
  for (size_t k = r - 1; k > 0; --k) in_stride[k - 1] = in_stride[k] * s[k];
  std::vector<double> y(x.size());
  for (int64_t i = 0; i < numel(out); ++i) {
    int64_t rem = i, src = 0;
    for (size_t k = r; k-- > 0;) {
      src += (rem % out[k]) * in_stride[static_cast<size_t>(perm[k])];
      rem /= out[k];
    }
    y[static_cast<size_t>(i)] = x[static_cast<size_t>(src)];
  }
  return y;
}

}  // namespace clg::test
