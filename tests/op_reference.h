#pragma once
// Plain C++ references of ops, in double, shared by the op case table
// (tests/op_cases.cpp) and the per-family tests. Layouts are the ops' own:
// row-major, NCHW for images.
#include <array>
#include <cstdint>
#include <functional>
#include <string>
#include <vector>

#include "graph/graph.h"

namespace clg::test {

using BinaryFn = std::function<double(double, double)>;

// A binary op with NumPy broadcasting of a (shape sa) and b (sb) to so.
std::vector<double> broadcast_ref(const BinaryFn& f, const std::vector<double>& a, const Shape& sa,
                                  const std::vector<double>& b, const Shape& sb, const Shape& so);
// kind: "sum", "mean", "max" or "min" over `axes` (all given, non-negative),
// in keepdims layout.
std::vector<double> reduce_ref(const std::vector<double>& x, const Shape& s, const std::vector<int>& axes,
                               const std::string& kind);

struct PoolWindow {
  int k, s, p;
};
// Max or average pooling of NCHW x; for max also the argmax (first maximum
// in scan order) of every output as a flat index into x.
std::vector<double> ref_pool(const std::vector<double>& x, const Shape& in, PoolWindow w, bool is_max,
                             std::vector<int64_t>* argmax = nullptr);
std::vector<double> ref_softmax(const std::vector<double>& x, const Shape& s, int axis, bool log_mode);

// Nearest upsampling of NCHW x by an integer factor.
std::vector<double> ref_nearest(const std::vector<double>& x, const Shape& s, int f);
struct BilinearTaps {
  int64_t i0, i1;
  double l;
};
// PyTorch's upsample_bilinear2d (align_corners=False) source taps of output index o.
BilinearTaps ref_taps(int64_t o, int64_t in, int64_t out);
// y = R x for one resize; `adjoint` applies R^T to an output-shaped g instead.
std::vector<double> ref_bilinear(const std::vector<double>& v, const Shape& in, int64_t OH, int64_t OW, bool adjoint);

// ReflectionPad2d's index rule (no edge repeated), for |i| < n.
int64_t reflect_index(int64_t i, int64_t n);
std::vector<double> ref_reflect_pad(const std::vector<double>& x, int64_t planes, int64_t H, int64_t W, int p);
// Monodepth2's SSIM loss map, per plane: ReflectionPad2d(1), AvgPool2d(3, 1).
std::vector<double> ssim_ref(const std::vector<double>& x, const std::vector<double>& y, int planes, int H, int W);
// Monodepth2's edge-aware smoothness of disparity d [N,1,H,W] against image im [N,C,H,W].
double smoothness_ref(const std::vector<double>& d, const std::vector<double>& im, int N, int C, int H, int W);

struct RelPosGeometry {
  int64_t B, H, W, Hm, Wm, dk;
};
// Relative-position logits: q [B, H*W, dk], tables [2Hm-1, dk] and [2Wm-1, dk].
std::vector<double> ref_rel(const std::vector<double>& q, const std::vector<double>& rh, const std::vector<double>& rw,
                            const RelPosGeometry& g);

// PyTorch's grid_sample (bilinear, padding_mode='border', align_corners=True)
// applied to the normalised grid of pixel coordinates, written as PyTorch
// computes it (unnormalise, clip, four corners with bounds checks).
double grid_sample_border_ref(const double* img, int H, int W, double u, double v);
// bilinear_sample: image [N,C,H,W] at pixel coordinates [N,Ho,Wo,2] (u, v).
std::vector<double> bilinear_sample_ref(const std::vector<double>& image, const Shape& image_shape,
                                        const std::vector<double>& coords, const Shape& coords_shape);

// Row-major 4x4 matrices (poses, intrinsics).
using Mat4 = std::array<double, 16>;
Mat4 matmul4(const Mat4& a, const Mat4& b);
// Monodepth2's rot_from_axisangle, written out.
Mat4 rodrigues_ref(double vx, double vy, double vz);
// Monodepth2's transformation_from_parameters of one axis-angle v[3] and translation t[3].
Mat4 transform_ref(const double* v, const double* t, bool invert);

// a [batch, m, k] times b [batch or 1, k, n].
std::vector<double> matmul_ref(const std::vector<double>& a, const std::vector<double>& b, int64_t batch, int64_t m,
                               int64_t k, int64_t n, bool b_batched);
// Zero-padded square-kernel conv of x [N,C,H,W] with w [O,C,K,K]; bias [O] or empty.
std::vector<double> conv2d_ref(const std::vector<double>& x, const Shape& xs, const std::vector<double>& w,
                               const Shape& ws, const std::vector<double>& bias, int stride, int pad);
std::vector<double> transpose_ref(const std::vector<double>& x, const Shape& s, const std::vector<int>& perm);

}  // namespace clg::test
