// Self-supervised losses (spec 1.9-1.11, 2.6): SSIM and the photometric
// error, the per-pixel minimum with the auto-mask, edge-aware smoothness and
// the depth-consistency term. Images are N x C x H x W; per-pixel kernels run
// over (pixel, image or plane), the SSIM, photometric and smoothness ones
// over row tiles that loop along the pixels (launch_tiles), so that LLVM
// vectorises them (docs/writing_ops.md).

// A program built with AUTOMASK_KI and AUTOMASK_KR (the numbers of identity
// and reprojection terms) holds automask_min alone; the other kernels come
// from the program built without them.
#ifndef AUTOMASK_KI
#define SSIM_C1 ((real)0.0001)
#define SSIM_C2 ((real)0.0009)

// Reflection padding by one (ReflectionPad2d(1)): -1 -> 1, n -> n-2.
CLG_INLINE int reflect1(const int i, const int n) { return i < 0 ? -i : (i >= n ? 2 * n - 2 - i : i); }

// SSIM reads its windows from reflection-padded copies (ReflectionPad2d(1),
// made by ssim_pad) on (column, row, plane) launches: the taps of
// neighbouring work-items are then neighbouring addresses, which PoCL loads
// as vectors (reflected indices computed per pixel became vector gathers and
// ran at 0.6 GB/s).
__kernel void ssim_pad(CLG_PARAMS_ssim_pad) {
  const int xo = get_global_id(0), yo = get_global_id(1), q = get_global_id(2);
  const int Wp = W + 2, Hp = H + 2;
  if (xo >= Wp || yo >= Hp) return;
  const size_t src = ((size_t)q * H + reflect1(yo - 1, H)) * W + reflect1(xo - 1, W);
  const size_t dst = ((size_t)q * Hp + yo) * Wp + xo;
  Xp[dst] = X[src];
  Yp[dst] = Y[src];
}

// The five 3x3 window means around (x, y) of a padded plane (Wp = W + 2
// wide): mu_x, mu_y, E[x^2], E[y^2], E[xy].
CLG_INLINE void ssim_stats(__global const real* Xp, __global const real* Yp, const int x, const int y, const int Wp,
                           real* s) {
  real mx = 0, my = 0, xx = 0, yy = 0, xy = 0;
#pragma unroll
  for (int dy = 0; dy < 3; ++dy) {
    const int r = (y + dy) * Wp + x;
#pragma unroll
    for (int dx = 0; dx < 3; ++dx) {
      const real a = Xp[r + dx], b = Yp[r + dx];
      mx += a;
      my += b;
      xx += a * a;
      yy += b * b;
      xy += a * b;
    }
  }
  const real k = (real)1 / (real)9;
  s[0] = mx * k;
  s[1] = my * k;
  s[2] = xx * k;
  s[3] = yy * k;
  s[4] = xy * k;
}

// clamp((1 - SSIM) / 2, 0, 1) and, when grad is given, d/d(stats) scaled by
// g (zero where the clamp is active, as torch.clamp's backward).
CLG_INLINE real ssim_loss(const real* s, const real g, real* grad) {
  const real mx = s[0], my = s[1];
  const real sx = s[2] - mx * mx, sy = s[3] - my * my, sxy = s[4] - mx * my;
  const real A1 = (real)2 * mx * my + SSIM_C1, A2 = (real)2 * sxy + SSIM_C2;
  const real B1 = mx * mx + my * my + SSIM_C1, B2 = sx + sy + SSIM_C2;
  const real num = A1 * A2, den = B1 * B2;
  const real v = ((real)1 - num / den) * (real)0.5;
  if (grad) {
    const bool pass = v >= (real)0 && v <= (real)1;
    const real dn = pass ? -g * (real)0.5 / den : (real)0;
    const real dd = pass ? g * (real)0.5 * num / (den * den) : (real)0;
    grad[0] = dn * (real)2 * my * (A2 - A1) + dd * (real)2 * mx * (B2 - B1);
    grad[1] = dn * (real)2 * mx * (A2 - A1) + dd * (real)2 * my * (B2 - B1);
    grad[2] = dd * B1;
    grad[3] = dd * B1;
    grad[4] = dn * (real)2 * A1;
  }
  return fmin(fmax(v, (real)0), (real)1);
}

