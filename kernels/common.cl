// Prepended to every kernel family. Kernels are written over `real` so that
// each builds in single precision (default) and in double (-DCLG_DOUBLE=1) for
// the finite-difference gradient checks.
#ifdef CLG_DOUBLE
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
typedef double real;
typedef double2 real2;
typedef double4 real4;
typedef double8 real8;
typedef double16 real16;
typedef ulong16 mask16;  // shuffle2 masks of real16 (CLG_SHUFFLE2 without clang)
#define REAL_MAX DBL_MAX
#define REAL_EPS DBL_EPSILON
#else
typedef float real;
typedef float2 real2;
typedef float4 real4;
typedef float8 real8;
typedef float16 real16;
typedef uint16 mask16;
#define REAL_MAX FLT_MAX
#define REAL_EPS FLT_EPSILON
#endif

// Kernel helpers are inlined whatever LLVM's cost estimate says: PoCL
// vectorises a kernel across its work-items only where no call is left in
// it, and a helper over the inliner's threshold (ssim_stats, gauss_noise)
// had kept its callers scalar (POCL_VECTORIZER_REMARKS=1: "not inlined ...
// too costly", then "call instruction cannot be vectorized").
#define CLG_INLINE inline __attribute__((always_inline))

// A two-input shuffle of real16 vectors by constant lane indices (0-15 the
// first, 16-31 the second). Clang's __builtin_shufflevector becomes one
// vpermt2ps; PoCL 3.1's shuffle2 with the same constant mask went element
// by element: a 16 x 16 register transpose of 64 of them took twice as
// long as its element-by-element loop (the conv weight repack, 0.9-2.2
// against 0.3-0.8 ms).
#if defined(__clang__)
#define CLG_SHUFFLE2(a, b, ...) __builtin_shufflevector(a, b, __VA_ARGS__)
#else
#define CLG_SHUFFLE2(a, b, ...) shuffle2(a, b, (mask16)(__VA_ARGS__))
#endif

// The flat index of a work-item launched by launch_flat (graph/ops/launch.h),
// which folds a long axis into dimensions 0 and 1: PoCL generates a second
// copy of a kernel's code for launches 65535 or more work-items wide, so no
// dimension is. Dimension 2 is the kernel's own (an image, a plane).
CLG_INLINE int flat_global_id(void) { return (int)(get_global_id(1) * get_global_size(0) + get_global_id(0)); }
// The same for work-groups: the flat index of this work-group.
CLG_INLINE int flat_group_id(void) { return (int)(get_group_id(1) * get_num_groups(0) + get_group_id(0)); }

// Stores lanes [lo, hi) of v to p[lo], ..., p[hi - 1] (0 <= lo <= hi <= 16),
// leaving the memory of the other lanes untouched, which may belong to
// another work-item or lie outside the buffer. With AVX-512 that is one
// masked store (PoCL's CPU devices compile with the host's features; the
// builds of a kernel that calls this take partial_store_options(),
// graph/ops/launch.h, so that tests can turn it off).
CLG_INLINE void store16_lanes(const real16 v, __global real* p, const int lo, const int hi) {
#if defined(__AVX512F__) && !defined(CLG_LANE_BY_LANE_STORES)
  const uint m = ((1u << hi) - 1u) & ~((1u << lo) - 1u);
#ifdef CLG_DOUBLE
  __builtin_ia32_storeupd512_mask((__global void*)p, v.lo, (uchar)m);
  __builtin_ia32_storeupd512_mask((__global void*)(p + 8), v.hi, (uchar)(m >> 8));
#else
  __builtin_ia32_storeups512_mask((__global void*)p, v, (ushort)m);
#endif
#else
  real t[16];
  vstore16(v, 0, t);
  for (int l = lo; l < hi; ++l) p[l] = t[l];
#endif
}

