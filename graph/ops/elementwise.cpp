// Elementwise ops: kernels/elementwise.cl. Binary ops broadcast NumPy-style.
#include <cmath>
#include <functional>
#include <map>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/launch.h"
#include "kernel_args/elementwise.h"
#include "runtime/kernel_sources.h"
#include "runtime/runtime.h"

namespace clg {

Shape broadcast_shapes(const Shape& a, const Shape& b, const std::string& what) {
  size_t r = std::max(a.size(), b.size());
  Shape out(r);
  for (size_t i = 0; i < r; ++i) {
    int64_t da = i < r - a.size() ? 1 : a[i - (r - a.size())];
    int64_t db = i < r - b.size() ? 1 : b[i - (r - b.size())];
    if (da != db && da != 1 && db != 1)
      throw GraphError(what + ": shapes " + shape_str(a) + " and " + shape_str(b) + " do not broadcast (axis " +
                       std::to_string(i) + ": " + std::to_string(da) + " vs " + std::to_string(db) + ")");
    out[i] = std::max(da, db);
  }
  return out;
}

namespace {

constexpr size_t kGroup = 256;

size_t group_for(EmitContext& c, cl_kernel k) { return std::min(kGroup, c.max_work_group(k)); }

// Every op is in one program per precision (see kernels/elementwise.cl).

// An op's position in kernels/elementwise.cl's UNARY_OPS or BINARY_OPS: the
// op code its _switch kernels take (every kernel of the family takes it
// last). Read from the embedded source, which holds the one list.
int op_code(const std::string& list, const std::string& op) {
  static const std::map<std::string, std::vector<std::string>> lists = [] {
    std::map<std::string, std::vector<std::string>> out;
    const std::string& src = embedded_kernel_sources().at("elementwise");
    for (const char* name : {"UNARY_OPS", "BINARY_OPS"}) {
      size_t at = src.find(std::string("#define ") + name + "(X)");
      if (at == std::string::npos) continue;
      // The list's lines end in a backslash, but the last.
      size_t end = at;
      for (;;) {
        size_t nl = src.find('\n', end);
        if (nl == std::string::npos || nl == 0 || src[nl - 1] != '\\') {
          end = nl;
          break;
        }
        end = nl + 1;
      }
      std::string text = src.substr(at, end - at);
      std::vector<std::string>& ops = out[name];
      for (size_t x = text.find("X("); x != std::string::npos; x = text.find("X(", x + 2))
        ops.push_back(text.substr(x + 2, text.find(',', x) - x - 2));
    }
    return out;
  }();
  auto it = lists.find(list);
  if (it != lists.end())
    for (size_t i = 0; i < it->second.size(); ++i)
      if (it->second[i] == op) return static_cast<int>(i);
  throw GraphError("kernels/elementwise.cl: no op '" + op + "' in " + list);
}

using GradFn = std::function<std::vector<Tensor>(GradContext&)>;

class UnaryOp : public OpDef {
 public:
  UnaryOp(const char* name, GradFn grad, bool differentiable = true)
      : name_(name), grad_(std::move(grad)), differentiable_(differentiable) {}
  const char* name() const override { return name_; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    std::string opts = c.dtype_options(t);
    cl_kernel k = c.kernel("elementwise", std::string("unary_") + name_, opts, opts, "unary_switch");
    int64_t n = numel(c.out().shape);
    const kernel_args::unary args{.n = n,
                                  .X_ = c.in_buf(0),
                                  .Y_ = c.out_buf(),
                                  .p0 = c.attrs().f("p0", 0.0),
                                  .p1 = c.attrs().f("p1", 0.0),
                                  .op = op_code("UNARY_OPS", name_)};
    launch_flat(c, k, static_cast<size_t>(n), 1, group_for(c, k), args.pack(t));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    if (!grad_) return OpDef::gradient(c);
    return grad_(c);
  }
  bool differentiable() const override { return differentiable_; }
  double flops(const Graph& g, const Node& n) const override {
    return static_cast<double>(numel(g.tensor(n.outputs[0]).shape));
  }