// Per channel: out [N,C,H,W].
__kernel void ssim_map(CLG_PARAMS_ssim_map) {
  const int x = get_global_id(0), y = get_global_id(1), plane = get_global_id(2);
  if (x >= W || y >= H) return;
  const size_t pp = (size_t)plane * (H + 2) * (W + 2);
  real s[5];
  ssim_stats(Xp + pp, Yp + pp, x, y, W + 2, s);
  out[((size_t)plane * H + y) * W + x] = ssim_loss(s, (real)0, 0);
}

// alpha mean_c(SSIM) + (1 - alpha) mean_c |x - y|: out [N,1,H,W]. A
// work-item covers cw x ch pixels of an image (launch_tiles): per row, each
// channel's terms are added into the output row by a loop over columns,
// which LLVM vectorises (per pixel, the statistics' x and y sums had been
// paired into 2-lane vectors first, see ssim_grad_stats).
__kernel void photometric_error(CLG_PARAMS_photometric_error) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, n = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, H);
  const int Wp = W + 2;
  for (int y = y0; y < y1; ++y) {
    __global real* restrict o = out + ((size_t)n * H + y) * W;
    for (int x = x0; x < x1; ++x) o[x] = (real)0;
    for (int c = 0; c < C; ++c) {
      const size_t pp = (size_t)(n * C + c) * (H + 2) * Wp;
      __global const real* xc = Xp + pp + (size_t)(y + 1) * Wp + 1;
      __global const real* yc = Yp + pp + (size_t)(y + 1) * Wp + 1;
      for (int x = x0; x < x1; ++x) {
        real s[5];
        ssim_stats(Xp + pp, Yp + pp, x, y, Wp, s);
        o[x] += alpha * ssim_loss(s, (real)0, 0) + ((real)1 - alpha) * fabs(xc[x] - yc[x]);
      }
    }
    for (int x = x0; x < x1; ++x) o[x] /= (real)C;
  }
}

// Backward pass 1: the gradient with respect to the five window means of
// every pixel, divided by 9 (the pool), written as 5 planes of [N*C*H*W].
// g_per_pixel: g is [N,1,H,W] shared by the C channels (photometric error),
// else [N,C,H,W]. scale multiplies g (alpha / C for the photometric error).
// A work-item covers cw x ch pixels of a plane (launch_tiles) and loops over
// them: in PoCL's loop over work-items, the SLP vectorizer had already paired
// the x and y statistics into 2-lane vectors, which kept the loop scalar
// ("instruction return type cannot be vectorized"); LLVM's loop vectorizer
// takes the column loop first.
__kernel void ssim_grad_stats(CLG_PARAMS_ssim_grad_stats) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, plane = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, H);
  const int P = H * W, NCP = planes * P;
  const size_t pp = (size_t)plane * (H + 2) * (W + 2);
  __global const real* gp = G + (size_t)(g_per_pixel ? plane / C : plane) * P;
  __global real* restrict cp = coef + (size_t)plane * P;
  const real k = (real)1 / (real)9;
  for (int y = y0; y < y1; ++y)
    for (int x = x0; x < x1; ++x) {
      const int p = y * W + x;
      real s[5], d[5];
      ssim_stats(Xp + pp, Yp + pp, x, y, W + 2, s);
      ssim_loss(s, gp[p] * scale, d);
#pragma unroll
      for (int j = 0; j < 5; ++j) cp[j * NCP + p] = d[j] * k;
    }
}

