// 2-D convolution (graph/ops/conv.cpp) and reflection padding.
//
// Layout trick shared by the kernels below: the input is first gathered into
// a padded copy split into STRIDE x STRIDE phase planes (plane (py,px) holds
// padded pixels (u*S+py, v*S+px)), each plane Wq wide. Output pixel (oy,ox)
// then reads plane pixel (oy + ky/S, ox + kx/S) of phase (ky%S, kx%S), so
// that on the flattened index j = oy*Wq + ox every tap is a constant offset:
// 16 neighbouring outputs read 16 neighbouring inputs with one unaligned
// vector load, no bounds checks and no stride. Columns ox >= Wout of the
// flattened grid are computed and dropped (a 2p/(W+2p) overhead).

// ---------------------------------------------------------------------------
// Gather: dst[n][c][py*S+px][r] for r < plane, r = u*Wq + v, takes the virtual
// padded image at (Y, X) = (u*S+py, v*S+px). The virtual image is the source
// shifted by (pad_t, pad_l), optionally upsampled by `up` (zeros between the
// samples: the input gradient of a strided conv), with zeros (mode 0) or
// reflections (mode 1) outside it and zeros beyond Hp x Wp and past row Hq.
// One work-item per plane row: the index arithmetic (integer divisions do
// not vectorize) is done once per row, not per element.
__kernel void conv_gather(const int rows, const int planes, const int S, const int plane, const int Wq,
                          const int Hq, const int H, const int W, const int Hp, const int Wp, const int pad_t,
                          const int pad_l, const int up, const int mode, __global const real* src,
                          __global real* dst) {
  const int u = get_global_id(0);
  const int q = get_global_id(1);
  if (u >= rows || q >= planes) return;
  const int ph = q % (S * S);
  const int nc = q / (S * S);
  const int px = ph % S;
  const int Y = u * S + ph / S;
  int yi = Y - pad_t;
  bool rowok = u < Hq && Y < Hp;
  if (up > 1) {
    rowok = rowok && yi >= 0 && yi % up == 0;
    yi /= up;
  }
  if (mode == 1) yi = yi < 0 ? -yi : (yi >= H ? 2 * (H - 1) - yi : yi);
  rowok = rowok && yi >= 0 && yi < H;
  __global const real* srow = src + ((size_t)nc * H + (rowok ? yi : 0)) * W;
  __global real* drow = dst + (size_t)q * plane + u * Wq;
  const int nv = min(Wq, plane - u * Wq);
  for (int v = 0; v < nv; ++v) {
    const int X = v * S + px;
    int xi = X - pad_l;
    bool ok = rowok && X < Wp;
    if (up > 1) {
      ok = ok && xi >= 0 && xi % up == 0;
      xi /= up;
    }
    if (mode == 1) xi = xi < 0 ? -xi : (xi >= W ? 2 * (W - 1) - xi : xi);
    ok = ok && xi >= 0 && xi < W;
    drow[v] = ok ? srow[ok ? xi : 0] : (real)0;
  }
}

// Weight repack: wp[kb][ci][tap][kk] = weight of output channel kb*KB+kk and
// input channel ci at tap (ty, tx) of a KH x KW kernel, zero past Kout, so that
// the forward inner loop reads KB consecutive scalars per tap. transpose != 0
// gives the weights of an input gradient from w [Cin][Kout][wkh][wkw]: tap
// (ty, tx) is w's tap (ry + ws*(KH-1-ty), rx + ws*(KW-1-tx)), flipped, and
// for a strided conv only the taps reaching one phase of the input.
__kernel void conv_repack(const int nkb, const int Kout, const int Cin, const int KH_, const int KW_,
                          const int KBv, const int transpose, const int wkh, const int wkw, const int ws,
                          const int ry, const int rx, __global const real* w, __global real* wp) {
  // One work-item per (kk, tap, ci), looping over the output-channel blocks:
  // integer division is emulated on CPUs, so the index maths stays outside.
  const int kk = get_global_id(0);
  const int tap = get_global_id(1);
  const int ci = get_global_id(2);
  const int T = KH_ * KW_;
  if (kk >= KBv || tap >= T || ci >= Cin) return;
  int src_tap = tap;
  if (transpose) {
    const int ty = tap / KW_, tx = tap - ty * KW_;
    src_tap = (ry + ws * (KH_ - 1 - ty)) * wkw + rx + ws * (KW_ - 1 - tx);
  }
  for (int kb = 0; kb < nkb; ++kb) {
    const int ko = kb * KBv + kk;
    real v = 0;
    if (ko < Kout)
      v = transpose ? w[((size_t)ci * Kout + ko) * (wkh * wkw) + src_tap] : w[((size_t)ko * Cin + ci) * T + tap];
    wp[(((size_t)kb * Cin + ci) * T + tap) * KBv + kk] = v;
  }
}