 private:
  const char* name_;
  GradFn grad_;
  bool differentiable_;
};

class BinaryOp : public OpDef {
 public:
  BinaryOp(const char* name, GradFn grad, bool differentiable = true)
      : name_(name), grad_(std::move(grad)), differentiable_(differentiable) {}
  const char* name() const override { return name_; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    Shape s;
    try {
      s = broadcast_shapes(c.shape(0), c.shape(1), name_);
    } catch (const GraphError&) {
      c.fail("operand shapes must broadcast");
    }
    if (s.size() > 8) c.fail("at most 8 dimensions");
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    const Shape& out = c.out().shape;
    const double p0 = c.attrs().f("p0", 0.0), p1 = c.attrs().f("p1", 0.0);
    const int op = op_code("BINARY_OPS", name_);
    std::string opts = c.dtype_options(t);
    if (c.in(0).shape == out && c.in(1).shape == out) {
      int64_t n = numel(out);
      cl_kernel k = c.kernel("elementwise", std::string("binary_") + name_, opts, opts, "binary_switch");
      const kernel_args::binary args{
          .n = n, .A_ = c.in_buf(0), .B_ = c.in_buf(1), .Y_ = c.out_buf(), .p0 = p0, .p1 = p1, .op = op};
      launch_flat(c, k, static_cast<size_t>(n), 1, group_for(c, k), args.pack(t));
      return;
    }
    cl_kernel k = c.kernel("elementwise", std::string("bcast_") + name_, opts, opts, "bcast_switch");
    const kernel_args::bcast args{
        .A_ = c.in_buf(0), .B_ = c.in_buf(1), .Y_ = c.out_buf(), .p0 = p0, .p1 = p1, .op = op};
    launch_broadcast_rows(c, k, broadcast_rows(out, c.in(0).shape, c.in(1).shape), args.pack(t), group_for(c, k));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    if (!grad_) return OpDef::gradient(c);
    return grad_(c);
  }
  bool differentiable() const override { return differentiable_; }
  double flops(const Graph& g, const Node& n) const override {
    return static_cast<double>(numel(g.tensor(n.outputs[0]).shape));
  }

