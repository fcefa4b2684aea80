// Softmax, log-softmax and dropout: kernels/activation.cl.
//   softmax, log_softmax          x -> y over attr axis
//   softmax_backward              (y, g) -> dx, attr log_mode
//   dropout                       (x, step) -> (y, mask); advances step when it mutates it
#include "graph/ops/activation.h"

#include "graph/collective.h"

#include <algorithm>
#include <cmath>

#include "graph/op.h"
#include "graph/ops.h"
#include "kernel_args/activation.h"

namespace clg {
namespace {

struct Rows {
  int64_t rows, len, inner;
};

Rows rows_around(const Shape& s, int64_t axis) {
  Rows r{1, s[static_cast<size_t>(axis)], 1};
  for (int64_t i = 0; i < axis; ++i) r.rows *= s[static_cast<size_t>(i)];
  for (size_t i = static_cast<size_t>(axis) + 1; i < s.size(); ++i) r.inner *= s[i];
  r.rows *= r.inner;
  return r;
}

// A work-item per row, in work-groups of up to 64.
void launch_rows(EmitContext& c, const char* kernel, const Rows& r, std::vector<KernelArg> args) {
  cl_kernel k = c.kernel("activation", kernel, c.dtype_options(c.out().dtype));
  c.launch(k, {static_cast<size_t>(r.rows)}, {std::min<size_t>(64, c.max_work_group(k))}, std::move(args));
}

class SoftmaxOp : public OpDef {
 public:
  explicit SoftmaxOp(bool log_mode) : log_(log_mode) {}
  const char* name() const override { return log_ ? "log_softmax" : "softmax"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    int64_t axis = c.attrs().i("axis");
    if (axis < 0 || axis >= static_cast<int64_t>(c.shape(0).size()))
      c.fail("axis " + std::to_string(axis) + " in range for the input's rank");
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Rows r = rows_around(c.in(0).shape, c.attrs().i("axis"));
    launch_rows(c, "softmax_forward", r,
                kernel_args::softmax_forward{.rows = r.rows, .L = r.len, .inner = r.inner, .log_mode = log_ ? 1 : 0,
                                             .x = c.in_buf(0), .y = c.out_buf()}
                    .pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("softmax_backward", {c.output(), c.grad_output()},
                             {{"axis", c.attrs().i("axis")}, {"log_mode", int64_t{log_}}})};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 5.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
  double bytes(const Graph& g, const Node& n) const override {
    // Three passes read x; one writes y.
    return 4.0 * static_cast<double>(g.tensor(n.inputs[0]).bytes());
  }

 private:
  bool log_;
};

class SoftmaxBackwardOp : public OpDef {
 public:
  const char* name() const override { return "softmax_backward"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    if (c.shape(0) != c.shape(1)) c.fail("the output and its gradient must have the same shape");
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Rows r = rows_around(c.in(0).shape, c.attrs().i("axis"));
    launch_rows(c, "softmax_backward", r,
                kernel_args::softmax_backward{.rows = r.rows, .L = r.len, .inner = r.inner,
                                              .log_mode = c.attrs().i("log_mode") != 0 ? 1 : 0, .y = c.in_buf(0),
                                              .g = c.in_buf(1), .dx = c.out_buf()}
                    .pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 4.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

uint32_t lowbias32(uint32_t v) {
  v ^= v >> 16;
  v *= 0x7feb352du;
  v ^= v >> 15;
  v *= 0x846ca68bu;
  v ^= v >> 16;
  return v;
}

uint32_t dropout_threshold(double p) {
  double t = std::round(p * 4294967296.0);
  return t >= 4294967295.0 ? 0xffffffffu : static_cast<uint32_t>(t);
}

class DropoutOp : public OpDef {
 public:
  const char* name() const override { return "dropout"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    double p = c.attrs().f("p");
    if (!(p >= 0 && p < 1)) c.fail("a drop probability p in [0, 1), got " + std::to_string(p));
    if (numel(c.shape(1)) != 1) c.fail("the step counter (input 1) must have one element");
    if (numel(c.shape(0)) > INT32_MAX) c.fail("fewer than 2^31 elements");
    return {{c.shape(0), c.dtype(0)}, {c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    double p = c.attrs().f("p");
    auto seed = static_cast<uint64_t>(c.attrs().i("seed"));
    int64_t n = numel(c.in(0).shape);
    const int64_t per_sample = c.in(0).shape.empty() || c.in(0).shape[0] == 0 ? n : n / c.in(0).shape[0];
    cl_kernel k = c.kernel("activation", "dropout_forward", c.dtype_options(t));
    c.launch(k, {static_cast<size_t>(n)}, {std::min<size_t>(256, c.max_work_group(k))},
             kernel_args::dropout_forward{.n = n,
                                          .x = c.in_buf(0),
                                          .step = c.in_buf(1),
                                          .seed_lo = static_cast<cl_uint>(seed & 0xffffffffu),
                                          .seed_hi = static_cast<cl_uint>(seed >> 32),
                                          .threshold = dropout_threshold(p),
                                          .scale = 1.0 / (1.0 - p),
                                          .y = c.out_buf(0),
                                          .mask = c.out_buf(1),
                                          .per_sample = per_sample,
                                          .n_mul = sample_map().mul,
                                          .n_add = sample_map().add}
                 .pack(t));
    if (!c.node().mutates.empty()) {
      if (c.node().mutates.size() != 1 || c.node().mutates[0] != c.node().inputs[1])
        throw GraphError("op dropout (" + c.node().label + ") may only advance its own step counter");
      cl_kernel ka = c.kernel("activation", "dropout_advance", c.dtype_options(t));
      c.launch(ka, {1}, {1}, kernel_args::dropout_advance{.step = c.mutated_buf(0)}.pack(), 0,
               2.0 * static_cast<double>(dtype_size(t)));
    }
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {mul(c.grad_output(0), c.output(1)), Tensor()};
  }
  double flops(const Graph& g, const Node& n) const override {
    return 12.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));  // the hash is ~10 integer ops
  }
  double bytes(const Graph& g, const Node& n) const override {
    return 3.0 * static_cast<double>(g.tensor(n.inputs[0]).bytes());
  }
};

int64_t norm_axis(Tensor x, int axis, const char* what) {
  int r = x.rank();
  int a = axis < 0 ? axis + r : axis;
  if (a < 0 || a >= r)
    throw GraphError(std::string(what) + " of '" + x.name() + "' " + shape_str(x.shape()) + ": axis " +
                     std::to_string(axis) + " is out of range");
  return a;
}

}  // namespace

CLG_REGISTER_OP(new SoftmaxOp(false));
CLG_REGISTER_OP(new SoftmaxOp(true));
CLG_REGISTER_OP(new SoftmaxBackwardOp());
CLG_REGISTER_OP(new DropoutOp());

Tensor softmax(Tensor x, int axis) {
  return x.graph().apply1("softmax", {x}, {{"axis", norm_axis(x, axis, "softmax")}});
}

Tensor log_softmax(Tensor x, int axis) {
  return x.graph().apply1("log_softmax", {x}, {{"axis", norm_axis(x, axis, "log_softmax")}});
}

Tensor dropout(Tensor x, double p, bool training, uint64_t seed, Tensor step) {
  if (!(p >= 0 && p < 1))
    throw GraphError("dropout of '" + x.name() + "': p must be in [0, 1), got " + std::to_string(p));
  if (!training) return x;
  Graph& g = x.graph();
  if (!step.valid()) {
    step = g.find("dropout_step");
    if (!step.valid()) step = g.state("dropout_step", {1}, Init::zeros());
  }
  Attrs attrs{{"p", p}, {"seed", static_cast<int64_t>(seed)}};
  std::vector<Tensor> mut;
  if (step.info().kind == TensorKind::State) mut.push_back(step);
  return g.apply("dropout", {x, step}, attrs, mut)[0];
}

double dropout_mask_value(double p, uint64_t seed, uint32_t step, uint32_t index) {
  uint32_t lo = static_cast<uint32_t>(seed & 0xffffffffu), hi = static_cast<uint32_t>(seed >> 32);
  uint32_t key = lowbias32(lowbias32(lo ^ lowbias32(hi + 0x9e3779b9u)) ^ lowbias32(step + 0x632be5abu));
  return lowbias32(key ^ index) < dropout_threshold(p) ? 0.0 : 1.0 / (1.0 - p);
}

}  // namespace clg
