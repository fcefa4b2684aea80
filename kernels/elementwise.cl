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

// Decomposes a flat output index over up to 8 dimensions and returns the
// offsets into two broadcast operands (stride 0 along stretched axes).
CLG_INLINE void broadcast_offsets(int i, const int rank, const int8 dims, const int8 sa, const int8 sb, int* oa,
                                  int* ob) {
  const int d[8] = {dims.s0, dims.s1, dims.s2, dims.s3, dims.s4, dims.s5, dims.s6, dims.s7};
  const int ea[8] = {sa.s0, sa.s1, sa.s2, sa.s3, sa.s4, sa.s5, sa.s6, sa.s7};
  const int eb[8] = {sb.s0, sb.s1, sb.s2, sb.s3, sb.s4, sb.s5, sb.s6, sb.s7};
  int a = 0, b = 0;
  for (int k = rank - 1; k >= 0; --k) {
    const int c = i % d[k];
    i /= d[k];
    a += c * ea[k];
    b += c * eb[k];
  }
  *oa = a;
  *ob = b;
}

#define DEFINE_BINARY(name, expr)                                                                  \
  __kernel void binary_##name(const int n, __global const real* restrict A_,                      \
                              __global const real* restrict B_, __global real* restrict Y_,       \
                              const real p0, const real p1) {                                     \
    const int i = flat_global_id();                                                                \
    if (i < n) {                                                                                   \
      const real a = A_[i], b = B_[i];                                                             \
      Y_[i] = (expr);                                                                              \
    }                                                                                              \
  }                                                                                                \
  __kernel void bcast_##name(const int n, const int rank, const int8 dims, const int8 sa,          \
                             const int8 sb, __global const real* restrict A_,                      \
                             __global const real* restrict B_, __global real* restrict Y_,         \
                             const real p0, const real p1) {                                       \
    const int i = flat_global_id();                                                                \
    if (i < n) {                                                                                   \
      int oa, ob;                                                                                  \
      broadcast_offsets(i, rank, dims, sa, sb, &oa, &ob);                                          \
      const real a = A_[oa], b = B_[ob];                                                           \
      Y_[i] = (expr);                                                                              \
    }                                                                                              \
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

__kernel void fill(const int n, __global real* restrict Y_, const real value) {
  const int i = flat_global_id();
  if (i < n) Y_[i] = value;
}