// How many taps of the reflected 3-window centred at p read index q.
CLG_INLINE int reflect_taps(const int p, const int q, const int n) {
  return (reflect1(p - 1, n) == q) + (p == q) + (reflect1(p + 1, n) == q);
}

// Backward pass 2: the transpose of the reflected pool, gathered: a pixel q
// receives from the windows (at most 3 x 3 centres) that read it, counting
// reflected taps twice. Then the chain rule through the window means, and
// the L1 term's sign(x - y). A work-item covers cw x ch pixels of a plane
// (launch_tiles). Rows are weighted as a whole (wy below); columns 2 to
// W - 3 take the three windows beside them once each, so their sums read
// the coefficients at consecutive addresses; the two columns at each end
// weigh every tap (a per-pixel scan with conditional addresses had PoCL
// gather every coefficient: 2.5 GB/s). The same sums in the same order
// either way: dy, then dx, with weights 0 for windows that do not exist.

// Pixel (qx, qy)'s sums S over the columns of its windows, taps weighed
// one by one; rows as ssim_grad_apply prepares them.
CLG_INLINE void ssim_apply_sums_checked(__global const real* cp, const int NCP, const int qx, const int W,
                                        const real* wy, const int* rofs, real* S) {
  // Rolled: at most four columns a row take this path, and its nine
  // unrolled taps had been half the kernel's code generation (0.55 s).
#pragma unroll 1
  for (int dy = 0; dy < 3; ++dy)
#pragma unroll 1
    for (int dx = -1; dx <= 1; ++dx) {
      const int px = qx + dx;
      const real w = (px >= 0 && px < W) ? wy[dy] * (real)reflect_taps(px, qx, W) : (real)0;
      const int i = rofs[dy] + (w != (real)0 ? px : qx);
#pragma unroll
      for (int j = 0; j < 5; ++j) S[j] += w * cp[j * NCP + i];
    }
}

// The gradients of pixel i (q within its plane) from its sums S.
CLG_INLINE void ssim_apply_finish(const real* S, const int i, const int q, const int plane, const int P, const int C,
                                  const int g_per_pixel, const real l1_scale, __global const real* restrict X,
                                  __global const real* restrict Y, __global const real* restrict G,
                                  __global real* restrict GX, __global real* restrict GY) {
  const real x = X[i], y = Y[i];
  real gx = S[0] + (real)2 * x * S[2] + y * S[4];
  real gy = S[1] + (real)2 * y * S[3] + x * S[4];
  if (l1_scale != (real)0) {
    const real g = g_per_pixel ? G[(plane / C) * P + q] : G[i];
    const real d = x - y;
    const real sg = d > (real)0 ? (real)1 : (d < (real)0 ? (real)-1 : (real)0);
    gx += l1_scale * g * sg;
    gy -= l1_scale * g * sg;
  }
  GX[i] = gx;
  GY[i] = gy;
}

