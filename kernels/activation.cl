// Softmax / log-softmax over one axis, and dropout.

// A tensor is viewed as [outer, L, inner] around the softmax axis; one
// work-item owns one (outer, inner) row of L strided elements. Neighbouring
// work-items take neighbouring inner indices, so PoCL's vectorised loop over
// work-items reads contiguous memory whenever inner > 1.
CLG_INLINE size_t row_base(const int row, const int L, const int inner) {
  const int o = row / inner;
  const int in = row - o * inner;
  return (size_t)o * L * inner + in;
}

// Numerically stable: the row maximum is subtracted before exponentiating.
__kernel void softmax_forward(CLG_PARAMS_softmax_forward) {
  const int row = get_global_id(0);
  if (row >= rows) return;
  const size_t b = row_base(row, L, inner);
  real m = -INFINITY;
  for (int k = 0; k < L; ++k) m = fmax(m, x[b + (size_t)k * inner]);
  real s = (real)0;
  for (int k = 0; k < L; ++k) s += exp(x[b + (size_t)k * inner] - m);
  if (log_mode) {
    const real lse = m + log(s);
    for (int k = 0; k < L; ++k) y[b + (size_t)k * inner] = x[b + (size_t)k * inner] - lse;
  } else {
    const real inv = (real)1 / s;
    for (int k = 0; k < L; ++k) y[b + (size_t)k * inner] = exp(x[b + (size_t)k * inner] - m) * inv;
  }
}

// From the forward output y and the incoming gradient g:
//   softmax:     dx = y (g - sum(g y))
//   log_softmax: dx = g - exp(y) sum(g)
__kernel void softmax_backward(CLG_PARAMS_softmax_backward) {
  const int row = get_global_id(0);
  if (row >= rows) return;
  const size_t b = row_base(row, L, inner);
  real s = (real)0;
  if (log_mode) {
    for (int k = 0; k < L; ++k) s += g[b + (size_t)k * inner];
    for (int k = 0; k < L; ++k) {
      const size_t o = b + (size_t)k * inner;
      dx[o] = g[o] - exp(y[o]) * s;
    }
  } else {
    for (int k = 0; k < L; ++k) s += g[b + (size_t)k * inner] * y[b + (size_t)k * inner];
    for (int k = 0; k < L; ++k) {
      const size_t o = b + (size_t)k * inner;
      dx[o] = y[o] * (g[o] - s);
    }
  }
}

// A bijective 32-bit integer mix ("lowbias32", C. Wellons): consecutive
// inputs give statistically independent outputs. dropout_mask_value() in
// graph/ops/activation.cpp is the host twin of this and dropout_key.
CLG_INLINE uint lowbias32(uint v) {
  v ^= v >> 16;
  v *= 0x7feb352du;
  v ^= v >> 15;
  v *= 0x846ca68bu;
  v ^= v >> 16;
  return v;
}

// The per-(seed, step) key; the element index is mixed in last.
CLG_INLINE uint dropout_key(const uint seed_lo, const uint seed_hi, const uint step) {
  return lowbias32(lowbias32(seed_lo ^ lowbias32(seed_hi + 0x9e3779b9u)) ^ lowbias32(step + 0x632be5abu));
}

// Keeps element i unless hash(seed, step, i) < threshold (= p * 2^32); kept
// elements are scaled by 1/(1-p). The mask (0 or the scale) is stored for
// the gradient. The step is read from a device buffer so that recorded
// launches replay unchanged while masks differ from step to step.
__kernel void dropout_forward(CLG_PARAMS_dropout_forward) {
  const int i = get_global_id(0);
  if (i >= n) return;
  const uint key = dropout_key(seed_lo, seed_hi, (uint)step[0]);
  // The element's index in a data-parallel job's global batch (sample
  // i / per_sample is the global batch's sample * n_mul + n_add).
  const uint gi = (uint)((i / per_sample) * n_mul + n_add) * (uint)per_sample + (uint)(i % per_sample);
  const real m = lowbias32(key ^ gi) < threshold ? (real)0 : scale;
  mask[i] = m;
  y[i] = x[i] * m;
}

// Runs after dropout_forward on the in-order queue; a separate launch because
// a kernel cannot order its own reads of the step before one item's write.
__kernel void dropout_advance(CLG_PARAMS_dropout_advance) {
  if (get_global_id(0) == 0) step[0] += (real)1;
}