// v in the lanes whose bit of m is set, zero in the others.
CLG_INLINE real16 lanes_in_mask(const real16 v, const uint m) {
#ifdef CLG_DOUBLE
  const ulong16 bit = (ulong16)(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768);
  return select((real16)0, v, ((ulong16)m & bit) != (ulong16)0);
#else
  const uint16 bit = (uint16)(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, 16384, 32768);
  return select((real16)0, v, ((uint16)m & bit) != (uint16)0);
#endif
}

// fma(a, b, c) in the lanes whose bit of m is set, c in the others: one
// merge-masked FMA where PoCL compiles with AVX-512 (CLG_MASKED_FMA), as
// fast as a plain one. (Zeroing the loaded vector instead, by a masked load
// or a blend, took a vector-port slot per load: 15% of a 3x3 conv.)
// Elsewhere kernels zero their loaded vectors with lanes_in_mask.
#if defined(__AVX512F__) && !defined(CLG_LANE_BY_LANE_STORES)
#define CLG_MASKED_FMA 1
CLG_INLINE real16 fma_lanes(const real16 a, const real16 b, const real16 c, const uint m) {
#ifdef CLG_DOUBLE
  real16 r;
  r.lo = __builtin_ia32_vfmaddpd512_mask3(a.lo, b.lo, c.lo, (uchar)m, 4);
  r.hi = __builtin_ia32_vfmaddpd512_mask3(a.hi, b.hi, c.hi, (uchar)(m >> 8), 4);
  return r;
#else
  return __builtin_ia32_vfmaddps512_mask3(a, b, c, (ushort)m, 4);
#endif
}
#endif

// v with lanes n..15 set to zero (0 <= n <= 16): a vector load that ran
// past the end of a row, cleaned without a conditional load per lane.
CLG_INLINE real16 lanes_below(const real16 v, const int n) {
#ifdef CLG_DOUBLE
  const long16 lane = (long16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  return select((real16)0, v, lane < (long16)n);
#else
  const int16 lane = (int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  return select((real16)0, v, lane < (int16)n);
#endif
}

// The elements [*lo, *hi) of n that work-item flat_global_id() covers in a
// launch_chunks launch (graph/ops/launch.h); empty past the end.
CLG_INLINE void chunk_range(const int n, const int chunk, int* lo, int* hi) {
  *lo = min(n, flat_global_id() * chunk);
  *hi = min(n, *lo + chunk);
}

// The part of a broadcast that work-item flat_global_id() covers
// (graph/ops/launch.h, launch_broadcast_rows): elements [x0, x1) of output
// row `row`, and the operands' offsets at the row's start, from the row's
// index over `rank` outer axes. False past the last row.
CLG_INLINE bool broadcast_row(const int rows, const int inner, const int chunk, const int rank, const int8 dims,
                              const int8 sa, const int8 sb, int* row, int* x0, int* x1, int* oa, int* ob) {
  const int u = flat_global_id(), per_row = (inner + chunk - 1) / chunk;
  const int r = u / per_row;
  if (r >= rows) return false;
  *row = r;
  *x0 = (u - r * per_row) * chunk;
  *x1 = min(inner, *x0 + chunk);
  const int d[8] = {dims.s0, dims.s1, dims.s2, dims.s3, dims.s4, dims.s5, dims.s6, dims.s7};
  const int ea[8] = {sa.s0, sa.s1, sa.s2, sa.s3, sa.s4, sa.s5, sa.s6, sa.s7};
  const int eb[8] = {sb.s0, sb.s1, sb.s2, sb.s3, sb.s4, sb.s5, sb.s6, sb.s7};
  int i = r, a = 0, b = 0;
  for (int k = rank - 1; k >= 0; --k) {
    const int c = i % d[k];
    i /= d[k];
    a += c * ea[k];
    b += c * eb[k];
  }
  *oa = a;
  *ob = b;
  return true;
}

// A kernel that exists in build variants (-D constants) is named through
// this: a bundle of variants in one program (runtime/runtime.h) redefines it
// to give each copy of the kernel its own name.
#ifndef CLG_VARIANT_KERNEL
#define CLG_VARIANT_KERNEL(name) name
#endif
