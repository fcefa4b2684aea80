// Geometry of view synthesis (spec 1.5, 1.7, 1.8, 2.2): kernels/geometry.cl.
// Forward ops are differentiable; their gradients are dedicated backward
// kernels registered as non-differentiable ops. Reductions over pixels (the
// pose and intrinsics gradients) are two-pass: per-chunk partial sums, then a
// fixed-order sum, so results are deterministic and need no float atomics.
#include "graph/ops/geometry.h"
#include "graph/ops/resample.h"

#include <algorithm>
#include <cmath>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/launch.h"
#include "kernel_args/geometry.h"
#include "runtime/runtime.h"

namespace clg {
namespace {

constexpr const char* kFamily = "geometry";
// Image rows a work-item of the per-pixel geometry kernels covers on a CPU
// (launch_tiles).
constexpr size_t kRowsPerItem = 4;
// Image channels the bilinear sampling kernels unroll (kUnrolledChannels in
// kernels/geometry.cl); more go to the _any kernels.
constexpr int64_t kUnrolledChannels = 4;

// `name` for images of up to kUnrolledChannels channels, name_any beyond;
// a cold start's first steps run name_any for both (EmitContext::kernel:
// quicker to compile, the same sums in the same order).
cl_kernel channel_kernel(EmitContext& c, const std::string& name, int64_t channels) {
  std::string opts = c.dtype_options(c.in(0).dtype);
  if (channels > kUnrolledChannels) return c.kernel(kFamily, name + "_any", opts);
  return c.kernel(kFamily, name, opts, opts, name + "_any");
}

size_t group(EmitContext& c, cl_kernel k, size_t want = 64) { return std::min(want, c.max_work_group(k)); }

size_t sz(int64_t v) { return static_cast<size_t>(v); }

bool is_mat4_batch(const Shape& s) { return s.size() == 3 && s[1] == 4 && s[2] == 4; }

// [N,1,3] or [N,3].
bool is_vec3_batch(const Shape& s) {
  return (s.size() == 3 && s[1] == 1 && s[2] == 3) || (s.size() == 2 && s[1] == 3);
}

// Chunks of pixels for the two-pass reductions: enough work-items to fill
// the device, few enough partials that the final pass is trivial.
int64_t reduction_chunks(int64_t pixels) { return std::max<int64_t>(1, std::min<int64_t>(64, (pixels + 255) / 256)); }

// ---------------------------------------------------------------- backproject

class BackprojectOp : public OpDef {
 public:
  const char* name() const override { return "backproject"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    const Shape& d = c.shape(0);
    if (d.size() != 4 || d[1] != 1) c.fail("depth must be [N,1,H,W]");
    if (!is_mat4_batch(c.shape(1)) || c.shape(1)[0] != d[0]) c.fail("inv_K must be [N,4,4] with N of the depth");
    return {{{d[0], 4, d[2] * d[3]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& d = c.in(0).shape;
    int64_t P = d[2] * d[3];
    cl_kernel k = c.kernel(kFamily, "backproject", c.dtype_options(c.in(0).dtype));
    launch_tiles(c, k, sz(d[3]), sz(d[2]), sz(d[0]), kRowsPerItem,
                 kernel_args::backproject{.P = P, .W = d[3], .depth = c.in_buf(0), .invK = c.in_buf(1), .out = c.out_buf()}
                     .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Tensor g = c.grad_output();
    Tensor gd, gk;
    if (c.needs_grad(0)) gd = c.graph().apply1("backproject_grad_depth", {c.input(1), g}, {{"width", c.input(0).dim(3)}});
    if (c.needs_grad(1)) gk = c.graph().apply1("backproject_grad_invk", {c.input(0), g});
    return {gd, gk};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 18.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

class BackprojectGradDepthOp : public OpDef {
 public:
  const char* name() const override { return "backproject_grad_depth"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    const Shape& g = c.shape(1);
    int64_t W = c.attrs().i("width");
    if (g.size() != 3 || g[1] != 4 || W <= 0 || g[2] % W != 0) c.fail("gradient must be [N,4,H*W]");
    return {{{g[0], 1, g[2] / W, W}, c.dtype(1)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& g = c.in(1).shape;
    cl_kernel k = c.kernel(kFamily, "backproject_grad_depth", c.dtype_options(c.in(1).dtype));
    int64_t W = c.attrs().i("width");
    launch_tiles(c, k, sz(W), sz(g[2] / W), sz(g[0]), kRowsPerItem,
                 kernel_args::backproject_grad_depth{
                     .P = g[2], .W = W, .invK = c.in_buf(0), .g = c.in_buf(1), .gdepth = c.out_buf()}
                     .pack());
  }
  bool differentiable() const override { return false; }
};

class BackprojectGradInvKOp : public OpDef {
 public:
  const char* name() const override { return "backproject_grad_invk"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    return {{{c.shape(0)[0], 4, 4}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& d = c.in(0).shape;
    DType t = c.in(0).dtype;
    int64_t N = d[0], P = d[2] * d[3], G = reduction_chunks(P), chunk = (P + G - 1) / G;
    cl_mem partial = c.scratch(sz(N * G * 9) * dtype_size(t));
    cl_kernel k1 = c.kernel(kFamily, "backproject_grad_invk_partial", c.dtype_options(t));
    c.launch(k1, {sz(G), sz(N)}, {1, 1},
             kernel_args::backproject_grad_invk_partial{
                 .P = P, .W = d[3], .chunk = chunk, .G = G, .depth = c.in_buf(0), .g = c.in_buf(1), .partial = partial}
                 .pack());
    cl_kernel k2 = c.kernel(kFamily, "backproject_grad_invk_final", c.dtype_options(t));
    c.launch(k2, {sz(N)}, {1},
             kernel_args::backproject_grad_invk_final{.N = N, .G = G, .partial = partial, .ginvK = c.out_buf()}.pack());
  }
  bool differentiable() const override { return false; }
};

// ---------------------------------------------------------------- project

class ProjectOp : public OpDef {
 public:
  const char* name() const override { return "project"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    c.expect_same_dtype();
    const Shape& x = c.shape(0);
    int64_t H = c.attrs().i("height"), W = c.attrs().i("width");
    if (x.size() != 3 || x[1] != 4) c.fail("points must be [N,4,H*W]");
    if (H <= 0 || W <= 0 || H * W != x[2])
      c.fail("height x width (" + std::to_string(H) + " x " + std::to_string(W) + ") must equal the " +
             std::to_string(x[2]) + " points");
    if (!is_mat4_batch(c.shape(1)) || c.shape(1)[0] != x[0]) c.fail("K must be [N,4,4] with N of the points");
    if (!is_mat4_batch(c.shape(2)) || c.shape(2)[0] != x[0]) c.fail("T must be [N,4,4] with N of the points");
    return {{{x[0], H, W, 2}, c.dtype(0)}, {{x[0], 1, H, W}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& x = c.in(0).shape;
    cl_kernel k = c.kernel(kFamily, "project", c.dtype_options(c.in(0).dtype));
    launch_chunks(c, k, sz(x[2]), sz(x[0]), group(c, k),
                  kernel_args::project{.P = x[2],
                                       .X = c.in_buf(0),
                                       .K = c.in_buf(1),
                                       .T = c.in_buf(2),
                                       .coords = c.out_buf(0),
                                       .z = c.out_buf(1)}
                      .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Tensor gc = c.grad_output_or_zeros(0);
    Tensor gz = c.grad_output(1);
    std::vector<Tensor> ins = {c.input(0), c.input(1), c.input(2), gc};
    if (gz.valid()) ins.push_back(gz);
    Tensor gx, gk, gt;
    if (c.needs_grad(0)) gx = c.graph().apply1("project_grad_points", ins);
    if (c.needs_grad(1) || c.needs_grad(2)) {
      auto r = c.graph().apply("project_grad_pose", ins);
      gt = r[0];
      gk = r[1];
    }
    return {gx, c.needs_grad(1) ? gk : Tensor(), c.needs_grad(2) ? gt : Tensor()};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 70.0 * static_cast<double>(g.tensor(n.inputs[0]).shape[2] * g.tensor(n.inputs[0]).shape[0]);
  }
};

bool has_depth_gradient(const EmitContext& c) { return c.node().inputs.size() == 5; }

// The depth gradient; without one the kernels never read it: any bound
// buffer will do.
cl_mem depth_gradient_or_any(const EmitContext& c) { return c.in_buf(has_depth_gradient(c) ? 4 : 3); }

void check_project_grad_inputs(const InferContext& c) {
  if (c.num_inputs() != 4 && c.num_inputs() != 5) c.fail("expected points, K, T, coordinate gradient [, depth gradient]");
  const Shape& x = c.shape(0);
  if (x.size() != 3 || x[1] != 4 || c.shape(3).size() != 4 || numel(c.shape(3)) != 2 * x[0] * x[2])
    c.fail("points [N,4,P] and a coordinate gradient [N,H,W,2] with H*W = P");
  if (c.num_inputs() == 5 && numel(c.shape(4)) != x[0] * x[2]) c.fail("depth gradient must be [N,1,H,W]");
}

class ProjectGradPointsOp : public OpDef {
 public:
  const char* name() const override { return "project_grad_points"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    check_project_grad_inputs(c);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& x = c.in(0).shape;
    cl_kernel k = c.kernel(kFamily, "project_grad_points", c.dtype_options(c.in(0).dtype));
    const kernel_args::project_grad_points args{.P = x[2],
                                                .has_gz = has_depth_gradient(c) ? 1 : 0,
                                                .X = c.in_buf(0),
                                                .K = c.in_buf(1),
                                                .T = c.in_buf(2),
                                                .gc = c.in_buf(3),
                                                .gz = depth_gradient_or_any(c),
                                                .gX = c.out_buf()};
    launch_chunks(c, k, sz(x[2]), sz(x[0]), group(c, k), args.pack());
  }
  bool differentiable() const override { return false; }
};

class ProjectGradPoseOp : public OpDef {
 public:
  const char* name() const override { return "project_grad_pose"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    check_project_grad_inputs(c);
    Shape m = {c.shape(0)[0], 4, 4};
    return {{m, c.dtype(0)}, {m, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& x = c.in(0).shape;
    DType t = c.in(0).dtype;
    int64_t N = x[0], P = x[2], G = reduction_chunks(P), chunk = (P + G - 1) / G;
    cl_mem partial = c.scratch(sz(N * G * 16) * dtype_size(t));
    cl_kernel k1 = c.kernel(kFamily, "project_grad_pose_partial", c.dtype_options(t));
    const kernel_args::project_grad_pose_partial args{.P = P,
                                                      .chunk = chunk,
                                                      .G = G,
                                                      .has_gz = has_depth_gradient(c) ? 1 : 0,
                                                      .X = c.in_buf(0),
                                                      .K = c.in_buf(1),
                                                      .T = c.in_buf(2),
                                                      .gc = c.in_buf(3),
                                                      .gz = depth_gradient_or_any(c),
                                                      .partial = partial};
    c.launch(k1, {sz(G), sz(N)}, {1, 1}, args.pack());
    cl_kernel k2 = c.kernel(kFamily, "project_grad_pose_final", c.dtype_options(t));
    c.launch(k2, {sz(N)}, {1},
             kernel_args::project_grad_pose_final{.N = N,
                                                  .G = G,
                                                  .K = c.in_buf(1),
                                                  .T = c.in_buf(2),
                                                  .partial = partial,
                                                  .gT = c.out_buf(0),
                                                  .gK = c.out_buf(1)}
                 .pack());
  }
  bool differentiable() const override { return false; }
};

// ---------------------------------------------------------------- pose algebra

class AxisAngleOp : public OpDef {
 public:
  const char* name() const override { return "axisangle_to_rotation"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    if (!is_vec3_batch(c.shape(0))) c.fail("axis-angle must be [N,1,3] or [N,3]");
    return {{{c.shape(0)[0], 4, 4}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.in(0).shape[0];
    cl_kernel k = c.kernel(kFamily, "axisangle_to_rotation", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N)}, {1}, kernel_args::axisangle_to_rotation{.N = N, .V = c.in_buf(0), .out = c.out_buf()}.pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("axisangle_to_rotation_grad", {c.input(0), c.grad_output()})};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 40.0 * static_cast<double>(g.tensor(n.inputs[0]).shape[0]);
  }
};

class AxisAngleGradOp : public OpDef {
 public:
  const char* name() const override { return "axisangle_to_rotation_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.in(0).shape[0];
    cl_kernel k = c.kernel(kFamily, "axisangle_to_rotation_grad", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N)}, {1},
             kernel_args::axisangle_to_rotation_grad{.N = N, .V = c.in_buf(0), .G = c.in_buf(1), .gV = c.out_buf()}
                 .pack());
  }
  bool differentiable() const override { return false; }
};

class TransformFromParamsOp : public OpDef {
 public:
  const char* name() const override { return "transformation_from_parameters"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    if (!is_vec3_batch(c.shape(0))) c.fail("axis-angle must be [N,1,3] or [N,3]");
    if (!is_vec3_batch(c.shape(1)) || c.shape(1)[0] != c.shape(0)[0])
      c.fail("translation must be [N,1,3] or [N,3] with N of the axis-angle");
    return {{{c.shape(0)[0], 4, 4}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.in(0).shape[0];
    cl_kernel k = c.kernel(kFamily, "transformation_from_parameters", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N)}, {1},
             kernel_args::transformation_from_parameters{
                 .N = N, .invert = c.attrs().i("invert"), .V = c.in_buf(0), .Tr = c.in_buf(1), .out = c.out_buf()}
                 .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    auto r = c.graph().apply("transformation_from_parameters_grad", {c.input(0), c.input(1), c.grad_output()},
                             {{"invert", c.attrs().i("invert")}});
    return {r[0], r[1]};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 60.0 * static_cast<double>(g.tensor(n.inputs[0]).shape[0]);
  }
};

class TransformFromParamsGradOp : public OpDef {
 public:
  const char* name() const override { return "transformation_from_parameters_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    return {{c.shape(0), c.dtype(0)}, {c.shape(1), c.dtype(1)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.in(0).shape[0];
    cl_kernel k = c.kernel(kFamily, "transformation_from_parameters_grad", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N)}, {1},
             kernel_args::transformation_from_parameters_grad{.N = N,
                                                              .invert = c.attrs().i("invert"),
                                                              .V = c.in_buf(0),
                                                              .Tr = c.in_buf(1),
                                                              .G = c.in_buf(2),
                                                              .gV = c.out_buf(0),
                                                              .gT = c.out_buf(1)}
                 .pack());
  }
  bool differentiable() const override { return false; }
};

// Batch size of a [4,4], [1,4,4] (shared, batch stride 0) or [N,4,4] operand.
int64_t mat4_batch(const Shape& s) { return s.size() == 2 ? 1 : s[0]; }
bool is_mat4(const Shape& s) { return (s.size() == 2 && s[0] == 4 && s[1] == 4) || is_mat4_batch(s); }

class Mat4MulOp : public OpDef {
 public:
  const char* name() const override { return "mat4_mul"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    if (!is_mat4(c.shape(0)) || !is_mat4(c.shape(1))) c.fail("operands must be [N,4,4] or [4,4]");
    int64_t na = mat4_batch(c.shape(0)), nb = mat4_batch(c.shape(1));
    if (na != nb && na != 1 && nb != 1) c.fail("batch sizes must match or be 1");
    int64_t n = std::max(na, nb);
    if (c.shape(0).size() == 2 && c.shape(1).size() == 2) return {{{4, 4}, c.dtype(0)}};
    return {{{n, 4, 4}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.out().shape.size() == 2 ? 1 : c.out().shape[0];
    int sa = mat4_batch(c.in(0).shape) == 1 ? 0 : 16, sb = mat4_batch(c.in(1).shape) == 1 ? 0 : 16;
    cl_kernel k = c.kernel(kFamily, "mat4_mul", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N * 16)}, {16},
             kernel_args::mat4_mul{.N = N,
                                   .ta = c.attrs().i("ta"),
                                   .tb = c.attrs().i("tb"),
                                   .sa = sa,
                                   .sb = sb,
                                   .A = c.in_buf(0),
                                   .B = c.in_buf(1),
                                   .C = c.out_buf()}
                 .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    // C = A' B' with A' = op(A), B' = op(B): dA' = G B'^T, dB' = A'^T G.
    Tensor g = c.grad_output(), a = c.input(0), b = c.input(1);
    bool ta = c.attrs().i("ta") != 0, tb = c.attrs().i("tb") != 0;
    Tensor ga, gb;
    if (c.needs_grad(0)) ga = sum_to(ta ? mat4_mul(b, g, tb, true) : mat4_mul(g, b, false, !tb), a.shape());
    if (c.needs_grad(1)) gb = sum_to(tb ? mat4_mul(g, a, true, ta) : mat4_mul(a, g, !ta, false), b.shape());
    return {ga, gb};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 128.0 * static_cast<double>(numel(g.tensor(n.outputs[0]).shape) / 16);
  }
};

class RigidInverseOp : public OpDef {
 public:
  const char* name() const override { return "rigid_inverse"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    if (!is_mat4_batch(c.shape(0))) c.fail("transform must be [N,4,4]");
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.in(0).shape[0];
    cl_kernel k = c.kernel(kFamily, "rigid_inverse", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N)}, {1}, kernel_args::rigid_inverse{.N = N, .M = c.in_buf(0), .out = c.out_buf()}.pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("rigid_inverse_grad", {c.input(0), c.grad_output()})};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 18.0 * static_cast<double>(g.tensor(n.inputs[0]).shape[0]);
  }
};

class RigidInverseGradOp : public OpDef {
 public:
  const char* name() const override { return "rigid_inverse_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int64_t N = c.in(0).shape[0];
    cl_kernel k = c.kernel(kFamily, "rigid_inverse_grad", c.dtype_options(c.in(0).dtype));
    c.launch(k, {sz(N)}, {1},
             kernel_args::rigid_inverse_grad{.N = N, .M = c.in_buf(0), .G = c.in_buf(1), .gM = c.out_buf()}.pack());
  }
  bool differentiable() const override { return false; }
};

// ---------------------------------------------------------------- bilinear sampling

void check_sample_inputs(const InferContext& c, size_t coords_index) {
  const Shape& img = c.shape(0);
  const Shape& co = c.shape(coords_index);
  if (img.size() != 4) c.fail("image must be [N,C,H,W]");
  if (co.size() != 4 || co[3] != 2 || co[0] != img[0]) c.fail("coords must be [N,H',W',2] with N of the image");
}

class BilinearSampleOp : public OpDef {
 public:
  const char* name() const override { return "bilinear_sample"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    check_sample_inputs(c, 1);
    const Shape &img = c.shape(0), &co = c.shape(1);
    return {{{img[0], img[1], co[1], co[2]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape &img = c.in(0).shape, &co = c.in(1).shape;
    int64_t Po = co[1] * co[2];
    // Up to 4 channels unrolled (a vectorised pixel loop), more in bilinear_sample_any (kernels/geometry.cl).
    cl_kernel k = channel_kernel(c, "bilinear_sample", img[1]);
    launch_chunks(c, k, sz(Po), sz(img[0]), group(c, k),
                  kernel_args::bilinear_sample{.C = img[1],
                                               .Hs = img[2],
                                               .Ws = img[3],
                                               .Po = Po,
                                               .img = c.in_buf(0),
                                               .coords = c.in_buf(1),
                                               .out = c.out_buf()}
                      .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Tensor gi, gc;
    if (c.needs_grad(0))
      gi = c.graph().apply1("bilinear_sample_grad_image", {c.input(1), c.grad_output()},
                            {{"height", c.input(0).dim(2)}, {"width", c.input(0).dim(3)}, {"bands", c.attrs().i("bands", 0)}});
    if (c.needs_grad(1)) gc = c.graph().apply1("bilinear_sample_grad_coords", {c.input(0), c.input(1), c.grad_output()});
    return {gi, gc};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 8.0 * static_cast<double>(numel(g.tensor(n.outputs[0]).shape));
  }
  // Each output reads 4 taps; on a smooth warp they mostly hit the cache, so
  // the traffic is counted as one image read plus coords and output.
};

class BilinearSampleGradCoordsOp : public OpDef {
 public:
  const char* name() const override { return "bilinear_sample_grad_coords"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    check_sample_inputs(c, 1);
    return {{c.shape(1), c.dtype(1)}};
  }
  void emit(EmitContext& c) const override {
    const Shape &img = c.in(0).shape, &co = c.in(1).shape;
    int64_t Po = co[1] * co[2];
    cl_kernel k = channel_kernel(c, "bilinear_sample_grad_coords", img[1]);
    launch_chunks(c, k, sz(Po), sz(img[0]), group(c, k),
                  kernel_args::bilinear_sample_grad_coords{.C = img[1],
                                                           .Hs = img[2],
                                                           .Ws = img[3],
                                                           .Po = Po,
                                                           .img = c.in_buf(0),
                                                           .coords = c.in_buf(1),
                                                           .g = c.in_buf(2),
                                                           .gcoords = c.out_buf()}
                      .pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 10.0 * static_cast<double>(numel(g.tensor(n.inputs[2]).shape));
  }
};

class BilinearSampleGradImageOp : public OpDef {
 public:
  const char* name() const override { return "bilinear_sample_grad_image"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    const Shape &co = c.shape(0), &g = c.shape(1);
    if (co.size() != 4 || co[3] != 2 || g.size() != 4 || g[0] != co[0] || g[2] != co[1] || g[3] != co[2])
      c.fail("coords [N,H',W',2] and an output gradient [N,C,H',W']");
    return {{{g[0], g[1], c.attrs().i("height"), c.attrs().i("width")}, c.dtype(1)}};
  }
  void emit(EmitContext& c) const override {
    const Shape &co = c.in(0).shape, &out = c.out().shape;
    DType t = c.in(1).dtype;
    int64_t N = out[0], C = out[1], Hs = out[2], Ws = out[3], Po = co[1] * co[2];
    // Work-items are (band, image): enough bands to give every compute unit
    // two, capped because every extra band costs one more partial image.
    int64_t bands = c.attrs().i("bands", 0);
    if (bands <= 0) {
      int64_t cu = std::max<int64_t>(1, c.runtime().device().compute_units);
      bands = std::min<int64_t>(8, std::max<int64_t>(1, (2 * cu + N - 1) / N));
    }
    bands = std::min(bands, Po);
    int64_t band_len = (Po + bands - 1) / bands;
    size_t image_bytes = sz(N * C * Hs * Ws) * dtype_size(t);
    cl_mem partial = bands == 1 ? c.out_buf() : c.scratch(image_bytes * sz(bands));
    c.fill_zero(partial, 0, image_bytes * sz(bands));
    cl_kernel k1 = c.kernel(kFamily, "bilinear_sample_grad_image_partial", c.dtype_options(t));
    c.launch(k1, {sz(bands), sz(N)}, {1, 1},
             kernel_args::bilinear_sample_grad_image_partial{.C = C,
                                                             .Hs = Hs,
                                                             .Ws = Ws,
                                                             .Po = Po,
                                                             .band_len = band_len,
                                                             .bands = bands,
                                                             .coords = c.in_buf(0),
                                                             .g = c.in_buf(1),
                                                             .partial = partial}
                 .pack(),
             8.0 * static_cast<double>(N * C * Po),
             static_cast<double>(c.in(0).bytes() + c.in(1).bytes()) + 2.0 * static_cast<double>(image_bytes * sz(bands)));
    if (bands > 1) {
      cl_kernel k2 = c.kernel(kFamily, "sum_bands", c.dtype_options(t));
      int64_t count = C * Hs * Ws;
      launch_flat(c, k2, sz(count), sz(N), group(c, k2),
                  kernel_args::sum_bands{.count = count, .bands = bands, .partial = partial, .out = c.out_buf()}.pack(),
                  static_cast<double>(N * count * bands),
                  static_cast<double>(image_bytes) * static_cast<double>(bands + 1));
    }
  }
  bool differentiable() const override { return false; }
};

// ---------------------------------------------------------------- upsampling

// ---------------------------------------------------------------- validity mask

class InsideImageMaskOp : public OpDef {
 public:
  const char* name() const override { return "inside_image_mask"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    if (c.num_inputs() != 1 && c.num_inputs() != 2) c.fail("expected coords [, z]");
    const Shape& co = c.shape(0);
    if (co.size() != 4 || co[3] != 2) c.fail("coords must be [N,H,W,2]");
    if (c.num_inputs() == 2 && numel(c.shape(1)) != co[0] * co[1] * co[2]) c.fail("z must be [N,1,H,W]");
    if (c.attrs().i("height") <= 0 || c.attrs().i("width") <= 0) c.fail("image size must be positive");
    return {{{co[0], 1, co[1], co[2]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& co = c.in(0).shape;
    int64_t P = co[0] * co[1] * co[2];
    bool use_z = c.node().inputs.size() == 2;
    cl_kernel k = c.kernel(kFamily, "inside_image_mask", c.dtype_options(c.in(0).dtype));
    launch_flat(c, k, sz(P), 1, group(c, k),
                kernel_args::inside_image_mask{.P = P,
                                               .Hs = c.attrs().i("height"),
                                               .Ws = c.attrs().i("width"),
                                               .use_z = use_z ? 1 : 0,
                                               .coords = c.in_buf(0),
                                               .z = c.in_buf(use_z ? 1 : 0),
                                               .mask = c.out_buf()}
                    .pack());
  }
  bool differentiable() const override { return false; }
};

}  // namespace

CLG_REGISTER_OP(new BackprojectOp());
CLG_REGISTER_OP(new BackprojectGradDepthOp());
CLG_REGISTER_OP(new BackprojectGradInvKOp());
CLG_REGISTER_OP(new ProjectOp());
CLG_REGISTER_OP(new ProjectGradPointsOp());
CLG_REGISTER_OP(new ProjectGradPoseOp());
CLG_REGISTER_OP(new AxisAngleOp());
CLG_REGISTER_OP(new AxisAngleGradOp());
CLG_REGISTER_OP(new TransformFromParamsOp());
CLG_REGISTER_OP(new TransformFromParamsGradOp());
CLG_REGISTER_OP(new Mat4MulOp());
CLG_REGISTER_OP(new RigidInverseOp());
CLG_REGISTER_OP(new RigidInverseGradOp());
CLG_REGISTER_OP(new BilinearSampleOp());
CLG_REGISTER_OP(new BilinearSampleGradCoordsOp());
CLG_REGISTER_OP(new BilinearSampleGradImageOp());
CLG_REGISTER_OP(new InsideImageMaskOp());

DispDepth disp_to_depth(Tensor sigma, double min_depth, double max_depth) {
  if (!(min_depth > 0) || !(max_depth > min_depth))
    throw GraphError("disp_to_depth: need 0 < min_depth < max_depth, got " + std::to_string(min_depth) + ", " +
                     std::to_string(max_depth));
  double lo = 1.0 / max_depth, hi = 1.0 / min_depth;
  Tensor disp = add_scalar(mul_scalar(sigma, hi - lo), lo);
  return {disp, pow_scalar(disp, -1.0)};
}

namespace {
Tensor per_image(Tensor scale, Tensor like, const char* what) {
  int64_t N = like.dim(0);
  if (scale.numel() != N)
    throw GraphError(std::string(what) + ": scale " + shape_str(scale.shape()) + " must hold one value per image of " +
                     shape_str(like.shape()));
  Shape s(static_cast<size_t>(like.rank()), 1);
  s[0] = N;
  return scale.shape() == s ? scale : reshape(scale, s);
}
}  // namespace

Tensor factorised_depth(Tensor sigma, Tensor scale, double r_min) {
  return mul(per_image(scale, sigma, "factorised_depth"), disp_to_depth(sigma, r_min, 1.0).depth);
}

DispDepth disp_to_depth_scale_max(Tensor sigma, Tensor scale, double min_depth) {
  if (!(min_depth > 0)) throw GraphError("disp_to_depth_scale_max: min_depth must be positive");
  Tensor inv_s = pow_scalar(per_image(scale, sigma, "disp_to_depth_scale_max"), -1.0);
  // 1/S + (1/d_min - 1/S) sigma = sigma / d_min + (1 - sigma) / S
  Tensor disp = add(mul_scalar(sigma, 1.0 / min_depth), mul(rsub_scalar(sigma, 1.0), inv_s));
  return {disp, pow_scalar(disp, -1.0)};
}

Tensor backproject(Tensor depth, Tensor inv_K) { return depth.graph().apply1("backproject", {depth, inv_K}); }

Projection project_with_depth(Tensor points, Tensor K, Tensor T, int64_t height, int64_t width) {
  auto r = points.graph().apply("project", {points, K, T}, {{"height", height}, {"width", width}});
  return {r[0], r[1]};
}

Tensor project(Tensor points, Tensor K, Tensor T, int64_t height, int64_t width) {
  return project_with_depth(points, K, T, height, width).coords;
}

Tensor axisangle_to_rotation(Tensor axisangle) { return axisangle.graph().apply1("axisangle_to_rotation", {axisangle}); }

Tensor transformation_from_parameters(Tensor axisangle, Tensor translation, bool invert) {
  return axisangle.graph().apply1("transformation_from_parameters", {axisangle, translation},
                                  {{"invert", static_cast<int64_t>(invert)}});
}

Tensor mat4_mul(Tensor a, Tensor b, bool trans_a, bool trans_b) {
  return a.graph().apply1("mat4_mul", {a, b}, {{"ta", static_cast<int64_t>(trans_a)}, {"tb", static_cast<int64_t>(trans_b)}});
}

Tensor rigid_inverse(Tensor m) { return m.graph().apply1("rigid_inverse", {m}); }

Tensor bilinear_sample(Tensor image, Tensor coords) { return image.graph().apply1("bilinear_sample", {image, coords}); }

Tensor upsample_bilinear_to(Tensor x, int64_t height, int64_t width) {
  // One bilinear resize serves the model and the losses (graph/ops/resample.h).
  return resize_bilinear(x, height, width);
}

Tensor inside_image_mask(Tensor coords, int64_t height, int64_t width, Tensor z) {
  std::vector<Tensor> ins = {coords};
  if (z.valid()) ins.push_back(z);
  return coords.graph().apply1("inside_image_mask", ins, {{"height", height}, {"width", width}});
}

Tensor warp(Tensor source, Tensor depth, Tensor K, Tensor inv_K, Tensor T) {
  Tensor pts = backproject(depth, inv_K);
  Tensor coords = project(pts, K, T, depth.dim(2), depth.dim(3));
  return bilinear_sample(source, coords);
}

}  // namespace clg