CLG_INLINE void ssim_grad_apply_tile(const int P, const int W, const int H, const int C, const int g_per_pixel,
                                     const real l1_scale, const int planes, __global const real* restrict X,
                                     __global const real* restrict Y, __global const real* restrict G,
                                     __global const real* restrict coef, __global real* restrict GX,
                                     __global real* restrict GY, const int cw, const int ch, const bool interior) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, plane = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, H);
  const int NCP = planes * P;
  __global const real* cp = coef + (size_t)plane * P;
  // Without the interior loop every column takes the checked sums.
  const int inner_lo = interior ? clamp(2, x0, x1) : x1, inner_hi = interior ? clamp(W - 2, inner_lo, x1) : x1;
  for (int qy = y0; qy < y1; ++qy) {
    // The rows of the windows that read row qy, weighted by how many of
    // their taps land on it (0: no such window; its row index then qy's).
    real wy[3];
    int rofs[3];
#pragma unroll
    for (int dy = 0; dy < 3; ++dy) {
      const int py = qy + dy - 1;
      const int w = (py >= 0 && py < H) ? reflect_taps(py, qy, H) : 0;
      wy[dy] = (real)w;
      rofs[dy] = (w ? py : qy) * W;
    }
    // The edge columns (at most two at each end of the map) through one
    // loop: a copy of the checked sums per end had made the kernel's code
    // generation 1.8 s.
    const int left = inner_lo - x0, edges = left + (x1 - max(inner_hi, inner_lo));
    for (int e = 0; e < edges; ++e) {
      const int qx = e < left ? x0 + e : max(inner_hi, inner_lo) + (e - left);
      real S[5] = {0, 0, 0, 0, 0};
      ssim_apply_sums_checked(cp, NCP, qx, W, wy, rofs, S);
      ssim_apply_finish(S, plane * P + qy * W + qx, qy * W + qx, plane, P, C, g_per_pixel, l1_scale, X, Y, G, GX, GY);
    }
    for (int qx = inner_lo; qx < inner_hi; ++qx) {
      real S[5] = {0, 0, 0, 0, 0};
#pragma unroll
      for (int dy = 0; dy < 3; ++dy)
#pragma unroll
        for (int dx = -1; dx <= 1; ++dx)
#pragma unroll
          for (int j = 0; j < 5; ++j) S[j] += wy[dy] * cp[j * NCP + rofs[dy] + qx + dx];
      ssim_apply_finish(S, plane * P + qy * W + qx, qy * W + qx, plane, P, C, g_per_pixel, l1_scale, X, Y, G, GX, GY);
    }
  }
}

// ssim_grad_apply, and ssim_grad_apply_checked with every column through
// the checked sums (the same sums in the same order): a cold start's first
// steps run that one, 0.35 s of code generation fewer (EmitContext::kernel's
// generic build).
#define SSIM_GRAD_APPLY_KERNEL(name, interior)                                                                  \
  __kernel void name(CLG_PARAMS_ssim_grad_apply) {                                                              \
    ssim_grad_apply_tile(P, W, H, C, g_per_pixel, l1_scale, planes, X, Y, G, coef, GX, GY, cw, ch, interior);   \
  }
SSIM_GRAD_APPLY_KERNEL(ssim_grad_apply, true)
SSIM_GRAD_APPLY_KERNEL(ssim_grad_apply_checked, false)
#undef SSIM_GRAD_APPLY_KERNEL

#endif  // AUTOMASK_KI

// ---------------------------------------------------------------- auto-mask minimum

// murmur3's finaliser: a full-avalanche 32-bit mix.
CLG_INLINE uint murmur3_fmix32(uint h) {
  h ^= h >> 16;
  h *= 0x85ebca6bu;
  h ^= h >> 13;
  h *= 0xc2b2ae35u;
  h ^= h >> 16;
  return h;
}

// Box-Muller's logarithm and cosine, as polynomials of the two 24-bit
// uniforms' integers: PoCL's log and cos cost 12 and 20 ns an element
// here (exp 1 ns: they are not vectorised), which made the noise most of
// the automask's time (17 ms a call at 256x320, batch 2). Both agree with
// the library functions to 1e-12 (tests/test_loss.cpp, which computes the
// same polynomials in double as the reference).
//
// log(k / 2^24) for k in [1, 2^24]: k = 2^e m with m in [sqrt(1/2), sqrt(2)),
// log m = 2 atanh(s), s = (m - 1) / (m + 1), |s| < 0.172, to s^13.
CLG_INLINE real noise_log(const uint k) {
  int e = 31 - (int)clz(k);
  real m = (real)k / (real)(1u << e);  // exact: a power of two
  if (m > (real)1.4142135623730951) {
    m *= (real)0.5;
    ++e;
  }
  const real s = (m - (real)1) / (m + (real)1), s2 = s * s;
  real series = (real)(1.0 / 13);  // 1 + s^2/3 + s^4/5 + ... + s^12/13
  series = (real)(1.0 / 11) + s2 * series;
  series = (real)(1.0 / 9) + s2 * series;
  series = (real)(1.0 / 7) + s2 * series;
  series = (real)(1.0 / 5) + s2 * series;
  series = (real)(1.0 / 3) + s2 * series;
  series = (real)1 + s2 * series;
  return (real)2 * s * series + (real)(e - 24) * (real)0.6931471805599453;
}

