// Data movement: permutations and block copies along one axis (slice,
// concat and the gradient of slice).

// Y is X permuted, by rows of the output's innermost (merged) axis
// (launch_broadcast_rows, graph/ops/launch.h): a work-item decomposes its
// row's index once and reads the row with the axis's source stride ix (a
// division per element had run at 0.8 GB/s). The second operand's strides
// are unused.
__kernel void permute(CLG_PARAMS_permute) {
  int row, x0, x1, ox, unused_offset;
  if (!broadcast_row(rows, inner, chunk, rank, dims, src_strides, unused, &row, &x0, &x1, &ox, &unused_offset))
    return;
  __global const real* restrict px = X + ox;
  __global real* restrict y = Y + (size_t)row * inner;
  if (ix == 1) {
    for (int x = x0; x < x1; ++x) y[x] = px[x];
  } else {
    for (int x = x0; x < x1; ++x) y[x] = px[(size_t)x * ix];
  }
}

// Views both tensors as [outer, axis, inner] and copies `count` rows of the
// axis from src (starting at src_start) to dst (starting at dst_start).
__kernel void copy_block(CLG_PARAMS_copy_block) {
  // The count x inner block is contiguous on both sides: a straight copy
  // per outer index (no division to find the row, which did not vectorise).
  const int i = flat_global_id();
  const int o = get_global_id(2);
  if (i >= count * inner || o >= outer) return;
  dst[((size_t)o * dst_axis + dst_start) * inner + i] = src[((size_t)o * src_axis + src_start) * inner + i];
}
