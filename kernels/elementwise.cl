// Elementwise maths. Each op is one expression; the macros below stamp out a
// contiguous kernel and a broadcasting kernel per op, so the whole family is
// one program (one build) however many ops it has.

// Unary: x is the input, p0 and p1 are scalar parameters.
#define UNARY_OPS(X)                                                   \
  X(neg, -x)                                                           \
  X(exp, exp(x))                                                       \
  X(log, log(x))                                                       \
  X(abs, fabs(x))                                                      \
  X(sqrt, sqrt(x))                                                     \
  X(square, x * x)                                                     \
  X(sign, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)-1 : (real)0)) \
  X(heaviside, (x > (real)0) ? (real)1 : ((x < (real)0) ? (real)0 : (real)0.5)) \
  X(clamp, fmin(fmax(x, p0), p1))                                      \
  X(add_scalar, x + p0)                                                \
  X(mul_scalar, x * p0)                                                \
  X(rsub_scalar, p0 - x)                                               \
  X(pow_scalar, pow(x, p0))                                            \
  X(relu, x > (real)0 ? x : (real)0)                                   \
  X(sigmoid, (real)1 / ((real)1 + exp(-x)))                            \
  X(tanh, tanh(x))                                                     \
  X(elu, x > (real)0 ? x : p0 * (exp(x) - (real)1))                    \
  X(softplus, x > (real)20 ? x : log1p(exp(x)))                        \
  X(copy, x)

// Binary: a and b are the operands (for the *_grad ops, a is the forward
// input or output and b the incoming gradient).
#define BINARY_OPS(X)                                                  \
  X(add, a + b)                                                        \
  X(sub, a - b)                                                        \
  X(mul, a * b)                                                        \
  X(div, a / b)                                                        \
  X(maximum, (isnan(a) || a > b) ? a : b)                              \
  X(minimum, (isnan(a) || a < b) ? a : b)                              \
  X(equal, (a == b) ? (real)1 : (real)0)                               \
  X(relu_grad, a > (real)0 ? b : (real)0)                              \
  X(clamp_grad, (a >= p0 && a <= p1) ? b : (real)0)                    \
  X(abs_grad, (a > (real)0) ? b : ((a < (real)0) ? -b : (real)0))      \
  X(sqrt_grad, (real)0.5 * b / a)                                      \
  X(square_grad, (real)2 * a * b)                                      \
  X(pow_grad, p0 * pow(a, p0 - (real)1) * b)                           \
  X(sigmoid_grad, b * a * ((real)1 - a))                               \
  X(tanh_grad, b * ((real)1 - a * a))                                  \
  X(elu_grad, a > (real)0 ? b : b * p0 * exp(a))                       \
  X(softplus_grad, a > (real)20 ? b : b / ((real)1 + exp(-a)))

#define DEFINE_UNARY(name, expr)                                                              \
  __kernel void unary_##name(const int n, __global const real* restrict X_,                  \
                             __global real* restrict Y_, const real p0, const real p1) {      \
    const int i = get_global_id(0);                                                           \
    if (i < n) {                                                                              \
      const real x = X_[i];                                                                   \
      Y_[i] = (expr);                                                                         \
    }                                                                                         \
  }
UNARY_OPS(DEFINE_UNARY)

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
BINARY_OPS(DEFINE_BINARY)

__kernel void fill(const int n, __global real* restrict Y_, const real value) {
  const int i = get_global_id(0);
  if (i < n) Y_[i] = value;
}