// 1 - t2 r5 (1 - t2 r4 (... (1 - t2 r0))): the Taylor series of cos t
// (r = 1/(11*12), ..., 1/(1*2)) and of sin(t)/t (r = 1/(12*13), ..., 1/(2*3))
// in nested form.
CLG_INLINE real nested_series(const real t2, const real r0, const real r1, const real r2, const real r3,
                              const real r4, const real r5) {
  real v = (real)1 - t2 * r0;
  v = (real)1 - t2 * r1 * v;
  v = (real)1 - t2 * r2 * v;
  v = (real)1 - t2 * r3 * v;
  v = (real)1 - t2 * r4 * v;
  return (real)1 - t2 * r5 * v;
}

// cos(2 pi j / 2^24) for j in [0, 2^24): the quadrant from j's top two bits,
// the angle within it folded to [0, pi/4] (exactly, on the integer), and
// Taylor series of its cosine and sine to t^12 and t^13.
CLG_INLINE real noise_cos(const uint j) {
  const uint q = j >> 22, r = j & 0x3FFFFFu;
  const bool folded = r > 0x200000u;  // past pi/4: cos t = sin(pi/2 - t)
  const real t = (real)(folded ? 0x400000u - r : r) * (real)(6.283185307179586 / 16777216.0), t2 = t * t;
  const real c = nested_series(t2, (real)(1.0 / 132), (real)(1.0 / 90), (real)(1.0 / 56), (real)(1.0 / 30),
                               (real)(1.0 / 12), (real)(1.0 / 2));
  const real sn = t * nested_series(t2, (real)(1.0 / 156), (real)(1.0 / 110), (real)(1.0 / 72), (real)(1.0 / 42),
                                    (real)(1.0 / 20), (real)(1.0 / 6));
  const real cos_r = folded ? sn : c, sin_r = folded ? c : sn;
  // Quadrants 1 and 3 take the sine, 1 and 2 the minus sign. (As two
  // selects: a chain of four compares kept the kernel scalar, 3x slower.)
  const real v = (q & 1u) ? sin_r : cos_r;
  return ((q + 1u) & 2u) ? -v : v;
}

// N(0,1) for element `index` of the run keyed by (seed, counter): two
// hashed uniforms u1 = (h1/2^8 + 1) / 2^24 in (0, 1] and u2 = (h2/2^8) / 2^24
// in [0, 1) through Box-Muller, sqrt(-2 log u1) cos(2 pi u2). Stateless,
// so the backward pass could regenerate exactly the noise of the forward pass.
CLG_INLINE real gauss_noise(const uint seed, const uint counter, const uint index) {
  const uint base = murmur3_fmix32(seed ^ murmur3_fmix32(counter + 0x9e3779b9u));
  const uint h1 = murmur3_fmix32(base ^ (index * 2u + 1u));
  const uint h2 = murmur3_fmix32(base ^ (index * 2u + 2u));
  return sqrt((real)-2 * noise_log((h1 >> 8) + 1u)) * noise_cos(h2 >> 8);
}

CLG_INLINE uint counter_value(const int has_counter, __global const real* CNT) {
  return has_counter ? (uint)(long)CNT[0] : 0u;
}

