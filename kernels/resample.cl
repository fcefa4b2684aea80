// Spatial resampling of NCHW planes (nearest x f, bilinear resize with
// align_corners=False) and the CoordConv coordinate channels. Launches are
// over (pixels of a plane, plane index). Backward passes are gathers over
// the output pixels that read each input pixel, or, for the bilinear resize,
// separable passes whose scatters stay within a work-item's own row: no
// atomics.

// One work-item per INPUT pixel writes its f x f output block: no division
// maps an output pixel back to its source.
// Both are launched by launch_tiles over the input pixels: a work-item
// covers cw x ch of them. Factor 2 (the decoder's) has its own loops, which
// LLVM vectorises (interleaved pairs of columns).
__kernel void upsample_nearest_forward(CLG_PARAMS_upsample_nearest_forward) {
  const int w0 = get_global_id(0) * cw, h0 = get_global_id(1) * ch, plane = get_global_id(2);
  const int w1 = min(w0 + cw, W), h1 = min(h0 + ch, H);
  const int OW = W * f;
  for (int ih = h0; ih < h1; ++ih) {
    __global const real* xr = x + ((size_t)plane * H + ih) * W;
    __global real* yr = y + ((size_t)plane * H + ih) * f * OW;
    if (f == 2) {
      // One loop per output row: stores into both rows from one loop were
      // "unsafe dependent memory operations" to LLVM (their distance OW is
      // not known), which left the loop scalar.
      for (int a = 0; a < 2; ++a) {
        __global real* restrict yo = yr + a * OW;
        for (int iw = w0; iw < w1; ++iw) {
          const real v = xr[iw];
          yo[2 * iw] = v;
          yo[2 * iw + 1] = v;
        }
      }
    } else {
      for (int iw = w0; iw < w1; ++iw)
        for (int a = 0; a < f; ++a)
          for (int b = 0; b < f; ++b) yr[a * OW + iw * f + b] = xr[iw];
    }
  }
}

__kernel void upsample_nearest_backward(CLG_PARAMS_upsample_nearest_backward) {
  const int w0 = get_global_id(0) * cw, h0 = get_global_id(1) * ch, plane = get_global_id(2);
  const int w1 = min(w0 + cw, W), h1 = min(h0 + ch, H);
  const int OW = W * f;
  for (int ih = h0; ih < h1; ++ih) {
    __global const real* gr = g + ((size_t)plane * H + ih) * f * OW;
    __global real* dr = dx + ((size_t)plane * H + ih) * W;
    if (f == 2) {
      for (int iw = w0; iw < w1; ++iw)
        dr[iw] = gr[2 * iw] + gr[2 * iw + 1] + gr[OW + 2 * iw] + gr[OW + 2 * iw + 1];
    } else {
      for (int iw = w0; iw < w1; ++iw) {
        real acc = (real)0;
        for (int a = 0; a < f; ++a)
          for (int b = 0; b < f; ++b) acc += gr[a * OW + iw * f + b];
        dr[iw] = acc;
      }
    }
  }
}

// PyTorch's source index for align_corners=False: (o + 0.5) * in/out - 0.5,
// negative values clamped to 0. The two taps are i0 and min(i0 + 1, n - 1).
typedef struct {
  int i0, i1;
  real l;  // weight of i1; i0 gets 1 - l
} taps;

CLG_INLINE taps taps_of(const int o, const real scale, const int n) {
  real src = ((real)o + (real)0.5) * scale - (real)0.5;
  src = fmax(src, (real)0);
  taps t;
  t.i0 = min((int)src, n - 1);
  t.i1 = min(t.i0 + 1, n - 1);
  t.l = src - (real)t.i0;
  return t;
}

// The weight output o gives input i (both taps may be i at the border).
CLG_INLINE real tap_weight(const taps t, const int i) {
  return (t.i0 == i ? (real)1 - t.l : (real)0) + (t.i1 == i ? t.l : (real)0);
}

