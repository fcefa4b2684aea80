// Batch normalisation over NCHW tensors. Per-channel statistics are reduced
// by one work-group per channel (a tree in local memory, no atomics); the
// elementwise passes run on a 3-D range (pixel, channel, image) so that no
// work-item divides to find its channel.

// The per-channel reductions run one work-item per channel (work-groups of
// one) over 16-lane partial sums: explicit vectors because OpenCL C may not
// reassociate a scalar float sum, and one work-item because PoCL's barriers
// split a work-group into loops (the local-memory tree ran at 1.7 GB/s).
CLG_INLINE real hsum16(const real16 a) {
  const real8 h8 = a.lo + a.hi;
  const real4 h4 = h8.lo + h8.hi;
  const real2 h2 = h4.lo + h4.hi;
  return h2.x + h2.y;
}

// The per-channel factor 1/sqrt(var + eps): stored directly by the training
// forward (invstd), derived from the running variance in evaluation mode.
CLG_INLINE real bn_scale(__global const real* restrict s, const int c, const int from_var, const real eps) {
  return from_var ? rsqrt(s[c] + eps) : s[c];
}

// Batch mean and biased variance per channel. Two passes over the data (mean,
// then centred squares) keep the variance accurate in float when |mean| is
// large against the spread. With `update` 1, the running statistics move
// towards the batch ones with the unbiased variance, as torch.nn.BatchNorm2d;
// with 2 (synchronised batch norm), invstd_out receives the biased variance
// and the host takes the job's statistics from it.
__kernel void bn_stats(CLG_PARAMS_bn_stats) {
  const int c = get_global_id(0);
  if (c >= C) return;
  const real count = (real)N * (real)HW;
  const int nv = HW / 16;
  real16 s16 = (real16)0;
  real s1 = (real)0;
  for (int n = 0; n < N; ++n) {
    __global const real* p = x + ((size_t)n * C + c) * HW;
    for (int v = 0; v < nv; ++v) s16 += vload16(v, p);
    for (int i = nv * 16; i < HW; ++i) s1 += p[i];
  }
  const real mean = (hsum16(s16) + s1) / count;
  real16 q16 = (real16)0;
  real q1 = (real)0;
  for (int n = 0; n < N; ++n) {
    __global const real* p = x + ((size_t)n * C + c) * HW;
    for (int v = 0; v < nv; ++v) {
      const real16 d = vload16(v, p) - mean;
      q16 = fma(d, d, q16);
    }
    for (int i = nv * 16; i < HW; ++i) {
      const real d = p[i] - mean;
      q1 += d * d;
    }
  }
  const real var = (hsum16(q16) + q1) / count;
  mean_out[c] = mean;
  invstd_out[c] = update == 2 ? var : rsqrt(var + eps);
  if (update == 1) {
    run_mean[c] = ((real)1 - momentum) * run_mean[c] + momentum * mean;
    run_var[c] = ((real)1 - momentum) * run_var[c] + momentum * var * count / (count - (real)1);
  }
}

// y = (x - mean) * s * weight + bias. Launched by launch_tiles over (pixel,
// channel, image): a work-item covers cw pixels of one channel's plane (ch,
// always 1 here, is the launch's rows per tile).
__kernel void bn_apply(CLG_PARAMS_bn_apply) {
  const int i0 = get_global_id(0) * cw, c = get_global_id(1), n = get_global_id(2);
  const int i1 = min(i0 + cw, HW);
  const size_t row = ((size_t)n * C + c) * HW;
  const real a = bn_scale(scale, c, from_var, eps) * weight[c], m = mean[c], b = bias[c];
  for (int i = i0; i < i1; ++i) y[row + i] = (x[row + i] - m) * a + b;
}

// Per channel: sum(g) and sum(g * xhat), the two reductions every gradient
// of batch norm needs (they are also d bias and d weight).
__kernel void bn_backward_reduce(CLG_PARAMS_bn_backward_reduce) {
  const int c = get_global_id(0);
  if (c >= C) return;
  const real m = mean[c];
  const int nv = HW / 16;
  real16 sg16 = (real16)0, sgx16 = (real16)0;
  real sg = (real)0, sgx = (real)0;
  for (int n = 0; n < N; ++n) {
    const size_t base = ((size_t)n * C + c) * HW;
    __global const real* gp = g + base;
    __global const real* xp = x + base;
    for (int v = 0; v < nv; ++v) {
      const real16 gv = vload16(v, gp);
      sg16 += gv;
      sgx16 = fma(gv, vload16(v, xp) - m, sgx16);
    }
    for (int i = nv * 16; i < HW; ++i) {
      sg += gp[i];
      sgx += gp[i] * (xp[i] - m);
    }
  }
  sum_g[c] = hsum16(sg16) + sg;
  sum_gxhat[c] = (hsum16(sgx16) + sgx) * bn_scale(scale, c, from_var, eps);
}

// Training: dx = w s (g - sum_g / M - xhat sum_gxhat / M), the gradient
// through the batch statistics. Evaluation: dx = w s g.
__kernel void bn_backward_input(CLG_PARAMS_bn_backward_input) {
  const int i0 = get_global_id(0) * cw, c = get_global_id(1), n = get_global_id(2);
  const int i1 = min(i0 + cw, HW);
  const size_t row = ((size_t)n * C + c) * HW;
  const real s = bn_scale(scale, c, from_var, eps), w = weight[c], m = mean[c];
  const real sg = sum_g[c], sgx = sum_gxhat[c];
  if (train) {
    for (int i = i0; i < i1; ++i) {
      const real xhat = (x[row + i] - m) * s;
      dx[row + i] = (g[row + i] - (sg + xhat * sgx) * inv_count) * s * w;
    }
  } else {
    for (int i = i0; i < i1; ++i) dx[row + i] = g[row + i] * s * w;
  }
}