#ifdef AUTOMASK_KI
// The smallest candidate (first on ties): identity terms (with the noise)
// first, then the reprojection terms, as Monodepth2 concatenates them. The
// numbers of terms are build constants: PoCL vectorises a kernel across
// work-items only when no loop is left inside it (LLVM vectorises innermost
// loops), and with loops over runtime counts automask_min ran scalar (7 ms a
// call at 256x320, batch 2). The winner's index is kept for the gradient,
// which so needs neither the candidates nor the noise.
__kernel void automask_min(CLG_PARAMS_automask_min) {
  // n_mul, n_add: this process's sample n is sample n * n_mul + n_add of a
  // data-parallel job's global batch, whose index the noise hashes.
  const int p = flat_global_id(), n = get_global_id(2), gn = n * n_mul + n_add;
  if (p >= P) return;
  const uint counter = counter_value(has_counter, CNT);
  int best = -1;
  real bv = (real)0;
#pragma unroll
  for (int k = 0; k < AUTOMASK_KI + AUTOMASK_KR; ++k) {
    real v;
    if (k < AUTOMASK_KI) {
      const int i = (n * AUTOMASK_KI + k) * P + p;
      v = ID[i];
      if (noise_std != (real)0) v += noise_std * gauss_noise(seed, counter, (uint)((gn * AUTOMASK_KI + k) * P + p));
    } else {
      v = RP[(n * AUTOMASK_KR + k - AUTOMASK_KI) * P + p];
    }
    if (best < 0 || v < bv) {
      best = k;
      bv = v;
    }
  }
  out[n * P + p] = bv;
  mask[n * P + p] = best >= AUTOMASK_KI ? (real)1 : (real)0;
  winner[n * P + p] = (real)best;
}
#else

__kernel void automask_min_grad(CLG_PARAMS_automask_min_grad) {
  const int p = flat_global_id(), n = get_global_id(2);
  if (p >= P) return;
  const int k = (int)winner[n * P + p];
  const real g = G[n * P + p];
  for (int j = 0; j < Ki; ++j) GID[(n * Ki + j) * P + p] = j == k ? g : (real)0;
  for (int j = 0; j < Kr; ++j) GRP[(n * Kr + j) * P + p] = Ki + j == k ? g : (real)0;
}

// ---------------------------------------------------------------- edge-aware smoothness

// exp(-mean_c |I(a) - I(b)|) for two pixel offsets of image n. Loops of max_channels (a build constant at
// the call sites of the unrolled kernels): channels past C read channel
// C - 1 and add nothing, the same sums in the same order.
CLG_INLINE real edge_weight(__global const real* I, const int C, const int P, const int a, const int b,
                            const int max_channels) {
  real s = 0;
#pragma unroll
  for (int c = 0; c < max_channels; ++c) {
    const int cc = min(c, C - 1);
    const real t = fabs(I[cc * P + a] - I[cc * P + b]);
    s += c < C ? t : (real)0;
  }
  return exp(-s / (real)C);
}

CLG_INLINE real sgn(const real d) { return d > (real)0 ? (real)1 : (d < (real)0 ? (real)-1 : (real)0); }

// The smoothness kernels run over row tiles (launch_tiles: cw x ch pixels
// of an image a work-item) and take a pixel's neighbours in the row from
// the column loop: the left and right ones exist but in the first and last
// columns, which go through the same code with those terms switched off
// (has_l, has_r: constants in the inner loop, so that its branches fold and
// LLVM vectorises it); the upper and lower ones are the same for a whole
// row, read at the pixel itself where absent and selected out. (A work-item
// per pixel with p % W, p / W and a channel loop inside ran scalar: 0.5-0.8
// GB/s.) Up to kSmoothChannels image channels unrolled, any number in the
// _any kernels.
#define kSmoothChannels 4