__kernel void bilinear_forward(CLG_PARAMS_bilinear_forward) {
  const int ow = get_global_id(0), oh = get_global_id(1), plane = get_global_id(2);
  if (ow >= OW || oh >= OH) return;
  const int o = oh * OW + ow;
  const taps th = taps_of(oh, sh, H), tw = taps_of(ow, sw, W);
  __global const real* xp = x + (size_t)plane * H * W;
  const real top = ((real)1 - tw.l) * xp[th.i0 * W + tw.i0] + tw.l * xp[th.i0 * W + tw.i1];
  const real bot = ((real)1 - tw.l) * xp[th.i1 * W + tw.i0] + tw.l * xp[th.i1 * W + tw.i1];
  y[(size_t)plane * OH * OW + o] = ((real)1 - th.l) * top + th.l * bot;
}

// A conservative range of outputs that can read input i: those with source
// coordinate in [i - 1, i + 1), widened by one on each side so that rounding
// cannot drop one; tap_weight() then decides exactly, with the same
// arithmetic as the forward pass.
CLG_INLINE int2 reader_range(const int i, const real scale, const int n_out) {
  const real lo = ((real)i - (real)0.5) / scale - (real)0.5;
  const real hi = ((real)i + (real)1.5) / scale - (real)0.5;
  return (int2)(max((int)floor(lo) - 1, 0), min((int)ceil(hi) + 1, n_out - 1));
}

// The backward pass is separable, rows then columns; a work-item per row of
// its output, looping over the row (on a CPU, work-groups of one). (One
// work-item per input pixel, summing over the 2D range of outputs that
// might read it, recomputed the column taps for every output row: 0.2 GB/s.)
// Pass 1: t[plane][oh][iw] = sum over ow of the weight output column ow
// gives iw times g[plane][oh][ow], scattered in increasing ow within the
// work-item's own row.
__kernel void bilinear_backward_rows(CLG_PARAMS_bilinear_backward_rows) {
  const int r = flat_global_id();
  if (r >= rows) return;
  __global const real* restrict gr = g + (size_t)r * OW;
  __global real* restrict tr = t + (size_t)r * W;
  for (int iw = 0; iw < W; ++iw) tr[iw] = (real)0;
  for (int ow = 0; ow < OW; ++ow) {
    const taps tw = taps_of(ow, sw, W);
    const real v = gr[ow];
    tr[tw.i0] += ((real)1 - tw.l) * v;
    tr[tw.i1] += tw.l * v;
  }
}

// Pass 2: dx[plane][ih][:] = sum over the output rows oh that read input row
// ih, in increasing oh, of their weight times t[plane][oh][:] (a loop over
// the row that LLVM vectorises).
__kernel void bilinear_backward_cols(CLG_PARAMS_bilinear_backward_cols) {
  const int r = flat_global_id();
  if (r >= rows) return;
  const int plane = r / H, ih = r - plane * H;
  __global real* restrict dr = dx + (size_t)r * W;
  for (int iw = 0; iw < W; ++iw) dr[iw] = (real)0;
  const int2 rh = reader_range(ih, sh, OH);
  for (int oh = rh.x; oh <= rh.y; ++oh) {
    const real wy = tap_weight(taps_of(oh, sh, H), ih);
    if (wy == (real)0) continue;
    __global const real* restrict tr = t + ((size_t)plane * OH + oh) * W;
    for (int iw = 0; iw < W; ++iw) dr[iw] += wy * tr[iw];
  }
}

// Channel 0: the row index, channel 1: the column index, each mapped
// linearly onto [-1, 1] (a size-1 axis gives -1, as torch.linspace).
__kernel void coord_channels(CLG_PARAMS_coord_channels) {
  const int w = get_global_id(0), h = get_global_id(1);
  const int plane = get_global_id(2);  // n * 2 + channel
  if (w >= W || h >= H) return;
  const int o = h * W + w;
  const int ch = plane & 1;
  const int idx = ch ? w : h;
  const int n = ch ? W : H;
  y[(size_t)plane * H * W + o] = n > 1 ? (real)-1 + (real)(2 * idx) / (real)(n - 1) : (real)-1;
}
