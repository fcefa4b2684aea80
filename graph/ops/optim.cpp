// Optimizer update ops (kernels/optim.cl): they write params and optimizer
// state in place and produce no output, so the schedule keeps them as effects.
#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/launch.h"
#include "graph/ops/optim.h"
#include "kernel_args/optim.h"

namespace clg {
namespace {

// The kernel's arguments for an update of n elements.
using UpdateArgs = std::vector<KernelArg> (*)(EmitContext& c, int64_t n);

class UpdateOp : public OpDef {
 public:
  UpdateOp(const char* name, size_t num_state, size_t hyper_len, UpdateArgs args)
      : name_(name), num_state_(num_state), hyper_len_(hyper_len), args_(args) {}
  const char* name() const override { return name_; }
  // inputs: param, grad, state..., hyper
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(3 + num_state_);
    c.expect_same_dtype();
    for (size_t i = 1; i < 2 + num_state_; ++i)
      if (c.shape(i) != c.shape(0)) c.fail("gradient and optimizer state must have the parameter's shape");
    if (numel(c.shape(2 + num_state_)) != static_cast<int64_t>(hyper_len_))
      c.fail("hyper-parameter buffer must have " + std::to_string(hyper_len_) + " entries");
    return {};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    cl_kernel k = c.kernel("optim", name_, c.dtype_options(t));
    int64_t n = numel(c.in(0).shape);
    launch_flat(c, k, static_cast<size_t>(n), 1, std::min<size_t>(256, c.max_work_group(k)), args_(c, n));
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& g, const Node& n) const override {
    return 10.0 * static_cast<double>(numel(g.tensor(n.inputs[0]).shape));
  }
  double bytes(const Graph& g, const Node& n) const override {
    // Reads param, grad and state; writes param and state.
    return static_cast<double>(g.tensor(n.inputs[0]).bytes()) * static_cast<double>(3 + 2 * num_state_);
  }

 private:
  const char* name_;
  size_t num_state_, hyper_len_;
  UpdateArgs args_;
};

std::vector<KernelArg> adam_args(EmitContext& c, int64_t n) {
  return kernel_args::adam{.n = n, .p = c.in_buf(0), .g = c.in_buf(1), .m = c.in_buf(2), .v = c.in_buf(3),
                           .hyper = c.in_buf(4)}
      .pack();
}

std::vector<KernelArg> sgd_momentum_args(EmitContext& c, int64_t n) {
  return kernel_args::sgd_momentum{.n = n, .p = c.in_buf(0), .g = c.in_buf(1), .buf = c.in_buf(2),
                                   .hyper = c.in_buf(3)}
      .pack();
}

}  // namespace

CLG_REGISTER_OP(new UpdateOp("adam", 2, kAdamHyperSize, adam_args));
CLG_REGISTER_OP(new UpdateOp("sgd_momentum", 1, kSgdHyperSize, sgd_momentum_args));

void adam_update(Tensor param, Tensor grad, Tensor m, Tensor v, Tensor hyper) {
  param.graph().apply("adam", {param, grad, m, v, hyper}, {}, {param, m, v});
}

void sgd_momentum_update(Tensor param, Tensor grad, Tensor momentum_buffer, Tensor hyper) {
  param.graph().apply("sgd_momentum", {param, grad, momentum_buffer, hyper}, {}, {param, momentum_buffer});
}

}  // namespace clg
