// Relative-position logits and the spatial self-attention block:
// kernels/attention.cl. The projections, q.k and A.v products are matmul /
// linear of graph/ops.h; only the relative-position term has kernels here.
//   rel_pos_logits              (q, r_h, r_w) -> [B, HW, HW]
//   rel_pos_logits_reduce       g -> Gp [B, HW, RH + RW]   (RH = 2H-1, RW = 2W-1)
//   rel_pos_logits_grad_q       (Gp, r_h, r_w) -> dq
//   rel_pos_logits_grad_tables  (Gp, q) -> (d r_h, d r_w)
#include "graph/ops/attention.h"

#include <algorithm>
#include <cmath>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/activation.h"
#include "graph/ops/matmul.h"
#include "kernel_args/attention.h"

namespace clg {
namespace {

struct RelGeom {
  int64_t H, W, Hm, Wm, dk;
  int64_t R() const { return 2 * H - 1 + 2 * W - 1; }
};

RelGeom geom_of(const Attrs& a, const Shape& rh, const Shape& rw) {
  return {a.i("height"), a.i("width"), (rh[0] + 1) / 2, (rw[0] + 1) / 2, rh[1]};
}

void expect_tables(const InferContext& c, size_t ih, size_t iw, int64_t dk) {
  const Shape& rh = c.shape(ih);
  const Shape& rw = c.shape(iw);
  int64_t H = c.attrs().i("height"), W = c.attrs().i("width");
  if (H < 1 || W < 1) c.fail("a positive map size, got " + std::to_string(H) + "x" + std::to_string(W));
  if (rh.size() != 2 || rw.size() != 2 || rh[0] % 2 == 0 || rw[0] % 2 == 0 || rh[1] != dk || rw[1] != dk)
    c.fail("tables r_h [2Hm-1, dk] and r_w [2Wm-1, dk] (odd row counts) with dk = " + std::to_string(dk));
  int64_t Hm = (rh[0] + 1) / 2, Wm = (rw[0] + 1) / 2;
  if (H > Hm || W > Wm)
    c.fail("a feature map of at most " + std::to_string(Hm) + "x" + std::to_string(Wm) +
           " (the size the relative tables were made for), got " + std::to_string(H) + "x" + std::to_string(W));
}

void launch2(EmitContext& c, cl_kernel k, int64_t x, int64_t y, std::vector<KernelArg> args) {
  size_t lx = std::min<size_t>(x >= 32 ? 32 : 8, c.max_work_group(k));
  c.launch(k, {static_cast<size_t>(x), static_cast<size_t>(y)}, {lx, 1}, std::move(args));
}

class RelPosLogitsOp : public OpDef {
 public:
  const char* name() const override { return "rel_pos_logits"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    c.expect_same_dtype();
    const Shape& q = c.shape(0);
    if (q.size() != 3) c.fail("q of rank 3 [B, H*W, dk]");
    expect_tables(c, 1, 2, q[2]);
    int64_t HW = c.attrs().i("height") * c.attrs().i("width");
    if (q[1] != HW) c.fail("q with H*W = " + std::to_string(HW) + " tokens");
    return {{{q[0], HW, HW}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    RelGeom g = geom_of(c.attrs(), c.in(1).shape, c.in(2).shape);
    int64_t rows = c.in(0).shape[0] * g.H * g.W;
    cl_mem P = c.scratch(static_cast<size_t>(rows * g.R()) * dtype_size(t));
    cl_kernel kp = c.kernel("attention", "rel_pos_project", c.dtype_options(t));
    launch2(c, kp, g.R(), rows,
            kernel_args::rel_pos_project{.rows = rows, .H = g.H, .W = g.W, .Hm = g.Hm, .Wm = g.Wm, .dk = g.dk,
                                         .q = c.in_buf(0), .rh = c.in_buf(1), .rw = c.in_buf(2), .P = P}
                .pack());
    cl_kernel ke = c.kernel("attention", "rel_pos_expand", c.dtype_options(t));
    launch2(c, ke, g.H * g.W, rows,
            kernel_args::rel_pos_expand{.rows = rows, .H = g.H, .W = g.W, .P = P, .out = c.out_buf()}.pack());
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Graph& g = c.graph();
    Attrs a{{"height", c.attrs().i("height")}, {"width", c.attrs().i("width")}};
    Tensor gp = g.apply1("rel_pos_logits_reduce", {c.grad_output()}, a);
    Tensor dq, drh, drw;
    if (c.needs_grad(0)) dq = g.apply1("rel_pos_logits_grad_q", {gp, c.input(1), c.input(2)}, a);
    if (c.needs_grad(1) || c.needs_grad(2)) {
      Attrs ta = a;
      ta.set("h_rows", c.input(1).dim(0));
      ta.set("w_rows", c.input(2).dim(0));
      auto d = g.apply("rel_pos_logits_grad_tables", {gp, c.input(0)}, ta);
      drh = d[0];
      drw = d[1];
    }
    return {dq, c.needs_grad(1) ? drh : Tensor(), c.needs_grad(2) ? drw : Tensor()};
  }
  double flops(const Graph& g, const Node& n) const override {
    const Shape& q = g.tensor(n.inputs[0]).shape;
    RelGeom r = geom_of(n.attrs, g.tensor(n.inputs[1]).shape, g.tensor(n.inputs[2]).shape);
    return 2.0 * static_cast<double>(q[0] * q[1] * r.R() * q[2]) + static_cast<double>(numel(g.tensor(n.outputs[0]).shape));
  }
};

class RelPosReduceOp : public OpDef {
 public:
  const char* name() const override { return "rel_pos_logits_reduce"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    int64_t H = c.attrs().i("height"), W = c.attrs().i("width");
    const Shape& s = c.shape(0);
    if (s.size() != 3 || s[1] != H * W || s[2] != H * W) c.fail("a gradient [B, H*W, H*W] with H*W = " + std::to_string(H * W));
    return {{{s[0], H * W, 2 * H - 1 + 2 * W - 1}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    int64_t H = c.attrs().i("height"), W = c.attrs().i("width");
    int64_t rows = c.in(0).shape[0] * H * W;
    cl_kernel k = c.kernel("attention", "rel_pos_reduce", c.dtype_options(t));
    launch2(c, k, 2 * H - 1 + 2 * W - 1, rows,
            kernel_args::rel_pos_reduce{.rows = rows, .H = H, .W = W, .g = c.in_buf(0), .Gp = c.out_buf()}.pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 2.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));  // each g element is summed twice
  }
};

class RelPosGradQOp : public OpDef {
 public:
  const char* name() const override { return "rel_pos_logits_grad_q"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    c.expect_same_dtype();
    const Shape& gp = c.shape(0);
    expect_tables(c, 1, 2, c.shape(1).size() == 2 ? c.shape(1)[1] : -1);
    int64_t H = c.attrs().i("height"), W = c.attrs().i("width");
    if (gp.size() != 3 || gp[1] != H * W || gp[2] != 2 * H - 1 + 2 * W - 1) c.fail("Gp [B, H*W, 2H-1 + 2W-1]");
    return {{{gp[0], gp[1], c.shape(1)[1]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    RelGeom g = geom_of(c.attrs(), c.in(1).shape, c.in(2).shape);
    int64_t rows = c.in(0).shape[0] * g.H * g.W;
    cl_kernel k = c.kernel("attention", "rel_pos_grad_q", c.dtype_options(t));
    launch2(c, k, g.dk, rows,
            kernel_args::rel_pos_grad_q{.rows = rows, .H = g.H, .W = g.W, .Hm = g.Hm, .Wm = g.Wm, .dk = g.dk,
                                        .Gp = c.in_buf(0), .rh = c.in_buf(1), .rw = c.in_buf(2), .dq = c.out_buf()}
                .pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 2.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape) * g.tensor(n.inputs[1]).shape[1]);
  }
};

class RelPosGradTablesOp : public OpDef {
 public:
  const char* name() const override { return "rel_pos_logits_grad_tables"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    const Shape& gp = c.shape(0);
    const Shape& q = c.shape(1);
    int64_t H = c.attrs().i("height"), W = c.attrs().i("width");
    int64_t th = c.attrs().i("h_rows"), tw = c.attrs().i("w_rows");
    if (q.size() != 3 || gp.size() != 3 || gp[0] != q[0] || gp[1] != q[1] || q[1] != H * W ||
        gp[2] != 2 * H - 1 + 2 * W - 1)
      c.fail("Gp [B, H*W, 2H-1 + 2W-1] and q [B, H*W, dk]");
    if (th < 2 * H - 1 || tw < 2 * W - 1 || th % 2 == 0 || tw % 2 == 0) c.fail("tables covering the map");
    return {{{th, q[2]}, c.dtype(0)}, {{tw, q[2]}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    RelGeom g = geom_of(c.attrs(), c.out(0).shape, c.out(1).shape);
    int64_t rows = c.in(1).shape[0] * g.H * g.W;
    cl_kernel k = c.kernel("attention", "rel_pos_grad_tables", c.dtype_options(t));
    launch2(c, k, g.dk, c.out(0).shape[0] + c.out(1).shape[0],
            kernel_args::rel_pos_grad_tables{.rows = rows, .H = g.H, .W = g.W, .Hm = g.Hm, .Wm = g.Wm, .dk = g.dk,
                                             .Gp = c.in_buf(0), .q = c.in_buf(1), .drh = c.out_buf(0),
                                             .drw = c.out_buf(1)}
                .pack());
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 2.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape) * g.tensor(n.inputs[1]).shape[2]);
  }
};

// FNV-1a: a per-name seed that does not depend on the standard library.
uint64_t name_seed(uint64_t seed, const std::string& name) {
  uint64_t h = 1469598103934665603ull ^ seed;
  for (unsigned char ch : name) {
    h ^= ch;
    h *= 1099511628211ull;
  }
  return h;
}

// [N, C, T] <-> [N*heads, T, C/heads] for per-head products.
Tensor split_heads(Tensor x, int64_t n, int64_t t, int heads) {
  int64_t c = x.dim(2) / heads;
  if (heads == 1) return x;
  return reshape(transpose(reshape(x, {n, t, heads, c}), {0, 2, 1, 3}), {n * heads, t, c});
}

Tensor merge_heads(Tensor x, int64_t n, int64_t t, int heads) {
  if (heads == 1) return x;
  int64_t c = x.dim(2);
  return reshape(transpose(reshape(x, {n, heads, t, c}), {0, 2, 1, 3}), {n, t, heads * c});
}

}  // namespace

CLG_REGISTER_OP(new RelPosLogitsOp());
CLG_REGISTER_OP(new RelPosReduceOp());
CLG_REGISTER_OP(new RelPosGradQOp());
CLG_REGISTER_OP(new RelPosGradTablesOp());

Tensor rel_pos_logits(Tensor q, Tensor r_h, Tensor r_w, int64_t height, int64_t width) {
  return q.graph().apply1("rel_pos_logits", {q, r_h, r_w}, {{"height", height}, {"width", width}});
}

AttentionParams make_attention_params(Graph& g, const std::string& prefix, int64_t channels, int64_t dk,
                                      int64_t h_max, int64_t w_max, int heads, uint64_t seed) {
  if (heads < 1 || dk % heads || channels % heads)
    throw GraphError("make_attention_params '" + prefix + "': " + std::to_string(heads) +
                     " heads must divide dk = " + std::to_string(dk) + " and D = " + std::to_string(channels));
  double bound = 1.0 / std::sqrt(static_cast<double>(channels));
  auto uni = [&](const std::string& name, const Shape& s) {
    std::string full = prefix + "." + name;
    return g.param(full, s, Init::uniform(-bound, bound, name_seed(seed, full)));
  };
  AttentionParams p;
  p.wq = uni("query.weight", {dk, channels});
  p.bq = uni("query.bias", {dk});
  p.wk = uni("key.weight", {dk, channels});
  p.bk = uni("key.bias", {dk});
  p.wv = uni("value.weight", {channels, channels});
  p.bv = uni("value.bias", {channels});
  p.wo = uni("out.weight", {channels, channels});
  p.bo = uni("out.bias", {channels});
  int64_t dkh = dk / heads;
  double std = 1.0 / std::sqrt(static_cast<double>(dkh));
  p.r_h = g.param(prefix + ".rel_h", {2 * h_max - 1, dkh}, Init::normal(0, std, name_seed(seed, prefix + ".rel_h")));
  p.r_w = g.param(prefix + ".rel_w", {2 * w_max - 1, dkh}, Init::normal(0, std, name_seed(seed, prefix + ".rel_w")));
  return p;
}

Tensor spatial_self_attention(Tensor f, const AttentionParams& p, const AttentionOptions& opts) {
  if (f.rank() != 4)
    throw GraphError("spatial_self_attention of '" + f.name() + "': F must be [N, D, H, W], got " + shape_str(f.shape()));
  int64_t N = f.dim(0), D = f.dim(1), H = f.dim(2), W = f.dim(3), T = H * W;
  int heads = opts.heads;
  int64_t dk = p.wq.dim(0);
  if (heads < 1 || dk % heads || D % heads)
    throw GraphError("spatial_self_attention of '" + f.name() + "': " + std::to_string(heads) +
                     " heads must divide dk = " + std::to_string(dk) + " and D = " + std::to_string(D));
  if (p.wv.dim(0) != D || p.wo.dim(0) != D || p.wo.dim(1) != D)
    throw GraphError("spatial_self_attention of '" + f.name() + "': value and output projections must be " +
                     std::to_string(D) + " -> " + std::to_string(D));
  Graph::Scope scope(f.graph(), "attention");
  Tensor tokens = transpose(reshape(f, {N, D, T}), {0, 2, 1});  // [N, T, D]
  Tensor q = split_heads(linear(tokens, p.wq, p.bq), N, T, heads);
  Tensor k = split_heads(linear(tokens, p.wk, p.bk), N, T, heads);
  Tensor v = split_heads(linear(tokens, p.wv, p.bv), N, T, heads);
  Tensor logits = add(matmul(q, k, false, true), rel_pos_logits(q, p.r_h, p.r_w, H, W));
  if (opts.scale_logits) logits = mul_scalar(logits, 1.0 / std::sqrt(static_cast<double>(dk / heads)));
  Tensor g = merge_heads(matmul(softmax(logits, -1), v), N, T, heads);  // [N, T, D]
  Tensor out = linear(g, p.wo, p.bo);
  return add(reshape(transpose(out, {0, 2, 1}), {N, D, H, W}), f);
}

}  // namespace clg
