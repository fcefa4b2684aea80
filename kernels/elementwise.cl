// Elementwise maths. Each op is one expression stamped into a contiguous
// kernel and a broadcasting kernel by the macros below, all in one program:
// on PoCL (which generates a kernel's code at its first launch) it builds in
// 0.35 s and loads from PoCL's cache in 0.05 s, against 3.7 s and 0.76 s for
// 18 one-op programs (docs/performance.md). (With a binary export, as our
// disk cache does, PoCL generates every kernel at once: 15 s.)

// The ops, each one expression: unary ones of x (and the scalar parameters
// p0, p1), binary ones of a and b (for the *_grad ops, a is the forward input
// or output and b the incoming gradient). The host passes an op's position
// in its list as the kernels' last argument (graph/ops/elementwise.cpp reads
// the lists from this file): the stamped kernels ignore it, the _switch
// kernels below switch on it.
#define UNARY_OPS(X)                                                             \
  X(neg, -x)                                                                     \
  X(exp, exp(x))                                                                 \
  X(log, log(x))                                                                 \
  X(abs, fabs(x))                                                                \
  X(sqrt, sqrt(x))                                                               \
  X(square, x * x)                                                               \
  X(sign, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)-1 : (real)0))        \
  X(heaviside, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)0 : (real)0.5))  \
  X(clamp, fmin(fmax(x, p0), p1))                                                \
  X(add_scalar, x + p0)                                                          \
  X(mul_scalar, x * p0)                                                          \
  X(rsub_scalar, p0 - x)                                                         \
  X(reciprocal, (real)1 / x)                                                     \
  X(pown_scalar, pown(x, (int)p0))                                               \
  X(pow_scalar, pow(x, p0))                                                      \
  X(relu, x > (real)0 ? x : (real)0)                                             \
  X(sigmoid, (real)1 / ((real)1 + exp(-x)))                                      \
  X(tanh, tanh(x))                                                               \
  X(elu, x > (real)0 ? x : p0 * (exp(x) - (real)1))                              \
  X(softplus, x > (real)20 ? x : log1p(exp(x)))                                  \
  X(copy, x)                                                                     \
  X(detach, x)

#define BINARY_OPS(X)                                              \
  X(add, a + b)                                                    \
  X(sub, a - b)                                                    \
  X(mul, a * b)                                                    \
  X(div, a / b)                                                    \
  X(maximum, (isnan(a) || a > b) ? a : b)                          \
  X(minimum, (isnan(a) || a < b) ? a : b)                          \
  X(equal, (a == b) ? (real)1 : (real)0)                           \
  X(relu_grad, a > (real)0 ? b : (real)0)                          \
  X(clamp_grad, (a >= p0 && a <= p1) ? b : (real)0)                \
  X(abs_grad, (a > (real)0) ? b : ((a < (real)0) ? -b : (real)0))  \
  X(sqrt_grad, (real)0.5 * b / a)                                  \
  X(square_grad, (real)2 * a * b)                                  \
  X(reciprocal_grad, -b * a * a)                                   \
  X(pown_grad, p0 * pown(a, (int)p0 - 1) * b)                      \
  X(pow_grad, p0 * pow(a, p0 - (real)1) * b)                       \
  X(sigmoid_grad, b * a * ((real)1 - a))                           \
  X(tanh_grad, b * ((real)1 - a * a))                              \
  X(elu_grad, a > (real)0 ? b : b * p0 * exp(a))                   \
  X(softplus_grad, a > (real)20 ? b : b / ((real)1 + exp(-a)))

// Every kernel takes the op last: a stamped kernel and its _switch kernel
// take the same arguments (EmitContext::kernel's generic build).
#define DEFINE_UNARY(name, expr)                                                              \
  __kernel void unary_##name(CLG_PARAMS_unary) {                                              \
    const int i = flat_global_id();                                                           \
    if (i < n) {                                                                              \
      const real x = X_[i];                                                                   \
      Y_[i] = (expr);                                                                         \
    }                                                                                         \
  }

#define DEFINE_BINARY(name, expr)                                                                       \
  __kernel void binary_##name(CLG_PARAMS_binary) {                                                      \
    const int i = flat_global_id();                                                                     \
    if (i < n) {                                                                                        \
      const real a = A_[i], b = B_[i];                                                                  \
      Y_[i] = (expr);                                                                                   \
    }                                                                                                   \
  }                                                                                                     \
  __kernel void bcast_##name(CLG_PARAMS_bcast) {                                                        \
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

UNARY_OPS(DEFINE_UNARY)
BINARY_OPS(DEFINE_BINARY)

// One kernel per kind for all the ops, switching on the op: a cold start's
// first steps run these (one code generation each instead of one per op,
// mostly PoCL's fixed cost per kernel: 0.05-0.15 s) until the stamped
// kernels are compiled. The same expression, so the same bits.
#define UNARY_ENUM(name, expr) UNARY_OP_##name,
#define BINARY_ENUM(name, expr) BINARY_OP_##name,
enum { UNARY_OPS(UNARY_ENUM) };
enum { BINARY_OPS(BINARY_ENUM) };
#undef UNARY_ENUM
#undef BINARY_ENUM

#define UNARY_CASE(name, expr) \
  case UNARY_OP_##name:        \
    return (expr);
#define BINARY_CASE(name, expr) \
  case BINARY_OP_##name:        \
    return (expr);
CLG_INLINE real unary_apply(const int op, const real x, const real p0, const real p1) {
  switch (op) { UNARY_OPS(UNARY_CASE) }
  return (real)0;
}
CLG_INLINE real binary_apply(const int op, const real a, const real b, const real p0, const real p1) {
  switch (op) { BINARY_OPS(BINARY_CASE) }
  return (real)0;
}
#undef UNARY_CASE
#undef BINARY_CASE

__kernel void unary_switch(CLG_PARAMS_unary) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = unary_apply(op, X_[i], p0, p1);
}

__kernel void binary_switch(CLG_PARAMS_binary) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = binary_apply(op, A_[i], B_[i], p0, p1);
}

__kernel void bcast_switch(CLG_PARAMS_bcast) {
  int row, x0, x1, oa, ob;
  if (!broadcast_row(rows, inner, chunk, rank, dims, sa, sb, &row, &x0, &x1, &oa, &ob)) return;
  __global const real* restrict pa = A_ + oa;
  __global const real* restrict pb = B_ + ob;
  __global real* restrict y = Y_ + (size_t)row * inner;
  for (int x = x0; x < x1; ++x) y[x] = binary_apply(op, pa[ia ? x : 0], pb[ib ? x : 0], p0, p1);
}

// Gradient accumulation (graph/autodiff.cpp): the sum of 3 or 4 tensors of
// one shape in one pass, added left to right as a chain of adds would (the
// same rounding), reading each once.
__kernel void sum3(CLG_PARAMS_sum3) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = (A_[i] + B_[i]) + C_[i];
}
__kernel void sum4(CLG_PARAMS_sum4) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = ((A_[i] + B_[i]) + C_[i]) + D_[i];
}

__kernel void fill(CLG_PARAMS_fill) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = value;
}
