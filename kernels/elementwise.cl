// Elementwise maths. Each op is one expression stamped into a contiguous
// kernel and a broadcasting kernel by the macros below, all in one program:
// on PoCL (which generates a kernel's code at its first launch) it builds in
// 0.35 s and loads from PoCL's cache in 0.05 s, against 3.7 s and 0.76 s for
// 18 one-op programs (docs/performance.md). (With a binary export, as our
// disk cache does, PoCL generates every kernel at once: 15 s.)

#define DEFINE_UNARY(name, expr)                                                              \
  __kernel void unary_##name(const int n, __global const real* restrict X_,                  \
                             __global real* restrict Y_, const real p0, const real p1) {      \
    const int i = flat_global_id();                                                           \
    if (i < n) {                                                                              \
      const real x = X_[i];                                                                   \
      Y_[i] = (expr);                                                                         \
    }                                                                                         \
  }
// Unary: x is the input, p0 and p1 are scalar parameters.
DEFINE_UNARY(neg, -x)
DEFINE_UNARY(exp, exp(x))
DEFINE_UNARY(log, log(x))
DEFINE_UNARY(abs, fabs(x))
DEFINE_UNARY(sqrt, sqrt(x))
DEFINE_UNARY(square, x * x)
DEFINE_UNARY(sign, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)-1 : (real)0))
DEFINE_UNARY(heaviside, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)0 : (real)0.5))
DEFINE_UNARY(clamp, fmin(fmax(x, p0), p1))
DEFINE_UNARY(add_scalar, x + p0)
DEFINE_UNARY(mul_scalar, x * p0)
DEFINE_UNARY(rsub_scalar, p0 - x)
DEFINE_UNARY(reciprocal, (real)1 / x)
DEFINE_UNARY(pown_scalar, pown(x, (int)p0))
DEFINE_UNARY(pow_scalar, pow(x, p0))
DEFINE_UNARY(relu, x > (real)0 ? x : (real)0)
DEFINE_UNARY(sigmoid, (real)1 / ((real)1 + exp(-x)))
DEFINE_UNARY(tanh, tanh(x))
DEFINE_UNARY(elu, x > (real)0 ? x : p0 * (exp(x) - (real)1))
DEFINE_UNARY(softplus, x > (real)20 ? x : log1p(exp(x)))
DEFINE_UNARY(copy, x)
DEFINE_UNARY(detach, x)

#define DEFINE_BINARY(name, expr)                                                                       \
  __kernel void binary_##name(const int n, __global const real* restrict A_,                            \
                              __global const real* restrict B_, __global real* restrict Y_,             \
                              const real p0, const real p1) {                                           \
    const int i = flat_global_id();                                                                     \
    if (i < n) {                                                                                        \
      const real a = A_[i], b = B_[i];                                                                  \
      Y_[i] = (expr);                                                                                   \
    }                                                                                                   \
  }                                                                                                     \
  __kernel void bcast_##name(const int rows, const int inner, const int chunk, const int rank,          \
                             const int8 dims, const int8 sa, const int8 sb, const int ia, const int ib, \
                             __global const real* restrict A_, __global const real* restrict B_,        \
                             __global real* restrict Y_, const real p0, const real p1) {                \
    int row, x0, x1, oa, ob;                                                                            \
    if (!broadcast_row(rows, inner, chunk, rank, dims, sa, sb, &row, &x0, &x1, &oa, &ob)) return;       \
    __global const real* restrict pa = A_ + oa;                                                         \
    __global const real* restrict pb = B_ + ob;                                                         \
    __global real* restrict y = Y_ + (size_t)row * inner;                                               \
    /* One loop per stride pattern along the row, each one LLVM vectorises. */                          \
    if (ia && ib) {                                                                                     \
      for (int x = x0; x < x1; ++x) {                                                                   \
        const real a = pa[x], b = pb[x];                                                                \
        y[x] = (expr);                                                                                  \
      }                                                                                                 \
    } else if (ia) {                                                                                    \
      const real b = pb[0];                                                                             \
      for (int x = x0; x < x1; ++x) {                                                                   \
        const real a = pa[x];                                                                           \
        y[x] = (expr);                                                                                  \
      }                                                                                                 \
    } else if (ib) {                                                                                    \
      const real a = pa[0];                                                                             \
      for (int x = x0; x < x1; ++x) {                                                                   \
        const real b = pb[x];                                                                           \
        y[x] = (expr);                                                                                  \
      }                                                                                                 \
    } else {                                                                                            \
      const real a = pa[0], b = pb[0];                                                                  \
      for (int x = x0; x < x1; ++x) y[x] = (expr);                                                      \
    }                                                                                                   \
  }

// Binary: a and b are the operands (for the *_grad ops, a is the forward
// input or output and b the incoming gradient).
DEFINE_BINARY(add, a + b)
DEFINE_BINARY(sub, a - b)
DEFINE_BINARY(mul, a * b)
DEFINE_BINARY(div, a / b)
DEFINE_BINARY(maximum, (isnan(a) || a > b) ? a : b)
DEFINE_BINARY(minimum, (isnan(a) || a < b) ? a : b)
DEFINE_BINARY(equal, (a == b) ? (real)1 : (real)0)
DEFINE_BINARY(relu_grad, a > (real)0 ? b : (real)0)
DEFINE_BINARY(clamp_grad, (a >= p0 && a <= p1) ? b : (real)0)
DEFINE_BINARY(abs_grad, (a > (real)0) ? b : ((a < (real)0) ? -b : (real)0))
DEFINE_BINARY(sqrt_grad, (real)0.5 * b / a)
DEFINE_BINARY(square_grad, (real)2 * a * b)
DEFINE_BINARY(reciprocal_grad, -b * a * a)
DEFINE_BINARY(pown_grad, p0 * pown(a, (int)p0 - 1) * b)
DEFINE_BINARY(pow_grad, p0 * pow(a, p0 - (real)1) * b)
DEFINE_BINARY(sigmoid_grad, b * a * ((real)1 - a))
DEFINE_BINARY(tanh_grad, b * ((real)1 - a * a))
DEFINE_BINARY(elu_grad, a > (real)0 ? b : b * p0 * exp(a))
DEFINE_BINARY(softplus_grad, a > (real)20 ? b : b / ((real)1 + exp(-a)))

// Gradient accumulation (graph/autodiff.cpp): the sum of 3 or 4 tensors of
// one shape in one pass, added left to right as a chain of adds would (the
// same rounding), reading each once.
__kernel void sum3(const int n, __global const real* restrict A_, __global const real* restrict B_,
                   __global const real* restrict C_, __global real* restrict Y_) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = (A_[i] + B_[i]) + C_[i];
}
__kernel void sum4(const int n, __global const real* restrict A_, __global const real* restrict B_,
                   __global const real* restrict C_, __global const real* restrict D_, __global real* restrict Y_) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = ((A_[i] + B_[i]) + C_[i]) + D_[i];
}

__kernel void fill(const int n, __global real* restrict Y_, const real value) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = value;
}
