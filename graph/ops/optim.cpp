// Optimizer update ops (kernels/optim.cl): they write params and optimizer
// state in place and produce no output, so the schedule keeps them as effects.
#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/launch.h"
#include "graph/ops/optim.h"

namespace clg {
namespace {

class UpdateOp : public OpDef {
 public:
  UpdateOp(const char* name, size_t num_state, size_t hyper_len)
      : name_(name), num_state_(num_state), hyper_len_(hyper_len) {}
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
    std::vector<KernelArg> args = {KernelArg::i32(n)};
    for (size_t i = 0; i < 3 + num_state_; ++i) args.push_back(KernelArg::buffer(c.in_buf(i)));
    launch_flat(c, k, static_cast<size_t>(n), 1, std::min<size_t>(256, c.max_work_group(k)), std::move(args));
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
};

}  // namespace

CLG_REGISTER_OP(new UpdateOp("adam", 2, kAdamHyperSize));
CLG_REGISTER_OP(new UpdateOp("sgd_momentum", 1, kSgdHyperSize));

void adam_update(Tensor param, Tensor grad, Tensor m, Tensor v, Tensor hyper) {
  param.graph().apply("adam", {param, grad, m, v, hyper}, {}, {param, m, v});
}

void sgd_momentum_update(Tensor param, Tensor grad, Tensor momentum_buffer, Tensor hyper) {
  param.graph().apply("sgd_momentum", {param, grad, momentum_buffer, hyper}, {}, {param, momentum_buffer});
}

}  // namespace clg