// ---------------------------------------------------------------------------
// Forward: one work-item computes KB output channels x PX*16 flattened output
// pixels of one sample in registers. KH, KW, STRIDE, KB, PX are build
// constants so that the tap loop unrolls into constant offsets.
#ifdef KB
__kernel void conv_fwd(const int C, const int K, const int Hout, const int Wout, const int Wq, const int plane,
                       const int ntiles, __global const real* xq, __global const real* wp,
                       __global const real* bias, const int has_bias, const int Hfull, const int Wfull,
                       const int osy, const int osx, const int ooff, __global real* out) {
  const int tile = get_global_id(0);
  const int kb = get_global_id(1);
  const int n = get_global_id(2);
  if (tile >= ntiles) return;
  const int j0 = tile * (16 * PX);
  const int SS = STRIDE * STRIDE;
  __global const real* xn = xq + (size_t)n * C * SS * plane + j0;
  __global const real* wk = wp + (size_t)kb * C * (KH * KW * KB);
  real16 acc[KB][PX];
#pragma unroll
  for (int k = 0; k < KB; ++k)
#pragma unroll
    for (int p = 0; p < PX; ++p) acc[k][p] = (real16)0;
  // Not unrolled further: one iteration is already KH*KW*KB*PX FMAs, and
  // unrolling it only multiplies PoCL's code-generation time.
#pragma unroll 1
  for (int c = 0; c < C; ++c) {
    __global const real* xc = xn + (size_t)c * SS * plane;
    __global const real* wc = wk + c * (KH * KW * KB);
#pragma unroll
    for (int ky = 0; ky < KH; ++ky) {
#pragma unroll
      for (int kx = 0; kx < KW; ++kx) {
        __global const real* s = xc + ((ky % STRIDE) * STRIDE + kx % STRIDE) * plane + (ky / STRIDE) * Wq + kx / STRIDE;
        real16 v[PX];
#pragma unroll
        for (int p = 0; p < PX; ++p) v[p] = vload16(p, s);
        __global const real* wt = wc + (ky * KW + kx) * KB;
#pragma unroll
        for (int k = 0; k < KB; ++k) {
          const real16 wv = (real16)wt[k];
#pragma unroll
          for (int p = 0; p < PX; ++p) acc[k][p] = fma(v[p], wv, acc[k][p]);
        }
      }
    }
  }
  // Output (oy, ox) lands at (oy*osy, ox*osx) + ooff of its Hfull x Wfull
  // plane: osy = osx = 1 but for the phases of a strided input gradient.
  const int k0 = kb * KB;
#pragma unroll
  for (int p = 0; p < PX; ++p) {
    const int j = j0 + p * 16;
    const int oy = j / Wq, ox = j - oy * Wq;
    if (oy >= Hout) break;
    const bool whole = osx == 1 && ox + 16 <= Wout;
#pragma unroll
    for (int k = 0; k < KB; ++k) {
      if (k0 + k >= K) break;
      real16 r = acc[k][p];
      if (has_bias) r += (real16)bias[k0 + k];
      __global real* o = out + (size_t)(n * K + k0 + k) * Hfull * Wfull + ooff;
      if (whole) {
        vstore16(r, 0, o + oy * osy * Wfull + ox);
      } else {
        real tmp[16];
        vstore16(r, 0, tmp);
        int y = oy, x = ox;
        for (int l = 0; l < 16; ++l) {
          if (y < Hout && x < Wout) o[y * osy * Wfull + x * osx] = tmp[l];
          if (++x == Wq) {
            x = 0;
            ++y;
          }
        }
      }
    }
  }
}
#endif

