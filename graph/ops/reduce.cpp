// Reductions (sum, mean, max, min over chosen axes) and broadcasting:
// kernels/reduce.cl.
#include <algorithm>
#include <cstring>
#include <numeric>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/launch.h"
#include "kernel_args/reduce.h"

namespace clg {
namespace {

std::vector<int64_t> normalise_axes(const std::vector<int>& axes, int rank, const std::string& what) {
  std::vector<int64_t> out;
  if (axes.empty()) {
    for (int i = 0; i < rank; ++i) out.push_back(i);
    return out;
  }
  for (int a : axes) {
    int j = a < 0 ? a + rank : a;
    if (j < 0 || j >= rank)
      throw GraphError(what + ": axis " + std::to_string(a) + " is out of range for rank " + std::to_string(rank));
    if (std::find(out.begin(), out.end(), j) != out.end())
      throw GraphError(what + ": axis " + std::to_string(a) + " is listed twice");
    out.push_back(j);
  }
  std::sort(out.begin(), out.end());
  return out;
}

Shape keepdims_shape(const Shape& in, const std::vector<int64_t>& axes) {
  Shape s = in;
  for (auto a : axes) s[static_cast<size_t>(a)] = 1;
  return s;
}

struct Packed {
  int rank = 0;
  cl_int dims[8] = {1, 1, 1, 1, 1, 1, 1, 1};
  cl_int strides[8] = {0, 0, 0, 0, 0, 0, 0, 0};
};

// The kernels' int8 of eight ints.
cl_int8 int8_of(const cl_int (&v)[8]) {
  cl_int8 out;
  std::memcpy(out.s, v, sizeof out.s);
  return out;
}

// Splits the axes of a contiguous tensor into kept and reduced groups,
// merging neighbours of the same kind.
void pack(const Shape& shape, const std::vector<int64_t>& axes, Packed& kept, Packed& red) {
  int r = static_cast<int>(shape.size());
  std::vector<int64_t> stride(static_cast<size_t>(r), 1);
  for (int i = r - 2; i >= 0; --i) stride[static_cast<size_t>(i)] = stride[static_cast<size_t>(i + 1)] * shape[static_cast<size_t>(i + 1)];
  int prev = -1;  // 0 kept, 1 reduced
  for (int i = 0; i < r; ++i) {
    if (shape[static_cast<size_t>(i)] == 1) continue;  // size-1 axes carry no index
    int kind = std::find(axes.begin(), axes.end(), i) != axes.end() ? 1 : 0;
    Packed& p = kind ? red : kept;
    if (kind == prev && p.rank > 0) {
      p.dims[p.rank - 1] *= static_cast<cl_int>(shape[static_cast<size_t>(i)]);
      p.strides[p.rank - 1] = static_cast<cl_int>(stride[static_cast<size_t>(i)]);
    } else {
      if (p.rank == 8) throw GraphError("reduction over a tensor of more than 8 alternating axis groups");
      p.dims[p.rank] = static_cast<cl_int>(shape[static_cast<size_t>(i)]);
      p.strides[p.rank] = static_cast<cl_int>(stride[static_cast<size_t>(i)]);
      ++p.rank;
    }
    prev = kind;
  }
  for (Packed* p : {&kept, &red})
    if (p->rank == 0) {
      p->rank = 1;
      p->dims[0] = 1;
      p->strides[0] = 0;
    }
}

class ReduceOp : public OpDef {
 public:
  ReduceOp(const char* name, const char* kernel, bool is_mean) : name_(name), kernel_(kernel), mean_(is_mean) {}
  const char* name() const override { return name_; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    const Shape& in = c.shape(0);
    if (in.size() > 8) c.fail("at most 8 dimensions");
    const auto& axes = c.attrs().ints("axes");
    for (auto a : axes)
      if (a < 0 || a >= static_cast<int64_t>(in.size())) c.fail("axes must be in range");
    Shape out;
    bool keep = c.attrs().i("keepdims") != 0;
    for (size_t i = 0; i < in.size(); ++i) {
      bool reduced = std::find(axes.begin(), axes.end(), static_cast<int64_t>(i)) != axes.end();
      if (!reduced)
        out.push_back(in[i]);
      else if (keep)
        out.push_back(1);
    }
    if (out.empty()) out.push_back(1);
    return {{out, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& in = c.in(0).shape;
    const auto& axes = c.attrs().ints("axes");
    Packed kept, red;
    pack(in, axes, kept, red);
    int64_t n_out = numel(c.out().shape);
    int64_t n_red = numel(in) / n_out;
    DType t = c.in(0).dtype;
    double scale = mean_ ? 1.0 / static_cast<double>(n_red) : 1.0;
    // Few inputs per output, or many outputs to spread: a loop per work-item.
    if (n_red <= 64 || (n_out >= 4096 && n_red <= 1024)) {
      cl_kernel k = c.kernel("reduce", std::string("reduce_small_") + kernel_, c.dtype_options(t));
      const kernel_args::reduce_small args{.n_out = n_out, .n_red = n_red, .krank = kept.rank,
                                           .kdims = int8_of(kept.dims), .kstr = int8_of(kept.strides),
                                           .rrank = red.rank, .rdims = int8_of(red.dims),
                                           .rstr = int8_of(red.strides), .X = c.in_buf(0), .Y = c.out_buf(),
                                           .scale = scale};
      launch_flat(c, k, static_cast<size_t>(n_out), 1, std::min<size_t>(64, c.max_work_group(k)), args.pack(t));
    } else {
      cl_kernel k = c.kernel("reduce", std::string("reduce_group_") + kernel_, c.dtype_options(t));
      // One group width for every size (PoCL compiles a kernel once per
      // work-group size): 128, the largest power of two the device allows
      // up to that. Reductions of 65 to 127 leave some lanes idle once.
      // On CPUs a work-item per output loops over its rows in vectors.
      size_t group = 1;
      size_t limit = loops_per_item(c) ? 1 : std::min<size_t>(128, c.max_work_group(k));
      while (group * 2 <= limit) group *= 2;
      const kernel_args::reduce_group args{.n_out = n_out, .n_red = n_red, .krank = kept.rank,
                                           .kdims = int8_of(kept.dims), .kstr = int8_of(kept.strides),
                                           .rrank = red.rank, .rdims = int8_of(red.dims),
                                           .rstr = int8_of(red.strides), .X = c.in_buf(0), .Y = c.out_buf(),
                                           .scale = scale, .partial_bytes = group * dtype_size(t)};
      launch_flat(c, k, static_cast<size_t>(n_out) * group, 1, group, args.pack(t));
    }
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Tensor x = c.input(0);
    const auto& axes = c.attrs().ints("axes");
    Shape kshape = keepdims_shape(x.shape(), axes);
    Tensor g = broadcast_to(reshape(c.grad_output(), kshape), x.shape());
    if (std::string(kernel_) == "sum") {
      if (!mean_) return {g};
      int64_t n_red = x.numel() / c.output().numel();
      return {mul_scalar(g, 1.0 / static_cast<double>(n_red))};
    }
    // max / min: the gradient is shared by the elements equal to the result.
    Tensor y = broadcast_to(reshape(c.output(), kshape), x.shape());
    Tensor mask = equal(x, y);
    std::vector<int> iaxes(axes.begin(), axes.end());
    Tensor count = broadcast_to(sum(mask, iaxes, true), x.shape());
    return {div(mul(g, mask), count)};
  }
  double flops(const Graph& g, const Node& n) const override {
    return static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }

 private:
  const char* name_;
  const char* kernel_;
  bool mean_;
};

class BroadcastOp : public OpDef {
 public:
  const char* name() const override { return "broadcast_to"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    const auto& target = c.attrs().ints("shape");
    Shape s;
    try {
      s = broadcast_shapes(c.shape(0), target, "broadcast_to");
    } catch (const GraphError&) {
      c.fail("input must broadcast to " + shape_str(target));
    }
    if (s != target) c.fail("input must broadcast to " + shape_str(target));
    if (s.size() > 8) c.fail("at most 8 dimensions");
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& out = c.out().shape;
    cl_kernel k = c.kernel("reduce", "broadcast", c.dtype_options(c.in(0).dtype));
    launch_broadcast_rows(c, k, broadcast_rows(out, c.in(0).shape, {}),
                          kernel_args::broadcast{.X = c.in_buf(0), .Y = c.out_buf()}.pack(),
                          std::min<size_t>(256, c.max_work_group(k)));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {sum_to(c.grad_output(), c.input(0).shape())};
  }
};

Tensor reduce(const char* op, Tensor x, const std::vector<int>& axes, bool keepdims) {
  auto ax = normalise_axes(axes, x.rank(), op);
  return x.graph().apply1(op, {x}, {{"axes", ax}, {"keepdims", static_cast<int64_t>(keepdims)}});
}

}  // namespace

CLG_REGISTER_OP(new ReduceOp("sum", "sum", false));
CLG_REGISTER_OP(new ReduceOp("mean", "sum", true));
CLG_REGISTER_OP(new ReduceOp("max", "max", false));
CLG_REGISTER_OP(new ReduceOp("min", "min", false));
CLG_REGISTER_OP(new BroadcastOp());

Tensor sum(Tensor x, std::vector<int> axes, bool keepdims) { return reduce("sum", x, axes, keepdims); }
Tensor mean(Tensor x, std::vector<int> axes, bool keepdims) { return reduce("mean", x, axes, keepdims); }
Tensor max(Tensor x, std::vector<int> axes, bool keepdims) { return reduce("max", x, axes, keepdims); }
Tensor min(Tensor x, std::vector<int> axes, bool keepdims) { return reduce("min", x, axes, keepdims); }

Tensor sum_to(Tensor x, const Shape& shape) {
  if (x.shape() == shape) return x;
  Shape check;
  try {
    check = broadcast_shapes(shape, x.shape(), "sum_to");
  } catch (const GraphError&) {
    check.clear();
  }
  if (check != x.shape())
    throw GraphError("sum_to: " + shape_str(x.shape()) + " is not a broadcast of " + shape_str(shape));
  int lead = x.rank() - static_cast<int>(shape.size());
  std::vector<int> axes;
  for (int i = 0; i < x.rank(); ++i)
    if (i < lead || (shape[static_cast<size_t>(i - lead)] == 1 && x.dim(i) != 1)) axes.push_back(i);
  Tensor s = axes.empty() ? x : sum(x, axes, true);
  return s.shape() == shape ? s : reshape(s, shape);
}

Tensor broadcast_to(Tensor x, const Shape& shape) {
  if (x.shape() == shape) return x;
  return x.graph().apply1("broadcast_to", {x}, {{"shape", shape}});
}

}  // namespace clg
