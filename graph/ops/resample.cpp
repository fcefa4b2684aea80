// Resampling: kernels/resample.cl.
//   upsample_nearest           x -> y, attr factor
//   upsample_nearest_backward  g -> dx
//   resize_bilinear            x -> y, attrs height, width (align_corners=False)
//   resize_bilinear_backward   g -> dx, attr in_shape
//   coord_channels             () -> [N,2,H,W]
#include "graph/ops/resample.h"

#include <algorithm>

#include "graph/op.h"
#include "graph/ops/launch.h"
#include "kernel_args/resample.h"
#include "graph/ops.h"

namespace clg {
namespace {

void expect_nchw(const InferContext& c, const Shape& s) {
  if (s.size() != 4) c.fail("an NCHW (rank 4) tensor");
}

// Nearest upsampling and its gradient over the pixels of the (smaller)
// input `s`, a whole channel plane per work-item on CPUs.
void launch_input_tiles(EmitContext& c, cl_kernel k, const Shape& s, std::vector<KernelArg> args) {
  launch_tiles(c, k, static_cast<size_t>(s[3]), static_cast<size_t>(s[2]), static_cast<size_t>(s[0] * s[1]),
               static_cast<size_t>(s[2]), std::move(args));
}

class UpsampleNearestOp : public OpDef {
 public:
  const char* name() const override { return "upsample_nearest"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    expect_nchw(c, c.shape(0));
    int64_t f = c.attrs().i("factor");
    if (f < 1) c.fail("an integer factor >= 1, got " + std::to_string(f));
    const Shape& s = c.shape(0);
    return {{{s[0], s[1], s[2] * f, s[3] * f}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.in(0).shape;
    cl_kernel k = c.kernel("resample", "upsample_nearest_forward", c.dtype_options(c.in(0).dtype));
    launch_input_tiles(c, k, s,
                       kernel_args::upsample_nearest_forward{
                           .H = s[2], .W = s[3], .f = c.attrs().i("factor"), .x = c.in_buf(0), .y = c.out_buf()}
                           .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("upsample_nearest_backward", {c.grad_output()}, c.attrs())};
  }
  double flops(const Graph&, const Node&) const override { return 0; }
};

class UpsampleNearestBackwardOp : public OpDef {
 public:
  const char* name() const override { return "upsample_nearest_backward"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    expect_nchw(c, c.shape(0));
    int64_t f = c.attrs().i("factor");
    const Shape& s = c.shape(0);
    if (f < 1 || s[2] % f || s[3] % f) c.fail("a gradient whose H and W are multiples of the factor " + std::to_string(f));
    return {{{s[0], s[1], s[2] / f, s[3] / f}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.out().shape;
    cl_kernel k = c.kernel("resample", "upsample_nearest_backward", c.dtype_options(c.out().dtype));
    launch_input_tiles(c, k, s,
                       kernel_args::upsample_nearest_backward{
                           .H = s[2], .W = s[3], .f = c.attrs().i("factor"), .g = c.in_buf(0), .dx = c.out_buf()}
                           .pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

// in -> out scale of PyTorch's area_pixel_compute_scale (align_corners=False).
double resize_scale(int64_t in, int64_t out) { return static_cast<double>(in) / static_cast<double>(out); }

class ResizeBilinearOp : public OpDef {
 public:
  const char* name() const override { return "resize_bilinear"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    expect_nchw(c, c.shape(0));
    int64_t h = c.attrs().i("height"), w = c.attrs().i("width");
    if (h < 1 || w < 1) c.fail("a positive output size, got " + std::to_string(h) + "x" + std::to_string(w));
    const Shape& s = c.shape(0);
    return {{{s[0], s[1], h, w}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    cl_kernel k = c.kernel("resample", "bilinear_forward", c.dtype_options(t));
    const Shape &in = c.in(0).shape, &out = c.out().shape;
    const kernel_args::bilinear_forward args{.H = in[2], .W = in[3], .OH = out[2], .OW = out[3],
                                             .sh = resize_scale(in[2], out[2]), .sw = resize_scale(in[3], out[3]),
                                             .x = c.in_buf(0), .y = c.out_buf()};
    launch_planes(c, k, out, args.pack(t));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Attrs a = c.attrs();
    a.set("in_shape", c.input(0).shape());
    return {c.graph().apply1("resize_bilinear_backward", {c.grad_output()}, a)};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 11.0 * static_cast<double>(numel(g.tensor(n.outputs[0]).shape));
  }
  double bytes(const Graph& g, const Node& n) const override {
    // Each output reads four taps (cached for upsampling) and writes once.
    return static_cast<double>(g.tensor(n.inputs[0]).bytes() + g.tensor(n.outputs[0]).bytes());
  }
};

class ResizeBilinearBackwardOp : public OpDef {
 public:
  const char* name() const override { return "resize_bilinear_backward"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    expect_nchw(c, c.shape(0));
    const Shape& in = c.attrs().ints("in_shape");
    const Shape& g = c.shape(0);
    if (in.size() != 4 || g[0] != in[0] || g[1] != in[1] || g[2] != c.attrs().i("height") || g[3] != c.attrs().i("width"))
      c.fail("a gradient of the resized shape of " + shape_str(in));
    return {{in, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.out().dtype;
    const Shape& in = c.out().shape;
    const Shape& g = c.in(0).shape;
    int64_t planes = in[0] * in[1], H = in[2], W = in[3], OH = g[2], OW = g[3];
    // Work-groups of one on CPUs: each work-item loops over a whole row.
    auto local = [&](cl_kernel k) { return loops_per_item(c) ? size_t{1} : std::min<size_t>(64, c.max_work_group(k)); };
    cl_mem rows_done = c.scratch(static_cast<size_t>(planes * OH * W) * dtype_size(t));
    cl_kernel kr = c.kernel("resample", "bilinear_backward_rows", c.dtype_options(t));
    launch_flat(c, kr, static_cast<size_t>(planes * OH), 1, local(kr),
                kernel_args::bilinear_backward_rows{.W = W, .OW = OW, .sw = resize_scale(W, OW), .rows = planes * OH,
                                                    .g = c.in_buf(0), .t = rows_done}
                    .pack(t));
    cl_kernel kc = c.kernel("resample", "bilinear_backward_cols", c.dtype_options(t));
    launch_flat(c, kc, static_cast<size_t>(planes * H), 1, local(kc),
                kernel_args::bilinear_backward_cols{.H = H, .W = W, .OH = OH, .sh = resize_scale(H, OH),
                                                    .rows = planes * H, .t = rows_done, .dx = c.out_buf()}
                    .pack(t));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    // Every output pixel is visited by the ~2x2 input pixels it reads (more
    // candidates are scanned and rejected when upsampling).
    return 8.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

class CoordChannelsOp : public OpDef {
 public:
  const char* name() const override { return "coord_channels"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(0);
    int64_t n = c.attrs().i("n"), h = c.attrs().i("height"), w = c.attrs().i("width");
    if (n < 1 || h < 1 || w < 1)
      c.fail("positive N, H, W, got " + std::to_string(n) + ", " + std::to_string(h) + ", " + std::to_string(w));
    return {{{n, 2, h, w}, static_cast<DType>(c.attrs().i("dtype"))}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.out().shape;
    cl_kernel k = c.kernel("resample", "coord_channels", c.dtype_options(c.out().dtype));
    launch_planes(c, k, s, kernel_args::coord_channels{.H = s[2], .W = s[3], .y = c.out_buf()}.pack());
  }
  bool differentiable() const override { return false; }
  double bytes(const Graph& g, const Node& n) const override {
    return static_cast<double>(g.tensor(n.outputs[0]).bytes());
  }
};

}  // namespace

CLG_REGISTER_OP(new UpsampleNearestOp());
CLG_REGISTER_OP(new UpsampleNearestBackwardOp());
CLG_REGISTER_OP(new ResizeBilinearOp());
CLG_REGISTER_OP(new ResizeBilinearBackwardOp());
CLG_REGISTER_OP(new CoordChannelsOp());

Tensor upsample_nearest(Tensor x, int factor) {
  if (factor == 1) return x;
  return x.graph().apply1("upsample_nearest", {x}, {{"factor", int64_t{factor}}});
}

Tensor resize_bilinear(Tensor x, int64_t height, int64_t width) {
  if (x.rank() == 4 && x.dim(2) == height && x.dim(3) == width) return x;  // the identity at align_corners=False
  return x.graph().apply1("resize_bilinear", {x}, {{"height", height}, {"width", width}});
}

Tensor coord_channels(Graph& g, int64_t n, int64_t height, int64_t width) {
  return coord_channels(g, n, height, width, g.default_dtype());
}

Tensor coord_channels(Graph& g, int64_t n, int64_t height, int64_t width, DType dtype) {
  return g.apply1("coord_channels", {},
                  {{"n", n}, {"height", height}, {"width", width}, {"dtype", static_cast<int64_t>(dtype)}});
}

}  // namespace clg
