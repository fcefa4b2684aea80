// 2-D max and average pooling over NCHW planes (square window k, stride s,
// zero padding p, floor output size). Launches are 3-D: (column, row, plane
// n*C + c), so no work-item divides to find its pixel (integer division does
// not vectorise on CPUs). Backward passes are gathers: each
// input pixel visits the few windows that contain it, so no atomics.

// The output rows [lo, hi] whose windows cover input row i.
inline int2 covering(const int i, const int k, const int s, const int p, const int out) {
  const int a = i + p - k + 1;  // first window start that still reaches i
  const int lo = a <= 0 ? 0 : (a + s - 1) / s;
  const int hi = min((i + p) / s, out - 1);
  return (int2)(lo, hi);
}

// Padding never wins: only in-range pixels are scanned. Ties keep the first
// maximum in scan order and NaN propagates, as PyTorch's CPU kernel. The
// argmax is stored as the flat index within the input plane (exact in float
// for planes below 2^24 pixels, which the op checks).
__kernel void max_pool2d_forward(const int H, const int W, const int OH, const int OW, const int k, const int s,
                                 const int p, __global const real* restrict x, __global real* restrict y,
                                 __global real* restrict arg) {
  const int ow = get_global_id(0), oh = get_global_id(1), plane = get_global_id(2);
  if (ow >= OW || oh >= OH) return;
  const int o = oh * OW + ow;
  const int h0 = oh * s - p, w0 = ow * s - p;
  const int hs = max(h0, 0), he = min(h0 + k, H);
  const int ws = max(w0, 0), we = min(w0 + k, W);
  __global const real* xp = x + (size_t)plane * H * W;
  real best = -INFINITY;
  int bi = hs * W + ws;
  for (int h = hs; h < he; ++h)
    for (int w = ws; w < we; ++w) {
      const real v = xp[h * W + w];
      if (v > best || isnan(v)) {
        best = v;
        bi = h * W + w;
      }
    }
  const size_t oo = (size_t)plane * OH * OW + o;
  y[oo] = best;
  arg[oo] = (real)bi;
}

__kernel void max_pool2d_backward(const int H, const int W, const int OH, const int OW, const int k, const int s,
                                  const int p, __global const real* restrict g, __global const real* restrict arg,
                                  __global real* restrict dx) {
  const int iw = get_global_id(0), ih = get_global_id(1), plane = get_global_id(2);
  if (iw >= W || ih >= H) return;
  const int i = ih * W + iw;
  const int2 rh = covering(ih, k, s, p, OH), rw = covering(iw, k, s, p, OW);
  const size_t base = (size_t)plane * OH * OW;
  const real me = (real)i;
  real acc = (real)0;
  for (int oh = rh.x; oh <= rh.y; ++oh)
    for (int ow = rw.x; ow <= rw.y; ++ow) {
      const size_t oo = base + oh * OW + ow;
      if (arg[oo] == me) acc += g[oo];
    }
  dx[(size_t)plane * H * W + i] = acc;
}

// count_include_pad=True: the divisor is always k*k (with floor output sizes
// no window reaches past the padding).
__kernel void avg_pool2d_forward(const int H, const int W, const int OH, const int OW, const int k, const int s,
                                 const int p, const real inv_area, __global const real* restrict x,
                                 __global real* restrict y) {
  const int ow = get_global_id(0), oh = get_global_id(1), plane = get_global_id(2);
  if (ow >= OW || oh >= OH) return;
  const int o = oh * OW + ow;
  const int h0 = oh * s - p, w0 = ow * s - p;
  const int hs = max(h0, 0), he = min(h0 + k, H);
  const int ws = max(w0, 0), we = min(w0 + k, W);
  __global const real* xp = x + (size_t)plane * H * W;
  real acc = (real)0;
  for (int h = hs; h < he; ++h)
    for (int w = ws; w < we; ++w) acc += xp[h * W + w];
  y[(size_t)plane * OH * OW + o] = acc * inv_area;
}

__kernel void avg_pool2d_backward(const int H, const int W, const int OH, const int OW, const int k, const int s,
                                  const int p, const real inv_area, __global const real* restrict g,
                                  __global real* restrict dx) {
  const int iw = get_global_id(0), ih = get_global_id(1), plane = get_global_id(2);
  if (iw >= W || ih >= H) return;
  const int i = ih * W + iw;
  const int2 rh = covering(ih, k, s, p, OH), rw = covering(iw, k, s, p, OW);
  __global const real* gp = g + (size_t)plane * OH * OW;
  real acc = (real)0;
  for (int oh = rh.x; oh <= rh.y; ++oh)
    for (int ow = rw.x; ow <= rw.y; ++ow) acc += gp[oh * OW + ow];
  dx[(size_t)plane * H * W + i] = acc * inv_area;
}
