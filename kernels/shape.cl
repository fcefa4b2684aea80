// Data movement: permutations and block copies along one axis (slice,
// concat and the gradient of slice).

CLG_INLINE int permuted_offset(int i, const int rank, const int8 dims, const int8 src_strides) {
  const int d[8] = {dims.s0, dims.s1, dims.s2, dims.s3, dims.s4, dims.s5, dims.s6, dims.s7};
  const int s[8] = {src_strides.s0, src_strides.s1, src_strides.s2, src_strides.s3,
                    src_strides.s4, src_strides.s5, src_strides.s6, src_strides.s7};
  int off = 0;
  for (int k = rank - 1; k >= 0; --k) {
    off += (i % d[k]) * s[k];
    i /= d[k];
  }
  return off;
}

// Y[i] = X[offset of i's output coordinates under the permuted strides].
__kernel void permute(const int n, const int rank, const int8 out_dims, const int8 src_strides,
                      __global const real* restrict X, __global real* restrict Y) {
  const int i = flat_global_id();
  if (i < n) Y[i] = X[permuted_offset(i, rank, out_dims, src_strides)];
}

// Views both tensors as [outer, axis, inner] and copies `count` rows of the
// axis from src (starting at src_start) to dst (starting at dst_start).
__kernel void copy_block(const int outer, const int count, const int inner, const int src_axis, const int src_start,
                         const int dst_axis, const int dst_start, __global const real* restrict src,
                         __global real* restrict dst) {
  // The count x inner block is contiguous on both sides: a straight copy
  // per outer index (no division to find the row, which did not vectorise).
  const int i = flat_global_id();
  const int o = get_global_id(2);
  if (i >= count * inner || o >= outer) return;
  dst[((size_t)o * dst_axis + dst_start) * inner + i] = src[((size_t)o * src_axis + src_start) * inner + i];
}
