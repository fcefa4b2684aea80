// Batch normalisation over NCHW tensors. Per-channel statistics are reduced
// by one work-group per channel (a tree in local memory, no atomics); the
// elementwise passes run on a 3-D range (pixel, channel, image) so that no
// work-item divides to find its channel.

// Tree sum over a power-of-two work-group; every work-item gets the total.
inline real group_sum(__local real* buf, const real v) {
  const int lid = get_local_id(0);
  const int lsz = get_local_size(0);
  buf[lid] = v;
  barrier(CLK_LOCAL_MEM_FENCE);
  for (int s = lsz / 2; s > 0; s >>= 1) {
    if (lid < s) buf[lid] += buf[lid + s];
    barrier(CLK_LOCAL_MEM_FENCE);
  }
  const real total = buf[0];
  // The buffer is reused by the next reduction of the same kernel.
  barrier(CLK_LOCAL_MEM_FENCE);
  return total;
}

// The per-channel factor 1/sqrt(var + eps): stored directly by the training
// forward (invstd), derived from the running variance in evaluation mode.
inline real bn_scale(__global const real* restrict s, const int c, const int from_var, const real eps) {
  return from_var ? rsqrt(s[c] + eps) : s[c];
}

// Batch mean and biased variance per channel. Two passes over the data (mean,
// then centred squares) keep the variance accurate in float when |mean| is
// large against the spread. With `update`, the running statistics move
// towards the batch ones with the unbiased variance, as torch.nn.BatchNorm2d.
__kernel void bn_stats(const int N, const int C, const int HW, __global const real* restrict x,
                       __global real* restrict mean_out, __global real* restrict invstd_out,
                       __global real* restrict run_mean, __global real* restrict run_var, const real momentum,
                       const real eps, const int update, __local real* buf) {
  const int c = get_group_id(0);
  const int lid = get_local_id(0);
  const int lsz = get_local_size(0);
  const real count = (real)N * (real)HW;
  real s = (real)0;
  for (int n = 0; n < N; ++n) {
    __global const real* p = x + ((size_t)n * C + c) * HW;
    for (int i = lid; i < HW; i += lsz) s += p[i];
  }
  const real mean = group_sum(buf, s) / count;
  real q = (real)0;
  for (int n = 0; n < N; ++n) {
    __global const real* p = x + ((size_t)n * C + c) * HW;
    for (int i = lid; i < HW; i += lsz) {
      const real d = p[i] - mean;
      q += d * d;
    }
  }
  const real var = group_sum(buf, q) / count;
  if (lid == 0) {
    mean_out[c] = mean;
    invstd_out[c] = rsqrt(var + eps);
    if (update) {
      run_mean[c] = ((real)1 - momentum) * run_mean[c] + momentum * mean;
      run_var[c] = ((real)1 - momentum) * run_var[c] + momentum * var * count / (count - (real)1);
    }
  }
}

// y = (x - mean) * s * weight + bias
__kernel void bn_apply(const int C, const int HW, const int from_var, const real eps, __global const real* restrict x,
                       __global const real* restrict mean, __global const real* restrict scale,
                       __global const real* restrict weight, __global const real* restrict bias,
                       __global real* restrict y) {
  const int i = get_global_id(0), c = get_global_id(1), n = get_global_id(2);
  if (i >= HW) return;
  const size_t row = (size_t)n * C + c;
  const real a = bn_scale(scale, c, from_var, eps) * weight[c];
  const size_t o = row * HW + i;
  y[o] = (x[o] - mean[c]) * a + bias[c];
}

// Per channel: sum(g) and sum(g * xhat), the two reductions every gradient
// of batch norm needs (they are also d bias and d weight).
__kernel void bn_backward_reduce(const int N, const int C, const int HW, const int from_var, const real eps,
                                 __global const real* restrict x, __global const real* restrict g,
                                 __global const real* restrict mean, __global const real* restrict scale,
                                 __global real* restrict sum_g, __global real* restrict sum_gxhat,
                                 __local real* buf) {
  const int c = get_group_id(0);
  const int lid = get_local_id(0);
  const int lsz = get_local_size(0);
  const real m = mean[c];
  real sg = (real)0, sgx = (real)0;
  for (int n = 0; n < N; ++n) {
    const size_t base = ((size_t)n * C + c) * HW;
    for (int i = lid; i < HW; i += lsz) {
      const real gv = g[base + i];
      sg += gv;
      sgx += gv * (x[base + i] - m);
    }
  }
  const real tg = group_sum(buf, sg);
  const real tgx = group_sum(buf, sgx);
  if (lid == 0) {
    sum_g[c] = tg;
    sum_gxhat[c] = tgx * bn_scale(scale, c, from_var, eps);
  }
}

// Training: dx = w s (g - sum_g / M - xhat sum_gxhat / M), the gradient
// through the batch statistics. Evaluation: dx = w s g.
__kernel void bn_backward_input(const int C, const int HW, const int train, const int from_var, const real eps,
                                const real inv_count, __global const real* restrict x,
                                __global const real* restrict g, __global const real* restrict mean,
                                __global const real* restrict scale, __global const real* restrict weight,
                                __global const real* restrict sum_g, __global const real* restrict sum_gxhat,
                                __global real* restrict dx) {
  const int i = get_global_id(0), c = get_global_id(1), n = get_global_id(2);
  if (i >= HW) return;
  const size_t row = (size_t)n * C + c;
  const real s = bn_scale(scale, c, from_var, eps);
  const size_t o = row * HW + i;
  real v = g[o];
  if (train) {
    const real xhat = (x[o] - mean[c]) * s;
    v -= (sum_g[c] + xhat * sum_gxhat[c]) * inv_count;
  }
  dx[o] = v * s * weight[c];
}
