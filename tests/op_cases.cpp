#include "op_cases.h"

#include <cmath>

#include "graph/ops/activation.h"
#include "graph/ops/attention.h"
#include "graph/ops/conv.h"
#include "graph/ops/geometry.h"
#include "graph/ops/loss.h"
#include "graph/ops/matmul.h"
#include "graph/ops/norm.h"
#include "graph/ops/optim.h"
#include "graph/ops/pool.h"
#include "graph/ops/resample.h"
#include "op_reference.h"

namespace clg::test {
namespace {

using Values = std::vector<double>;
using Inputs = std::vector<Values>;
using Ins = std::vector<Tensor>;

// 1155 values: no multiple of a vector width (4, 8, 16) or a work-group.
const Shape kOdd = {3, 5, 7, 11};
// An NCHW image of odd height and width.
const Shape kImage = {2, 3, 9, 13};

OpCase make_case(std::string name, std::string op, BuildFn build, std::vector<InputSpec> inputs,
                 ReferenceFn reference = {}) {
  OpCase c;
  c.name = std::move(name);
  c.op = std::move(op);
  c.build = std::move(build);
  c.inputs = std::move(inputs);
  c.reference = std::move(reference);
  return c;
}

OpCase with_perf_inputs(OpCase c, std::vector<InputSpec> perf_inputs) {
  c.perf_inputs = std::move(perf_inputs);
  return c;
}

// A MonoIndoor++ decoder feature map at 256 x 320 input: 32 x 64 x 80.
const Shape kFeatures = {4, 32, 64, 80};

void set_perf_inputs(std::vector<OpCase>& cases, const std::string& name, std::vector<InputSpec> perf_inputs) {
  for (auto& c : cases)
    if (c.name == name) c.perf_inputs = perf_inputs;
}

OpCase not_differentiable(OpCase c) {
  c.differentiable = false;
  return c;
}

OpCase unary_case(std::string name, std::string op, std::function<Tensor(Tensor)> f, std::function<double(double)> ref,
                  double lo, double hi) {
  return with_perf_inputs(make_case(
                              std::move(name), std::move(op), [f](Graph&, const Ins& in) { return f(in[0]); },
                              {{kOdd, lo, hi}},
                              [ref](const Inputs& in) {
                                Values y(in[0].size());
                                for (size_t i = 0; i < y.size(); ++i) y[i] = ref(in[0][i]);
                                return y;
                              }),
                          {{kFeatures, lo, hi}});
}

std::vector<OpCase> unary_cases() {
  // Kinks (relu, abs, clamp) are far from a random value compared with the
  // finite-difference step.
  std::vector<OpCase> cases = {
      unary_case("neg", "neg", [](Tensor x) { return neg(x); }, [](double x) { return -x; }, -2, 2),
      unary_case("exp", "exp", [](Tensor x) { return exp(x); }, [](double x) { return std::exp(x); }, -2, 2),
      unary_case("log", "log", [](Tensor x) { return log(x); }, [](double x) { return std::log(x); }, 0.2, 3),
      unary_case("abs", "abs", [](Tensor x) { return abs(x); }, [](double x) { return std::fabs(x); }, -2, 2),
      unary_case("sqrt", "sqrt", [](Tensor x) { return sqrt(x); }, [](double x) { return std::sqrt(x); }, 0.2, 3),
      unary_case("square", "square", [](Tensor x) { return square(x); }, [](double x) { return x * x; }, -2, 2),
      unary_case("clamp", "clamp", [](Tensor x) { return clamp(x, -0.5, 0.7); },
                 [](double x) { return std::min(std::max(x, -0.5), 0.7); }, -2, 2),
      unary_case("add_scalar", "add_scalar", [](Tensor x) { return x + 1.25; }, [](double x) { return x + 1.25; }, -2, 2),
      unary_case("mul_scalar", "mul_scalar", [](Tensor x) { return x * -3.0; }, [](double x) { return -3 * x; }, -2, 2),
      unary_case("rsub_scalar", "rsub_scalar", [](Tensor x) { return 2.0 - x; }, [](double x) { return 2 - x; }, -2, 2),
      unary_case("pow_scalar", "pow_scalar", [](Tensor x) { return pow_scalar(x, 2.5); },
                 [](double x) { return std::pow(x, 2.5); }, 0.2, 2),
      unary_case("pown_scalar", "pown_scalar", [](Tensor x) { return pow_scalar(x, 3.0); },
                 [](double x) { return x * x * x; }, -2, 2),
      unary_case("pown_negative", "pown_scalar", [](Tensor x) { return pow_scalar(x, -2.0); },
                 [](double x) { return 1 / (x * x); }, 0.5, 2),
      unary_case("reciprocal", "reciprocal", [](Tensor x) { return reciprocal(x); }, [](double x) { return 1 / x; }, 0.3, 3),
      unary_case("relu", "relu", [](Tensor x) { return relu(x); }, [](double x) { return x > 0 ? x : 0; }, -2, 2),
      unary_case("sigmoid", "sigmoid", [](Tensor x) { return sigmoid(x); },
                 [](double x) { return 1 / (1 + std::exp(-x)); }, -4, 4),
      unary_case("tanh", "tanh", [](Tensor x) { return tanh(x); }, [](double x) { return std::tanh(x); }, -3, 3),
      unary_case("elu", "elu", [](Tensor x) { return elu(x, 1.0); },
                 [](double x) { return x > 0 ? x : std::exp(x) - 1; }, -3, 3),
      unary_case("softplus", "softplus", [](Tensor x) { return softplus(x); },
                 [](double x) { return std::log1p(std::exp(x)); }, -4, 4),
      unary_case("copy", "copy", [](Tensor x) { return copy(x); }, [](double x) { return x; }, -2, 2),
  };
  cases.push_back(not_differentiable(
      unary_case("detach", "detach", [](Tensor x) { return detach(x); }, [](double x) { return x; }, -2, 2)));
  cases.push_back(not_differentiable(unary_case(
      "sign", "sign", [](Tensor x) { return sign(x); }, [](double x) { return x > 0 ? 1.0 : (x < 0 ? -1.0 : 0.0); }, -2, 2)));
  cases.push_back(not_differentiable(unary_case(
      "heaviside", "heaviside",
      [](Tensor x) { return x.graph().apply1("heaviside", {x}, {{"p0", 0.0}, {"p1", 0.0}}); },
      [](double x) { return x > 0 ? 1.0 : 0.0; }, -2, 2)));
  return cases;
}

OpCase binary_case(std::string name, std::string op, std::function<Tensor(Tensor, Tensor)> f, BinaryFn ref, Shape sa,
                   Shape sb, double b_lo = -1, double b_hi = 1) {
  const Shape so = broadcast_shapes(sa, sb, name);
  // The same broadcast at feature-map size: the operand's size-1 axes stay 1.
  Shape perf_a = kFeatures, perf_b = kFeatures;
  perf_a.erase(perf_a.begin(), perf_a.end() - static_cast<std::ptrdiff_t>(sa.size()));
  perf_b.erase(perf_b.begin(), perf_b.end() - static_cast<std::ptrdiff_t>(sb.size()));
  for (size_t k = 0; k < sa.size(); ++k)
    if (sa[k] == 1) perf_a[k] = 1;
  for (size_t k = 0; k < sb.size(); ++k)
    if (sb[k] == 1) perf_b[k] = 1;
  return with_perf_inputs(
      make_case(std::move(name), std::move(op), [f](Graph&, const Ins& in) { return f(in[0], in[1]); },
                {{sa, -1, 1}, {sb, b_lo, b_hi}},
                [ref, sa, sb, so](const Inputs& in) { return broadcast_ref(ref, in[0], sa, in[1], sb, so); }),
      {{perf_a, -1, 1}, {perf_b, b_lo, b_hi}});
}

std::vector<OpCase> binary_cases() {
  const Shape channel = {5, 1, 1}, row = {1, 11};
  const auto add_fn = [](Tensor a, Tensor b) { return a + b; };
  std::vector<OpCase> cases = {
      binary_case("add", "add", add_fn, [](double a, double b) { return a + b; }, kOdd, kOdd),
      binary_case("add_channel", "add", add_fn, [](double a, double b) { return a + b; }, kOdd, channel),
      binary_case("add_both_stretched", "add", add_fn, [](double a, double b) { return a + b; }, {1, 5, 1, 9},
                  {3, 1, 7, 1}),
      binary_case("sub", "sub", [](Tensor a, Tensor b) { return a - b; }, [](double a, double b) { return a - b; },
                  kOdd, row),
      binary_case("mul", "mul", [](Tensor a, Tensor b) { return a * b; }, [](double a, double b) { return a * b; },
                  kOdd, channel),
      binary_case("mul_scalar_operand", "mul", [](Tensor a, Tensor b) { return a * b; },
                  [](double a, double b) { return a * b; }, kOdd, {1}),
      binary_case("div", "div", [](Tensor a, Tensor b) { return a / b; }, [](double a, double b) { return a / b; },
                  kOdd, channel, 0.5, 2),
      binary_case("maximum", "maximum", [](Tensor a, Tensor b) { return maximum(a, b); },
                  [](double a, double b) { return std::max(a, b); }, kOdd, kOdd),
      binary_case("minimum", "minimum", [](Tensor a, Tensor b) { return minimum(a, b); },
                  [](double a, double b) { return std::min(a, b); }, kOdd, row),
  };
  // Random values are never equal: the comparison is of x with max(x, y).
  cases.push_back(not_differentiable(binary_case(
      "equal", "equal", [](Tensor a, Tensor b) { return equal(a, maximum(a, b)); },
      [](double a, double b) { return a >= b ? 1.0 : 0.0; }, kOdd, kOdd)));
  for (int parts : {3, 4}) {
    std::vector<InputSpec> inputs(static_cast<size_t>(parts), InputSpec{kOdd, -1, 1});
    cases.push_back(make_case(
        "sum_of_" + std::to_string(parts), "sum_of", [](Graph&, const Ins& in) { return sum_of(in); }, inputs,
        [](const Inputs& in) {
          Values y = in[0];
          for (size_t k = 1; k < in.size(); ++k)
            for (size_t i = 0; i < y.size(); ++i) y[i] += in[k][i];
          return y;
        }));
  }
  cases.push_back(not_differentiable(make_case(
      "fill", "fill", [](Graph& g, const Ins&) { return full(g, {3, 1, 7}, 2.5, g.default_dtype()); }, {},
      [](const Inputs&) { return Values(21, 2.5); })));
  return cases;
}

std::vector<OpCase> reduce_cases() {
  struct Reduction {
    const char* kind;
    Shape shape;
    std::vector<int> axes;
    const char* variant;
  };
  const std::vector<Reduction> reductions = {
      {"sum", {3, 5, 7, 9}, {0, 2, 3}, "nchw_bias"}, {"sum", {2, 3001}, {1}, "long_rows"},
      {"sum", {7, 1, 13}, {1}, "size_one_axis"},     {"mean", {3, 5, 7, 9}, {2, 3}, "spatial"},
      {"mean", {1000, 3}, {0}, "strided"},           {"max", {3, 5, 7, 9}, {1}, "channels"},
      {"max", {5, 100}, {}, "everything"},           {"min", {3, 5, 7, 9}, {0, 2, 3}, "nchw"},
  };
  std::vector<OpCase> cases;
  for (const auto& r : reductions) {
    const std::string kind = r.kind;
    const std::vector<int> axes = r.axes;
    std::vector<int> all_axes = axes;
    if (all_axes.empty())
      for (int a = 0; a < static_cast<int>(r.shape.size()); ++a) all_axes.push_back(a);
    const Shape shape = r.shape;
    cases.push_back(make_case(
        kind + "_" + r.variant, kind,
        [kind, axes](Graph&, const Ins& in) {
          if (kind == "sum") return sum(in[0], axes);
          if (kind == "mean") return mean(in[0], axes);
          if (kind == "max") return max(in[0], axes);
          return min(in[0], axes);
        },
        {{shape, -1, 1}}, [kind, shape, all_axes](const Inputs& in) { return reduce_ref(in[0], shape, all_axes, kind); }));
  }
  set_perf_inputs(cases, "sum_nchw_bias", {{kFeatures, -1, 1}});
  set_perf_inputs(cases, "mean_spatial", {{kFeatures, -1, 1}});
  cases.push_back(make_case(
      "broadcast_to", "broadcast_to", [](Graph&, const Ins& in) { return broadcast_to(in[0], {3, 5, 7, 9}); },
      {{{5, 1, 9}, -1, 1}}, [](const Inputs& in) {
        return broadcast_ref([](double a, double) { return a; }, in[0], {5, 1, 9}, Values(945, 0.0), {3, 5, 7, 9},
                             {3, 5, 7, 9});
      }));
  return cases;
}

std::vector<OpCase> shape_cases() {
  return {
      make_case("reshape", "reshape", [](Graph&, const Ins& in) { return reshape(in[0], {15, -1}); }, {{kOdd, -1, 1}},
                [](const Inputs& in) { return in[0]; }),
      make_case("transpose", "transpose", [](Graph&, const Ins& in) { return transpose(in[0], {0, 2, 3, 1}); },
                {{kOdd, -1, 1}}, [](const Inputs& in) { return transpose_ref(in[0], kOdd, {0, 2, 3, 1}); }),
      make_case("transpose_inner", "transpose", [](Graph&, const Ins& in) { return transpose(in[0], 1, 2); },
                {{{3, 17, 33}, -1, 1}}, [](const Inputs& in) { return transpose_ref(in[0], {3, 17, 33}, {0, 2, 1}); }),
      make_case("slice", "slice", [](Graph&, const Ins& in) { return slice(in[0], 2, 1, 6); }, {{kOdd, -1, 1}},
                [](const Inputs& in) {
                  Values y;
                  for (int64_t p = 0; p < 15; ++p)
                    for (int64_t h = 1; h < 6; ++h)
                      for (int64_t w = 0; w < 11; ++w) y.push_back(in[0][static_cast<size_t>((p * 7 + h) * 11 + w)]);
                  return y;
                }),
      make_case("concat", "concat", [](Graph&, const Ins& in) { return concat({in[0], in[1]}, 1); },
                {{{2, 3, 5}, -1, 1}, {{2, 1, 5}, -1, 1}},
                [](const Inputs& in) {
                  Values y;
                  for (size_t b = 0; b < 2; ++b) {
                    y.insert(y.end(), in[0].begin() + static_cast<std::ptrdiff_t>(b * 15),
                             in[0].begin() + static_cast<std::ptrdiff_t>(b * 15 + 15));
                    y.insert(y.end(), in[1].begin() + static_cast<std::ptrdiff_t>(b * 5),
                             in[1].begin() + static_cast<std::ptrdiff_t>(b * 5 + 5));
                  }
                  return y;
                }),
  };
}

std::vector<OpCase> matmul_cases() {
  std::vector<OpCase> cases = {
      make_case("matmul_shared_b", "matmul", [](Graph&, const Ins& in) { return matmul(in[0], in[1]); },
                {{{2, 5, 7}, -1, 1}, {{7, 3}, -1, 1}},
                [](const Inputs& in) { return matmul_ref(in[0], in[1], 2, 5, 7, 3, false); }),
      make_case("matmul_batched", "matmul", [](Graph&, const Ins& in) { return matmul(in[0], in[1]); },
                {{{3, 17, 9}, -1, 1}, {{3, 9, 33}, -1, 1}},
                [](const Inputs& in) { return matmul_ref(in[0], in[1], 3, 17, 9, 33, true); }),
      make_case("matmul_transposed", "matmul", [](Graph&, const Ins& in) { return matmul(in[0], in[1], true, true); },
                {{{2, 7, 5}, -1, 1}, {{2, 3, 7}, -1, 1}},
                [](const Inputs& in) {
                  return matmul_ref(transpose_ref(in[0], {2, 7, 5}, {0, 2, 1}), transpose_ref(in[1], {2, 3, 7}, {0, 2, 1}),
                                    2, 5, 7, 3, true);
                }),
  };
  set_perf_inputs(cases, "matmul_batched", {{{4, 256, 320}, -1, 1}, {{4, 320, 256}, -1, 1}});
  return cases;
}

std::vector<OpCase> activation_cases() {
  const Shape s = {3, 7, 5};
  std::vector<OpCase> cases = {
      make_case("softmax", "softmax", [](Graph&, const Ins& in) { return softmax(in[0], 1); }, {{s, -2, 2}},
                [s](const Inputs& in) { return ref_softmax(in[0], s, 1, false); }),
      make_case("log_softmax", "log_softmax", [](Graph&, const Ins& in) { return log_softmax(in[0]); }, {{s, -2, 2}},
                [s](const Inputs& in) { return ref_softmax(in[0], s, 2, true); }),
      make_case("dropout", "dropout",
                [](Graph& g, const Ins& in) { return dropout(in[0], 0.4, true, 1234, g.constant("step", {1}, {7})); },
                {{kOdd, -1, 1}},
                [](const Inputs& in) {
                  Values y(in[0].size());
                  for (size_t i = 0; i < y.size(); ++i)
                    y[i] = in[0][i] * dropout_mask_value(0.4, 1234, 7, static_cast<uint32_t>(i));
                  return y;
                }),
  };
  set_perf_inputs(cases, "softmax", {{{16, 1000, 80}, -2, 2}});
  set_perf_inputs(cases, "dropout", {{kFeatures, -1, 1}});
  return cases;
}

std::vector<OpCase> conv_cases() {
  const Shape w3 = {5, 3, 3, 3};
  std::vector<OpCase> cases = {
      make_case("conv2d_stride2_bias", "conv2d",
                [](Graph&, const Ins& in) { return conv2d(in[0], in[1], in[2], 2, 1); },
                {{kImage, -1, 1}, {w3, -0.5, 0.5}, {{5}, -1, 1}},
                [w3](const Inputs& in) { return conv2d_ref(in[0], kImage, in[1], w3, in[2], 2, 1); }),
      make_case("conv2d_same", "conv2d", [](Graph&, const Ins& in) { return conv2d(in[0], in[1], {}, 1, 1); },
                {{kImage, -1, 1}, {w3, -0.5, 0.5}},
                [w3](const Inputs& in) { return conv2d_ref(in[0], kImage, in[1], w3, {}, 1, 1); }),
      make_case("conv2d_1x1", "conv2d", [](Graph&, const Ins& in) { return conv2d(in[0], in[1]); },
                {{kImage, -1, 1}, {{7, 3, 1, 1}, -1, 1}},
                [](const Inputs& in) { return conv2d_ref(in[0], kImage, in[1], {7, 3, 1, 1}, {}, 1, 0); }),
      make_case("conv2d_reflect", "conv2d",
                [](Graph&, const Ins& in) { return conv2d(in[0], in[1], {}, 1, 1, PaddingMode::Reflect); },
                {{kImage, -1, 1}, {w3, -0.5, 0.5}},
                [w3](const Inputs& in) {
                  return conv2d_ref(ref_reflect_pad(in[0], 6, 9, 13, 1), {2, 3, 11, 15}, in[1], w3, {}, 1, 0);
                }),
      make_case("reflect_pad2d", "reflect_pad2d", [](Graph&, const Ins& in) { return reflect_pad2d(in[0], 2); },
                {{kImage, -1, 1}}, [](const Inputs& in) { return ref_reflect_pad(in[0], 6, 9, 13, 2); }),
  };
  // Sums of 27 products in a different order: float rounding of a few ulps of the largest.
  for (auto& c : cases) c.reference_rtol = 1e-5;
  set_perf_inputs(cases, "conv2d_stride2_bias", {{kFeatures, -1, 1}, {{64, 32, 3, 3}, -0.1, 0.1}, {{64}, -1, 1}});
  set_perf_inputs(cases, "conv2d_same", {{kFeatures, -1, 1}, {{32, 32, 3, 3}, -0.1, 0.1}});
  set_perf_inputs(cases, "conv2d_1x1", {{kFeatures, -1, 1}, {{64, 32, 1, 1}, -0.1, 0.1}});
  set_perf_inputs(cases, "reflect_pad2d", {{kFeatures, -1, 1}});
  return cases;
}

std::vector<OpCase> pool_resample_cases() {
  const Shape s = {2, 3, 13, 17};
  std::vector<OpCase> cases = {
      make_case("max_pool2d", "max_pool2d", [](Graph&, const Ins& in) { return max_pool2d(in[0], 3, 2, 1); },
                {{s, -1, 1}}, [s](const Inputs& in) { return ref_pool(in[0], s, {3, 2, 1}, true); }),
      make_case("avg_pool2d", "avg_pool2d", [](Graph&, const Ins& in) { return avg_pool2d(in[0], 3, 1, 0); },
                {{s, -1, 1}}, [s](const Inputs& in) { return ref_pool(in[0], s, {3, 1, 0}, false); }),
      make_case("upsample_nearest", "upsample_nearest", [](Graph&, const Ins& in) { return upsample_nearest(in[0], 3); },
                {{{2, 3, 5, 7}, -1, 1}}, [](const Inputs& in) { return ref_nearest(in[0], {2, 3, 5, 7}, 3); }),
      make_case("resize_bilinear", "resize_bilinear",
                [](Graph&, const Ins& in) { return resize_bilinear(in[0], 11, 9); }, {{{2, 3, 5, 7}, -1, 1}},
                [](const Inputs& in) { return ref_bilinear(in[0], {2, 3, 5, 7}, 11, 9, false); }),
      not_differentiable(make_case("coord_channels", "coord_channels",
                                   [](Graph& g, const Ins&) { return coord_channels(g, 2, 5, 7); }, {},
                                   [](const Inputs&) {
                                     // Row, then column index, each scaled to [-1, 1].
                                     Values y;
                                     for (int n = 0; n < 2; ++n)
                                       for (int channel = 0; channel < 2; ++channel)
                                         for (int r = 0; r < 5; ++r)
                                           for (int c = 0; c < 7; ++c)
                                             y.push_back(channel == 0 ? -1 + 2.0 * r / 4 : -1 + 2.0 * c / 6);
                                     return y;
                                   })),
  };
  for (const char* name : {"max_pool2d", "avg_pool2d", "upsample_nearest", "resize_bilinear"})
    set_perf_inputs(cases, name, {{kFeatures, -1, 1}});
  return cases;
}

BuildFn batch_norm_build(bool training, bool sync) {
  return [training, sync](Graph& g, const Ins& in) {
    // The synchronised form's gradient takes the job's sums
    // (batch_norm2d_sync_sums), in one process a copy of this one's.
    g.options().sync_batch_norm = sync;
    const int64_t C = in[0].dim(1);
    Tensor rm = g.state("rm", {C}, training ? Init::zeros() : Init::uniform(-0.5, 0.5, 5));
    Tensor rv = g.state("rv", {C}, training ? Init::constant(1.0) : Init::uniform(0.5, 2.0, 6));
    // A nonlinearity after it makes the incoming gradient differ within a channel.
    return tanh(batch_norm2d(in[0], in[1], in[2], rm, rv, training));
  };
}

// tanh(batch_norm2d(x, w, b)) of NCHW x [2,3,5,7]: with the batch's
// statistics (biased variance) in training, else the running ones that
// batch_norm_build initialises.
ReferenceFn batch_norm_ref(bool training) {
  return [training](const Inputs& in) {
    const size_t C = 3, plane = 35, N = 2;
    const Values running_mean = Init::uniform(-0.5, 0.5, 5).materialise(C);
    const Values running_var = Init::uniform(0.5, 2.0, 6).materialise(C);
    Values y(in[0].size());
    for (size_t c = 0; c < C; ++c) {
      double mean = 0, var = 0;
      for (size_t n = 0; n < N; ++n)
        for (size_t p = 0; p < plane; ++p) mean += in[0][(n * C + c) * plane + p] / (N * plane);
      for (size_t n = 0; n < N; ++n)
        for (size_t p = 0; p < plane; ++p) var += std::pow(in[0][(n * C + c) * plane + p] - mean, 2) / (N * plane);
      if (!training) {
        mean = running_mean[c];
        var = running_var[c];
      }
      for (size_t n = 0; n < N; ++n)
        for (size_t p = 0; p < plane; ++p) {
          const size_t i = (n * C + c) * plane + p;
          y[i] = std::tanh((in[0][i] - mean) / std::sqrt(var + 1e-5) * in[1][c] + in[2][c]);
        }
    }
    return y;
  };
}

std::vector<OpCase> norm_cases() {
  const std::vector<InputSpec> inputs = {{{2, 3, 5, 7}, -1, 1}, {{3}, 0.5, 1.5}, {{3}, -1, 1}};
  const std::vector<InputSpec> perf_inputs = {{kFeatures, -1, 1}, {{32}, 0.5, 1.5}, {{32}, -1, 1}};
  return {
      with_perf_inputs(make_case("batch_norm2d_train", "batch_norm2d", batch_norm_build(true, false), inputs,
                                 batch_norm_ref(true)),
                       perf_inputs),
      with_perf_inputs(make_case("batch_norm2d_eval", "batch_norm2d_eval", batch_norm_build(false, false), inputs,
                                 batch_norm_ref(false)),
                       perf_inputs),
      make_case("batch_norm2d_sync", "batch_norm2d_sync_sums", batch_norm_build(true, true), inputs,
                batch_norm_ref(true)),
  };
}

// Near-identity 4x4 matrices: the input plus a constant matrix.
Tensor around(Graph& g, Tensor x, const std::vector<double>& m, const char* name) {
  std::vector<double> batch;
  for (int64_t n = 0; n < x.dim(0); ++n) batch.insert(batch.end(), m.begin(), m.end());
  return add(x, g.constant(name, x.shape(), batch));
}
const std::vector<double> kIdentity = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
const std::vector<double> kIntrinsics = {6, 0, 3.5, 0, 0, 5, 2.2, 0, 0, 0, 1, 0, 0, 0, 0, 1};

// Points in front of the camera: the input plus (0, 0, 3, 1).
Tensor lift_points(Graph& g, Tensor p) {
  const int64_t N = p.dim(0), P = p.dim(2);
  std::vector<double> offset(static_cast<size_t>(N * 4 * P), 0.0);
  for (int64_t n = 0; n < N; ++n)
    for (int64_t i = 0; i < P; ++i) {
      offset[static_cast<size_t>((n * 4 + 2) * P + i)] = 3.0;
      offset[static_cast<size_t>((n * 4 + 3) * P + i)] = 1.0;
    }
  return add(p, g.constant("point_offset", p.shape(), offset));
}

// transformation_from_parameters of axis-angles and translations [3,1,3].
ReferenceFn transformation_ref(bool invert) {
  return [invert](const Inputs& in) {
    Values y;
    for (size_t n = 0; n < 3; ++n) {
      const Mat4 M = transform_ref(&in[0][n * 3], &in[1][n * 3], invert);
      y.insert(y.end(), M.begin(), M.end());
    }
    return y;
  };
}

std::vector<OpCase> geometry_cases() {
  const int64_t H = 3, W = 5;
  const Shape mats = {2, 4, 4}, vecs = {3, 1, 3};
  std::vector<OpCase> cases = {
      make_case("backproject", "backproject",
                [](Graph& g, const Ins& in) { return backproject(in[0], around(g, in[1], kIdentity, "inv_K0")); },
                {{{2, 1, 5, 9}, 0.5, 3}, {mats, -0.2, 0.2}},
                [](const Inputs& in) {
                  // depth * inv_K[:3,:3] (u, v, 1), then 1: [N, 4, H*W].
                  const size_t P = 45, W = 9;
                  Values y(2 * 4 * P);
                  for (size_t n = 0; n < 2; ++n)
                    for (size_t p = 0; p < P; ++p) {
                      const double uv1[3] = {double(p % W), double(p / W), 1.0};
                      for (size_t r = 0; r < 3; ++r) {
                        double s = 0;
                        for (size_t k = 0; k < 3; ++k) s += (in[1][n * 16 + r * 4 + k] + kIdentity[r * 4 + k]) * uv1[k];
                        y[(n * 4 + r) * P + p] = in[0][n * P + p] * s;
                      }
                      y[(n * 4 + 3) * P + p] = 1.0;
                    }
                  return y;
                }),
      make_case("project", "project",
                [H, W](Graph& g, const Ins& in) {
                  Projection pr = project_with_depth(lift_points(g, in[0]), around(g, in[1], kIntrinsics, "K0"),
                                                     around(g, in[2], kIdentity, "T0"), H, W);
                  // Both outputs feed the result, so both gradients are checked.
                  return add(reshape(pr.coords, {2, H * W * 2}),
                             reshape(broadcast_to(pr.depth, {2, 2, H, W}), {2, H * W * 2}));
                },
                {{{2, 4, H * W}, -1, 1}, {mats, -0.2, 0.2}, {mats, -0.2, 0.2}},
                [H, W](const Inputs& in) {
                  // x = (K T)[:3,:] X gives the pixel (x0, x1) / (x2 + 1e-7);
                  // (T X)_z the depth, broadcast over the two halves.
                  const size_t P = static_cast<size_t>(H * W);
                  Values y(2 * 2 * P, 0.0);
                  for (size_t n = 0; n < 2; ++n) {
                    double K[16], T[16], M[16] = {};
                    for (size_t i = 0; i < 16; ++i) {
                      K[i] = in[1][n * 16 + i] + kIntrinsics[i];
                      T[i] = in[2][n * 16 + i] + kIdentity[i];
                    }
                    for (size_t i = 0; i < 4; ++i)
                      for (size_t j = 0; j < 4; ++j)
                        for (size_t k = 0; k < 4; ++k) M[i * 4 + j] += K[i * 4 + k] * T[k * 4 + j];
                    for (size_t p = 0; p < P; ++p) {
                      double X[4], x[3];
                      for (size_t c = 0; c < 4; ++c) X[c] = in[0][(n * 4 + c) * P + p] + (c == 2 ? 3.0 : 0.0);
                      X[3] += 1.0;
                      for (size_t r = 0; r < 3; ++r)
                        x[r] = M[r * 4] * X[0] + M[r * 4 + 1] * X[1] + M[r * 4 + 2] * X[2] + M[r * 4 + 3] * X[3];
                      const double z = T[8] * X[0] + T[9] * X[1] + T[10] * X[2] + T[11] * X[3];
                      for (size_t j = 0; j < 2; ++j) y[n * 2 * P + p * 2 + j] += x[j] / (x[2] + 1e-7);
                      for (size_t half = 0; half < 2; ++half) y[n * 2 * P + half * P + p] += z;
                    }
                  }
                  return y;
                }),
      make_case("axisangle_to_rotation", "axisangle_to_rotation",
                [](Graph&, const Ins& in) { return axisangle_to_rotation(in[0]); }, {{vecs, -1.5, 1.5}},
                [](const Inputs& in) {
                  Values y;
                  for (size_t n = 0; n < 3; ++n) {
                    const Mat4 R = rodrigues_ref(in[0][n * 3], in[0][n * 3 + 1], in[0][n * 3 + 2]);
                    y.insert(y.end(), R.begin(), R.end());
                  }
                  return y;
                }),
      make_case("transformation_from_parameters", "transformation_from_parameters",
                [](Graph&, const Ins& in) { return transformation_from_parameters(in[0], in[1], false); },
                {{vecs, -1, 1}, {vecs, -2, 2}}, transformation_ref(false)),
      make_case("transformation_from_parameters_inverted", "transformation_from_parameters",
                [](Graph&, const Ins& in) { return transformation_from_parameters(in[0], in[1], true); },
                {{vecs, -1, 1}, {vecs, -2, 2}}, transformation_ref(true)),
      make_case("mat4_mul", "mat4_mul", [](Graph&, const Ins& in) { return mat4_mul(in[0], in[1], true, false); },
                {{{3, 4, 4}, -1, 1}, {{3, 4, 4}, -1, 1}},
                [](const Inputs& in) {
                  Values y(48, 0.0);
                  for (size_t n = 0; n < 3; ++n)
                    for (size_t i = 0; i < 4; ++i)
                      for (size_t j = 0; j < 4; ++j)
                        for (size_t k = 0; k < 4; ++k) y[n * 16 + i * 4 + j] += in[0][n * 16 + k * 4 + i] * in[1][n * 16 + k * 4 + j];
                  return y;
                }),
      make_case("rigid_inverse", "rigid_inverse", [](Graph&, const Ins& in) { return rigid_inverse(in[0]); },
                {{{3, 4, 4}, -1, 1}},
                [](const Inputs& in) {
                  // [R t; 0 1]^-1 = [R^T  -R^T t; 0 1], whatever the input's last row.
                  Values y(48, 0.0);
                  for (size_t n = 0; n < 3; ++n) {
                    const double* m = &in[0][n * 16];
                    double* o = &y[n * 16];
                    for (size_t i = 0; i < 3; ++i) {
                      for (size_t j = 0; j < 3; ++j) {
                        o[i * 4 + j] = m[j * 4 + i];
                        o[i * 4 + 3] -= m[j * 4 + i] * m[j * 4 + 3];
                      }
                    }
                    o[15] = 1;
                  }
                  return y;
                }),
      make_case("bilinear_sample", "bilinear_sample", [](Graph&, const Ins& in) { return bilinear_sample(in[0], in[1]); },
                {{{2, 3, 5, 8}, -1, 1}, {{2, 6, 7, 2}, -2, 9}},
                [](const Inputs& in) { return bilinear_sample_ref(in[0], {2, 3, 5, 8}, in[1], {2, 6, 7, 2}); }),
      make_case("bilinear_sample_banded", "bilinear_sample",
                [](Graph& g, const Ins& in) { return g.apply1("bilinear_sample", {in[0], in[1]}, {{"bands", int64_t{3}}}); },
                {{{2, 2, 5, 8}, -1, 1}, {{2, 6, 7, 2}, -2, 9}},
                [](const Inputs& in) { return bilinear_sample_ref(in[0], {2, 2, 5, 8}, in[1], {2, 6, 7, 2}); }),
      not_differentiable(make_case(
          "inside_image_mask", "inside_image_mask",
          [](Graph&, const Ins& in) { return inside_image_mask(in[0], 4, 6, in[1]); },
          {{{2, 3, 5, 2}, -2, 8}, {{2, 1, 3, 5}, -1, 2}},
          [](const Inputs& in) {
            Values m(30);
            for (size_t i = 0; i < 30; ++i) {
              const double u = in[0][2 * i], v = in[0][2 * i + 1];
              m[i] = u >= 0 && u <= 5 && v >= 0 && v <= 3 && in[1][i] > 0 ? 1.0 : 0.0;
            }
            return m;
          })),
  };
  set_perf_inputs(cases, "bilinear_sample", {{{4, 3, 128, 160}, -1, 1}, {{4, 128, 160, 2}, -2, 170}});
  return cases;
}

std::vector<OpCase> loss_cases() {
  const Shape s = {2, 3, 5, 7};
  const int planes = 6, h = 5, w = 7;
  std::vector<OpCase> cases = {
      make_case("ssim", "ssim", [](Graph&, const Ins& in) { return ssim(in[0], in[1]); }, {{s, 0, 1}, {s, 0, 1}},
                [=](const Inputs& in) { return ssim_ref(in[0], in[1], planes, h, w); }),
      make_case("photometric_error", "photometric_error",
                [](Graph&, const Ins& in) { return photometric_error(in[0], in[1], 0.85); }, {{s, 0, 1}, {s, 0, 1}},
                [=](const Inputs& in) {
                  // 0.85 mean_c SSIM map + 0.15 mean_c |pred - target| -> [N,1,H,W].
                  const Values map = ssim_ref(in[0], in[1], planes, h, w);
                  const size_t P = static_cast<size_t>(h * w), C = 3;
                  Values y(2 * P, 0.0);
                  for (size_t n = 0; n < 2; ++n)
                    for (size_t c = 0; c < C; ++c)
                      for (size_t p = 0; p < P; ++p) {
                        const size_t i = (n * C + c) * P + p;
                        y[n * P + p] += (0.85 * map[i] + 0.15 * std::fabs(in[0][i] - in[1][i])) / C;
                      }
                  return y;
                }),
      make_case("automask_min", "automask_min",
                [](Graph&, const Ins& in) { return min_reprojection(in[0], in[1]).min; },
                {{{2, 2, 3, 5}, 0, 1}, {{2, 3, 3, 5}, 0, 1}}),
      make_case("automask_min_noiseless", "automask_min",
                [](Graph&, const Ins& in) {
                  AutomaskOptions opts;
                  opts.noise_std = 0;
                  return min_reprojection(in[0], in[1], opts).min;
                },
                {{{2, 2, 3, 5}, 0, 1}, {{2, 3, 3, 5}, 0, 1}},
                [](const Inputs& in) {
                  // The smallest of the 2 identity and 3 reprojection terms per pixel.
                  Values y(30, INFINITY);
                  for (size_t n = 0; n < 2; ++n)
                    for (size_t p = 0; p < 15; ++p) {
                      for (size_t c = 0; c < 2; ++c) y[n * 15 + p] = std::min(y[n * 15 + p], in[0][(n * 2 + c) * 15 + p]);
                      for (size_t c = 0; c < 3; ++c) y[n * 15 + p] = std::min(y[n * 15 + p], in[1][(n * 3 + c) * 15 + p]);
                    }
                  return y;
                }),
      make_case("edge_aware_smoothness", "smoothness_map",
                [](Graph&, const Ins& in) { return edge_aware_smoothness(in[0], in[1]); },
                {{{2, 1, 5, 7}, 0.01, 1}, {{2, 3, 5, 7}, 0, 1}},
                [](const Inputs& in) { return Values{smoothness_ref(in[0], in[1], 2, 3, 5, 7)}; }),
      make_case("depth_consistency_map", "depth_consistency_map",
                [](Graph& g, const Ins& in) {
                  Values mask(30);
                  for (size_t i = 0; i < mask.size(); ++i) mask[i] = i % 3 ? 1.0 : 0.0;
                  return depth_consistency_map(in[0], in[1], g.constant("mask", {2, 1, 3, 5}, mask));
                },
                {{{2, 1, 3, 5}, 0.5, 3}, {{2, 1, 3, 5}, 0.5, 3}},
                [](const Inputs& in) {
                  Values y(30);
                  for (size_t i = 0; i < y.size(); ++i)
                    y[i] = i % 3 ? std::fabs(in[0][i] - in[1][i]) / (in[0][i] + in[1][i]) : 0.0;
                  return y;
                }),
  };
  // SSIM's ratio of float sums of squares: a few ulps of its operands.
  cases[0].reference_rtol = 2e-5;
  const Shape images = {4, 3, 128, 160};
  set_perf_inputs(cases, "ssim", {{images, 0, 1}, {images, 0, 1}});
  set_perf_inputs(cases, "photometric_error", {{images, 0, 1}, {images, 0, 1}});
  return cases;
}

std::vector<OpCase> attention_cases() {
  const RelPosGeometry geo = {3, 3, 5, 4, 7, 6};
  return {make_case(
      "rel_pos_logits", "rel_pos_logits",
      [geo](Graph&, const Ins& in) { return rel_pos_logits(in[0], in[1], in[2], geo.H, geo.W); },
      {{{geo.B, geo.H * geo.W, geo.dk}, -1, 1}, {{2 * geo.Hm - 1, geo.dk}, -1, 1}, {{2 * geo.Wm - 1, geo.dk}, -1, 1}},
      [geo](const Inputs& in) { return ref_rel(in[0], in[1], in[2], geo); })};
}

// Optimizer updates write their parameter in place and have no output: the
// case's result is the parameter after one step, its initial value drawn
// from a seed that the reference draws again.
constexpr int64_t kParamSize = 67;
Values initial_param() { return Init::uniform(-1, 1, 21).materialise(kParamSize); }

std::vector<OpCase> optimizer_cases() {
  const std::vector<double> adam_hyper = {0.01, 0.9, 0.999, 1e-8, 0.1, 0.001, 0.01};
  const std::vector<double> sgd_hyper = {0.05, 0.9, 0.01};
  OpCase adam = make_case(
      "adam", "adam",
      [adam_hyper](Graph& g, const Ins& in) {
        Tensor p = g.param("p", {kParamSize}, Init::uniform(-1, 1, 21));
        Tensor m = g.state("m", {kParamSize}, Init::zeros()), v = g.state("v", {kParamSize}, Init::zeros());
        adam_update(p, in[0], m, v, g.constant("hyper", {kAdamHyperSize}, adam_hyper));
        return p;
      },
      {{{kParamSize}, -1, 1}},
      [adam_hyper](const Inputs& in) {
        // torch.optim.Adam from zero moments, weight decay added to the
        // gradient, bias corrections 1 - b^t from the hyper-parameters.
        const double lr = adam_hyper[0], b1 = adam_hyper[1], b2 = adam_hyper[2], eps = adam_hyper[3];
        const double c1 = adam_hyper[4], c2 = adam_hyper[5], wd = adam_hyper[6];
        Values p = initial_param();
        for (size_t i = 0; i < p.size(); ++i) {
          const double gr = in[0][i] + wd * p[i], m = (1 - b1) * gr, v = (1 - b2) * gr * gr;
          p[i] -= (lr / c1) * m / (std::sqrt(v) / std::sqrt(c2) + eps);
        }
        return p;
      });
  OpCase sgd = make_case(
      "sgd_momentum", "sgd_momentum",
      [sgd_hyper](Graph& g, const Ins& in) {
        Tensor p = g.param("p", {kParamSize}, Init::uniform(-1, 1, 21));
        Tensor buf = g.state("momentum", {kParamSize}, Init::zeros());
        sgd_momentum_update(p, in[0], buf, g.constant("hyper", {kSgdHyperSize}, sgd_hyper));
        return p;
      },
      {{{kParamSize}, -1, 1}},
      [sgd_hyper](const Inputs& in) {
        // From a zero buffer the first step's momentum is the decayed gradient.
        const double lr = sgd_hyper[0], wd = sgd_hyper[2];
        Values p = initial_param();
        for (size_t i = 0; i < p.size(); ++i) p[i] -= lr * (in[0][i] + wd * p[i]);
        return p;
      });
  return {not_differentiable(adam), not_differentiable(sgd)};
}

}  // namespace

void PrintTo(const OpCase& c, std::ostream* os) { *os << c.name << " (op " << c.op << ")"; }

const std::vector<OpCase>& op_cases() {
  static const std::vector<OpCase> cases = [] {
    std::vector<OpCase> all;
    for (auto family : {unary_cases, binary_cases, reduce_cases, shape_cases, matmul_cases, activation_cases,
                        conv_cases, pool_resample_cases, norm_cases, geometry_cases, loss_cases, attention_cases,
                        optimizer_cases}) {
      std::vector<OpCase> some = family();
      all.insert(all.end(), some.begin(), some.end());
    }
    return all;
  }();
  return cases;
}

}  // namespace clg::test
