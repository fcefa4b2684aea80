// 2-D max and average pooling over NCHW planes (square window k, stride s,
// zero padding p, floor output size). Launches are 3-D: (column, row, plane
// n*C + c), or row tiles of them, so no work-item divides to find its pixel
// (integer division does not vectorise on CPUs). The average pool's backward pass is a gather (each
// input pixel visits the few windows that contain it) and max pool's a
// scatter within one work-item per plane: no atomics either way.

// The window (POOL_K, POOL_S, POOL_P) is a build constant, and every loop
// below runs a constant number of times with the range checks inside: the
// loops unroll and PoCL vectorises across work-items (loops bounded by
// per-pixel clamps did neither and ran at 1.5 GB/s).
#define TAPS_PER_AXIS ((POOL_K + POOL_S - 1) / POOL_S)  // windows covering one input pixel, per axis

// Tap (dh, dw) of the window starting at (h0, w0): its flat index in the
// plane, and whether it lies inside (index 0 otherwise, a safe address).
CLG_INLINE int window_tap(const int h0, const int w0, const int dh, const int dw, const int H, const int W, bool* ok) {
  const int h = h0 + dh, w = w0 + dw;
  *ok = h >= 0 && h < H && w >= 0 && w < W;
  return *ok ? h * W + w : 0;
}

// Candidate (th, tw) of the windows covering input (ih, iw): its flat index
// in the output plane, and whether that window exists and reaches the pixel.
CLG_INLINE int covering_window(const int ih, const int iw, const int th, const int tw, const int OH, const int OW,
                               bool* ok) {
  const int oh = (ih + POOL_P) / POOL_S - th, ow = (iw + POOL_P) / POOL_S - tw;
  *ok = oh >= 0 && oh < OH && oh * POOL_S - POOL_P + POOL_K > ih && ow >= 0 && ow < OW &&
        ow * POOL_S - POOL_P + POOL_K > iw;
  return *ok ? oh * OW + ow : 0;
}

// The maximum of the window at (h0, w0) and its flat index, taps checked
// one by one (the windows that reach past a row's ends).
CLG_INLINE real max_window_checked(__global const real* xp, const int h0, const int w0, const int H, const int W,
                                   int* bi) {
  real best = -INFINITY;
  *bi = max(h0, 0) * W + max(w0, 0);
  // Rolled: only the columns at a row's ends take this path.
#pragma unroll 1
  for (int dh = 0; dh < POOL_K; ++dh)
#pragma unroll 1
    for (int dw = 0; dw < POOL_K; ++dw) {
      bool ok;
      const int idx = window_tap(h0, w0, dh, dw, H, W, &ok);
      const real v = xp[idx];
      if (ok && (v > best || isnan(v))) {
        best = v;
        *bi = idx;
      }
    }
  return best;
}

