// Self-supervised losses (spec 1.9-1.11, 2.6): kernels/loss.cl. The SSIM
// family is fused (memory-bound, 16 instances per training step): the
// forward reads each image once; the backward is two kernels, the gradient
// with respect to the window means, then its gather through the reflected
// pool, with the means' intermediate a planned graph tensor.
#include "graph/ops/loss.h"

#include "graph/collective.h"

#include <algorithm>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/geometry.h"
#include "graph/ops/launch.h"
#include "kernel_args/loss.h"
#include "runtime/runtime.h"

namespace clg {
namespace {

constexpr const char* kFamily = "loss";

size_t group(EmitContext& c, cl_kernel k, size_t want = 64) { return std::min(want, c.max_work_group(k)); }
size_t sz(int64_t v) { return static_cast<size_t>(v); }

void expect_image_pair(const InferContext& c) {
  const Shape &x = c.shape(0), &y = c.shape(1);
  if (x.size() != 4) c.fail("images must be [N,C,H,W]");
  if (x != y) c.fail("both images must have the same shape");
  if (x[2] < 2 || x[3] < 2) c.fail("SSIM's reflection padding needs H, W >= 2");
}

// ---------------------------------------------------------------- SSIM and photometric error

// Reflection-padded (by one) copies of both images in this node's scratch,
// which the SSIM kernels read their windows from.
std::pair<cl_mem, cl_mem> ssim_padded(EmitContext& c, const Shape& s, DType t) {
  size_t bytes = sz(s[0] * s[1] * (s[2] + 2) * (s[3] + 2)) * dtype_size(t);
  cl_mem xp = c.scratch(bytes), yp = c.scratch(bytes);
  cl_kernel k = c.kernel(kFamily, "ssim_pad", c.dtype_options(t));
  launch_planes(c, k, {s[0], s[1], s[2] + 2, s[3] + 2},
                kernel_args::ssim_pad{.H = s[2], .W = s[3], .X = c.in_buf(0), .Y = c.in_buf(1), .Xp = xp, .Yp = yp}
                    .pack());
  return {xp, yp};
}

class SsimOp : public OpDef {
 public:
  const char* name() const override { return "ssim"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    expect_image_pair(c);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.in(0).shape;
    auto [xp, yp] = ssim_padded(c, s, c.in(0).dtype);
    cl_kernel k = c.kernel(kFamily, "ssim_map", c.dtype_options(c.in(0).dtype));
    launch_planes(c, k, s,
                  kernel_args::ssim_map{.H = s[2], .W = s[3], .Xp = xp, .Yp = yp, .out = c.out_buf()}.pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Graph& g = c.graph();
    Attrs a = {{"per_pixel", int64_t{0}}, {"scale", 1.0}, {"l1", 0.0}};
    Tensor coef = g.apply1("ssim_grad_stats", {c.input(0), c.input(1), c.grad_output()}, a);
    auto r = g.apply("ssim_grad_apply", {c.input(0), c.input(1), c.grad_output(), coef}, a);
    return {r[0], r[1]};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 75.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

// Image rows a work-item of the photometric and SSIM-gradient kernels
// covers on a CPU (launch_tiles).
constexpr size_t kSsimRowsPerItem = 2;

class PhotometricOp : public OpDef {
 public:
  const char* name() const override { return "photometric_error"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    expect_image_pair(c);
    double alpha = c.attrs().f("alpha");
    if (alpha < 0 || alpha > 1) c.fail("alpha must be in [0, 1]");
    const Shape& s = c.shape(0);
    return {{{s[0], 1, s[2], s[3]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.in(0).shape;
    DType t = c.in(0).dtype;
    auto [xp, yp] = ssim_padded(c, s, t);
    cl_kernel k = c.kernel(kFamily, "photometric_error", c.dtype_options(t));
    launch_tiles(c, k, sz(s[3]), sz(s[2]), sz(s[0]), kSsimRowsPerItem,
                 kernel_args::photometric_error{.H = s[2],
                                                .W = s[3],
                                                .C = s[1],
                                                .alpha = c.attrs().f("alpha"),
                                                .Xp = xp,
                                                .Yp = yp,
                                                .out = c.out_buf()}
                     .pack(t));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Graph& g = c.graph();
    double alpha = c.attrs().f("alpha"), C = static_cast<double>(c.input(0).dim(1));
    Attrs a = {{"per_pixel", int64_t{1}}, {"scale", alpha / C}, {"l1", (1 - alpha) / C}};
    Tensor coef = g.apply1("ssim_grad_stats", {c.input(0), c.input(1), c.grad_output()}, a);
    auto r = g.apply("ssim_grad_apply", {c.input(0), c.input(1), c.grad_output(), coef}, a);
    return {r[0], r[1]};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 78.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

void expect_ssim_grad_inputs(const InferContext& c, size_t n) {
  c.expect_inputs(n);
  const Shape &x = c.shape(0), &gs = c.shape(2);
  bool per_pixel = c.attrs().i("per_pixel") != 0;
  Shape want = x;
  if (per_pixel) want[1] = 1;
  if (x.size() != 4 || c.shape(1) != x || gs != want) c.fail("x, y [N,C,H,W] and a gradient " + shape_str(want));
}

class SsimGradStatsOp : public OpDef {
 public:
  const char* name() const override { return "ssim_grad_stats"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    expect_ssim_grad_inputs(c, 3);
    Shape s = c.shape(0);
    s.insert(s.begin(), 5);
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.in(0).shape;
    DType t = c.in(0).dtype;
    int64_t planes = s[0] * s[1];
    auto [xp, yp] = ssim_padded(c, s, t);
    cl_kernel k = c.kernel(kFamily, "ssim_grad_stats", c.dtype_options(t));
    launch_tiles(c, k, sz(s[3]), sz(s[2]), sz(planes), kSsimRowsPerItem,
                 kernel_args::ssim_grad_stats{.H = s[2],
                                              .W = s[3],
                                              .C = s[1],
                                              .g_per_pixel = c.attrs().i("per_pixel"),
                                              .scale = c.attrs().f("scale"),
                                              .planes = planes,
                                              .Xp = xp,
                                              .Yp = yp,
                                              .G = c.in_buf(2),
                                              .coef = c.out_buf()}
                     .pack(t));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 100.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

class SsimGradApplyOp : public OpDef {
 public:
  const char* name() const override { return "ssim_grad_apply"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    expect_ssim_grad_inputs(c, 4);
    return {{c.shape(0), c.dtype(0)}, {c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.in(0).shape;
    DType t = c.in(0).dtype;
    int64_t P = s[2] * s[3], planes = s[0] * s[1];
    std::string opts = c.dtype_options(t);
    cl_kernel k = c.kernel(kFamily, "ssim_grad_apply", opts, opts, "ssim_grad_apply_checked");
    launch_tiles(c, k, sz(s[3]), sz(s[2]), sz(planes), kSsimRowsPerItem,
                 kernel_args::ssim_grad_apply{.P = P,
                                              .W = s[3],
                                              .H = s[2],
                                              .C = s[1],
                                              .g_per_pixel = c.attrs().i("per_pixel"),
                                              .l1_scale = c.attrs().f("l1"),
                                              .planes = planes,
                                              .X = c.in_buf(0),
                                              .Y = c.in_buf(1),
                                              .G = c.in_buf(2),
                                              .coef = c.in_buf(3),
                                              .GX = c.out_buf(0),
                                              .GY = c.out_buf(1)}
                     .pack(t));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 60.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

// ---------------------------------------------------------------- auto-mask minimum

// Inputs: reprojection [, identity] [, counter], as flagged by the attrs.
struct AutomaskInputs {
  size_t identity = 0, counter = 0;  // 0: absent
};
AutomaskInputs automask_layout(const Attrs& a) {
  AutomaskInputs l;
  size_t next = 1;
  if (a.i("has_identity")) l.identity = next++;
  if (a.i("has_counter")) l.counter = next++;
  return l;
}

void expect_automask_inputs(const InferContext& c) {
  AutomaskInputs l = automask_layout(c.attrs());
  size_t n = 1 + (l.identity ? 1 : 0) + (l.counter ? 1 : 0);
  c.expect_inputs(n);
  const Shape& rp = c.shape(0);
  if (rp.size() != 4 || rp[1] < 1) c.fail("reprojection errors must be [N,K,H,W] with K >= 1");
  if (l.identity) {
    const Shape& id = c.shape(l.identity);
    if (id.size() != 4 || id[0] != rp[0] || id[2] != rp[2] || id[3] != rp[3])
      c.fail("identity errors must be [N,K',H,W] with N, H, W of the reprojection errors");
  }
  if (l.counter && numel(c.shape(l.counter)) != 1) c.fail("the noise counter must hold one value");
}

// automask_min is built for its numbers of identity and reprojection terms
// (kernels/loss.cl): loops of constant counts unroll, and PoCL then
// vectorises it.
std::string automask_options(EmitContext& c) {
  AutomaskInputs l = automask_layout(c.attrs());
  int64_t Ki = l.identity ? c.in(l.identity).shape[1] : 0;
  return c.dtype_options(c.in(0).dtype) + " -DAUTOMASK_KI=" + std::to_string(Ki) +
         " -DAUTOMASK_KR=" + std::to_string(c.in(0).shape[1]);
}

std::vector<KernelArg> automask_args(EmitContext& c) {
  AutomaskInputs l = automask_layout(c.attrs());
  const Shape& rp = c.in(0).shape;
  // Absent inputs are never read by the kernel; any bound buffer will do.
  return kernel_args::automask_min{.P = rp[2] * rp[3],
                                   .seed = static_cast<cl_uint>(c.attrs().i("seed")),
                                   .noise_std = c.attrs().f("noise_std"),
                                   .has_counter = l.counter ? 1 : 0,
                                   .ID = c.in_buf(l.identity),
                                   .RP = c.in_buf(0),
                                   .CNT = c.in_buf(l.counter),
                                   .n_mul = sample_map().mul,
                                   .n_add = sample_map().add,
                                   .out = c.out_buf(0),
                                   .mask = c.out_buf(1),
                                   .winner = c.out_buf(2)}
      .pack(c.in(0).dtype);
}

class AutomaskMinOp : public OpDef {
 public:
  const char* name() const override { return "automask_min"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    expect_automask_inputs(c);
    const Shape& rp = c.shape(0);
    Shape o = {rp[0], 1, rp[2], rp[3]};
    // The minimum, the mask, and the winner's index (for the gradient).
    return {{o, c.dtype(0)}, {o, c.dtype(0)}, {o, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& rp = c.in(0).shape;
    cl_kernel k = c.kernel(kFamily, "automask_min", automask_options(c));
    launch_flat(c, k, sz(rp[2] * rp[3]), sz(rp[0]), group(c, k), automask_args(c));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    // The mask is piecewise constant: only the minimum carries a gradient.
    Tensor g = c.grad_output(0);
    if (!g.valid()) return std::vector<Tensor>(c.node().inputs.size());
    AutomaskInputs l = automask_layout(c.attrs());
    Attrs a = {{"identity_channels", l.identity ? c.input(l.identity).shape()[1] : int64_t{0}},
               {"reprojection_channels", c.input(0).shape()[1]}};
    auto r = c.graph().apply("automask_min_grad", {c.output(2), g}, a);
    std::vector<Tensor> out(c.node().inputs.size());
    out[0] = r[1];
    if (l.identity) out[l.identity] = r[0];
    return out;
  }
  double flops(const Graph& g, const Node& n) const override {
    double f = 0;
    for (int id : n.inputs) f += static_cast<double>(numel(g.tensor(id).shape));
    return f;
  }
};

// Inputs: the winner indices of automask_min and the gradient of its minimum.
class AutomaskMinGradOp : public OpDef {
 public:
  const char* name() const override { return "automask_min_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    const Shape& w = c.shape(0);
    if (w.size() != 4 || w[1] != 1 || c.shape(1) != w) c.fail("winner and gradient must both be [N,1,H,W]");
    int64_t ki = c.attrs().i("identity_channels"), kr = c.attrs().i("reprojection_channels");
    if (ki < 0 || kr < 1) c.fail("needs identity_channels >= 0 and reprojection_channels >= 1");
    // Without identity terms output 0 is an empty placeholder.
    Shape id = ki ? Shape{w[0], ki, w[2], w[3]} : Shape{1};
    return {{id, c.dtype(0)}, {{w[0], kr, w[2], w[3]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& w = c.in(0).shape;
    cl_kernel k = c.kernel(kFamily, "automask_min_grad", c.dtype_options(c.in(0).dtype));
    launch_flat(c, k, sz(w[2] * w[3]), sz(w[0]), group(c, k),
                kernel_args::automask_min_grad{.P = w[2] * w[3],
                                               .Ki = c.attrs().i("identity_channels"),
                                               .Kr = c.attrs().i("reprojection_channels"),
                                               .winner = c.in_buf(0),
                                               .G = c.in_buf(1),
                                               .GID = c.out_buf(0),
                                               .GRP = c.out_buf(1)}
                    .pack());
  }
  bool differentiable() const override { return false; }
};

// ---------------------------------------------------------------- smoothness

void expect_smoothness_inputs(const InferContext& c, size_t n) {
  c.expect_inputs(n);
  c.expect_same_dtype();
  const Shape &d = c.shape(0), &im = c.shape(1);
  if (d.size() != 4 || d[1] != 1) c.fail("disparity must be [N,1,H,W]");
  if (im.size() != 4 || im[0] != d[0] || im[2] != d[2] || im[3] != d[3])
    c.fail("image must be [N,C,H,W] with N, H, W of the disparity");
}

// The sizes and term weights every smoothness kernel takes first.
struct SmoothnessSizes {
  int64_t P, W, H, C;
  double sx, sy;
};

SmoothnessSizes smoothness_sizes(EmitContext& c) {
  const Shape &d = c.in(0).shape, &im = c.in(1).shape;
  int64_t N = d[0], H = d[2], W = d[3];
  // Each term is a mean over its own count; an axis of size 1 has no terms.
  double sx = W > 1 ? 1.0 / static_cast<double>(N * H * (W - 1)) : 0.0;
  double sy = H > 1 ? 1.0 / static_cast<double>(N * (H - 1) * W) : 0.0;
  return {H * W, W, H, im[1], sx, sy};
}

// Image rows a work-item of the smoothness kernels covers on a CPU
// (launch_tiles), and the image channels they unroll (kSmoothChannels in
// kernels/loss.cl); more go to the _any kernels.
constexpr size_t kSmoothRowsPerItem = 4;
constexpr int64_t kSmoothChannels = 4;
// A cold start's first steps run the _any kernel where the unrolled one
// serves (EmitContext::kernel: quicker to compile, the same sums).
cl_kernel smoothness_kernel(EmitContext& c, const std::string& name, const std::string& options) {
  if (c.in(1).shape[1] > kSmoothChannels) return c.kernel(kFamily, name + "_any", options);
  return c.kernel(kFamily, name, options, options, name + "_any");
}

class SmoothnessMapOp : public OpDef {
 public:
  const char* name() const override { return "smoothness_map"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    expect_smoothness_inputs(c, 2);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& d = c.in(0).shape;
    cl_kernel k = smoothness_kernel(c, "smoothness_map", c.dtype_options(c.in(0).dtype));
    const SmoothnessSizes z = smoothness_sizes(c);
    const kernel_args::smoothness_map args{.P = z.P,
                                           .W = z.W,
                                           .H = z.H,
                                           .C = z.C,
                                           .sx = z.sx,
                                           .sy = z.sy,
                                           .D = c.in_buf(0),
                                           .I = c.in_buf(1),
                                           .out = c.out_buf()};
    launch_tiles(c, k, sz(d[3]), sz(d[2]), sz(d[0]), kSmoothRowsPerItem, args.pack(c.in(0).dtype));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    std::vector<Tensor> ins = {c.input(0), c.input(1), c.grad_output()};
    Tensor gd, gi;
    if (c.needs_grad(0)) gd = c.graph().apply1("smoothness_grad_disp", ins);
    if (c.needs_grad(1)) gi = c.graph().apply1("smoothness_grad_image", ins);
    return {gd, gi};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 10.0 * static_cast<double>(numel(g.tensor(n.inputs[1]).shape));
  }
};

class SmoothnessGradOp : public OpDef {
 public:
  SmoothnessGradOp(const char* name, bool image) : name_(name), image_(image) {}
  const char* name() const override { return name_; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    expect_smoothness_inputs(c, 3);
    if (c.shape(2) != c.shape(0)) c.fail("gradient must have the disparity's shape");
    return {{c.shape(image_ ? 1 : 0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& d = c.in(0).shape;
    std::string opts = c.dtype_options(c.in(0).dtype);
    cl_kernel k = image_ ? c.kernel(kFamily, name_, opts) : smoothness_kernel(c, name_, opts);
    const SmoothnessSizes z = smoothness_sizes(c);
    const DType t = c.in(0).dtype;
    std::vector<KernelArg> args =
        image_ ? kernel_args::smoothness_grad_image{.P = z.P, .W = z.W, .H = z.H, .C = z.C, .sx = z.sx, .sy = z.sy,
                                                    .D = c.in_buf(0), .I = c.in_buf(1), .G = c.in_buf(2),
                                                    .GI = c.out_buf()}
                     .pack(t)
               : kernel_args::smoothness_grad_disp{.P = z.P, .W = z.W, .H = z.H, .C = z.C, .sx = z.sx, .sy = z.sy,
                                                   .D = c.in_buf(0), .I = c.in_buf(1), .G = c.in_buf(2),
                                                   .GD = c.out_buf()}
                     .pack(t);
    launch_tiles(c, k, sz(d[3]), sz(d[2]), sz(d[0]), kSmoothRowsPerItem, std::move(args));
  }
  bool differentiable() const override { return false; }

 private:
  const char* name_;
  bool image_;
};

// ---------------------------------------------------------------- depth consistency

class DepthConsistencyMapOp : public OpDef {
 public:
  const char* name() const override { return "depth_consistency_map"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    c.expect_same_dtype();
    if (c.shape(1) != c.shape(0) || c.shape(2) != c.shape(0)) c.fail("z, sampled depth and mask must have one shape");
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t n = numel(c.in(0).shape);
    cl_kernel k = c.kernel(kFamily, "depth_consistency_map", c.dtype_options(c.in(0).dtype));
    launch_flat(c, k, sz(n), 1, group(c, k),
                kernel_args::depth_consistency_map{
                    .n = n, .Z = c.in_buf(0), .S = c.in_buf(1), .M = c.in_buf(2), .out = c.out_buf()}
                    .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    auto r = c.graph().apply("depth_consistency_grad", {c.input(0), c.input(1), c.input(2), c.grad_output()});
    return {r[0], r[1], Tensor()};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 5.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

class DepthConsistencyGradOp : public OpDef {
 public:
  const char* name() const override { return "depth_consistency_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(4);
    for (size_t i = 1; i < 4; ++i)
      if (c.shape(i) != c.shape(0)) c.fail("all inputs must have one shape");
    return {{c.shape(0), c.dtype(0)}, {c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t n = numel(c.in(0).shape);
    cl_kernel k = c.kernel(kFamily, "depth_consistency_grad", c.dtype_options(c.in(0).dtype));
    launch_flat(c, k, sz(n), 1, group(c, k),
                kernel_args::depth_consistency_grad{.n = n,
                                                    .Z = c.in_buf(0),
                                                    .S = c.in_buf(1),
                                                    .M = c.in_buf(2),
                                                    .G = c.in_buf(3),
                                                    .GZ = c.out_buf(0),
                                                    .GS = c.out_buf(1)}
                    .pack());
  }
  bool differentiable() const override { return false; }
};

}  // namespace

CLG_REGISTER_OP(new SsimOp());
CLG_REGISTER_OP(new PhotometricOp());
CLG_REGISTER_OP(new SsimGradStatsOp());
CLG_REGISTER_OP(new SsimGradApplyOp());
CLG_REGISTER_OP(new AutomaskMinOp());
CLG_REGISTER_OP(new AutomaskMinGradOp());
CLG_REGISTER_OP(new SmoothnessMapOp());
CLG_REGISTER_OP(new SmoothnessGradOp("smoothness_grad_disp", false));
CLG_REGISTER_OP(new SmoothnessGradOp("smoothness_grad_image", true));
CLG_REGISTER_OP(new DepthConsistencyMapOp());
CLG_REGISTER_OP(new DepthConsistencyGradOp());

Tensor ssim(Tensor x, Tensor y) { return x.graph().apply1("ssim", {x, y}); }

Tensor photometric_error(Tensor pred, Tensor target, double alpha) {
  return pred.graph().apply1("photometric_error", {pred, target}, {{"alpha", alpha}});
}

MinReprojection min_reprojection(Tensor identity, Tensor reprojection, const AutomaskOptions& opts) {
  std::vector<Tensor> ins = {reprojection};
  if (identity.valid()) ins.push_back(identity);
  if (opts.counter.valid()) ins.push_back(opts.counter);
  Attrs a = {{"has_identity", static_cast<int64_t>(identity.valid())},
             {"has_counter", static_cast<int64_t>(opts.counter.valid())},
             {"seed", static_cast<int64_t>(opts.seed)},
             {"noise_std", opts.noise_std}};
  auto r = reprojection.graph().apply("automask_min", ins, a);
  return {r[0], r[1]};
}

Tensor edge_aware_smoothness(Tensor disp, Tensor image) {
  Tensor norm = div(disp, add_scalar(mean(disp, {2, 3}, true), 1e-7));
  return sum(disp.graph().apply1("smoothness_map", {norm, image}));
}

Tensor depth_consistency_map(Tensor z, Tensor sampled, Tensor mask) {
  return z.graph().apply1("depth_consistency_map", {z, sampled, mask});
}

DepthConsistency depth_consistency(Tensor depth_target, Tensor depth_source, Tensor K, Tensor inv_K, Tensor T,
                                   const DepthConsistencyOptions& opts) {
  if (depth_target.shape() != depth_source.shape())
    throw GraphError("depth_consistency: target depth " + shape_str(depth_target.shape()) + " and source depth " +
                     shape_str(depth_source.shape()) + " must have one shape");
  int64_t H = depth_target.dim(2), W = depth_target.dim(3);
  Projection pr = project_with_depth(backproject(depth_target, inv_K), K, T, H, W);
  Tensor valid = inside_image_mask(pr.coords, H, W, opts.require_positive_z ? pr.depth : Tensor());
  Tensor sampled = bilinear_sample(depth_source, pr.coords);
  Tensor map = depth_consistency_map(pr.depth, sampled, valid);
  Tensor count = maximum(sum(valid), full(depth_target.graph(), {1}, 1.0, depth_target.dtype()));
  return {div(sum(map), count), valid, map};
}

}  // namespace clg
