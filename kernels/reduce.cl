// Reductions over arbitrary axes. The host merges adjacent axes so that the
// kept and the reduced index spaces have few dimensions each; an output
// element's inputs are then base(kept index) + offset(reduced index).

CLG_INLINE int offset_of(int i, const int rank, const int8 dims, const int8 strides) {
  const int d[8] = {dims.s0, dims.s1, dims.s2, dims.s3, dims.s4, dims.s5, dims.s6, dims.s7};
  const int s[8] = {strides.s0, strides.s1, strides.s2, strides.s3, strides.s4, strides.s5, strides.s6, strides.s7};
  int off = 0;
  for (int k = rank - 1; k >= 0; --k) {
    off += (i % d[k]) * s[k];
    i /= d[k];
  }
  return off;
}

#define SUM_INIT (real)0
#define SUM_COMBINE(acc, v) ((acc) + (v))
#define MAX_INIT (-INFINITY)
#define MAX_COMBINE(acc, v) ((isnan(v) || (v) > (acc)) ? (v) : (acc))
#define MIN_INIT (INFINITY)
#define MIN_COMBINE(acc, v) ((isnan(v) || (v) < (acc)) ? (v) : (acc))

// Small reductions: one work-item per output element.
// Large reductions: one work-group per output element, a tree in local memory.
#define DEFINE_REDUCE(name, INIT, COMBINE)                                                                     \
  __kernel void reduce_small_##name(CLG_PARAMS_reduce_small) {                                                \
    const int o = flat_global_id();                                                                            \
    if (o >= n_out) return;                                                                                    \
    const int base = offset_of(o, krank, kdims, kstr);                                                         \
    real acc = INIT;                                                                                           \
    for (int r = 0; r < n_red; ++r) acc = COMBINE(acc, X[base + offset_of(r, rrank, rdims, rstr)]);           \
    Y[o] = acc * scale;                                                                                        \
  }                                                                                                            \
  __kernel void reduce_group_##name(CLG_PARAMS_reduce_group) {                                                \
    const int o = flat_group_id();                                                                             \
    if (o >= n_out) return; /* the whole group: a folded launch's last row */                                 \
    const int lid = get_local_id(0);                                                                           \
    const int lsz = get_local_size(0);                                                                         \
    const int base = offset_of(o, krank, kdims, kstr);                                                         \
    real acc = INIT;                                                                                           \
    if (lsz == 1 && (rrank == 1 || rrank == 2) && rstr.s0 * (rrank == 1) + rstr.s1 * (rrank == 2) == 1) {      \
      /* CPUs (a work-item per output): its contiguous rows in 16-lane */                                     \
      /* vectors, combined lane by lane at the end (a loop of 128 work- */                                    \
      /* items striding through a row read each cache line 16 times and */                                    \
      /* ran at 2.4 GB/s). */                                                                                 \
      const int rows = rrank == 2 ? rdims.s0 : 1, len = rrank == 2 ? rdims.s1 : n_red;                         \
      const int rstep = rrank == 2 ? rstr.s0 : 0;                                                              \
      real16 acc16 = (real16)(INIT);                                                                           \
      for (int r0 = 0; r0 < rows; ++r0) {                                                                      \
        __global const real* row = X + base + r0 * rstep;                                                      \
        int r = 0;                                                                                             \
        for (; r + 16 <= len; r += 16) acc16 = COMBINE(acc16, vload16(0, row + r));                            \
        for (; r < len; ++r) acc = COMBINE(acc, row[r]);                                                       \
      }                                                                                                        \
      real lanes[16];                                                                                          \
      vstore16(acc16, 0, lanes);                                                                               \
      for (int l = 0; l < 16; ++l) acc = COMBINE(acc, lanes[l]);                                               \
    } else if (rrank == 1 && rstr.s0 == 1) {                                                                   \
      for (int r = lid; r < n_red; r += lsz) acc = COMBINE(acc, X[base + r]);                                  \
    } else if (rrank == 2 && rstr.s1 == 1) {                                                                   \
      /* Rows of contiguous elements (a bias gradient: N rows of H*W): no */                                  \
      /* division per element, which does not vectorise. */                                                   \
      for (int r0 = 0; r0 < rdims.s0; ++r0) {                                                                  \
        __global const real* row = X + base + r0 * rstr.s0;                                                    \
        for (int r = lid; r < rdims.s1; r += lsz) acc = COMBINE(acc, row[r]);                                  \
      }                                                                                                        \
    } else {                                                                                                   \
      for (int r = lid; r < n_red; r += lsz) acc = COMBINE(acc, X[base + offset_of(r, rrank, rdims, rstr)]);   \
    }                                                                                                          \
    partial[lid] = acc;                                                                                        \
    barrier(CLK_LOCAL_MEM_FENCE);                                                                              \
    for (int step = lsz / 2; step > 0; step /= 2) {                                                            \
      if (lid < step) partial[lid] = COMBINE(partial[lid], partial[lid + step]);                               \
      barrier(CLK_LOCAL_MEM_FENCE);                                                                            \
    }                                                                                                          \
    if (lid == 0) Y[o] = partial[0] * scale;                                                                   \
  }

DEFINE_REDUCE(sum, SUM_INIT, SUM_COMBINE)
DEFINE_REDUCE(max, MAX_INIT, MAX_COMBINE)
DEFINE_REDUCE(min, MIN_INIT, MIN_COMBINE)

// Y reads X broadcast along axes whose stride is 0, by rows
// (launch_broadcast_rows; the second operand's strides are unused).
__kernel void broadcast(CLG_PARAMS_broadcast) {
  int row, x0, x1, ox, unused_offset;
  if (!broadcast_row(rows, inner, chunk, rank, dims, xstr, unused, &row, &x0, &x1, &ox, &unused_offset)) return;
  __global const real* restrict px = X + ox;
  __global real* restrict y = Y + (size_t)row * inner;
  if (ix) {
    for (int x = x0; x < x1; ++x) y[x] = px[x];
  } else {
    const real v = px[0];
    for (int x = x0; x < x1; ++x) y[x] = v;
  }
}