// Padding never wins: only in-range pixels are scanned. Ties keep the first
// maximum in scan order and NaN propagates, as PyTorch's CPU kernel. The
// argmax is stored as the flat index within the input plane (exact in float
// for planes below 2^24 pixels, which the op checks). A work-item covers cw
// x ch outputs of a plane (launch_tiles). The columns whose windows lie
// within the row read without checks (a work-item per output, reading
// through checked addresses, had PoCL gather every tap: 2 GB/s); rows past
// the plane's edges read the edge row again, which cannot change the
// result: an equal value does not replace the maximum, and a NaN met again
// leaves the same index.
__kernel void max_pool2d_forward(CLG_PARAMS_max_pool2d_forward) {
  const int ow0 = get_global_id(0) * cw, oh0 = get_global_id(1) * ch, plane = get_global_id(2);
  const int ow1 = min(ow0 + cw, OW), oh1 = min(oh0 + ch, OH);
  // Inner columns: w0 = ow*S - P >= 0 and w0 + K <= W.
  const int inner_lo = clamp((POOL_P + POOL_S - 1) / POOL_S, ow0, ow1);
  const int inner_hi = clamp(W + POOL_P - POOL_K >= 0 ? (W + POOL_P - POOL_K) / POOL_S + 1 : 0, inner_lo, ow1);
  __global const real* xp = x + (size_t)plane * H * W;
  for (int oh = oh0; oh < oh1; ++oh) {
    const int h0 = oh * POOL_S - POOL_P;
    int rows[POOL_K];
#pragma unroll
    for (int dh = 0; dh < POOL_K; ++dh) rows[dh] = clamp(h0 + dh, 0, H - 1) * W;
    const size_t o = (size_t)plane * OH * OW + (size_t)oh * OW;
    __global real* restrict yo = y + o;
    __global real* restrict ao = arg + o;
    // The columns at both ends through one loop: a copy of the checked
    // window per end had made the kernel's code generation 0.95 s.
    const int left = inner_lo - ow0, edges = left + (ow1 - inner_hi);
    for (int e = 0; e < edges; ++e) {
      const int ow = e < left ? ow0 + e : inner_hi + (e - left);
      int bi;
      yo[ow] = max_window_checked(xp, h0, ow * POOL_S - POOL_P, H, W, &bi);
      ao[ow] = (real)bi;
    }
    int ow = inner_lo;
#if POOL_K == 3 && POOL_S == 2 && !defined(CLG_DOUBLE)
    // The ResNet stem's pool, 8 outputs at a time in vectors: each row's
    // 17 inputs as two loads, its three taps their even and odd lanes. (The
    // scalar loop below is not vectorised across the outputs: 16-24 ms for
    // a 64x128x160 stem map, this 2.2-6 ms.) The second load's last lane lies one
    // past the last tap, in the plane, the next one or the read slack.
    for (; ow + 8 <= inner_hi; ow += 8) {
      const int w0 = ow * POOL_S - POOL_P;
      const int8 lane = (int8)(0, 2, 4, 6, 8, 10, 12, 14);
      float8 best = (float8)(-INFINITY);
      int8 bi = (int8)(rows[0] + w0) + lane;
#pragma unroll
      for (int dh = 0; dh < POOL_K; ++dh) {
        const float16 a = vload16(0, xp + rows[dh] + w0), b = vload16(0, xp + rows[dh] + w0 + 2);
        const int8 i0 = (int8)(rows[dh] + w0) + lane;
        const float8 taps[3] = {a.even, a.odd, b.even};
#pragma unroll
        for (int dw = 0; dw < 3; ++dw) {
          const int8 take = isgreater(taps[dw], best) | isnan(taps[dw]);
          best = select(best, taps[dw], take);
          bi = select(bi, i0 + dw, take);
        }
      }
      vstore8(best, 0, yo + ow);
      vstore8(convert_float8(bi), 0, ao + ow);
    }
#endif
    for (; ow < inner_hi; ++ow) {
      const int w0 = ow * POOL_S - POOL_P;
      real best = -INFINITY;
      int bi = rows[0] + w0;
#pragma unroll
      for (int dh = 0; dh < POOL_K; ++dh)
#pragma unroll
        for (int dw = 0; dw < POOL_K; ++dw) {
          const int idx = rows[dh] + w0 + dw;
          const real v = xp[idx];
          const bool take = (v > best) | (v != v);
          best = take ? v : best;
          bi = take ? idx : bi;
        }
      yo[ow] = best;
      ao[ow] = (real)bi;
    }
  }
}

// A scatter of each output's gradient to its argmax, one work-item per
// plane (work-groups of one) that first zeroes its plane: within a plane the
// outputs are taken in increasing order, so every input sums its windows in
// that order, deterministically. (A gather per input pixel over the windows
// covering it compared four argmaxes per pixel through vector gathers and
// ran at 0.7 GB/s.)
__kernel void max_pool2d_backward(CLG_PARAMS_max_pool2d_backward) {
  const int plane = get_global_id(0);
  if (plane >= planes) return;
  __global real* restrict d = dx + (size_t)plane * H * W;
  for (int i = 0; i < H * W; ++i) d[i] = (real)0;
  __global const real* restrict gp = g + (size_t)plane * OH * OW;
  __global const real* restrict ap = arg + (size_t)plane * OH * OW;
  for (int o = 0; o < OH * OW; ++o) d[(int)ap[o]] += gp[o];
}

__kernel void avg_pool2d_forward(CLG_PARAMS_avg_pool2d_forward) {
  const int ow = get_global_id(0), oh = get_global_id(1), plane = get_global_id(2);
  if (ow >= OW || oh >= OH) return;
  const int h0 = oh * POOL_S - POOL_P, w0 = ow * POOL_S - POOL_P;
  __global const real* xp = x + (size_t)plane * H * W;
  real acc = (real)0;
#pragma unroll
  for (int dh = 0; dh < POOL_K; ++dh)
#pragma unroll
    for (int dw = 0; dw < POOL_K; ++dw) {
      bool ok;
      const real v = xp[window_tap(h0, w0, dh, dw, H, W, &ok)];
      acc += ok ? v : (real)0;
    }
  y[(size_t)plane * OH * OW + oh * OW + ow] = acc * inv_area;
}

__kernel void avg_pool2d_backward(CLG_PARAMS_avg_pool2d_backward) {
  const int iw = get_global_id(0), ih = get_global_id(1), plane = get_global_id(2);
  if (iw >= W || ih >= H) return;
  __global const real* gp = g + (size_t)plane * OH * OW;
  real acc = (real)0;
#pragma unroll
  for (int th = TAPS_PER_AXIS - 1; th >= 0; --th)
#pragma unroll
    for (int tw = TAPS_PER_AXIS - 1; tw >= 0; --tw) {
      bool ok;
      const real gv = gp[covering_window(ih, iw, th, tw, OH, OW, &ok)];
      acc += ok ? gv : (real)0;
    }
  dx[(size_t)plane * H * W + ih * W + iw] = acc * inv_area;
}