// Per pixel: sx |d(x) - d(x+1)| e_x + sy |d(y) - d(y+1)| e_y, where sx, sy
// are 1 / (number of terms), so the sum over all pixels is
// mean(g_x) + mean(g_y).
CLG_INLINE real smoothness_value(__global const real* d, __global const real* im, const int C, const int P,
                                 const int p, const int has_r, const int down, const real sx, const real sy,
                                 const int max_channels) {
  real v = 0;
  if (has_r) v += sx * fabs(d[p] - d[p + 1]) * edge_weight(im, C, P, p, p + 1, max_channels);
  const real t = sy * fabs(d[p] - d[p + down]) * edge_weight(im, C, P, p, p + down, max_channels);
  v += down ? t : (real)0;
  return v;
}

CLG_INLINE void smoothness_map_rows(const int P, const int W, const int H, const int C, const real sx,
                                    const real sy, __global const real* restrict D, __global const real* restrict I,
                                    __global real* restrict out, const int cw, const int ch, const int max_channels) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, n = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, H);
  __global const real* d = D + n * P;
  __global const real* im = I + n * C * P;
  __global real* o = out + n * P;
  for (int y = y0; y < y1; ++y) {
    const int down = y + 1 < H ? W : 0;
    for (int x = x0; x < min(x1, W - 1); ++x)
      o[y * W + x] = smoothness_value(d, im, C, P, y * W + x, 1, down, sx, sy, max_channels);
    if (x1 == W) o[y * W + W - 1] = smoothness_value(d, im, C, P, y * W + W - 1, 0, down, sx, sy, max_channels);
  }
}

__kernel void smoothness_map(CLG_PARAMS_smoothness_map) {
  smoothness_map_rows(P, W, H, C, sx, sy, D, I, out, cw, ch, kSmoothChannels);
}

__kernel void smoothness_map_any(CLG_PARAMS_smoothness_map) {
  smoothness_map_rows(P, W, H, C, sx, sy, D, I, out, cw, ch, C);
}

// Gather form: pixel q is in the x term of q and q-1 and the y term of q and
// q-W.
CLG_INLINE real smoothness_grad_value(__global const real* d, __global const real* im, __global const real* g,
                                      const int C, const int P, const int q, const int has_l, const int has_r,
                                      const int up, const int down, const real sx, const real sy,
                                      const int max_channels) {
  real s = 0;
  if (has_r) s += sx * g[q] * edge_weight(im, C, P, q, q + 1, max_channels) * sgn(d[q] - d[q + 1]);
  if (has_l) s -= sx * g[q - 1] * edge_weight(im, C, P, q - 1, q, max_channels) * sgn(d[q - 1] - d[q]);
  const real td = sy * g[q] * edge_weight(im, C, P, q, q + down, max_channels) * sgn(d[q] - d[q + down]);
  s += down ? td : (real)0;
  const real tu = sy * g[q - up] * edge_weight(im, C, P, q - up, q, max_channels) * sgn(d[q - up] - d[q]);
  s -= up ? tu : (real)0;
  return s;
}

CLG_INLINE void smoothness_grad_disp_rows(const int P, const int W, const int H, const int C, const real sx,
                                          const real sy, __global const real* restrict D,
                                          __global const real* restrict I, __global const real* restrict G,
                                          __global real* restrict GD, const int cw, const int ch,
                                          const int max_channels) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, n = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, H);
  __global const real* d = D + n * P;
  __global const real* im = I + n * C * P;
  __global const real* g = G + n * P;
  __global real* o = GD + n * P;
  for (int y = y0; y < y1; ++y) {
    const int up = y > 0 ? W : 0, down = y + 1 < H ? W : 0;
    const int inner_lo = clamp(1, x0, x1), inner_hi = clamp(W - 1, inner_lo, x1);
    // The first and last columns through one loop (a copy of the checked
    // code per end had made the kernel's code generation 1.2 s).
    const int left = inner_lo - x0, edges = left + (x1 - max(inner_hi, inner_lo));
    for (int e = 0; e < edges; ++e) {
      const int x = e < left ? x0 + e : max(inner_hi, inner_lo) + (e - left);
      o[y * W + x] = smoothness_grad_value(d, im, g, C, P, y * W + x, x > 0, x + 1 < W, up, down, sx, sy,
                                           max_channels);
    }
    for (int x = inner_lo; x < inner_hi; ++x)
      o[y * W + x] = smoothness_grad_value(d, im, g, C, P, y * W + x, 1, 1, up, down, sx, sy, max_channels);
  }
}