// ---------------------------------------------------------------------------
// Weight gradient, first pass: partial[chunk][k][c][tap] = sum over the
// chunk's flattened (sample, pixel) vectors of dy * x(shifted by the tap).
// dyf is the output gradient on the Wq-wide flattened grid with zeros in the
// dropped columns, so the garbage columns of x contribute nothing. One
// work-item holds a KB x CB register tile of 16-lane partial sums.
#ifdef WKB
__kernel void conv_wgrad(const int C, const int K, const int T, const int KW_, const int S, const int Wq,
                         const int plane_x, const int plane_dy, const int nvec, const int total_vec,
                         const int chunk_vec, const int nkb, __global const real* xq, __global const real* dyf,
                         __global real* partial) {
  const int tap = get_global_id(0);
  const int cb = get_global_id(1);
  const int z = get_global_id(2);
  if (tap >= T) return;
  const int kb = z % nkb, chunk = z / nkb;
  const int ky = tap / KW_, kx = tap - ky * KW_;
  const int off = ((ky % S) * S + kx % S) * plane_x + (ky / S) * Wq + kx / S;
  const int SS = S * S;
  int kidx[WKB], cidx[WCB];
#pragma unroll
  for (int k = 0; k < WKB; ++k) kidx[k] = min(kb * WKB + k, K - 1);
#pragma unroll
  for (int c = 0; c < WCB; ++c) cidx[c] = min(cb * WCB + c, C - 1);
  real16 acc[WKB][WCB];
#pragma unroll
  for (int k = 0; k < WKB; ++k)
#pragma unroll
    for (int c = 0; c < WCB; ++c) acc[k][c] = (real16)0;
  const int g0 = chunk * chunk_vec;
  const int g1 = min(g0 + chunk_vec, total_vec);
  int g = g0;
  while (g < g1) {
    const int n = g / nvec;
    const int v0 = g - n * nvec;
    const int v1 = min(nvec, v0 + (g1 - g));
    __global const real* dyp[WKB];
    __global const real* xp[WCB];
#pragma unroll
    for (int k = 0; k < WKB; ++k) dyp[k] = dyf + (size_t)(n * K + kidx[k]) * plane_dy;
#pragma unroll
    for (int c = 0; c < WCB; ++c) xp[c] = xq + (size_t)(n * C + cidx[c]) * SS * plane_x + off;
    for (int v = v0; v < v1; ++v) {
      real16 d[WKB];
#pragma unroll
      for (int k = 0; k < WKB; ++k) d[k] = vload16(v, dyp[k]);
#pragma unroll
      for (int c = 0; c < WCB; ++c) {
        const real16 xv = vload16(0, xp[c] + v * 16);
#pragma unroll
        for (int k = 0; k < WKB; ++k) acc[k][c] = fma(d[k], xv, acc[k][c]);
      }
    }
    g += v1 - v0;
  }
  __global real* pc = partial + (size_t)chunk * K * C * T;
#pragma unroll
  for (int k = 0; k < WKB; ++k) {
    const int kk = kb * WKB + k;
#pragma unroll
    for (int c = 0; c < WCB; ++c) {
      const int cc = cb * WCB + c;
      if (kk < K && cc < C) {
        const real16 a = acc[k][c];
        const real8 h8 = a.lo + a.hi;
        const real4 h4 = h8.lo + h8.hi;
        const real2 h2 = h4.lo + h4.hi;
        pc[((size_t)kk * C + cc) * T + tap] = h2.x + h2.y;
      }
    }
  }
}
#endif

// Weight gradient, second pass: the sum over chunks, in a fixed order.
__kernel void conv_wgrad_reduce(const int n, const int nchunks, __global const real* partial, __global real* dw) {
  const int i = get_global_id(0);
  if (i >= n) return;
  real s = 0;
  for (int ch = 0; ch < nchunks; ++ch) s += partial[(size_t)ch * n + i];
  dw[i] = s;
}

// ---------------------------------------------------------------------------
// Reflection padding as PyTorch's ReflectionPad2d (the edge is not repeated).
__kernel void reflect_pad2d_fwd(const int total, const int H, const int W, const int pad, __global const real* x,
                                __global real* y) {
  const int i = get_global_id(0);
  if (i >= total) return;
  const int Wp = W + 2 * pad, Hp = H + 2 * pad;
  const int X = i % Wp;
  const int Y = (i / Wp) % Hp;
  const int q = i / (Wp * Hp);
  int yi = Y - pad, xi = X - pad;
  yi = yi < 0 ? -yi : (yi >= H ? 2 * (H - 1) - yi : yi);
  xi = xi < 0 ? -xi : (xi >= W ? 2 * (W - 1) - xi : xi);
  y[i] = x[((size_t)q * H + yi) * W + xi];
}

// Its gradient as a gather: source pixel y appears at padded rows y+pad,
// pad-y (when 1 <= y <= pad) and 2(H-1)-y+pad (when H-1-pad <= y <= H-2);
// pad < H keeps these distinct.
__kernel void reflect_pad2d_bwd(const int total, const int H, const int W, const int pad, __global const real* dy,
                                __global real* dx) {
  const int i = get_global_id(0);
  if (i >= total) return;
  const int Wp = W + 2 * pad, Hp = H + 2 * pad;
  const int x = i % W;
  const int y = (i / W) % H;
  const int q = i / (W * H);
  int rows[3], cols[3];
  int nr = 0, nc = 0;
  rows[nr++] = y + pad;
  if (y >= 1 && y <= pad) rows[nr++] = pad - y;
  if (y >= H - 1 - pad && y <= H - 2) rows[nr++] = 2 * (H - 1) - y + pad;
  cols[nc++] = x + pad;
  if (x >= 1 && x <= pad) cols[nc++] = pad - x;
  if (x >= W - 1 - pad && x <= W - 2) cols[nc++] = 2 * (W - 1) - x + pad;
  __global const real* g = dy + (size_t)q * Hp * Wp;
  real s = 0;
  for (int a = 0; a < nr; ++a)
    for (int b = 0; b < nc; ++b) s += g[rows[a] * Wp + cols[b]];
  dx[i] = s;
}