 private:
  const char* name_;
  GradFn grad_;
  bool differentiable_;
};

// sum_of's kernel: 3 or 4 inputs of one shape, summed left to right.
class SumOfOp : public OpDef {
 public:
  const char* name() const override { return "sum_of"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    if (c.num_inputs() != 3 && c.num_inputs() != 4) c.fail("takes 3 or 4 inputs");
    c.expect_same_dtype();
    for (size_t i = 1; i < c.num_inputs(); ++i)
      if (c.shape(i) != c.shape(0))
        c.fail("input " + std::to_string(i) + " has shape " + shape_str(c.shape(i)) + ", input 0 " +
               shape_str(c.shape(0)) + " (no broadcasting)");
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    size_t k = c.node().inputs.size();
    cl_kernel kern = c.kernel("elementwise", "sum" + std::to_string(k), c.dtype_options(t));
    int64_t n = numel(c.out().shape);
    std::vector<KernelArg> args =
        k == 3 ? kernel_args::sum3{.n = n, .A_ = c.in_buf(0), .B_ = c.in_buf(1), .C_ = c.in_buf(2), .Y_ = c.out_buf()}
                     .pack()
               : kernel_args::sum4{.n = n,
                                   .A_ = c.in_buf(0),
                                   .B_ = c.in_buf(1),
                                   .C_ = c.in_buf(2),
                                   .D_ = c.in_buf(3),
                                   .Y_ = c.out_buf()}
                     .pack();
    launch_flat(c, kern, static_cast<size_t>(n), 1, group_for(c, kern), std::move(args));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return std::vector<Tensor>(c.node().inputs.size(), c.grad_output());
  }
  double flops(const Graph& g, const Node& n) const override {
    return static_cast<double>(n.inputs.size() - 1) * static_cast<double>(numel(g.tensor(n.outputs[0]).shape));
  }
};
CLG_REGISTER_OP(new SumOfOp());

class FillOp : public OpDef {
 public:
  const char* name() const override { return "fill"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(0);
    return {{c.attrs().ints("shape"), static_cast<DType>(c.attrs().i("dtype"))}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.out().dtype;
    cl_kernel k = c.kernel("elementwise", "fill", c.dtype_options(t));
    int64_t n = numel(c.out().shape);
    launch_flat(c, k, static_cast<size_t>(n), 1, group_for(c, k),
                kernel_args::fill{.n = n, .Y_ = c.out_buf(), .value = c.attrs().f("value")}.pack(t));
  }
  bool differentiable() const override { return false; }
  double bytes(const Graph& g, const Node& n) const override {
    return static_cast<double>(g.tensor(n.outputs[0]).bytes());
  }
};

Tensor unary(const char* op, Tensor x, double p0 = 0, double p1 = 0) {
  return x.graph().apply1(op, {x}, {{"p0", p0}, {"p1", p1}});
}
Tensor binary(const char* op, Tensor a, Tensor b, double p0 = 0, double p1 = 0) {
  return a.graph().apply1(op, {a, b}, {{"p0", p0}, {"p1", p1}});
}

// The gradient of a unary op computed by a fused *_grad kernel from the
// forward input (or output) and the incoming gradient.
GradFn fused(const char* grad_op, bool from_output) {
  return [grad_op, from_output](GradContext& c) -> std::vector<Tensor> {
    Tensor src = from_output ? c.output() : c.input(0);
    return {binary(grad_op, src, c.grad_output(), c.attrs().f("p0", 0), c.attrs().f("p1", 0))};
  };
}

}  // namespace

CLG_REGISTER_OP(new UnaryOp("neg", [](GradContext& c) -> std::vector<Tensor> { return {neg(c.grad_output())}; }));
CLG_REGISTER_OP(new UnaryOp("exp", [](GradContext& c) -> std::vector<Tensor> {
  return {mul(c.grad_output(), c.output())};
}));
CLG_REGISTER_OP(new UnaryOp("log", [](GradContext& c) -> std::vector<Tensor> {
  return {div(c.grad_output(), c.input(0))};
}));
CLG_REGISTER_OP(new UnaryOp("abs", fused("abs_grad", false)));
CLG_REGISTER_OP(new UnaryOp("sqrt", fused("sqrt_grad", true)));
CLG_REGISTER_OP(new UnaryOp("square", fused("square_grad", false)));
CLG_REGISTER_OP(new UnaryOp("clamp", fused("clamp_grad", false)));
CLG_REGISTER_OP(new UnaryOp("pow_scalar", fused("pow_grad", false)));
// Integer powers and the reciprocal avoid pow(), which is slow on CPUs and
// undefined for negative bases.
CLG_REGISTER_OP(new UnaryOp("pown_scalar", fused("pown_grad", false)));
CLG_REGISTER_OP(new UnaryOp("reciprocal", fused("reciprocal_grad", true)));
// From the output: y > 0 exactly where x > 0 (NaN and -0 included), and the
// output is what the next layer keeps anyway, so the input (a batch norm's
// or a residual sum's result) is free once the relu has run: 414 MiB less
// at the peak of a MonoIndoor++ step at 256x320, batch 4.
CLG_REGISTER_OP(new UnaryOp("relu", fused("relu_grad", true)));
CLG_REGISTER_OP(new UnaryOp("sigmoid", fused("sigmoid_grad", true)));
CLG_REGISTER_OP(new UnaryOp("tanh", fused("tanh_grad", true)));
CLG_REGISTER_OP(new UnaryOp("elu", fused("elu_grad", false)));
CLG_REGISTER_OP(new UnaryOp("softplus", fused("softplus_grad", false)));
CLG_REGISTER_OP(new UnaryOp("add_scalar", [](GradContext& c) -> std::vector<Tensor> { return {c.grad_output()}; }));
CLG_REGISTER_OP(new UnaryOp("copy", [](GradContext& c) -> std::vector<Tensor> { return {c.grad_output()}; }));
CLG_REGISTER_OP(new UnaryOp("mul_scalar", [](GradContext& c) -> std::vector<Tensor> {
  return {mul_scalar(c.grad_output(), c.attrs().f("p0"))};
}));
CLG_REGISTER_OP(new UnaryOp("rsub_scalar", [](GradContext& c) -> std::vector<Tensor> {
  return {neg(c.grad_output())};
}));
CLG_REGISTER_OP(new UnaryOp("sign", nullptr, false));
// A copy that gradients do not flow through (torch's .detach()).
CLG_REGISTER_OP(new UnaryOp("detach", nullptr, false));
CLG_REGISTER_OP(new UnaryOp("heaviside", nullptr, false));

CLG_REGISTER_OP(new BinaryOp("add", [](GradContext& c) -> std::vector<Tensor> {
  Tensor g = c.grad_output();
  return {c.needs_grad(0) ? sum_to(g, c.input(0).shape()) : Tensor(),
          c.needs_grad(1) ? sum_to(g, c.input(1).shape()) : Tensor()};
}));
CLG_REGISTER_OP(new BinaryOp("sub", [](GradContext& c) -> std::vector<Tensor> {
  Tensor g = c.grad_output();
  return {c.needs_grad(0) ? sum_to(g, c.input(0).shape()) : Tensor(),
          c.needs_grad(1) ? sum_to(neg(g), c.input(1).shape()) : Tensor()};
}));
CLG_REGISTER_OP(new BinaryOp("mul", [](GradContext& c) -> std::vector<Tensor> {
  Tensor g = c.grad_output();
  return {c.needs_grad(0) ? sum_to(mul(g, c.input(1)), c.input(0).shape()) : Tensor(),
          c.needs_grad(1) ? sum_to(mul(g, c.input(0)), c.input(1).shape()) : Tensor()};
}));
CLG_REGISTER_OP(new BinaryOp("div", [](GradContext& c) -> std::vector<Tensor> {
  Tensor g = c.grad_output();
  return {c.needs_grad(0) ? sum_to(div(g, c.input(1)), c.input(0).shape()) : Tensor(),
          c.needs_grad(1) ? sum_to(neg(div(mul(g, c.output()), c.input(1))), c.input(1).shape()) : Tensor()};
}));
// Ties split the gradient equally, as PyTorch's maximum and minimum do.
CLG_REGISTER_OP(new BinaryOp("maximum", [](GradContext& c) -> std::vector<Tensor> {
  Tensor g = c.grad_output();
  Tensor a = c.input(0), b = c.input(1);
  return {c.needs_grad(0) ? sum_to(mul(g, unary("heaviside", sub(a, b))), a.shape()) : Tensor(),
          c.needs_grad(1) ? sum_to(mul(g, unary("heaviside", sub(b, a))), b.shape()) : Tensor()};
}));
CLG_REGISTER_OP(new BinaryOp("minimum", [](GradContext& c) -> std::vector<Tensor> {
  Tensor g = c.grad_output();
  Tensor a = c.input(0), b = c.input(1);
  return {c.needs_grad(0) ? sum_to(mul(g, unary("heaviside", sub(b, a))), a.shape()) : Tensor(),
          c.needs_grad(1) ? sum_to(mul(g, unary("heaviside", sub(a, b))), b.shape()) : Tensor()};
}));
CLG_REGISTER_OP(new BinaryOp("equal", nullptr, false));
// Fused gradient kernels; second derivatives are not needed by training.
CLG_REGISTER_OP(new BinaryOp("relu_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("clamp_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("abs_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("sqrt_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("square_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("pow_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("pown_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("reciprocal_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("sigmoid_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("tanh_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("elu_grad", nullptr, false));
CLG_REGISTER_OP(new BinaryOp("softplus_grad", nullptr, false));
CLG_REGISTER_OP(new FillOp());

Tensor add(Tensor a, Tensor b) { return binary("add", a, b); }
Tensor sum_of(const std::vector<Tensor>& parts) {
  if (parts.empty()) throw GraphError("sum_of: no tensors to sum");
  Tensor s = parts[0];
  // Up to three more parts a pass, left to right: the same sums, in the same
  // order, as a chain of adds.
  for (size_t i = 1; i < parts.size();) {
    size_t take = std::min<size_t>(3, parts.size() - i);
    if (take == 1) {
      s = add(s, parts[i]);
    } else {
      std::vector<Tensor> ins = {s};
      for (size_t j = 0; j < take; ++j) ins.push_back(parts[i + j]);
      s = s.graph().apply1("sum_of", ins);
    }
    i += take;
  }
  return s;
}
Tensor sub(Tensor a, Tensor b) { return binary("sub", a, b); }
Tensor mul(Tensor a, Tensor b) { return binary("mul", a, b); }
Tensor div(Tensor a, Tensor b) { return binary("div", a, b); }
Tensor maximum(Tensor a, Tensor b) { return binary("maximum", a, b); }
Tensor minimum(Tensor a, Tensor b) { return binary("minimum", a, b); }
Tensor equal(Tensor a, Tensor b) { return binary("equal", a, b); }
Tensor add_scalar(Tensor x, double s) { return unary("add_scalar", x, s); }
Tensor mul_scalar(Tensor x, double s) { return unary("mul_scalar", x, s); }
Tensor rsub_scalar(Tensor x, double s) { return unary("rsub_scalar", x, s); }
Tensor pow_scalar(Tensor x, double p) {
  if (p == 1.0) return x;
  if (p == 2.0) return square(x);
  if (p == -1.0) return reciprocal(x);
  if (p == std::floor(p) && std::fabs(p) < 64) return unary("pown_scalar", x, p);
  return unary("pow_scalar", x, p);
}
Tensor reciprocal(Tensor x) { return unary("reciprocal", x); }
Tensor neg(Tensor x) { return unary("neg", x); }
Tensor exp(Tensor x) { return unary("exp", x); }
Tensor log(Tensor x) { return unary("log", x); }
Tensor abs(Tensor x) { return unary("abs", x); }
Tensor sqrt(Tensor x) { return unary("sqrt", x); }
Tensor square(Tensor x) { return unary("square", x); }
Tensor clamp(Tensor x, double lo, double hi) {
  if (lo > hi) throw GraphError("clamp: lower bound " + std::to_string(lo) + " exceeds upper bound " + std::to_string(hi));
  return unary("clamp", x, lo, hi);
}
Tensor relu(Tensor x) { return unary("relu", x); }
Tensor sigmoid(Tensor x) { return unary("sigmoid", x); }
Tensor tanh(Tensor x) { return unary("tanh", x); }
Tensor elu(Tensor x, double alpha) { return unary("elu", x, alpha); }
Tensor softplus(Tensor x) { return unary("softplus", x); }
Tensor sign(Tensor x) { return unary("sign", x); }
Tensor copy(Tensor x) { return unary("copy", x); }
Tensor detach(Tensor x) { return unary("detach", x); }

Tensor full(Graph& g, const Shape& shape, double value, DType dtype) {
  return g.apply1("fill", {}, {{"shape", shape}, {"dtype", static_cast<int64_t>(dtype)}, {"value", value}});
}
Tensor zeros_like(Tensor x) { return full(x.graph(), x.shape(), 0.0, x.dtype()); }
Tensor ones_like(Tensor x) { return full(x.graph(), x.shape(), 1.0, x.dtype()); }

}  // namespace clg