__kernel void smoothness_grad_disp(CLG_PARAMS_smoothness_grad_disp) {
  smoothness_grad_disp_rows(P, W, H, C, sx, sy, D, I, G, GD, cw, ch, kSmoothChannels);
}

__kernel void smoothness_grad_disp_any(CLG_PARAMS_smoothness_grad_disp) {
  smoothness_grad_disp_rows(P, W, H, C, sx, sy, D, I, G, GD, cw, ch, C);
}

// d/dI of t = s |dd| exp(-mean_c |I(a) - I(b)|): -t/C sgn(I(a) - I(b)) at a, the
// opposite at b. (Not on the training step's path: the images take no
// gradient. Any C, a pixel at a time.)
__kernel void smoothness_grad_image(CLG_PARAMS_smoothness_grad_image) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, n = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, H);
  __global const real* d = D + n * P;
  __global const real* im = I + n * C * P;
  __global const real* g = G + n * P;
  const real invC = (real)1 / (real)C;
  for (int y = y0; y < y1; ++y)
    for (int x = x0; x < x1; ++x) {
      const int q = y * W + x;
      real tr = 0, tl = 0, td = 0, tu = 0;  // terms with the right, left, lower, upper neighbour
      if (x + 1 < W) tr = sx * g[q] * fabs(d[q] - d[q + 1]) * edge_weight(im, C, P, q, q + 1, C) * invC;
      if (x > 0) tl = sx * g[q - 1] * fabs(d[q - 1] - d[q]) * edge_weight(im, C, P, q - 1, q, C) * invC;
      if (y + 1 < H) td = sy * g[q] * fabs(d[q] - d[q + W]) * edge_weight(im, C, P, q, q + W, C) * invC;
      if (y > 0) tu = sy * g[q - W] * fabs(d[q - W] - d[q]) * edge_weight(im, C, P, q - W, q, C) * invC;
      for (int c = 0; c < C; ++c) {
        __global const real* ic = im + c * P;
        real s = 0;
        if (x + 1 < W) s -= tr * sgn(ic[q] - ic[q + 1]);
        if (x > 0) s += tl * sgn(ic[q - 1] - ic[q]);
        if (y + 1 < H) s -= td * sgn(ic[q] - ic[q + W]);
        if (y > 0) s += tu * sgn(ic[q - W] - ic[q]);
        GI[(n * C + c) * P + q] = s;
      }
    }
}

// ---------------------------------------------------------------- depth consistency

// mask |z - s| / (z + s), exactly 0 (not NaN) where the mask is 0.
__kernel void depth_consistency_map(CLG_PARAMS_depth_consistency_map) {
  const int i = flat_global_id();
  if (i >= n) return;
  const real z = Z[i], s = S[i];
  out[i] = M[i] > (real)0 ? M[i] * fabs(z - s) / (z + s) : (real)0;
}

__kernel void depth_consistency_grad(CLG_PARAMS_depth_consistency_grad) {
  const int i = flat_global_id();
  if (i >= n) return;
  if (!(M[i] > (real)0)) {
    GZ[i] = (real)0;
    GS[i] = (real)0;
    return;
  }
  const real z = Z[i], s = S[i], r = z - s, inv = (real)1 / (z + s);
  const real f = fabs(r) * inv * inv, sg = sgn(r) * inv, g = G[i] * M[i];
  GZ[i] = g * (sg - f);
  GS[i] = g * (-sg - f);
}
#endif  // AUTOMASK_KI
