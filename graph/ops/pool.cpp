// Pooling: kernels/pool.cl.
//   max_pool2d           x -> (y, argmax index within the input plane)
//   max_pool2d_backward  (g, argmax) -> dx
//   avg_pool2d           x -> y
//   avg_pool2d_backward  g -> dx
// global_avg_pool is the mean reduction over (H, W) of graph/ops.h.
#include "graph/ops/pool.h"

#include <algorithm>

#include "graph/op.h"
#include "graph/ops/launch.h"
#include "graph/ops.h"
#include "kernel_args/pool.h"

namespace clg {
namespace {

struct Window {
  int64_t k, s, p;
};

Window window_of(const Attrs& a) { return {a.i("k"), a.i("s"), a.i("p")}; }

int64_t out_size(int64_t in, const Window& w) { return (in + 2 * w.p - w.k) / w.s + 1; }

// Checks an NCHW input against the window and returns the pooled shape.
Shape pooled_shape(const InferContext& c, const Shape& in, bool is_max) {
  Window w = window_of(c.attrs());
  if (in.size() != 4) c.fail("x must be NCHW (rank 4)");
  if (w.k < 1 || w.s < 1 || w.p < 0)
    c.fail("kernel >= 1, stride >= 1, padding >= 0 (got k=" + std::to_string(w.k) + " s=" + std::to_string(w.s) +
           " p=" + std::to_string(w.p) + ")");
  if (2 * w.p > w.k) c.fail("padding at most half the kernel (k=" + std::to_string(w.k) + ", p=" + std::to_string(w.p) + ")");
  if (in[2] + 2 * w.p < w.k || in[3] + 2 * w.p < w.k)
    c.fail("a padded input of at least the kernel size " + std::to_string(w.k));
  if (is_max && in[2] * in[3] >= (int64_t{1} << 24))
    c.fail("planes below 2^24 pixels (the argmax is stored exactly in float)");
  return {in[0], in[1], out_size(in[2], w), out_size(in[3], w)};
}

double window_work(const Graph& g, const Node& n, int out_index) {
  Window w = window_of(n.attrs);
  return static_cast<double>(numel(g.tensor(n.outputs[static_cast<size_t>(out_index)]).shape) * w.k * w.k);
}

Attrs with_input_shape(const Attrs& a, const Shape& in) {
  Attrs b = a;
  b.set("in_shape", in);
  return b;
}

// Kernel options: the window (size, stride, padding) baked in.
std::string window_options(EmitContext& c, DType t) {
  Window w = window_of(c.attrs());
  return c.dtype_options(t) + " -DPOOL_K=" + std::to_string(w.k) + " -DPOOL_S=" + std::to_string(w.s) +
         " -DPOOL_P=" + std::to_string(w.p);
}

// Output rows a work-item of the max pool's forward covers on a CPU
// (launch_tiles).
constexpr size_t kMaxPoolRowsPerItem = 4;

class MaxPoolOp : public OpDef {
 public:
  const char* name() const override { return "max_pool2d"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    Shape out = pooled_shape(c, c.shape(0), true);
    return {{out, c.dtype(0)}, {out, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& in = c.in(0).shape;
    const Shape& out = c.out(0).shape;
    cl_kernel k = c.kernel("pool", "max_pool2d_forward", window_options(c, c.in(0).dtype));
    const Window w = window_of(c.attrs());
    const kernel_args::max_pool2d_forward args{.H = in[2], .W = in[3], .OH = out[2], .OW = out[3], .k_arg = w.k,
                                               .s_arg = w.s, .p_arg = w.p, .x = c.in_buf(0), .y = c.out_buf(0),
                                               .arg = c.out_buf(1)};
    launch_tiles(c, k, static_cast<size_t>(out[3]), static_cast<size_t>(out[2]), static_cast<size_t>(out[0] * out[1]),
                 kMaxPoolRowsPerItem, args.pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("max_pool2d_backward", {c.grad_output(0), c.output(1)},
                             with_input_shape(c.attrs(), c.input(0).shape()))};
  }
  double flops(const Graph& g, const Node& n) const override { return window_work(g, n, 0); }
};

class MaxPoolBackwardOp : public OpDef {
 public:
  const char* name() const override { return "max_pool2d_backward"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    const Shape& in = c.attrs().ints("in_shape");
    if (pooled_shape(c, in, true) != c.shape(0) || c.shape(1) != c.shape(0))
      c.fail("gradient and argmax of the pooled shape of " + shape_str(in));
    return {{in, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& in = c.out().shape;
    cl_kernel k = c.kernel("pool", "max_pool2d_backward", window_options(c, c.out().dtype));
    const Shape& out = c.in(0).shape;
    const Window w = window_of(c.attrs());
    const int64_t planes = in[0] * in[1];
    const kernel_args::max_pool2d_backward args{.H = in[2], .W = in[3], .OH = out[2], .OW = out[3], .k_arg = w.k,
                                                .s_arg = w.s, .p_arg = w.p, .planes = planes, .g = c.in_buf(0),
                                                .arg = c.in_buf(1), .dx = c.out_buf()};
    c.launch(k, {static_cast<size_t>(planes)}, {1}, args.pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override { return window_work(g, n, 0); }
};

class AvgPoolOp : public OpDef {
 public:
  const char* name() const override { return "avg_pool2d"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    return {{pooled_shape(c, c.shape(0), false), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    Window w = window_of(c.attrs());
    cl_kernel k = c.kernel("pool", "avg_pool2d_forward", window_options(c, t));
    const Shape &in = c.in(0).shape, &out = c.out().shape;
    const kernel_args::avg_pool2d_forward args{.H = in[2], .W = in[3], .OH = out[2], .OW = out[3], .k_arg = w.k,
                                               .s_arg = w.s, .p_arg = w.p,
                                               .inv_area = 1.0 / static_cast<double>(w.k * w.k), .x = c.in_buf(0),
                                               .y = c.out_buf()};
    launch_planes(c, k, out, args.pack(t));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("avg_pool2d_backward", {c.grad_output()}, with_input_shape(c.attrs(), c.input(0).shape()))};
  }
  double flops(const Graph& g, const Node& n) const override { return window_work(g, n, 0); }
};

class AvgPoolBackwardOp : public OpDef {
 public:
  const char* name() const override { return "avg_pool2d_backward"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    const Shape& in = c.attrs().ints("in_shape");
    if (pooled_shape(c, in, false) != c.shape(0)) c.fail("a gradient of the pooled shape of " + shape_str(in));
    return {{in, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.out().dtype;
    Window w = window_of(c.attrs());
    const Shape& in = c.out().shape;
    cl_kernel k = c.kernel("pool", "avg_pool2d_backward", window_options(c, t));
    const Shape& out = c.in(0).shape;
    const kernel_args::avg_pool2d_backward args{.H = in[2], .W = in[3], .OH = out[2], .OW = out[3], .k_arg = w.k,
                                                .s_arg = w.s, .p_arg = w.p,
                                                .inv_area = 1.0 / static_cast<double>(w.k * w.k), .g = c.in_buf(0),
                                                .dx = c.out_buf()};
    launch_planes(c, k, in, args.pack(t));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override { return window_work(g, n, 0); }
};

Attrs window_attrs(int k, int s, int p) { return {{"k", int64_t{k}}, {"s", int64_t{s}}, {"p", int64_t{p}}}; }

}  // namespace

CLG_REGISTER_OP(new MaxPoolOp());
CLG_REGISTER_OP(new MaxPoolBackwardOp());
CLG_REGISTER_OP(new AvgPoolOp());
CLG_REGISTER_OP(new AvgPoolBackwardOp());

Tensor max_pool2d(Tensor x, int k, int s, int p) { return x.graph().apply("max_pool2d", {x}, window_attrs(k, s, p))[0]; }

Tensor avg_pool2d(Tensor x, int k, int s, int p) { return x.graph().apply1("avg_pool2d", {x}, window_attrs(k, s, p)); }

Tensor global_avg_pool(Tensor x) {
  if (x.rank() != 4) throw GraphError("global_avg_pool of '" + x.name() + "': x must be NCHW, got " + shape_str(x.shape()));
  return mean(x, {2, 3}, true);
}

}  // namespace clg
