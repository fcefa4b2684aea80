// Shape ops: reshape (a view, no kernel), transpose, slice, concat:
// kernels/shape.cl.
#include <algorithm>
#include <numeric>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/launch.h"
#include "kernel_args/shape.h"

namespace clg {
namespace {

int norm_axis(int axis, int rank, const std::string& what) {
  int a = axis < 0 ? axis + rank : axis;
  if (a < 0 || a >= rank)
    throw GraphError(what + ": axis " + std::to_string(axis) + " is out of range for rank " + std::to_string(rank));
  return a;
}

// [outer, axis, inner] view of a shape around one axis.
void around(const Shape& s, int axis, int64_t& outer, int64_t& inner) {
  outer = 1;
  inner = 1;
  for (int i = 0; i < axis; ++i) outer *= s[static_cast<size_t>(i)];
  for (size_t i = static_cast<size_t>(axis) + 1; i < s.size(); ++i) inner *= s[i];
}

void emit_copy_block(EmitContext& c, cl_mem src, cl_mem dst, int64_t outer, int64_t count, int64_t inner,
                     int64_t src_axis, int64_t src_start, int64_t dst_axis, int64_t dst_start, DType t) {
  cl_kernel k = c.kernel("shape", "copy_block", c.dtype_options(t));
  size_t row = static_cast<size_t>(count * inner);
  size_t lx = std::min<size_t>(64, c.max_work_group(k));
  launch_flat(c, k, row, static_cast<size_t>(outer), lx,
              kernel_args::copy_block{.outer = outer, .count = count, .inner = inner, .src_axis = src_axis,
                                      .src_start = src_start, .dst_axis = dst_axis, .dst_start = dst_start,
                                      .src = src, .dst = dst}
                  .pack(),
              -1, static_cast<double>(2 * outer * count * inner) * static_cast<double>(dtype_size(t)));
}

class ReshapeOp : public OpDef {
 public:
  const char* name() const override { return "reshape"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    const auto& s = c.attrs().ints("shape");
    if (numel(s) != numel(c.shape(0))) c.fail("reshape to " + shape_str(s) + " must keep the element count");
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext&) const override {}
  int alias_input() const override { return 0; }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {reshape(c.grad_output(), c.input(0).shape())};
  }
  double bytes(const Graph&, const Node&) const override { return 0; }
};

class TransposeOp : public OpDef {
 public:
  const char* name() const override { return "transpose"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    const auto& perm = c.attrs().ints("perm");
    const Shape& in = c.shape(0);
    if (perm.size() != in.size()) c.fail("permutation " + shape_str(perm) + " must have one entry per axis");
    if (in.size() > 8) c.fail("at most 8 dimensions");
    std::vector<int64_t> sorted = perm;
    std::sort(sorted.begin(), sorted.end());
    for (size_t i = 0; i < sorted.size(); ++i)
      if (sorted[i] != static_cast<int64_t>(i)) c.fail("permutation " + shape_str(perm) + " is not a permutation");
    Shape out;
    for (auto p : perm) out.push_back(in[static_cast<size_t>(p)]);
    return {{out, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& in = c.in(0).shape;
    const auto& perm = c.attrs().ints("perm");
    int r = static_cast<int>(in.size());
    std::vector<int64_t> stride(static_cast<size_t>(r), 1);
    for (int i = r - 2; i >= 0; --i) stride[static_cast<size_t>(i)] = stride[static_cast<size_t>(i + 1)] * in[static_cast<size_t>(i + 1)];
    // Rows of the output's innermost (merged) axis, read with its source
    // stride.
    std::vector<RowAxis> axes;
    for (int i = r - 1; i >= 0; --i) {
      auto p = static_cast<size_t>(perm[static_cast<size_t>(i)]);
      axes.push_back({in[p], stride[p], 0});
    }
    BroadcastRows rows = rows_of_axes(axes);
    cl_kernel k = c.kernel("shape", "permute", c.dtype_options(c.in(0).dtype));
    launch_broadcast_rows(c, k, rows, kernel_args::permute{.X = c.in_buf(0), .Y = c.out_buf()}.pack(),
                          std::min<size_t>(256, c.max_work_group(k)));
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    const auto& perm = c.attrs().ints("perm");
    std::vector<int> inv(perm.size());
    for (size_t i = 0; i < perm.size(); ++i) inv[static_cast<size_t>(perm[i])] = static_cast<int>(i);
    return {transpose(c.grad_output(), inv)};
  }
};

class SliceOp : public OpDef {
 public:
  const char* name() const override { return "slice"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    Shape s = c.shape(0);
    int64_t axis = c.attrs().i("axis"), start = c.attrs().i("start"), end = c.attrs().i("end");
    if (axis < 0 || axis >= static_cast<int64_t>(s.size())) c.fail("slice axis out of range");
    if (start < 0 || end > s[static_cast<size_t>(axis)] || start >= end)
      c.fail("slice [" + std::to_string(start) + ", " + std::to_string(end) + ") of axis " + std::to_string(axis) +
             " must be non-empty and inside the axis");
    s[static_cast<size_t>(axis)] = end - start;
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int axis = static_cast<int>(c.attrs().i("axis"));
    int64_t outer, inner;
    around(c.in(0).shape, axis, outer, inner);
    emit_copy_block(c, c.in_buf(0), c.out_buf(), outer, c.out().shape[static_cast<size_t>(axis)], inner,
                    c.in(0).shape[static_cast<size_t>(axis)], c.attrs().i("start"), c.out().shape[static_cast<size_t>(axis)], 0,
                    c.in(0).dtype);
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Attrs a = c.attrs();
    a.set("shape", c.input(0).shape());
    return {c.graph().apply1("slice_grad", {c.grad_output()}, a)};
  }
};

// Places the gradient of a slice into zeros of the sliced tensor's shape.
class SliceGradOp : public OpDef {
 public:
  const char* name() const override { return "slice_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    return {{c.attrs().ints("shape"), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int axis = static_cast<int>(c.attrs().i("axis"));
    int64_t outer, inner;
    const Shape& full = c.out().shape;
    around(full, axis, outer, inner);
    c.fill_zero(c.out_buf(), 0, c.out().bytes());
    emit_copy_block(c, c.in_buf(0), c.out_buf(), outer, c.in(0).shape[static_cast<size_t>(axis)], inner,
                    c.in(0).shape[static_cast<size_t>(axis)], 0, full[static_cast<size_t>(axis)], c.attrs().i("start"),
                    c.in(0).dtype);
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {slice(c.grad_output(), static_cast<int>(c.attrs().i("axis")), c.attrs().i("start"), c.attrs().i("end"))};
  }
};

class ConcatOp : public OpDef {
 public:
  const char* name() const override { return "concat"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    if (c.num_inputs() < 1) c.fail("concat needs at least one input");
    c.expect_same_dtype();
    int64_t axis = c.attrs().i("axis");
    Shape s = c.shape(0);
    if (axis < 0 || axis >= static_cast<int64_t>(s.size())) c.fail("concat axis out of range");
    int64_t total = 0;
    for (size_t i = 0; i < c.num_inputs(); ++i) {
      const Shape& si = c.shape(i);
      if (si.size() != s.size()) c.fail("all inputs must have the same rank");
      for (size_t d = 0; d < s.size(); ++d)
        if (static_cast<int64_t>(d) != axis && si[d] != s[d])
          c.fail("inputs must agree on every axis but " + std::to_string(axis));
      total += si[static_cast<size_t>(axis)];
    }
    s[static_cast<size_t>(axis)] = total;
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    int axis = static_cast<int>(c.attrs().i("axis"));
    int64_t outer, inner, offset = 0;
    around(c.out().shape, axis, outer, inner);
    int64_t dst_axis = c.out().shape[static_cast<size_t>(axis)];
    for (size_t i = 0; i < c.node().inputs.size(); ++i) {
      int64_t len = c.in(i).shape[static_cast<size_t>(axis)];
      emit_copy_block(c, c.in_buf(i), c.out_buf(), outer, len, inner, len, 0, dst_axis, offset, c.in(i).dtype);
      offset += len;
    }
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    int axis = static_cast<int>(c.attrs().i("axis"));
    std::vector<Tensor> out;
    int64_t offset = 0;
    for (size_t i = 0; i < c.node().inputs.size(); ++i) {
      int64_t len = c.input(i).dim(axis);
      out.push_back(c.needs_grad(i) ? slice(c.grad_output(), axis, offset, offset + len) : Tensor());
      offset += len;
    }
    return out;
  }
};

}  // namespace

CLG_REGISTER_OP(new ReshapeOp());
CLG_REGISTER_OP(new TransposeOp());
CLG_REGISTER_OP(new SliceOp());
CLG_REGISTER_OP(new SliceGradOp());
CLG_REGISTER_OP(new ConcatOp());

Tensor reshape(Tensor x, Shape shape) {
  int infer_at = -1;
  int64_t known = 1;
  for (size_t i = 0; i < shape.size(); ++i) {
    if (shape[i] == -1) {
      if (infer_at >= 0) throw GraphError("reshape of '" + x.name() + "': more than one -1 in " + shape_str(shape));
      infer_at = static_cast<int>(i);
    } else {
      known *= shape[i];
    }
  }
  if (infer_at >= 0) {
    if (known <= 0 || x.numel() % known != 0)
      throw GraphError("reshape of '" + x.name() + "' " + shape_str(x.shape()) + " to " + shape_str(shape) +
                       ": element count does not divide");
    shape[static_cast<size_t>(infer_at)] = x.numel() / known;
  }
  if (shape == x.shape()) return x;
  return x.graph().apply1("reshape", {x}, {{"shape", shape}});
}

Tensor transpose(Tensor x, std::vector<int> perm) {
  std::vector<int64_t> p(perm.begin(), perm.end());
  bool identity = true;
  for (size_t i = 0; i < p.size(); ++i) identity = identity && p[i] == static_cast<int64_t>(i);
  if (identity && p.size() == static_cast<size_t>(x.rank())) return x;
  return x.graph().apply1("transpose", {x}, {{"perm", p}});
}

Tensor transpose(Tensor x, int a, int b) {
  int r = x.rank();
  a = norm_axis(a, r, "transpose");
  b = norm_axis(b, r, "transpose");
  std::vector<int> perm(static_cast<size_t>(r));
  std::iota(perm.begin(), perm.end(), 0);
  std::swap(perm[static_cast<size_t>(a)], perm[static_cast<size_t>(b)]);
  return transpose(x, perm);
}

Tensor slice(Tensor x, int axis, int64_t start, int64_t end) {
  int a = norm_axis(axis, x.rank(), "slice of '" + x.name() + "'");
  int64_t len = x.dim(a);
  if (start < 0) start += len;
  if (end < 0) end += len;
  return x.graph().apply1("slice", {x}, {{"axis", static_cast<int64_t>(a)}, {"start", start}, {"end", end}});
}

Tensor concat(const std::vector<Tensor>& xs, int axis) {
  if (xs.empty()) throw GraphError("concat of no tensors");
  if (xs.size() == 1) return xs[0];
  int a = norm_axis(axis, xs[0].rank(), "concat");
  return xs[0].graph().apply1("concat", xs, {{"axis", static_cast<int64_t>(a)}});
}

}  // namespace clg
