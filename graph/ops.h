#pragma once
// The builder API: maths on graph tensors. Each function adds a node through
// Graph::apply; the op behind it is defined in graph/ops/<family>.cpp.
#include <vector>

#include "graph/graph.h"

namespace clg {

// --- elementwise (graph/ops/elementwise.cpp) -------------------------------
// Binary ops broadcast NumPy-style (trailing dimensions aligned, size-1 axes
// stretched), so an NCHW tensor combines with [C,1,1], [1,C,1,1] or a scalar.
Tensor add(Tensor a, Tensor b);
// The sum of same-shape tensors, added left to right (each with the next) as
// a chain of add() would, with up to four read in one pass: gradient
// accumulation.
Tensor sum_of(const std::vector<Tensor>& parts);
Tensor sub(Tensor a, Tensor b);
Tensor mul(Tensor a, Tensor b);
Tensor div(Tensor a, Tensor b);
Tensor maximum(Tensor a, Tensor b);
Tensor minimum(Tensor a, Tensor b);
Tensor add_scalar(Tensor x, double s);
Tensor mul_scalar(Tensor x, double s);
Tensor rsub_scalar(Tensor x, double s);  // s - x
Tensor pow_scalar(Tensor x, double p);  // integer p uses pown (negative bases allowed)
Tensor reciprocal(Tensor x);
Tensor neg(Tensor x);
Tensor exp(Tensor x);
Tensor log(Tensor x);
Tensor abs(Tensor x);
Tensor sqrt(Tensor x);
Tensor square(Tensor x);
Tensor clamp(Tensor x, double lo, double hi);
Tensor relu(Tensor x);
Tensor sigmoid(Tensor x);
Tensor tanh(Tensor x);
Tensor elu(Tensor x, double alpha = 1.0);
Tensor softplus(Tensor x);
// Not differentiable: 1 where the predicate holds, else 0.
Tensor equal(Tensor a, Tensor b);
Tensor sign(Tensor x);
Tensor copy(Tensor x);
Tensor detach(Tensor x);  // the same values; no gradient flows through
Tensor full(Graph& g, const Shape& shape, double value, DType dtype);
Tensor zeros_like(Tensor x);
Tensor ones_like(Tensor x);

inline Tensor operator+(Tensor a, Tensor b) { return add(a, b); }
inline Tensor operator-(Tensor a, Tensor b) { return sub(a, b); }
inline Tensor operator*(Tensor a, Tensor b) { return mul(a, b); }
inline Tensor operator/(Tensor a, Tensor b) { return div(a, b); }
inline Tensor operator-(Tensor a) { return neg(a); }
inline Tensor operator+(Tensor a, double s) { return add_scalar(a, s); }
inline Tensor operator+(double s, Tensor a) { return add_scalar(a, s); }
inline Tensor operator-(Tensor a, double s) { return add_scalar(a, -s); }
inline Tensor operator-(double s, Tensor a) { return rsub_scalar(a, s); }
inline Tensor operator*(Tensor a, double s) { return mul_scalar(a, s); }
inline Tensor operator*(double s, Tensor a) { return mul_scalar(a, s); }
inline Tensor operator/(Tensor a, double s) { return mul_scalar(a, 1.0 / s); }

// The shape both operands broadcast to; throws GraphError naming `what`.
Shape broadcast_shapes(const Shape& a, const Shape& b, const std::string& what);

// --- reductions (graph/ops/reduce.cpp) -------------------------------------
// Axes may be negative; an empty list reduces over every axis.
Tensor sum(Tensor x, std::vector<int> axes = {}, bool keepdims = false);
Tensor mean(Tensor x, std::vector<int> axes = {}, bool keepdims = false);
Tensor max(Tensor x, std::vector<int> axes = {}, bool keepdims = false);
Tensor min(Tensor x, std::vector<int> axes = {}, bool keepdims = false);
// Sums x down to `shape` (the inverse of broadcasting): gradients of broadcasts.
Tensor sum_to(Tensor x, const Shape& shape);
Tensor broadcast_to(Tensor x, const Shape& shape);

// --- shape ops (graph/ops/shape.cpp) ---------------------------------------
Tensor reshape(Tensor x, Shape shape);  // one entry may be -1
Tensor transpose(Tensor x, std::vector<int> perm);
Tensor transpose(Tensor x, int axis_a, int axis_b);
Tensor slice(Tensor x, int axis, int64_t start, int64_t end);  // [start, end), negative from the end
Tensor concat(const std::vector<Tensor>& xs, int axis);

// --- matrix products (graph/ops/matmul.cpp) --------------------------------
// a [..., M, K] times b [..., K, N] (or b [K, N] shared by the batch).
Tensor matmul(Tensor a, Tensor b);
// PyTorch's nn.Linear: x [..., in], weight [out, in], optional bias [out].
Tensor linear(Tensor x, Tensor weight, Tensor bias = {});

}  // namespace clg
