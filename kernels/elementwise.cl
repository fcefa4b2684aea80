// Elementwise maths. Each op is one expression stamped into a contiguous
// kernel and a broadcasting kernel by the macros below. The host builds one
// small program per op (-DOP_<name>): a single program with every op took
// PoCL over 15 s to build, while per-op programs build in a fraction of a
// second each and in parallel.

#define DEFINE_UNARY(name, expr)                                                              \
  __kernel void unary_##name(const int n, __global const real* restrict X_,                  \
                             __global real* restrict Y_, const real p0, const real p1) {      \
    const int i = get_global_id(0);                                                           \
    if (i < n) {                                                                              \
      const real x = X_[i];                                                                   \
      Y_[i] = (expr);                                                                         \
    }                                                                                         \
  }
// Unary: x is the input, p0 and p1 are scalar parameters.
#ifdef OP_neg
DEFINE_UNARY(neg, -x)
#endif
#ifdef OP_exp
DEFINE_UNARY(exp, exp(x))
#endif
#ifdef OP_log
DEFINE_UNARY(log, log(x))
#endif
#ifdef OP_abs
DEFINE_UNARY(abs, fabs(x))
#endif
#ifdef OP_sqrt
DEFINE_UNARY(sqrt, sqrt(x))
#endif
#ifdef OP_square
DEFINE_UNARY(square, x * x)
#endif
#ifdef OP_sign
DEFINE_UNARY(sign, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)-1 : (real)0))
#endif
#ifdef OP_heaviside
DEFINE_UNARY(heaviside, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)0 : (real)0.5))
#endif
#ifdef OP_clamp
DEFINE_UNARY(clamp, fmin(fmax(x, p0), p1))
#endif
#ifdef OP_add_scalar
DEFINE_UNARY(add_scalar, x + p0)
#endif
#ifdef OP_mul_scalar
DEFINE_UNARY(mul_scalar, x * p0)
#endif
#ifdef OP_rsub_scalar
DEFINE_UNARY(rsub_scalar, p0 - x)
#endif
#ifdef OP_reciprocal
DEFINE_UNARY(reciprocal, (real)1 / x)
#endif
#ifdef OP_pown_scalar
DEFINE_UNARY(pown_scalar, pown(x, (int)p0))
#endif
#ifdef OP_pow_scalar
DEFINE_UNARY(pow_scalar, pow(x, p0))
#endif
#ifdef OP_relu
DEFINE_UNARY(relu, x > (real)0 ? x : (real)0)
#endif
#ifdef OP_sigmoid
DEFINE_UNARY(sigmoid, (real)1 / ((real)1 + exp(-x)))
#endif
#ifdef OP_tanh
DEFINE_UNARY(tanh, tanh(x))
#endif
#ifdef OP_elu
DEFINE_UNARY(elu, x > (real)0 ? x : p0 * (exp(x) - (real)1))
#endif
#ifdef OP_softplus
DEFINE_UNARY(softplus, x > (real)20 ? x : log1p(exp(x)))
#endif
#ifdef OP_copy
DEFINE_UNARY(copy, x)
#endif
#ifdef OP_detach
DEFINE_UNARY(detach, x)
#endif

// Decomposes a flat output index over up to 8 dimensions and returns the
// offsets into two broadcast operands (stride 0 along stretched axes).
inline void broadcast_offsets(int i, const int rank, const int8 dims, const int8 sa, const int8 sb, int* oa,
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
    const int i = get_global_id(0);                                                                \
    if (i < n) {                                                                                   \
      const real a = A_[i], b = B_[i];                                                             \
      Y_[i] = (expr);                                                                              \
    }                                                                                              \
  }                                                                                                \
  __kernel void bcast_##name(const int n, const int rank, const int8 dims, const int8 sa,          \
                             const int8 sb, __global const real* restrict A_,                      \
                             __global const real* restrict B_, __global real* restrict Y_,         \
                             const real p0, const real p1) {                                       \
    const int i = get_global_id(0);                                                                \
    if (i < n) {                                                                                   \
      int oa, ob;                                                                                  \
      broadcast_offsets(i, rank, dims, sa, sb, &oa, &ob);                                          \
      const real a = A_[oa], b = B_[ob];                                                           \
      Y_[i] = (expr);                                                                              \
    }                                                                                              \
  }
// Binary: a and b are the operands (for the *_grad ops, a is the forward
// input or output and b the incoming gradient).
#ifdef OP_add
DEFINE_BINARY(add, a + b)
#endif
#ifdef OP_sub
DEFINE_BINARY(sub, a - b)
#endif
#ifdef OP_mul
DEFINE_BINARY(mul, a * b)
#endif
#ifdef OP_div
DEFINE_BINARY(div, a / b)
#endif
#ifdef OP_maximum
DEFINE_BINARY(maximum, (isnan(a) || a > b) ? a : b)
#endif
#ifdef OP_minimum
DEFINE_BINARY(minimum, (isnan(a) || a < b) ? a : b)
#endif
#ifdef OP_equal
DEFINE_BINARY(equal, (a == b) ? (real)1 : (real)0)
#endif
#ifdef OP_relu_grad
DEFINE_BINARY(relu_grad, a > (real)0 ? b : (real)0)
#endif
#ifdef OP_clamp_grad
DEFINE_BINARY(clamp_grad, (a >= p0 && a <= p1) ? b : (real)0)
#endif
#ifdef OP_abs_grad
DEFINE_BINARY(abs_grad, (a > (real)0) ? b : ((a < (real)0) ? -b : (real)0))
#endif
#ifdef OP_sqrt_grad
DEFINE_BINARY(sqrt_grad, (real)0.5 * b / a)
#endif
#ifdef OP_square_grad
DEFINE_BINARY(square_grad, (real)2 * a * b)
#endif
#ifdef OP_reciprocal_grad
DEFINE_BINARY(reciprocal_grad, -b * a * a)
#endif
#ifdef OP_pown_grad
DEFINE_BINARY(pown_grad, p0 * pown(a, (int)p0 - 1) * b)
#endif
#ifdef OP_pow_grad
DEFINE_BINARY(pow_grad, p0 * pow(a, p0 - (real)1) * b)
#endif
#ifdef OP_sigmoid_grad
DEFINE_BINARY(sigmoid_grad, b * a * ((real)1 - a))
#endif
#ifdef OP_tanh_grad
DEFINE_BINARY(tanh_grad, b * ((real)1 - a * a))
#endif
#ifdef OP_elu_grad
DEFINE_BINARY(elu_grad, a > (real)0 ? b : b * p0 * exp(a))
#endif
#ifdef OP_softplus_grad
DEFINE_BINARY(softplus_grad, a > (real)20 ? b : b / ((real)1 + exp(-a)))
#endif

#ifdef OP_fill
__kernel void fill(const int n, __global real* restrict Y_, const real value) {
  const int i = get_global_id(0);
  if (i < n) Y_[i] = value;
}
#endif
