// Batch normalisation: kernels/norm.cl.
//   batch_norm2d                 training forward: (x, weight, bias) -> (y, batch mean, batch invstd);
//                                updates the running statistics it mutates
//   batch_norm2d_eval            evaluation forward: (x, weight, bias, running_mean, running_var) -> y
//   batch_norm2d_backward_reduce (x, g, mean, s) -> (sum g, sum g xhat), per channel
//   batch_norm2d_backward_input  (x, g, mean, s, weight[, sum g, sum g xhat]) -> dx
// "s" is the batch invstd in training and the running variance in evaluation
// (attr from_var), so that both modes share the backward kernels.
#include "graph/ops/norm.h"

#include <algorithm>
#include <cmath>

#include "graph/collective.h"

#include "graph/op.h"
#include "graph/ops/launch.h"
#include "kernel_args/norm.h"
#include "graph/ops.h"
#include "runtime/runtime.h"

namespace clg {
namespace {

struct Nchw {
  int64_t n, c, hw;
};

Nchw nchw(const Shape& s) { return {s[0], s[1], s[2] * s[3]}; }

// The elementwise passes run over (pixel, channel, image), a work-item per
// channel plane on CPUs (launch_tiles).
void launch_rows(EmitContext& c, cl_kernel k, const Nchw& d, std::vector<KernelArg> args, double flops = -1,
                 double bytes = -1) {
  launch_tiles(c, k, static_cast<size_t>(d.hw), static_cast<size_t>(d.c), static_cast<size_t>(d.n), 1,
               std::move(args), flops, bytes);
}

void expect_nchw(const InferContext& c) {
  if (c.shape(0).size() != 4) c.fail("x must be NCHW (rank 4)");
}

void expect_channel_vector(const InferContext& c, size_t i, const char* what) {
  const Shape& s = c.shape(i);
  if (s.size() != 1 || s[0] != c.shape(0)[1])
    c.fail(std::string(what) + " must be [C] with C = " + std::to_string(c.shape(0)[1]) + " channels of x");
}

// The job's reductions where a synchronised batch norm takes its statistics
// over several processes, else nullptr (one process: the local statistics
// are the job's).
Collective* sync_collective(const EmitContext& c) {
  Collective* coll = collective();
  return c.attrs().i("sync", 0) && coll && coll->size() > 1 ? coll : nullptr;
}

// Values of a small device tensor as doubles, and back (host steps).
std::vector<double> read_values(Runtime& rt, cl_mem m, size_t n, DType t, const char* what) {
  std::vector<double> v(n);
  if (t == DType::F64) {
    rt.read(m, 0, n * sizeof(double), v.data(), what);
  } else {
    std::vector<float> f(n);
    rt.read(m, 0, n * sizeof(float), f.data(), what);
    std::copy(f.begin(), f.end(), v.begin());
  }
  return v;
}

void write_values(Runtime& rt, cl_mem m, const std::vector<double>& v, DType t, const char* what) {
  if (t == DType::F64) {
    rt.write(m, 0, v.size() * sizeof(double), v.data(), what);
  } else {
    std::vector<float> f(v.begin(), v.end());
    rt.write(m, 0, f.size() * sizeof(float), f.data(), what);
  }
}

class BatchNormTrainOp : public OpDef {
 public:
  const char* name() const override { return "batch_norm2d"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3);
    c.expect_same_dtype();
    expect_nchw(c);
    expect_channel_vector(c, 1, "weight");
    expect_channel_vector(c, 2, "bias");
    const Shape& s = c.shape(0);
    if (s[0] * s[2] * s[3] < 2) c.fail("training needs more than one value per channel (N*H*W >= 2)");
    Shape ch = {s[1]};
    return {{s, c.dtype(0)}, {ch, c.dtype(0)}, {ch, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    Nchw d = nchw(c.in(0).shape);
    bool update = c.node().mutates.size() == 2;
    if (!update && !c.node().mutates.empty())
      throw GraphError("op batch_norm2d (" + c.node().label + ") mutates both running statistics or neither");
    if (update)
      for (size_t i = 0; i < 2; ++i)
        if (c.mutated(i).shape != Shape{d.c} || c.mutated(i).dtype != t)
          throw GraphError("op batch_norm2d (" + c.node().label + "): running statistic '" + c.mutated(i).name +
                           "' must be [" + std::to_string(d.c) + "] of the input's dtype, got " +
                           shape_str(c.mutated(i).shape));
    // Without running statistics the kernel's update branch is off and the
    // statistic outputs stand in as (unused) buffers.
    cl_mem rm = update ? c.mutated_buf(0) : c.out_buf(1);
    cl_mem rv = update ? c.mutated_buf(1) : c.out_buf(2);
    double momentum = c.attrs().f("momentum"), eps = c.attrs().f("eps");
    Collective* sync = sync_collective(c);
    cl_kernel ks = c.kernel("norm", "bn_stats", c.dtype_options(t));
    double xbytes = static_cast<double>(c.in(0).bytes());
    c.launch(ks, {static_cast<size_t>(d.c)}, {1},
             kernel_args::bn_stats{.N = d.n, .C = d.c, .HW = d.hw, .x = c.in_buf(0), .mean_out = c.out_buf(1),
                                   .invstd_out = c.out_buf(2), .run_mean = rm, .run_var = rv, .momentum = momentum,
                                   .eps = eps, .update = sync ? 2 : update ? 1 : 0}
                 .pack(t),
             4.0 * static_cast<double>(numel(c.in(0).shape)), 2.0 * xbytes);
    if (sync) {
      // bn_stats left this process's mean and biased variance (mode 2): the
      // job's come from the sums over the processes (equal batches), then
      // the running statistics move as one process's over the whole batch.
      Runtime& rt = c.runtime();
      cl_mem mean_buf = c.out_buf(1), s_buf = c.out_buf(2);
      const size_t C = static_cast<size_t>(d.c);
      const double count = static_cast<double>(d.n * d.hw) * sync->size();
      c.host("synchronised batch statistics", [=, &rt](cl_command_queue) {
        std::vector<double> mean = read_values(rt, mean_buf, C, t, "batch mean");
        std::vector<double> var = read_values(rt, s_buf, C, t, "batch variance");
        std::vector<double> sums(3 * C);
        for (size_t i = 0; i < C; ++i) sums[i] = mean[i], sums[C + i] = var[i], sums[2 * C + i] = mean[i] * mean[i];
        sync->allreduce_sum(sums, "synchronised batch norm statistics");
        const double p = sync->size();
        std::vector<double> invstd(C);
        for (size_t i = 0; i < C; ++i) {
          mean[i] = sums[i] / p;
          // Within-process variance plus the spread of the process means.
          var[i] = std::max(0.0, sums[C + i] / p + sums[2 * C + i] / p - mean[i] * mean[i]);
          invstd[i] = 1.0 / std::sqrt(var[i] + eps);
        }
        write_values(rt, mean_buf, mean, t, "batch mean");
        write_values(rt, s_buf, invstd, t, "batch invstd");
        if (update) {
          std::vector<double> run_mean = read_values(rt, rm, C, t, "running mean");
          std::vector<double> run_var = read_values(rt, rv, C, t, "running variance");
          for (size_t i = 0; i < C; ++i) {
            run_mean[i] = (1 - momentum) * run_mean[i] + momentum * mean[i];
            run_var[i] = (1 - momentum) * run_var[i] + momentum * var[i] * count / (count - 1);
          }
          write_values(rt, rm, run_mean, t, "running mean");
          write_values(rt, rv, run_var, t, "running variance");
        }
      });
    }
    cl_kernel ka = c.kernel("norm", "bn_apply", c.dtype_options(t));
    launch_rows(c, ka, d,
                kernel_args::bn_apply{.C = d.c, .HW = d.hw, .from_var = 0, .eps = eps, .x = c.in_buf(0),
                                      .mean = c.out_buf(1), .scale = c.out_buf(2), .weight = c.in_buf(1),
                                      .bias = c.in_buf(2), .y = c.out_buf(0)}
                    .pack(t),
                3.0 * static_cast<double>(numel(c.in(0).shape)), 2.0 * xbytes);
  }
  std::vector<Tensor> gradient(GradContext& c) const override;
  double flops(const Graph& g, const Node& n) const override {
    return 7.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
  double bytes(const Graph& g, const Node& n) const override {
    return 4.0 * static_cast<double>(g.tensor(n.inputs[0]).bytes());
  }
};

class BatchNormEvalOp : public OpDef {
 public:
  const char* name() const override { return "batch_norm2d_eval"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(5);
    c.expect_same_dtype();
    expect_nchw(c);
    expect_channel_vector(c, 1, "weight");
    expect_channel_vector(c, 2, "bias");
    expect_channel_vector(c, 3, "running_mean");
    expect_channel_vector(c, 4, "running_var");
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    Nchw d = nchw(c.in(0).shape);
    cl_kernel k = c.kernel("norm", "bn_apply", c.dtype_options(t));
    launch_rows(c, k, d,
                kernel_args::bn_apply{.C = d.c,
                                      .HW = d.hw,
                                      .from_var = 1,
                                      .eps = c.attrs().f("eps"),
                                      .x = c.in_buf(0),
                                      .mean = c.in_buf(3),
                                      .scale = c.in_buf(4),
                                      .weight = c.in_buf(1),
                                      .bias = c.in_buf(2),
                                      .y = c.out_buf()}
                    .pack(t));
  }
  std::vector<Tensor> gradient(GradContext& c) const override;
  double flops(const Graph& g, const Node& n) const override {
    return 3.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
  double bytes(const Graph& g, const Node& n) const override {
    return 2.0 * static_cast<double>(g.tensor(n.inputs[0]).bytes());
  }
};

class BatchNormBackwardReduceOp : public OpDef {
 public:
  const char* name() const override { return "batch_norm2d_backward_reduce"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(4);
    c.expect_same_dtype();
    expect_nchw(c);
    if (c.shape(1) != c.shape(0)) c.fail("the incoming gradient must have the shape of x");
    expect_channel_vector(c, 2, "mean");
    expect_channel_vector(c, 3, "scale");
    Shape ch = {c.shape(0)[1]};
    return {{ch, c.dtype(0)}, {ch, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    Nchw d = nchw(c.in(0).shape);
    cl_kernel k = c.kernel("norm", "bn_backward_reduce", c.dtype_options(t));
    c.launch(k, {static_cast<size_t>(d.c)}, {1},
             kernel_args::bn_backward_reduce{.N = d.n,
                                             .C = d.c,
                                             .HW = d.hw,
                                             .from_var = c.attrs().i("from_var"),
                                             .eps = c.attrs().f("eps"),
                                             .x = c.in_buf(0),
                                             .g = c.in_buf(1),
                                             .mean = c.in_buf(2),
                                             .scale = c.in_buf(3),
                                             .sum_g = c.out_buf(0),
                                             .sum_gxhat = c.out_buf(1)}
                 .pack(t));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 4.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

class BatchNormBackwardInputOp : public OpDef {
 public:
  const char* name() const override { return "batch_norm2d_backward_input"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    bool train = c.attrs().i("train") != 0;
    c.expect_inputs(train ? 7 : 5);
    c.expect_same_dtype();
    expect_nchw(c);
    if (c.shape(1) != c.shape(0)) c.fail("the incoming gradient must have the shape of x");
    expect_channel_vector(c, 2, "mean");
    expect_channel_vector(c, 3, "scale");
    expect_channel_vector(c, 4, "weight");
    if (train) {
      expect_channel_vector(c, 5, "sum_g");
      expect_channel_vector(c, 6, "sum_gxhat");
    }
    return {{c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    Nchw d = nchw(c.in(0).shape);
    bool train = c.attrs().i("train") != 0;
    cl_kernel k = c.kernel("norm", "bn_backward_input", c.dtype_options(t));
    // Evaluation reads neither sum; any buffer fills the unused slots.
    cl_mem sg = train ? c.in_buf(5) : c.in_buf(4);
    cl_mem sgx = train ? c.in_buf(6) : c.in_buf(4);
    launch_rows(c, k, d,
                kernel_args::bn_backward_input{
                    .C = d.c,
                    .HW = d.hw,
                    .train = train ? 1 : 0,
                    .from_var = c.attrs().i("from_var"),
                    .eps = c.attrs().f("eps"),
                    .inv_count = 1.0 / (static_cast<double>(d.n * d.hw) * (sync_collective(c) ? collective()->size() : 1)),
                    .x = c.in_buf(0),
                    .g = c.in_buf(1),
                    .mean = c.in_buf(2),
                    .scale = c.in_buf(3),
                    .weight = c.in_buf(4),
                    .sum_g = sg,
                    .sum_gxhat = sgx,
                    .dx = c.out_buf()}
                    .pack(t));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 6.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
};

// (sum g, sum g xhat) over every process of a job (graph/collective.h):
// the input gradient of a synchronised batch norm takes the job's sums,
// while its weight and bias keep this process's (their gradients are
// averaged over the processes with the others').
class BatchNormSyncSumsOp : public OpDef {
 public:
  const char* name() const override { return "batch_norm2d_sync_sums"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    if (c.shape(0).size() != 1 || c.shape(1) != c.shape(0)) c.fail("expected two [C] sums");
    return {{c.shape(0), c.dtype(0)}, {c.shape(0), c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const size_t bytes = c.in(0).bytes();
    Collective* sync = sync_collective(c);
    if (!sync) {
      c.copy(c.in_buf(0), 0, c.out_buf(0), 0, bytes);
      c.copy(c.in_buf(1), 0, c.out_buf(1), 0, bytes);
      return;
    }
    Runtime& rt = c.runtime();
    const DType t = c.in(0).dtype;
    const size_t C = static_cast<size_t>(c.in(0).shape[0]);
    cl_mem a = c.in_buf(0), b = c.in_buf(1), oa = c.out_buf(0), ob = c.out_buf(1);
    c.host("synchronised batch norm gradient sums", [=, &rt](cl_command_queue) {
      std::vector<double> v = read_values(rt, a, C, t, "sum g");
      std::vector<double> w = read_values(rt, b, C, t, "sum g xhat");
      v.insert(v.end(), w.begin(), w.end());
      sync->allreduce_sum(v, "synchronised batch norm gradient sums");
      write_values(rt, oa, std::vector<double>(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(C)), t, "sum g");
      write_values(rt, ob, std::vector<double>(v.begin() + static_cast<std::ptrdiff_t>(C), v.end()), t, "sum g xhat");
    });
  }
  bool differentiable() const override { return false; }
};

// Shared by both modes: mean/scale are (batch mean, invstd) in training and
// (running mean, running var) in evaluation.
std::vector<Tensor> bn_gradient(GradContext& c, Tensor mean, Tensor scale, bool train, bool from_var, double eps,
                                bool sync = false) {
  Graph& g = c.graph();
  Tensor x = c.input(0), w = c.input(1);
  Tensor gy = c.grad_output_or_zeros(0);
  bool need_sums = train || c.needs_grad(1) || c.needs_grad(2);
  Attrs ra{{"from_var", int64_t{from_var}}, {"eps", eps}};
  std::vector<Tensor> sums;
  if (need_sums) sums = g.apply("batch_norm2d_backward_reduce", {x, gy, mean, scale}, ra);
  Tensor dx;
  if (c.needs_grad(0)) {
    Attrs ia{{"train", int64_t{train}}, {"from_var", int64_t{from_var}}, {"eps", eps}};
    std::vector<Tensor> ins = {x, gy, mean, scale, w};
    if (train && sync) {
      ia.set("sync", int64_t{1});
      std::vector<Tensor> job = g.apply("batch_norm2d_sync_sums", {sums[0], sums[1]}, Attrs{{"sync", int64_t{1}}});
      ins.push_back(job[0]);
      ins.push_back(job[1]);
    } else if (train) {
      ins.push_back(sums[0]);
      ins.push_back(sums[1]);
    }
    dx = g.apply1("batch_norm2d_backward_input", ins, ia);
  }
  std::vector<Tensor> out = {dx, c.needs_grad(1) ? sums[1] : Tensor(), c.needs_grad(2) ? sums[0] : Tensor()};
  out.resize(c.node().inputs.size());  // no gradient to the running statistics
  return out;
}

std::vector<Tensor> BatchNormTrainOp::gradient(GradContext& c) const {
  // The batch statistics are outputs 1 and 2: their own incoming gradients
  // are not used (the builder never exposes them).
  return bn_gradient(c, c.output(1), c.output(2), true, false, c.attrs().f("eps"), c.attrs().i("sync", 0) != 0);
}

std::vector<Tensor> BatchNormEvalOp::gradient(GradContext& c) const {
  return bn_gradient(c, c.input(3), c.input(4), false, true, c.attrs().f("eps"));
}

}  // namespace

CLG_REGISTER_OP(new BatchNormTrainOp());
CLG_REGISTER_OP(new BatchNormEvalOp());
CLG_REGISTER_OP(new BatchNormBackwardReduceOp());
CLG_REGISTER_OP(new BatchNormBackwardInputOp());
CLG_REGISTER_OP(new BatchNormSyncSumsOp());

Tensor batch_norm2d(Tensor x, Tensor weight, Tensor bias, Tensor running_mean, Tensor running_var, bool training,
                    double momentum, double eps) {
  if (!weight.valid() || !bias.valid())
    throw GraphError("batch_norm2d of '" + x.name() + "': weight and bias are required (use ones and zeros for affine=False)");
  if (running_mean.valid() != running_var.valid())
    throw GraphError("batch_norm2d of '" + x.name() + "': give both running statistics or neither");
  if (!(eps > 0)) throw GraphError("batch_norm2d of '" + x.name() + "': eps must be positive");
  Graph& g = x.graph();
  Attrs attrs{{"momentum", momentum}, {"eps", eps}};
  if (training && g.options().sync_batch_norm) attrs.set("sync", int64_t{1});
  if (training) {
    if (!(momentum >= 0 && momentum <= 1))
      throw GraphError("batch_norm2d of '" + x.name() + "': momentum " + std::to_string(momentum) +
                       " must be in [0, 1]");
    std::vector<Tensor> mut;
    if (running_mean.valid()) mut = {running_mean, running_var};
    return g.apply("batch_norm2d", {x, weight, bias}, attrs, mut)[0];
  }
  if (!running_mean.valid())
    throw GraphError("batch_norm2d of '" + x.name() + "': evaluation mode needs the running statistics");
  return g.apply1("batch_norm2d_eval", {x, weight, bias, running_mean, running_var}, attrs);
}

BatchNorm2d make_batch_norm2d(Graph& g, const std::string& prefix, int64_t channels) {
  BatchNorm2d bn;
  bn.weight = g.param(prefix + ".weight", {channels}, Init::constant(1.0));
  bn.bias = g.param(prefix + ".bias", {channels}, Init::zeros());
  bn.running_mean = g.state(prefix + ".running_mean", {channels}, Init::zeros());
  bn.running_var = g.state(prefix + ".running_var", {channels}, Init::constant(1.0));
  return bn;
}

}  // namespace clg
