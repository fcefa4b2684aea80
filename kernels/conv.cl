// 2-D convolution (graph/ops/conv.cpp) and reflection padding.
//
// Layout trick shared by the kernels below: the input is first gathered into
// a padded copy split into STRIDE x STRIDE phase planes (plane (py,px) holds
// padded pixels (u*S+py, v*S+px)), each plane Wq wide. Output pixel (oy,ox)
// then reads plane pixel (oy + ky/S, ox + kx/S) of phase (ky%S, kx%S), so
// that on the flattened index j = oy*Wq + ox every tap is a constant offset:
// 16 neighbouring outputs read 16 neighbouring inputs with one unaligned
// vector load, no bounds checks and no stride. Columns ox >= Wout of the
// flattened grid are computed and dropped (a 2p/(W+2p) overhead). Where
// the padding is zeros and the conv is stride 1 and centred (DIRECT below),
// the kernels read the source itself on its own W-wide grid instead and
// leave the padding's lanes out of their FMAs.

// A program built for one kernel variant (the -D constants below) holds
// that kernel alone: the shared kernels come from the base program, and
// compiling them into each of the ~30 variants of a training graph would
// cost a clang and LLVM pass over them per variant on a cold start. Variant
// kernels are named through CLG_VARIANT_KERNEL, so that the runtime can also
// build many variants as copies of this file in one program (a bundle,
// runtime/runtime.h), which is why everything outside the variant sections
// is guarded against a second definition.
#undef CONV_VARIANT
#if defined(KB) || defined(FKV) || defined(TKV) || defined(WKB) || defined(PKB)
#define CONV_VARIANT
#endif

#ifndef CONV_TAP_OFFSET
#define CONV_TAP_OFFSET
// Where tap (ky, kx) of output j = 0 reads in the gathered phase planes of
// one channel: phase plane (ky%S, kx%S) of the phx kept per row, shifted by
// (ky/S, kx/S). (Constant when its arguments are build constants.)
CLG_INLINE int tap_offset(const int ky, const int kx, const int S, const int phx, const int plane, const int Wq) {
  return ((ky % S) * phx + kx % S) * plane + (ky / S) * Wq + kx / S;
}

// Accumulators that wait in private memory between passes start at zero,
// and move between there and the registers whole (n a build constant: the
// copy unrolls, and register arrays stay in registers).
CLG_INLINE void zero_vectors(real16* v, const int n) {
  for (int i = 0; i < n; ++i) v[i] = (real16)0;
}
CLG_INLINE void copy_vectors(real16* dst, const real16* src, const int n) {
#pragma unroll
  for (int i = 0; i < n; ++i) dst[i] = src[i];
}

// Where sample n's panel of the KG channels from k0 on starts in dy's
// channels-last copy, dyt[N][Kpad/KG][Hout*Wq][KG] (conv_dy_channels_last
// writes it, conv_wgrad_t reads it).
CLG_INLINE size_t dyt_panel_offset(const int n, const int k0, const int Kpad, const int KG, const int Hout,
                                   const int Wq) {
  return ((size_t)n * (Kpad / KG) + k0 / KG) * Hout * Wq * KG + k0 % KG;
}
#endif

#ifndef CONV_STORE_VECTOR_ROWS
#define CONV_STORE_VECTOR_ROWS
// A vector of 16 consecutive positions of a flattened grid (Hout rows of
// Wq >= 16 positions, the first Wout of them real; rows row_stride apart
// in o) from (oy, ox): its real lanes, in at most two masked stores.
CLG_INLINE void store16_grid(const real16 r, __global real* o, const int oy, const int ox, const int Hout,
                             const int Wout, const int Wq, const int row_stride) {
  const int n1 = min(16, Wout - ox), next = Wq - ox;
  if (n1 > 0) store16_lanes(r, o + oy * row_stride + ox, 0, n1);
  if (next < 16 && oy + 1 < Hout) store16_lanes(r, o + (oy + 1) * row_stride - next, next, min(16, next + Wout));
}

// The same on a grid without dropped columns (rows of wd >= 16), from
// column x of `row`: the lanes past the row's end (if next_row) at the
// start of the next row.
CLG_INLINE void store16_across_row(const real16 v, __global real* row, const int x, const int wd, const int row_stride,
                                   const bool next_row) {
  store16_grid(v, row, 0, x, next_row ? 2 : 1, wd, wd, row_stride);
}

// 16 outputs of a 1x1 stride-2 input gradient's one phase with taps, from
// (oy, ox) of its Hout x wd grid (flattened, rows of wd >= 8), into dx of
// 2 Hout x 2 wd at (2 oy, 2 ox): each value followed by a zero in the even
// rows, zeros in the odd rows below them, so that dx needs no fill and no
// merge of phase planes.
CLG_INLINE void store_zero_gaps(const real16 r, __global real* o, const int oy, const int ox, const int Hout,
                                const int wd) {
  const real16 z = (real16)0;
  const real16 lo = CLG_SHUFFLE2(r, z, 0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
  const real16 hi = CLG_SHUFFLE2(r, z, 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
  // On the grid of the even rows (rows of 2 wd, 4 wd apart), hi starts 16
  // positions after lo.
  const int w2 = 2 * wd, xh = 2 * ox + 16, yh = oy + xh / w2, xhr = xh - (yh - oy) * w2;
  __global real* even = o + oy * 2 * w2;
  store16_across_row(lo, even, 2 * ox, w2, 2 * w2, oy + 1 < Hout);
  store16_across_row(z, even + w2, 2 * ox, w2, 2 * w2, oy + 1 < Hout);
  if (yh < Hout) {
    __global real* even_h = o + yh * 2 * w2;
    store16_across_row(hi, even_h, xhr, w2, 2 * w2, yh + 1 < Hout);
    store16_across_row(z, even_h + w2, xhr, w2, 2 * w2, yh + 1 < Hout);
  }
}

// The 16 outputs of flattened grid positions j..j+15 (row oy, column ox of
// the Wq-wide grid) that are real pixels (column < Wout, row < Hout), stored
// at o + row * row_stride + column * osx: one masked store per row where
// osx is 1 (store16_lanes), element by element otherwise. Not inlined: the
// forward kernel's KB*PX unrolled stores would each carry a copy (0.6 s
// more code generation per variant), and it runs work-groups of one, so
// there is nothing to vectorise across work-items.
__attribute__((noinline)) void store_vector_rows(const real16 r, __global real* o, const int j, const int oy,
                                                 const int ox, const int Hout, const int Wout, const int Wq,
                                                 const int row_stride, const int osx) {
  if (osx == 1) {
    for (int y = oy; y < Hout; ++y) {
      const int lo = max(0, y * Wq - j), hi = min(16, y * Wq - j + Wout);
      if (lo >= 16) break;
      if (hi > lo) store16_lanes(r, o + y * row_stride + (j - y * Wq), lo, hi);
    }
    return;
  }
  real tmp[16];
  vstore16(r, 0, tmp);
  int y = oy, x = ox;
  for (int l = 0; l < 16; ++l) {
    if (y < Hout && x < Wout) o[y * row_stride + x * osx] = tmp[l];
    if (++x == Wq) {
      x = 0;
      ++y;
    }
  }
}
#endif

#ifndef CONV_TRANSPOSE16
#define CONV_TRANSPOSE16
// Transposes the 16 x 16 block r in registers: four perfect-shuffle passes
// (each interleaving rows i and i+8) rotate the 8-bit element address by
// one bit each, and four rotations swap row and column.
CLG_INLINE void transpose16(real16 r[16]) {
#pragma unroll
  for (int pass = 0; pass < 4; ++pass) {
    real16 t[16];
#pragma unroll
    for (int i = 0; i < 8; ++i) {
      t[2 * i] = CLG_SHUFFLE2(r[i], r[i + 8], 0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
      t[2 * i + 1] = CLG_SHUFFLE2(r[i], r[i + 8], 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    }
#pragma unroll
    for (int i = 0; i < 16; ++i) r[i] = t[i];
  }
}
#endif

#ifndef CONV_VARIANT
// ---------------------------------------------------------------------------
// Gather: dst[n][c][py*phx+px][r] for r < plane, r = u*Wq + v, takes the
// virtual padded image at (Y, X) = (u*S+py, v*S+px). The virtual image is the
// source shifted by (pad_t, pad_l), with zeros (mode 0) or reflections
// (mode 1) outside it and zeros beyond Hp x Wp and past row Hq. Only the phases some tap
// reads are kept: phx x (nph/phx) of the S x S.

// One element of a gathered row, every case handled (the row's edges).
CLG_INLINE real gather_one(__global const real* restrict srow, const int v, const int S, const int px, const int W,
                           const int Wp, const int pad_l, const int mode) {
  const int X = v * S + px;
  int xi = X - pad_l;
  bool ok = X < Wp;
  if (mode == 1) xi = xi < 0 ? -xi : (xi >= W ? 2 * (W - 1) - xi : xi);
  ok = ok && xi >= 0 && xi < W;
  return ok ? srow[xi] : (real)0;
}

// One work-item per phase plane (work-groups of one: PoCL's cost per
// work-group is paid per plane, not per row: a work-item per row runs at
// 6-8 GB/s); the index arithmetic is done once per row, and the row's
// interior, where every column reads the source directly, is a plain copy
// that LLVM vectorises.
__kernel void conv_gather(CLG_PARAMS_conv_gather) {
  // planes counts work-items: one per phase plane, or, for stride 2 with
  // both column phases kept (pairs), one per pair of column phases, which
  // reads each source row once, contiguously, and splits it into the two
  // planes (each phase reading every other element runs at 10 GB/s), or,
  // with all four phases kept (quads, set by the caller for pairs only),
  // one per channel plane, which reads the source's rows in order.
  const int pairs = S == 2 && phx == 2;
  const int q = get_global_id(0);
  if (q >= planes) return;
  const int ph0 = quads ? 0 : pairs ? 2 * (q % (nph / 2)) : q % nph;
  const int nc = quads ? q : pairs ? q / (nph / 2) : q / nph;
  const int px = ph0 % phx;
  const int row_phases = quads ? 2 : 1;
  // Interior columns: 0 <= v*S + px - pad_l < W and X < Wp (for a pair:
  // of both phases).
  int v0 = clamp((pad_l - px + S - 1) / S, 0, Wq);
  int v1 = clamp((min(pad_l + W, Wp) - px + S - 1) / S, v0, Wq);
  if (pairs) {
    v0 = max(v0, clamp((pad_l - 1 + S - 1) / S, 0, Wq));
    v1 = max(v0, min(v1, clamp((min(pad_l + W, Wp) - 1 + S - 1) / S, 0, Wq)));
  }
  for (int u = 0; u < rows; ++u) {
    for (int r = 0; r < row_phases; ++r) {
      const int ph = ph0 + r * phx, py = ph / phx;
      const int Y = u * S + py;
      int yi = Y - pad_t;
      bool rowok = u < Hq && Y < Hp;
      if (mode == 1) yi = yi < 0 ? -yi : (yi >= H ? 2 * (H - 1) - yi : yi);
      rowok = rowok && yi >= 0 && yi < H;
      const size_t q0 = (size_t)nc * nph + ph;
      __global real* restrict drow = dst + q0 * plane + u * Wq;
      __global real* restrict drow1 = drow + plane;
      const int nv = min(Wq, plane - u * Wq);
      if (!rowok) {
        for (int v = 0; v < nv; ++v) drow[v] = (real)0;
        if (pairs)
          for (int v = 0; v < nv; ++v) drow1[v] = (real)0;
        continue;
      }
      __global const real* restrict srow = src + ((size_t)nc * H + yi) * W;
      const int a = min(v0, nv), b = min(v1, nv);
      // The columns before the interior and after it through one loop (a
      // copy of the checked element per end and phase would be most of the
      // kernel's code generation).
      const int edges = a + (nv - b);
      for (int e = 0; e < edges; ++e) {
        const int v = e < a ? e : b + (e - a);
        drow[v] = gather_one(srow, v, S, px, W, Wp, pad_l, mode);
        if (pairs) drow1[v] = gather_one(srow, v, S, 1, W, Wp, pad_l, mode);
      }
      __global const real* restrict sp = srow + px - pad_l;
      // Stride 1 and 2 in whole vectors, the row's last part with a masked
      // store (store16_lanes): rows are short (6 to 82 columns here), and the
      // scalar remainder of a vectorised loop is most of a short row's time.
      // The last loads read up to 31 elements past the row, within the next
      // row or the read slack the executor leaves after every buffer.
      if (pairs || S == 2) {
        for (int v = a; v < b; v += 16) {
          const real16 lo = vload16(0, sp + 2 * v), hi = vload16(1, sp + 2 * v);
          const int n = min(16, b - v);
          store16_lanes(CLG_SHUFFLE2(lo, hi, 0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30), drow + v, 0, n);
          if (pairs)
            store16_lanes(CLG_SHUFFLE2(lo, hi, 1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31), drow1 + v, 0,
                          n);
        }
      } else if (S == 1) {
        for (int v = a; v < b; v += 16) store16_lanes(vload16(0, sp + v), drow + v, 0, min(16, b - v));
      } else {
        for (int v = a; v < b; ++v) drow[v] = sp[v * S];
      }
    }
  }
}

// Weight repacks: wp[kb][ci][tap][kk] = weight of output channel kb*KB+kk and
// input channel ci at tap (ty, tx) of a KH x KW kernel, zero past Kout, so that
// the forward kernels read KB consecutive values per tap. An input
// gradient's packing comes from w [Cin][Kout][wkh][wkw]: tap (ty, tx) is w's
// tap (ry + ws*(KH-1-ty), rx + ws*(KW-1-tx)), flipped, and for a strided conv
// only the taps reaching one phase of the input.

// Weight tap (ty, tx) of a KH_ x KW_ phase (ry, rx) of a wkw-wide kernel
// with stride ws, flipped: the input gradient's tap order.
CLG_INLINE int transposed_src_tap(const int ty, const int tx, const int KH_, const int KW_, const int wkw,
                                  const int ws, const int ry, const int rx) {
  return (ry + ws * (KH_ - 1 - ty)) * wkw + rx + ws * (KW_ - 1 - tx);
}

// The transposed packing of input channel ci (w's dim 0, a row block of
// Kout x wkh*wkw values) for one phase (ry, rx) of KH_ x KW_ taps, from
// output channel k_from on (the rows before it packed elsewhere).
CLG_INLINE void repack_transposed(__global const real* restrict src, __global real* restrict wp, const int ci,
                                  const int Cin, const int Kout, const int KBv, const int KH_, const int KW_,
                                  const int wkh, const int wkw, const int ws, const int ry, const int rx,
                                  const int k_from) {
  const int wt = wkh * wkw, T = KH_ * KW_, nkb = (Kout + KBv - 1) / KBv;
  for (int kb = k_from / KBv; kb < nkb; ++kb) {
    const int k0 = max(kb * KBv, k_from) - kb * KBv, kvalid = min(KBv, Kout - kb * KBv);
    __global real* restrict dst = wp + ((size_t)kb * Cin + ci) * T * KBv;
    for (int ty = 0; ty < KH_; ++ty)
      for (int tx = 0; tx < KW_; ++tx) {
        const int src_tap = transposed_src_tap(ty, tx, KH_, KW_, wkw, ws, ry, rx);
        __global real* restrict d = dst + (ty * KW_ + tx) * KBv;
        for (int kk = k0; kk < kvalid; ++kk) d[kk] = src[(kb * KBv + kk) * wt + src_tap];
        for (int kk = max(k0, kvalid); kk < KBv; ++kk) d[kk] = (real)0;
      }
  }
}

// Stores tap columns of 16 output channels k0..k0+15 (transposed rows of w)
// into one phase's packing [kb][ci][tap][KBv], KBv a multiple of 16 (a
// vector per tap) or 4 or 8 (the column split over 16 / KBv blocks; element
// by element, the packing for blocks of 4 takes 1-2 ms of layer 3's
// stride-2 input gradient, against 0.3-0.6 ms this way).
CLG_INLINE void store_transposed_group(const real16* cols, __global real* restrict wp, const int ci, const int Cin,
                                       const int KBv, const int KH_, const int KW_, const int wkw, const int ws,
                                       const int ry, const int rx, const int k0) {
  const int T = KH_ * KW_;
  for (int sub = 0; sub < max(1, 16 / KBv); ++sub) {
    const int k = k0 + sub * KBv;
    __global real* restrict dst = wp + ((size_t)(k / KBv) * Cin + ci) * T * KBv + k % KBv;
    for (int ty = 0; ty < KH_; ++ty)
      for (int tx = 0; tx < KW_; ++tx) {
        const real16 col = cols[transposed_src_tap(ty, tx, KH_, KW_, wkw, ws, ry, rx)];
        __global real* restrict d = dst + (ty * KW_ + tx) * KBv;
        if (KBv >= 16) {
          vstore16(col, 0, d);
        } else if (KBv == 8) {
          vstore8(sub == 0 ? col.lo : col.hi, 0, d);
        } else {
          const real8 h8 = sub < 2 ? col.lo : col.hi;
          vstore4((sub & 1) == 0 ? h8.lo : h8.hi, 0, d);
        }
      }
  }
}

// Up to four phases' transposed packings of an input gradient (one phase
// at stride 1, four at stride 2, groups of four beyond) in one pass over w,
// one work-item per input channel ci (w's dim 0). Kernels of up to 16 taps
// go 16 output channels at a time through a 16 x 16 register transpose
// (rows of w as vectors, out come the tap columns every phase stores
// whole); a repack per phase, element by element, reads all of w per
// phase: 0.6-0.9 ms of layer 4's 4-5 ms stride-2 input gradient. Phase p
// has kh.sp x kw.sp taps from (ry.sp, rx.sp), output-channel blocks of
// kbv.sp.
CLG_INLINE void repack_phases(const int Kout, const int Cin, const int wkh, const int wkw, const int ws, const int nph,
                              const int4 ry, const int4 rx, const int4 kh, const int4 kw, const int4 kbv,
                              __global const real* restrict w, __global real* restrict wp0,
                              __global real* restrict wp1, __global real* restrict wp2, __global real* restrict wp3,
                              const bool transposed_groups) {
  const int ci = get_global_id(0);
  if (ci >= Cin) return;
  const int wt = wkh * wkw;
  __global const real* restrict src = w + (size_t)ci * Kout * wt;
  __global real* restrict wp[4] = {wp0, wp1, wp2, wp3};
  const int pry[4] = {ry.s0, ry.s1, ry.s2, ry.s3}, prx[4] = {rx.s0, rx.s1, rx.s2, rx.s3};
  const int pkh[4] = {kh.s0, kh.s1, kh.s2, kh.s3}, pkw[4] = {kw.s0, kw.s1, kw.s2, kw.s3};
  const int pkb[4] = {kbv.s0, kbv.s1, kbv.s2, kbv.s3};
  // Whole groups of 16 output channels, for conv_fwd_t's blocks of 32 and
  // conv_fwd's and conv_igrad_pair's of 8 and 4; the vector loads of the
  // last rows run up to 15 - wt values past the block (into the next one,
  // or the read slack after the buffer).
  bool whole_vectors = transposed_groups && wt <= 16;
  for (int p = 0; p < nph; ++p) whole_vectors = whole_vectors && (pkb[p] % 16 == 0 || pkb[p] == 8 || pkb[p] == 4);
  const int k_fast = whole_vectors ? Kout / 16 * 16 : 0;
  for (int k0 = 0; k0 < k_fast; k0 += 16) {
    real16 r[16];
    if (wt == 1) {
      // One tap (1x1 kernels): its column is a row of w (through the
      // transpose, the packing runs at 7-8 GB/s: 0.13-0.16 ms of layer 4's
      // 0.7-0.8 ms 1x1 stride-2 input gradient, against 0.06-0.07 without).
      r[0] = vload16(0, src + k0);
    } else {
#pragma unroll
      for (int j = 0; j < 16; ++j) r[j] = vload16(0, src + (size_t)(k0 + j) * wt);
      transpose16(r);
    }
    for (int p = 0; p < nph; ++p)
      store_transposed_group(r, wp[p], ci, Cin, pkb[p], pkh[p], pkw[p], wkw, ws, pry[p], prx[p], k0);
  }
  for (int p = 0; p < nph; ++p)
    repack_transposed(src, wp[p], ci, Cin, Kout, pkb[p], pkh[p], pkw[p], wkh, wkw, ws, pry[p], prx[p], k_fast);
}

__kernel void conv_repack_phases(CLG_PARAMS_conv_repack_phases) {
  repack_phases(Kout, Cin, wkh, wkw, ws, nph, ry, rx, kh, kw, kbv, w, wp0, wp1, wp2, wp3, true);
}

// The same packings element by element only: a copy, so the same bits. A
// cold start's first steps run it (EmitContext::kernel's generic build):
// 0.1 s of code generation against 0.4 s with the transpose.
__kernel void conv_repack_phases_plain(CLG_PARAMS_conv_repack_phases) {
  repack_phases(Kout, Cin, wkh, wkw, ws, nph, ry, rx, kh, kw, kbv, w, wp0, wp1, wp2, wp3, false);
}

// The forward weights: wp[kb][ci][tap][kk] = w[kb*KBv + kk][ci][tap], zero
// past Kout. A work-item per output-channel block (work-groups of one; a
// work-item per element runs at 3 GB/s: strided reads and PoCL's cost per
// work-group).
__kernel void conv_repack(CLG_PARAMS_conv_repack) {
  const int kb = get_global_id(0);
  if (kb >= nkb) return;
  const int kvalid = min(KBv, Kout - kb * KBv);
  __global real* restrict dst = wp + (size_t)kb * Cin * T * KBv;
  __global const real* restrict src = w + (size_t)kb * KBv * Cin * T;
  // (Through 16 x 16 register transposes, as conv_repack_phases, it is no
  // faster in the training step, where most packed weights are small, and
  // costs 0.2 s more code generation.)
  const int CT = Cin * T;
  for (int i = 0; i < CT; ++i) {
    for (int kk = 0; kk < kvalid; ++kk) dst[(size_t)i * KBv + kk] = src[(size_t)kk * CT + i];
    for (int kk = kvalid; kk < KBv; ++kk) dst[(size_t)i * KBv + kk] = (real)0;
  }
}

#endif  // CONV_VARIANT

// ---------------------------------------------------------------------------
// The tap geometry of both forward kernels: build constants in a specialised
// variant (-DKH -DKW -DSTRIDE -DPHY -DPHX: the taps unroll into constant
// offsets), the launch's taps_* arguments in a generic one (built without
// them: one build serves every kernel size, stride and phase set of a tile
// shape, with the tap loops rolled). A cold start runs the generic builds
// while the specialised ones are compiled beside it (graph/ops/conv.cpp);
// both take the same arguments and sum in the same order.
#undef TKH
#undef TKW
#undef TSTRIDE
#undef TPHY
#undef TPHX
#ifdef KH
#define TKH KH
#define TKW KW
#define TSTRIDE STRIDE
#define TPHY PHY
#define TPHX PHX
#else
#define TKH taps_kh
#define TKW taps_kw
#define TSTRIDE taps_stride
#define TPHY taps_phy
#define TPHX taps_phx
#endif

// Where tap (ky, kx) reads, from a channel's first gathered plane. In a
// specialised build the offsets are loop invariants that LLVM hoists out
// of the channel loop; a generic build computes them once per work-item
// into tap_offs (up to 7x7; beyond, per use): with the stride an argument,
// each costs four integer divisions, which per channel and tap would be
// 10-11% of a generic conv_fwd's time (layers 1 and 2 at 256x320).
#undef CONV_TAP_TABLE
#undef CONV_TAP_OFFSET_AT
#ifdef KH
#define CONV_TAP_TABLE
#define CONV_TAP_OFFSET_AT(ky, kx) tap_offset(ky, kx, TSTRIDE, TPHX, plane, Wq)
#else
#define CONV_TAP_TABLE                                                  \
  int tap_offs[49];                                                     \
  for (int t = 0; t < min(TKH * TKW, 49); ++t)                          \
    tap_offs[t] = tap_offset(t / TKW, t % TKW, TSTRIDE, TPHX, plane, Wq);
#define CONV_TAP_OFFSET_AT(ky, kx) \
  ((ky) * TKW + (kx) < 49 ? tap_offs[(ky) * TKW + (kx)] : tap_offset(ky, kx, TSTRIDE, TPHX, plane, Wq))
#endif

#ifndef CONV_DIRECT_MASK
#define CONV_DIRECT_MASK
// A direct forward (-DDIRECT: stride 1, zero padding, output as large as
// the input, graph/ops/conv.cpp) reads x in place instead of a padded
// gather: output j = oy*W + ox reads tap (ky, kx) at j + (ky - pad_t)*W +
// (kx - pad_l), a constant offset (xoff carries the pads), and the lanes
// whose input pixel (oy + dy, ox + dx) lies outside the H x W image, which
// the loads read from the neighbouring row or plane (or the read slack
// around every buffer), are left out of the FMAs. For the 16 outputs from
// jb on, the mask of tap (dy, dx) is direct_row_bits(dy) (lanes whose row
// y + dy is inside, those past the last output, nout, left out too) &
// direct_col_bits(dx), both over the rows the vector spans from y0 = jb / W
// on (y0 passed in: one division per vector, not one per tap and vector).
// Lanes lo .. hi-1 of 16 set (lo >= 0, hi <= 16).
CLG_INLINE uint lane_range(const int lo, const int hi) {
  return hi > lo ? (0xffffffffu >> (32 - hi)) & ~((1u << lo) - 1u) : 0u;
}
CLG_INLINE uint direct_row_bits(const int jb, const int y0, const int W, const int H, const int nout, const int dy) {
  uint bits = 0;
  const int end = min(jb + 16, nout);
  for (int y = y0, s = y0 * W; s < end; ++y, s += W)
    if (y + dy >= 0 && y + dy < H) bits |= lane_range(max(s, jb) - jb, min(s + W, end) - jb);
  return bits;
}
CLG_INLINE uint direct_col_bits(const int jb, const int y0, const int W, const int dx) {
  uint bits = 0;
  const int col_lo = max(0, -dx), col_hi = min(W, W - dx);
  for (int s = y0 * W; s < jb + 16; s += W) bits |= lane_range(max(s + col_lo, jb) - jb, min(s + col_hi, jb + 16) - jb);
  return bits;
}
#endif
// The masks are kept per tap (up to 7x7 in a generic build), but for the
// centre tap of a specialised build, which reads inside the image wherever
// its output is (the lanes past the last output are computed and dropped).
#undef DIRECT_TAPS
#undef DIRECT_CENTRE
#undef DIRECT_MASK_AT
#undef CONV_MASKS
// A generic build (no -DKH) carries the masks whatever the launch, and a
// launch that is not direct (direct_h 0) sets them all: one generic build
// fewer for a cold start, and a masked FMA with every lane set is the
// plain one, bit for bit.
#if defined(DIRECT) || !defined(KH)
#define CONV_MASKS 1
#endif
#ifdef KH
#define DIRECT_TAPS (KH * KW)
#define DIRECT_CENTRE(ky, kx) ((ky) == (KH - 1) / 2 && (kx) == (KW - 1) / 2)
#define DIRECT_MASK_AT(ky, kx) ((ky) * KW + (kx))
#else
#define DIRECT_TAPS 49
#define DIRECT_CENTRE(ky, kx) 0
// (Kernels over 7x7 are never direct: their taps share the last mask, set.)
#define DIRECT_MASK_AT(ky, kx) min((ky) * TKW + (kx), DIRECT_TAPS - 1)
#endif

#undef CONV_INTERIOR
#if defined(DIRECT) && defined(KH)
#define CONV_INTERIOR 1
#endif
// A tap's vectors with the lanes outside the image left out: by masked
// FMAs (kernels/common.cl, fma_lanes), or elsewhere by zeroing them as
// they are loaded; not at all where plain.
#ifndef MASKED_TAP_FMA
#if defined(CLG_MASKED_FMA)
#define MASKED_TAP_LOAD(plain, s, p, m) vload16(p, s)
#define MASKED_TAP_FMA(plain, v, wv, a, m) ((plain) ? fma(v, wv, a) : fma_lanes(v, wv, a, m))
#else
#define MASKED_TAP_LOAD(plain, s, p, m) ((plain) ? vload16(p, s) : lanes_in_mask(vload16(p, s), m))
#define MASKED_TAP_FMA(plain, v, wv, a, m) fma(v, wv, a)
#endif
#endif
#undef CONV_ROW_UNROLL
#undef CONV_COL_UNROLL
// Over 3x3 taps (the input gradients' phases of a 7x7 stride-2 conv: up
// to 4x4) the row loop stays, as in conv_fwd_t; generic builds keep both.
#if !defined(KH) || KH * KW > 9
#define CONV_ROW_UNROLL _Pragma("unroll 1")
#else
#define CONV_ROW_UNROLL _Pragma("unroll")
#endif
#ifdef KH
#define CONV_COL_UNROLL _Pragma("unroll")
#else
#define CONV_COL_UNROLL _Pragma("unroll 1")
#endif
// conv_fwd's channel loop: acc += w * x over C x the taps, the lanes of
// tap (ky, kx) left out by MASK(ky, kx, p) unless PLAIN(ky, kx). The
// channel loop is not unrolled: one iteration is already KH*KW*KB*PX
// FMAs, and unrolling it only multiplies PoCL's code-generation time.
// With -DFWD_PREFETCH=d (CPU builds of 1x1 convs, graph/ops/conv.cpp),
// the tile's lines of channel c + d are asked for at channel c: one tap
// per channel is too little work to hide each channel's new lines, a plane
// away from the last channel's (clang's builtin: PoCL 3.1 compiles
// OpenCL's prefetch() to nothing; past the last channel the hint reads
// nothing).
#undef CONV_FWD_PREFETCH
#ifdef FWD_PREFETCH
#define CONV_FWD_PREFETCH(xc) \
  _Pragma("unroll") for (int p = 0; p < PX; ++p) __builtin_prefetch((xc) + (size_t)FWD_PREFETCH * SS * plane + 16 * p);
#else
#define CONV_FWD_PREFETCH(xc)
#endif
#undef CONV_FWD_CHANNELS
#define CONV_FWD_CHANNELS(ROW_UNROLL, PLAIN, MASK)                                                     \
  _Pragma("unroll 1") for (int c = 0; c < C; ++c) {                                                    \
    __global const real* xc = xn + (size_t)c * SS * plane;                                             \
    __global const real* wc = wk + c * (TKH * TKW * KB);                                               \
    CONV_FWD_PREFETCH(xc)                                                                              \
    ROW_UNROLL for (int ky = 0; ky < TKH; ++ky) {                                                      \
      CONV_COL_UNROLL for (int kx = 0; kx < TKW; ++kx) {                                               \
        __global const real* s = xc + CONV_TAP_OFFSET_AT(ky, kx);                                      \
        __global const real* wt = wc + (ky * TKW + kx) * KB;                                           \
        real16 v[PX];                                                                                  \
        _Pragma("unroll") for (int p = 0; p < PX; ++p) v[p] = MASKED_TAP_LOAD(PLAIN, s, p, MASK);      \
        _Pragma("unroll") for (int k = 0; k < KB; ++k) {                                               \
          const real16 wv = (real16)wt[k];                                                             \
          _Pragma("unroll") for (int p = 0; p < PX; ++p)                                               \
            acc[k][p] = MASKED_TAP_FMA(PLAIN, v[p], wv, acc[k][p], MASK);                              \
        }                                                                                              \
      }                                                                                                \
    }                                                                                                  \
  }

// ---------------------------------------------------------------------------
// Forward: one work-item computes KB output channels x PX*16 flattened output
// pixels of one sample in registers. KH, KW, STRIDE, KB, PX are build
// constants so that the tap loop unrolls into constant offsets.
#ifdef KB
__kernel void CLG_VARIANT_KERNEL(conv_fwd)(CLG_PARAMS_conv_fwd) {
  // Launch order (dimension 0 runs fastest): output-channel blocks innermost
  // (neighbouring work-items share the input tile) or, where the weights are
  // the larger operand, pixel tiles and samples innermost (they share the
  // weight block).
  // (Arithmetic, not a ?: of get_global_id calls: PoCL 3.1 then emits a
  // kernel whose .so misses the symbol _group_id_x.)
  const int g0 = get_global_id(0), g2 = get_global_id(2);
  const int kbg = g0 + weights_outer * (g2 - g0);
  const int tile = get_global_id(1);
  const int n = g2 + weights_outer * (g0 - g2);
  if (tile >= ntiles) return;
  const int j0 = tile * (16 * PX);
  const int SS = TPHY * TPHX;
  __global const real* xn = xq + (size_t)n * C * SS * plane + j0 + xoff;
  CONV_TAP_TABLE
#ifdef CONV_MASKS
  // Which lanes of each tap's vectors lie inside the image (the rest read
  // as the zero padding), the same for every channel and block.
  uint msk[DIRECT_TAPS][PX];
#ifdef CONV_INTERIOR
  // A tile whose rows are all at least the padding away from the top and
  // bottom needs only the column masks (KW x PX, most of them kept in mask
  // registers): with all KH*KW x PX masks live LLVM reloads them from
  // the stack inside the channel loop (41 stack reads per channel, against
  // 6 in this loop), and the direct forward runs 10-18% slower than with
  // cheap masks.
  uint cmsk[KW][PX];
  const int y_first = j0 / Wq, y_last = (min(j0 + 16 * PX, Hout * Wq) - 1) / Wq;
  const bool interior = direct_h > 0 && y_first >= direct_pad_t && y_last + (KH - 1 - direct_pad_t) < direct_h;
#else
  const bool interior = false;
#endif
  if (interior) {
#ifdef CONV_INTERIOR
#pragma unroll
    for (int p = 0; p < PX; ++p)
#pragma unroll
      for (int kx = 0; kx < KW; ++kx) cmsk[kx][p] = direct_col_bits(j0 + 16 * p, (j0 + 16 * p) / Wq, Wq, kx - direct_pad_l);
#endif
  } else if (direct_h > 0) {
#pragma unroll
    for (int p = 0; p < PX; ++p) {
      const int jb = j0 + 16 * p, y0 = jb / Wq;
      for (int ky = 0; ky < TKH; ++ky) {
        const uint rows = direct_row_bits(jb, y0, Wq, direct_h, Hout * Wq, ky - direct_pad_t);
        for (int kx = 0; kx < TKW; ++kx) msk[ky * TKW + kx][p] = rows & direct_col_bits(jb, y0, Wq, kx - direct_pad_l);
      }
    }
  } else {
    for (int t = 0; t < DIRECT_TAPS; ++t)
#pragma unroll
      for (int p = 0; p < PX; ++p) msk[t][p] = 0xffffffffu;
  }
#endif
  // kb_per_item output-channel blocks one after the other: with few taps
  // the input tile is used by few FMAs per load, and kept in L1 for the
  // next block it is not fetched again from L2 by another work-item.
#pragma unroll 1
  for (int kb = kbg * kb_per_item; kb < min((kbg + 1) * kb_per_item, (K + KB - 1) / KB); ++kb) {
  __global const real* wk = wp + (size_t)kb * C * (TKH * TKW * KB);
  real16 acc[KB][PX];
#pragma unroll
  for (int k = 0; k < KB; ++k)
#pragma unroll
    for (int p = 0; p < PX; ++p) acc[k][p] = (real16)0;
#if defined(CONV_INTERIOR)
  if (interior) {
    CONV_FWD_CHANNELS(CONV_ROW_UNROLL, (kx) == (KW - 1) / 2, cmsk[kx][p])
  } else {
    // The few border tiles with the row loop rolled: a second unrolled
    // copy of the loop would cost each variant more code generation.
    CONV_FWD_CHANNELS(_Pragma("unroll 1"), DIRECT_CENTRE(ky, kx), msk[DIRECT_MASK_AT(ky, kx)][p])
  }
#elif defined(CONV_MASKS)
  CONV_FWD_CHANNELS(CONV_ROW_UNROLL, DIRECT_CENTRE(ky, kx), msk[DIRECT_MASK_AT(ky, kx)][p])
#else
  CONV_FWD_CHANNELS(CONV_ROW_UNROLL, 1, 0u)
#endif
  // Output (oy, ox) lands at (oy*osy, ox*osx) + ooff of its Hfull x Wfull
  // plane: osy = osx = 1 but for the phases of a strided input gradient.
  const int k0 = kb * KB;
#pragma unroll
  for (int p = 0; p < PX; ++p) {
    const int j = j0 + p * 16;
    const int oy = j / Wq, ox = j - oy * Wq;
    if (oy >= Hout) break;
    // Whole vector stores: inside a row, or, where the output rows are as
    // wide as the flattened grid's (Wfull == Wq: a 1x1 conv without padding,
    // whose grid drops no columns, or a strided input gradient's phase
    // planes, which keep the dropped columns as row padding), anywhere
    // before the plane's end. (Moving the lanes of a vector across 1 or 2
    // dropped columns with a shuffle and storing it whole makes 3x3 convs
    // slower: 5.1-6.3 against 4.9-5.3 ms at 64x80 stride 2.)
    const bool flat = osy == 1 && Wfull == Wq;
    const bool whole = osx == 1 && (ox + 16 <= Wout || (flat && j + 16 <= Hout * Wq));
#pragma unroll
    for (int k = 0; k < KB; ++k) {
      if (k0 + k >= K) break;
      real16 r = acc[k][p];
      if (has_bias) r += (real16)bias[k0 + k];
      __global real* o = out + (size_t)(n * K + k0 + k) * Hfull * Wfull + ooff;
      if (zero_gaps) {
        store_zero_gaps(r, o, oy, ox, Hout, Wout);
      } else if (whole) {
        vstore16(r, 0, o + oy * osy * Wfull + ox);
      } else if (osx == 1 && Wq >= 16) {
        store16_grid(r, o, oy, ox, Hout, Wout, Wq, osy * Wfull);
      } else {
        store_vector_rows(r, o, j, oy, ox, Hout, Wout, Wq, osy * Wfull, osx);
      }
    }
  }
  }
}
#endif

// ---------------------------------------------------------------------------
// The input gradient of a stride-2 conv whose four phases all read dy in
// place (input_grad_plan, graph/ops/conv.cpp: an even-sized map, phases
// centred on their pixels): the two column phases (py, 0) and (py, 1) of
// one row phase, computed together over the same H x W grid of dy, each
// with its taps (KH x KW0, KH x KW1, pads (k-1)/2, masked as conv_fwd's
// direct reads) and packed weights, and interleaved in registers into
// whole rows 2*oy + py of dx. Written so, no phase planes are stored and
// merged (conv_merge_phases: 0.4-0.8 ms of a 5-7 ms pass at 64x80). One
// work-item: PKB channels of dx x PX vectors of 16 positions, for both
// phases (2 * PKB * PX accumulators). The weights are broadcast from the
// forward's packing ([C/PFKB][K][WKH*WKW][PFKB], dy's channels C in blocks
// of PFKB: conv_repack), which the forward pass has made: a block of dx's
// channels finds a run of dy's channels' values on each line. A packing of
// its own (conv_repack_phases, blocks of PKB) would take 0.24-0.45 ms of
// layer 3's 3.3-4 ms 128->256 input gradient; w read as it is (a page
// further for each channel) makes the kernel 16% slower.
#ifdef PKB
#undef TKW0
#undef TKW1
#undef PAIR_CENTRE
#undef PAIR_TAPS0
#undef PAIR_TAPS1
#undef PAIR_UNROLL
#undef PAIR_PHASE_TAPS
#undef PAIR_CHANNELS
#undef TRY
#undef TRX0
#undef TRX1
#undef TWKW
#undef TWT
#undef TFKB
#undef PAIR_SRC_TAP
#ifdef KH
#define TKW0 KW0
#define TKW1 KW1
#define TRY RY
#define TRX0 RX0
#define TRX1 RX1
#define TWKW WKW
#define TWT (WKH * WKW)
#define TFKB PFKB
#define PAIR_TAPS0 (KH * KW0)
#define PAIR_TAPS1 (KH * KW1)
#define PAIR_CENTRE(ky, kx, kw) ((ky) == (KH - 1) / 2 && (kx) == ((kw) - 1) / 2)
#define PAIR_UNROLL _Pragma("unroll")
#else
#define TKW0 taps_kw0
#define TKW1 taps_kw1
#define TRY taps_ry
#define TRX0 taps_rx0
#define TRX1 taps_rx1
#define TWKW taps_wkw
#define TWT (taps_wkh * taps_wkw)
#define TFKB taps_fkb
#define PAIR_TAPS0 49
#define PAIR_TAPS1 49
#define PAIR_CENTRE(ky, kx, kw) 0
#define PAIR_UNROLL _Pragma("unroll 1")
#endif
// w's tap of the phase's tap (ky, kx) (the phase with column rx), flipped
// (transposed_src_tap at stride 2).
#define PAIR_SRC_TAP(ky, kx, TKWP, rx) ((TRY + 2 * (TKH - 1 - (ky))) * TWKW + (rx) + 2 * ((TKWP) - 1 - (kx)))
// The taps of one phase over one channel: acc += w * dy at each tap, the
// lanes outside dy left out.
#define PAIR_PHASE_TAPS(TKWP, RXP, PLAIN, MASK, accp)                                                  \
  PAIR_UNROLL for (int kx = 0; kx < TKWP; ++kx) {                                                      \
    __global const real* s = dc + (ky - (TKH - 1) / 2) * W + kx - (TKWP - 1) / 2;                      \
    __global const real* wt = wc + PAIR_SRC_TAP(ky, kx, TKWP, RXP) * TFKB;                             \
    real16 v[PX];                                                                                      \
    _Pragma("unroll") for (int p = 0; p < PX; ++p) v[p] = MASKED_TAP_LOAD(PLAIN, s, p, MASK);          \
    _Pragma("unroll") for (int k = 0; k < PKB; ++k) {                                                  \
      const real16 wv = (real16)wt[krow[k]];                                                           \
      _Pragma("unroll") for (int p = 0; p < PX; ++p)                                                   \
        accp[k][p] = MASKED_TAP_FMA(PLAIN, v[p], wv, accp[k][p], MASK);                                \
    }                                                                                                  \
  }
// Both phases over all channels.
#define PAIR_CHANNELS(PLAIN0, MASK0, PLAIN1, MASK1)                                \
  _Pragma("unroll 1") for (int c = 0; c < C; ++c) {                                \
    __global const real* dc = dn + (size_t)c * plane;                              \
    __global const real* wc = wp + (size_t)(c / TFKB) * K * TWT * TFKB + c % TFKB; \
    PAIR_UNROLL for (int ky = 0; ky < TKH; ++ky) {                                 \
      PAIR_PHASE_TAPS(TKW0, TRX0, PLAIN0, MASK0, a0)                               \
      PAIR_PHASE_TAPS(TKW1, TRX1, PLAIN1, MASK1, a1)                               \
    }                                                                              \
  }
__kernel void CLG_VARIANT_KERNEL(conv_igrad_pair)(CLG_PARAMS_conv_igrad_pair) {
  const int kbg = get_global_id(0), tile = get_global_id(1), n = get_global_id(2);
  if (tile >= ntiles) return;
  const int j0 = tile * (16 * PX), plane = H * W;
  uint m0[PAIR_TAPS0][PX], m1[PAIR_TAPS1][PX];
  // (Unlike conv_fwd's direct tiles, no second copy of the channel loop
  // with only column masks for tiles away from the top and bottom: it
  // doubled these kernels' code generation, 0.3-0.8 s each, without a
  // speed-up measurable through the noise.)
#pragma unroll
  for (int p = 0; p < PX; ++p) {
    const int jb = j0 + 16 * p, y0 = jb / W;
    for (int ky = 0; ky < TKH; ++ky) {
      const uint rows = direct_row_bits(jb, y0, W, H, plane, ky - (TKH - 1) / 2);
      for (int kx = 0; kx < TKW0; ++kx) m0[ky * TKW0 + kx][p] = rows & direct_col_bits(jb, y0, W, kx - (TKW0 - 1) / 2);
      for (int kx = 0; kx < TKW1; ++kx) m1[ky * TKW1 + kx][p] = rows & direct_col_bits(jb, y0, W, kx - (TKW1 - 1) / 2);
    }
  }
  __global const real* dn = dy + (size_t)n * C * plane + j0;
  // kb_per_item blocks of dx channels in sequence over one tile of dy, as
  // conv_fwd's.
#pragma unroll 1
  for (int kb = kbg * kb_per_item; kb < min((kbg + 1) * kb_per_item, (K + PKB - 1) / PKB); ++kb) {
  // The block's dx channels in the packing; those past K read channel
  // K-1's values, whose sums are not stored.
  int krow[PKB];
#pragma unroll
  for (int k = 0; k < PKB; ++k) krow[k] = min(kb * PKB + k, K - 1) * TWT * TFKB;
  real16 a0[PKB][PX], a1[PKB][PX];
#pragma unroll
  for (int k = 0; k < PKB; ++k)
#pragma unroll
    for (int p = 0; p < PX; ++p) a0[k][p] = a1[k][p] = (real16)0;
  PAIR_CHANNELS(PAIR_CENTRE(ky, kx, TKW0), m0[ky * TKW0 + kx][p], PAIR_CENTRE(ky, kx, TKW1), m1[ky * TKW1 + kx][p])
  // Lanes l of the two phases' vectors are dx columns 2*(ox + l) and
  // 2*(ox + l) + 1: interleaved, 32 consecutive columns of row 2*oy + py
  // (a grid twice as wide, rows 2*Wfull apart).
  const int k0 = kb * PKB;
#pragma unroll
  for (int p = 0; p < PX; ++p) {
    const int j = j0 + p * 16;
    const int oy = j / W, ox = j - oy * W;
#pragma unroll
    for (int k = 0; k < PKB; ++k) {
      // (Conditions, not breaks: with a break LLVM left these loops rolled.)
      if (oy >= H || k0 + k >= K) continue;
      const real16 lo = CLG_SHUFFLE2(a0[k][p], a1[k][p], 0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
      const real16 hi =
          CLG_SHUFFLE2(a0[k][p], a1[k][p], 8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
      __global real* o = dx + (size_t)(n * K + k0 + k) * Hfull * Wfull + py * Wfull;
      if (ox + 16 <= W) {
        vstore16(lo, 0, o + oy * 2 * Wfull + 2 * ox);
        vstore16(hi, 0, o + oy * 2 * Wfull + 2 * ox + 16);
      } else if (2 * W >= 16) {
        const int jh = 2 * j + 16, oyh = jh / (2 * W);
        store16_across_row(lo, o + oy * 2 * Wfull, 2 * ox, 2 * W, 2 * Wfull, oy + 1 < H);
        if (oyh < H) store16_across_row(hi, o + oyh * 2 * Wfull, jh - oyh * 2 * W, 2 * W, 2 * Wfull, oyh + 1 < H);
      } else {
        const int jh = 2 * j + 16, oyh = jh / (2 * W);
        store_vector_rows(lo, o, 2 * j, oy, 2 * ox, H, Wfull, 2 * W, 2 * Wfull, 1);
        store_vector_rows(hi, o, jh, oyh, jh - oyh * 2 * W, H, Wfull, 2 * W, 2 * Wfull, 1);
      }
    }
  }
  }
}
#endif

// ---------------------------------------------------------------------------
// Forward with output channels in the vector lanes, for maps too small to
// fill conv_fwd's 16-pixel vectors (layers 3 and 4: an 8x10 map on a 12-wide
// flattened grid uses 83% of them) and kernels over 3x3: one work-item
// computes FKV vectors of 16 output channels x FP pixels of one output row,
// so that per (c, tap) FKV vector loads of the packed weights
// ([K/(16 FKV)][C][tap][16 FKV]) and FP scalar broadcasts feed FKV*FP FMAs,
// and every lane is an output channel. Pixels need not be contiguous, so
// only real output pixels are computed; the last tile of a row is moved back
// to end at Wout (its overlap is computed twice, written twice with equal
// values). A row's tile is transposed into per-channel runs of pixels
// (fwd_t_store_rows); a strided input gradient's phase writes straight into
// dx with scalar stores (FKV*16*FP per work-item against C*KH*KW times that
// many FMAs). xoff shifts every read (a phase's window in a gather shared by
// all phases).
#ifdef FKV
// Read in place (direct_h > 0: zero padding, the kernel centred, pads
// (k-1)/2; Wq = W, plane = H*W and xoff carries the pads): pixel (oy, ox)
// reads tap (ky, kx) at source row S*oy + ky - pad_t and column S*ox + kx -
// pad_l (S = direct_s: strided loads are free for broadcasts), no gather.
// Rows outside the image are left out by the bounds of the row loop. Of
// the columns, a specialised build (-DDIRECT -DDIRECT_S -DDIRECT_W=W
// -DDIRECT_WOUT=Wout) knows at compile time which (pixel, tap) pairs fall
// outside the image in a row's first and last tiles (FWDT_CHECKED: the
// others are inside in every tile) and leaves those out, where the tile is
// the whole row, or leaves them out where the tile's position says so (the
// read itself lands in the neighbouring row or the read slack): by
// merge-masked FMAs where PoCL compiles with AVX-512 (FWDT_EDGE_MASKS),
// else by zeroing the broadcast.
#undef FWDT_SKIPPED
#undef FWDT_CHECKED
#undef FWDT_PX_STEP
#undef FWDT_TAP_AT
#undef FWDT_PLANES
#undef FWDT_COL
#undef FWDT_COL_IN
#undef FWDT_OX_LAST
#undef FWDT_EDGE_MASKS
#if defined(KH) && defined(DIRECT)
#define FWDT_COL(ox, p, kx) (DIRECT_S * ((ox) + (p)) + (kx) - (KW - 1) / 2)
#define FWDT_COL_IN(ox, p, kx) (FWDT_COL(ox, p, kx) >= 0 && FWDT_COL(ox, p, kx) < DIRECT_W)
#define FWDT_OX_LAST (FP >= DIRECT_WOUT ? 0 : DIRECT_WOUT - FP)
#define FWDT_SKIPPED(p, kx) (FP >= DIRECT_WOUT && ((p) >= DIRECT_WOUT || !FWDT_COL_IN(0, p, kx)))
#define FWDT_CHECKED(p, kx) (!FWDT_COL_IN(0, p, kx) || !FWDT_COL_IN(FWDT_OX_LAST, p, kx))
#define FWDT_PX_STEP DIRECT_S
#define FWDT_TAP_AT(ky, kx) ((ky) * Wq + (kx))
#define FWDT_PLANES 1
#ifdef CLG_MASKED_FMA
#define FWDT_EDGE_MASKS 1
#endif
#elif defined(KH)
#define FWDT_SKIPPED(p, kx) 0
#define FWDT_CHECKED(p, kx) 0
#define FWDT_PX_STEP 1
#define FWDT_TAP_AT(ky, kx) CONV_TAP_OFFSET_AT(ky, kx)
#define FWDT_PLANES (TPHY * TPHX)
#else
#define FWDT_SKIPPED(p, kx) 0
#define FWDT_CHECKED(p, kx) (direct_h > 0)
#define FWDT_PX_STEP (direct_h > 0 ? direct_s : 1)
#define FWDT_TAP_AT(ky, kx) (direct_h > 0 ? (ky) * Wq + (kx) : CONV_TAP_OFFSET_AT(ky, kx))
#define FWDT_PLANES (direct_h > 0 ? 1 : TPHY * TPHX)
#endif
// conv_fwd_t's stores where a tile is FP consecutive pixels of an output
// row (osx == 1): tile[v][p] (FKV x FP vectors of 16 output channels)
// transposed 16 x 16 in registers, then one masked store of np pixels per
// channel (out + k * kstride), against 16 x np scalar stores per vector:
// 12% off layer 4's 1x1 stride-2 forward. With zero_gaps (the one phase of
// a 1x1 stride-2 input gradient, osy = osx = 2), each channel's pixels are
// interleaved with zeros into its row of dx (wlim columns left in it) and
// the row below (if second_row) gets zeros: dx needs no fill. Kept out of
// line (noinline): next to the live accumulators, the transpose's
// registers make the allocator spill accumulators inside the channel loop
// (5 stack stores per channel, the 3x3 forwards 10-20% slower).
__attribute__((noinline)) void CLG_VARIANT_KERNEL(fwd_t_store_rows)(const real16* tile, const int K, const int kvb,
                                                                     const int has_bias, __global const real* bias,
                                                                     __global real* out, const int kstride,
                                                                     const int np, const int zero_gaps,
                                                                     const int wlim, const int row_stride,
                                                                     const int second_row) {
#pragma unroll
  for (int v = 0; v < FKV; ++v) {
    real16 r[16];
#pragma unroll
    for (int p = 0; p < FP; ++p) r[p] = tile[v * FP + p];
#pragma unroll
    for (int p = FP; p < 16; ++p) r[p] = (real16)0;
    transpose16(r);
    // (continue, not break: with a break LLVM left these loops rolled.)
#pragma unroll
    for (int l = 0; l < 16; ++l) {
      const int k = (kvb * FKV + v) * 16 + l;
      if (k >= K) continue;
      const real16 y = r[l] + (has_bias ? bias[k] : (real)0);
      __global real* o = out + (size_t)k * kstride;
      if (!zero_gaps) {
        store16_lanes(y, o, 0, np);
        continue;
      }
      const real16 z = (real16)0;
      const int cols = min(2 * np, wlim);
      store16_lanes(CLG_SHUFFLE2(y, z, 0, 16, 1, 16, 2, 16, 3, 16, 4, 16, 5, 16, 6, 16, 7, 16), o, 0, min(16, cols));
      if (cols > 16)
        store16_lanes(CLG_SHUFFLE2(y, z, 8, 16, 9, 16, 10, 16, 11, 16, 12, 16, 13, 16, 14, 16, 15, 16), o + 16, 0,
                      cols - 16);
      if (second_row) {
        store16_lanes(z, o + row_stride, 0, min(16, cols));
        if (cols > 16) store16_lanes(z, o + row_stride + 16, 0, cols - 16);
      }
    }
  }
}

// acc[p] += w * x for pixel p at tap column kx (wv: the tap's FKV weight
// vectors, xs: the pixel's source value), unless the tap lies outside the
// source in every tile (FWDT_SKIPPED) or in this one (FWDT_CHECKED: masked
// FMAs, or a zeroed broadcast without them).
#undef FWDT_TAP_FMAS
#ifdef FWDT_EDGE_MASKS
#define FWDT_TAP_FMAS(p, kx, wv, xs)                                                                 \
  if (!FWDT_SKIPPED(p, kx)) {                                                                        \
    const real16 xv = (real16)(xs);                                                                  \
    if (FWDT_CHECKED(p, kx)) {                                                                       \
      _Pragma("unroll") for (int v = 0; v < FKV; ++v) acc[p][v] =                                    \
          fma_lanes((wv)[v], xv, acc[p][v], edge_mask[p][kx]);                                       \
    } else {                                                                                         \
      _Pragma("unroll") for (int v = 0; v < FKV; ++v) acc[p][v] = fma((wv)[v], xv, acc[p][v]);       \
    }                                                                                                \
  }
#else
#define FWDT_TAP_FMAS(p, kx, wv, xs)                                                                 \
  if (!FWDT_SKIPPED(p, kx)) {                                                                        \
    real16 xv = (real16)(xs);                                                                        \
    if (FWDT_CHECKED(p, kx) && (uint)(step * (ox0 + p) + kx - direct_pad_l) >= (uint)Wq) xv = (real16)0; \
    _Pragma("unroll") for (int v = 0; v < FKV; ++v) acc[p][v] = fma((wv)[v], xv, acc[p][v]);         \
  }
#endif
// FWDT_ROWS (-D, a specialised build's): rows of pixel tiles per
// work-item, which must divide Hout. They take turns over runs of 16
// channels, their accumulators in private memory between turns: each
// run's weights (16 x taps x FKV vectors: 18 KiB at 3x3) are read from L2
// once for all rows. The sums keep their order: the same bits.
#ifdef FWDT_ROWS
#define FWDT_RT FWDT_ROWS
#define FWDT_CCH 16
#else
#define FWDT_RT 1
#define FWDT_CCH C
#endif
__kernel void CLG_VARIANT_KERNEL(conv_fwd_t)(CLG_PARAMS_conv_fwd_t) {
  // Launch order: pixel tiles fastest, output-channel blocks slowest, so
  // that consecutive work-groups (which PoCL deals to a thread in runs)
  // share one weight block. (Blocks fastest, sharing the input rows
  // instead, is as fast or slower on every shape once the strided and 1x1
  // convs prefetch their rows: layer 3's 128->256 stride-2 kernel 5-9%
  // slower, layer 2's 128-channel 3x3 1-5%.)
  const int tile = get_global_id(0), row0 = get_global_id(1) * FWDT_RT, kvb = get_global_id(2);
  const int ox0 = max(0, min(tile * FP, Wout - FP));
  const int SS = FWDT_PLANES;
  const int step = FWDT_PX_STEP;
  CONV_TAP_TABLE
  __global const real* wk = wp + (size_t)kvb * C * (TKH * TKW * FKV * 16);
#ifdef FWDT_EDGE_MASKS
  // Whether each checked (pixel, tap) of this tile reads inside the row,
  // as the masks of merge-masked FMAs: with the broadcast zeroed in the
  // channel loop, LLVM branches on each check and copies 16 vectors
  // between registers to join the paths.
  uint edge_mask[FP][KW];
#pragma unroll
  for (int p = 0; p < FP; ++p)
#pragma unroll
    for (int kx = 0; kx < KW; ++kx)
      edge_mask[p][kx] = (uint)(step * (ox0 + p) + kx - direct_pad_l) < (uint)Wq ? 0xffffu : 0u;
#endif
  real16 acc[FP][FKV];
#pragma unroll
  for (int p = 0; p < FP; ++p)
#pragma unroll
    for (int v = 0; v < FKV; ++v) acc[p][v] = (real16)0;
#if FWDT_RT > 1
  real16 saved[FWDT_RT][FP][FKV];
  zero_vectors(&saved[0][0][0], FWDT_RT * FP * FKV);
#endif
  // FWDT_RT rows of tiles take turns over runs of FWDT_CCH channels, whose
  // weights the later rows then find in L1 (with one row, one run of all
  // channels).
#pragma unroll 1
  for (int c0 = 0; c0 < C; c0 += FWDT_CCH) {
#pragma unroll 1
  for (int t = 0; t < FWDT_RT; ++t) {
  const int row = row0 + t;
  const int n = row / Hout, oy = row - n * Hout;
  __global const real* xn = xq + (size_t)n * C * SS * plane + oy * step * Wq + ox0 * step + xoff;
#if defined(KH) && !defined(DIRECT)
  const int ky_lo = 0, ky_hi = KH;
#else
  const int ky_lo = direct_h > 0 ? max(0, direct_pad_t - step * oy) : 0;
  const int ky_hi = direct_h > 0 ? min(TKH, direct_h + direct_pad_t - step * oy) : TKH;
#endif
#if FWDT_RT > 1
  copy_vectors(&acc[0][0], &saved[t][0][0], FP * FKV);
#endif
#pragma unroll 1
  for (int c = c0; c < min(C, c0 + FWDT_CCH); ++c) {
    __global const real* xc = xn + (size_t)c * SS * plane;
    __global const real* wc = wk + c * (TKH * TKW * FKV * 16);
#ifdef FWDT_PREFETCH
    // Strided and 1x1 convs use few of a line's values per FMA, and each
    // channel's rows lie a plane away from the last channel's: the lines
    // of channel c + FWDT_PREFETCH's rows are asked for now (clang's
    // builtin: PoCL 3.1 compiles OpenCL's prefetch() to nothing; past the
    // last channel the hint reads nothing).
    for (int ky = ky_lo; ky < ky_hi; ++ky) {
      __global const real* r = xc + (size_t)FWDT_PREFETCH * SS * plane + FWDT_TAP_AT(ky, 0);
      __builtin_prefetch(r);
      __builtin_prefetch(r + (FP - 1) * step + TKW - 1);
    }
#endif
// Kernels over 3x3 (conv1's 7x7: 49 taps x 24 FMAs) keep the row loop:
// unrolled, its code generation alone takes 2.3 s of a cold start, and one
// row is already KW*FP*FKV FMAs per iteration. So do direct builds, whose
// row bounds are the work-item's.
#if !defined(KH) || KH * KW > 9 || defined(DIRECT)
#pragma unroll 1
#else
#pragma unroll
#endif
    for (int ky = ky_lo; ky < ky_hi; ++ky) {
#ifdef FWDT_PIXELS_OUTER
      // Pixels outer, the row's TKW x FKV weight vectors held (specialised
      // builds reading x in place with a stride, 2 or 3 taps a row): with
      // the taps outer, LLVM kept the row's (FP - 1) * S + TKW broadcasts
      // live beside the accumulators and spilled (layer 3's 128->256
      // stride-2 forward, FP 10: 126 instructions a row with a spill and
      // a reload, now 96 for the same 60 FMAs).
      {
        real16 wr[TKW][FKV];
#pragma unroll
        for (int kx = 0; kx < TKW; ++kx)
#pragma unroll
          for (int v = 0; v < FKV; ++v) wr[kx][v] = vload16(v, wc + (ky * TKW + kx) * (FKV * 16));
        __global const real* s = xc + FWDT_TAP_AT(ky, 0);
#pragma unroll
        for (int p = 0; p < FP; ++p)
#pragma unroll
          for (int kx = 0; kx < TKW; ++kx) FWDT_TAP_FMAS(p, kx, wr[kx], s[p * step + kx])
      }
#else
#ifdef KH
#pragma unroll
#else
#pragma unroll 1
#endif
      for (int kx = 0; kx < TKW; ++kx) {
        __global const real* s = xc + FWDT_TAP_AT(ky, kx);
        __global const real* wt = wc + (ky * TKW + kx) * (FKV * 16);
        real16 wv[FKV];
#pragma unroll
        for (int v = 0; v < FKV; ++v) wv[v] = vload16(v, wt);
#pragma unroll
        for (int p = 0; p < FP; ++p) FWDT_TAP_FMAS(p, kx, wv, s[p * step])
      }
#endif
    }
  }
#if FWDT_RT > 1
  copy_vectors(&saved[t][0][0], &acc[0][0], FP * FKV);
#endif
  }
  }
  const int np = min(FP, Wout - ox0);
#pragma unroll 1
  for (int t = 0; t < FWDT_RT; ++t) {
  const int row = row0 + t;
  const int n = row / Hout, oy = row - n * Hout;
#if FWDT_RT > 1
  copy_vectors(&acc[0][0], &saved[t][0][0], FP * FKV);
#endif
  if (osx == 1 || zero_gaps) {
    real16 tile[FKV][FP];
#pragma unroll
    for (int v = 0; v < FKV; ++v)
#pragma unroll
      for (int p = 0; p < FP; ++p) tile[v][p] = acc[p][v];
    CLG_VARIANT_KERNEL(fwd_t_store_rows)
    (&tile[0][0], K, kvb, has_bias, bias, out + (size_t)n * K * Hfull * Wfull + ooff + oy * osy * Wfull + ox0 * osx,
     Hfull * Wfull, np, zero_gaps, Wfull - ox0 * osx, Wfull, oy * osy + 1 < Hfull);
    continue;
  }
  // A strided input gradient's phase, every osx-th column of dx: scalar
  // stores.
#pragma unroll
  for (int v = 0; v < FKV; ++v) {
    real tile_v[FP][16];
#pragma unroll
    for (int p = 0; p < FP; ++p) vstore16(acc[p][v], 0, tile_v[p]);
    for (int l = 0; l < 16; ++l) {
      const int k = (kvb * FKV + v) * 16 + l;
      if (k >= K) break;
      const real b = has_bias ? bias[k] : (real)0;
      __global real* o = out + (size_t)(n * K + k) * Hfull * Wfull + ooff + oy * osy * Wfull + ox0 * osx;
      for (int p = 0; p < np; ++p) o[p * osx] = tile_v[p][l] + b;
    }
  }
  }
}
#undef FWDT_RT
#undef FWDT_CCH
#endif

// ---------------------------------------------------------------------------
// Weight gradient, first pass: partial[chunk][k][c][tap] = sum over the
// chunk's flattened (sample, pixel) vectors of dy * x(shifted by the tap).
// dyf is the output gradient on the Wq-wide flattened grid with zeros in the
// dropped columns, so the garbage columns of x contribute nothing. One
// work-item holds a KB x CB register tile of 16-lane partial sums.
#ifdef WKB
__kernel void CLG_VARIANT_KERNEL(conv_wgrad)(CLG_PARAMS_conv_wgrad) {
  const int t0 = get_global_id(0) * taps_per_item;
  const int cb = get_global_id(1);
  const int z = get_global_id(2);
  if (t0 >= T) return;
  const int kb = z % nkb, chunk = z / nkb;
  // Several taps per work-item where the reduction is short (small maps):
  // PoCL's fixed cost per work-group would otherwise dominate.
#pragma unroll 1
  for (int tap = t0; tap < min(T, t0 + taps_per_item); ++tap) {
  const int ky = tap / KW_, kx = tap - ky * KW_;
  const int off = tap_offset(ky, kx, S, phx, plane_x, Wq);
  const int SS = nph;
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
}
#endif

#ifndef CONV_VARIANT
// Input gradient of a strided conv: dx[nc][y][x] = phase (y%S, x%S) plane
// nc at (y/S, x/S), or zero for the phases no tap reaches (bit a*S+b of
// present clear: a kernel smaller than the stride), which are neither
// computed nor zero-filled. One work-item per (sample, channel) plane
// (work-groups of one); the x loop for S == 2 reads the two phase rows in
// order.
__kernel void conv_merge_phases(CLG_PARAMS_conv_merge_phases) {
  const int nc = get_global_id(0);
  if (nc >= planes) return;
  for (int y = 0; y < h; ++y) {
    __global real* restrict drow = dx + ((size_t)nc * h + y) * w;
    const int a = y % S;
    __global const real* restrict row0 = ph + (size_t)(a * S) * phase_elems + ((size_t)nc * Hph + y / S) * Wph;
    if (S == 2) {
      __global const real* restrict row1 = row0 + phase_elems;
      const int m = (present >> (2 * a)) & 3;
      if (m == 3) {
        for (int x = 0; x + 1 < w; x += 2) {
          drow[x] = row0[x / 2];
          drow[x + 1] = row1[x / 2];
        }
      } else {
        for (int x = 0; x + 1 < w; x += 2) {
          drow[x] = (m & 1) ? row0[x / 2] : (real)0;
          drow[x + 1] = (m & 2) ? row1[x / 2] : (real)0;
        }
      }
      if (w % 2) drow[w - 1] = (m & 1) ? row0[w / 2] : (real)0;
    } else {
      for (int x = 0; x < w; ++x)
        drow[x] = (present >> (a * S + x % S)) & 1 ? row0[(size_t)(x % S) * phase_elems + x / S] : (real)0;
    }
  }
}
#endif  // CONV_VARIANT

// Weight gradient with output channels in the vector lanes. dyt is the
// output gradient channels-last on the Wq-wide flattened grid in panels of
// TKV*16 channels, dyt[n][Kpad/(TKV*16)][j][TKV*16] (zeros in the dropped
// columns and past K). Per position j
// the tile (TKV vectors of 16 output channels) x (TCB input channels) costs
// TKV vector loads and TCB broadcasts for TKV*TCB FMAs, like the forward
// kernel, with no horizontal sums. A work-item runs its chunk in blocks of
// SUB positions and, per block, every tap: the block's dy (SUB*TKV*64
// bytes) stays in L1 for all TT taps, whose accumulators wait in private
// memory between blocks.
#ifdef TKV
#define SUB 64
#undef WG_DIRECT
#undef WG_STEP
#undef WG_SRC_W
#undef WG_X_INDEX
#ifdef WDIRECT_S
#define WG_DIRECT 1
#define WG_STEP WDIRECT_S
#define WG_SRC_W direct_w
#define WG_X_INDEX(row, j) ((row) * row_skew + WDIRECT_S * (j))
#else
#define WG_DIRECT (direct_h > 0)
#define WG_STEP 1
#define WG_SRC_W Wq
#define WG_X_INDEX(row, j) (j)
#endif
// TTP taps per pass over a block: with few input channels (conv1's 3) the
// tile is TCB channels x TTP taps, so that it still holds 24 accumulators.
// TTR is TT rounded up to whole passes; the padding taps repeat the last
// tap and are not written.
#define TTR (((TT + TTP - 1) / TTP) * TTP)
// TCBG blocks of TCB input channels per work-item, one after the other over
// each block of positions, which transposes dy (-DDY_NCHW) once for all.
#undef WG_CBG
#undef WG_FOR_EACH_BLOCK
#ifdef TCBG
#define WG_CBG TCBG
#define WG_FOR_EACH_BLOCK for (int g = 0; g < WG_CBG && (cbg * WG_CBG + g) * TCB < C; ++g)
#else
#define WG_CBG 1
#define WG_FOR_EACH_BLOCK for (int g = 0; g < 1; ++g)
#endif
// In place, the output columns [lo, hi) and the rows whose pixel of a tap
// (offset tdx, tdy from the output's source pixel) lies inside x.
#undef WG_TAP_COL_LO
#undef WG_TAP_COL_HI
#undef WG_TAP_ROW_IN
#define WG_TAP_COL_LO(tdx) (direct ? max(0, (WG_STEP - 1 - (tdx)) / WG_STEP) : 0)
#define WG_TAP_COL_HI(tdx) (direct ? min(Wout, max(0, (WG_SRC_W - 1 - (tdx)) / WG_STEP + 1)) : Wout)
#define WG_TAP_ROW_IN(row, tdy) (!direct || (WG_STEP * (row) + (tdy) >= 0 && WG_STEP * (row) + (tdy) < direct_h))
#undef WG_T_DY_LOADS
#ifdef DY_NCHW
#define WG_T_DY_LOADS _Pragma("unroll") for (int v = 0; v < TKV; ++v) d[v] = dblk[j - j0][v];
#else
#define WG_T_DY_LOADS _Pragma("unroll") for (int v = 0; v < TKV; ++v) d[v] = vload16(v, dp + (size_t)j * (TKV * 16));
#endif
__kernel void CLG_VARIANT_KERNEL(conv_wgrad_t)(CLG_PARAMS_conv_wgrad_t) {
  const int cbg = get_global_id(0);
  const int z = get_global_id(1);
  const int kvb = z % nkvb, chunk = z / nkvb;
  const bool direct = WG_DIRECT;
  // The blocks' input channels (past C, channel C - 1's, not written).
  int cidx[WG_CBG][TCB];
  for (int g = 0; g < WG_CBG; ++g)
#pragma unroll
    for (int c = 0; c < TCB; ++c) cidx[g][c] = min((cbg * WG_CBG + g) * TCB + c, C - 1);
  int offs[TTR];
  for (int t = 0; t < TTR; ++t) {
    const int tap = min(t, TT - 1);
    const int ky = tap / KW_, kx = tap - ky * KW_;
    offs[t] = direct ? (ky - direct_pad_t) * WG_SRC_W + kx - direct_pad_l : tap_offset(ky, kx, S, phx, plane_x, Wq);
  }
#ifdef WDIRECT_S
  // In place with a stride (-DWDIRECT_S): output position j (row, col) of
  // the Wout-wide grid reads x at (S*row + ky - pad_t, S*col + kx - pad_l)
  // of the direct_w-wide source, a per-row skew and a column step.
  const int row_skew = WDIRECT_S * (direct_w - Wq);
#endif
  real16 saved[WG_CBG][TTR][TKV][TCB];
  zero_vectors(&saved[0][0][0][0], WG_CBG * TTR * TKV * TCB);
  const int g1 = min((chunk + 1) * chunk_pos, total_pos);
  for (int b0 = chunk * chunk_pos; b0 < g1;) {
    // A block of up to SUB positions inside one sample.
    const int n = b0 / plane_dy;
    const int j0 = b0 - n * plane_dy;
    const int j1 = min(min(plane_dy, j0 + SUB), j0 + (g1 - b0));
#ifdef DY_NCHW
    // dy as the graph holds it ([N][K][Hout][Wout], -DDY_NCHW: one block
    // of input channels, as conv1's 3, or all of them per work-item,
    // -DTCBG), the block's positions of the Wq-wide grid put channels-last
    // here, 16 x 16 at a time through a register transpose: the
    // transposing pass over dy (conv_dy_channels_last, 3.5-4 ms of conv1's
    // 11 ms weight gradient) goes. Work-items of several blocks each would
    // transpose the same dy again.
    real16 dblk[SUB][TKV];
    {
      const int Hout = plane_dy / Wq;
#pragma unroll 1
      for (int v = 0; v < TKV; ++v)
#pragma unroll 1
        for (int row = j0 / Wq; row * Wq < j1; ++row) {
          // The row's real columns in the block, 16 at a time (the last
          // loads run past the row: into the next one, or the read slack
          // after the buffer).
          const int a = max(j0, row * Wq), b = min(j1, row * Wq + Wout);
#pragma unroll 1
          for (int jb = a; jb < b; jb += 16) {
            const int nq = min(16, b - jb);
            __global const real* src = dyt + ((size_t)n * K * Hout + row) * Wout + (jb - row * Wq);
            real16 r[16];
#pragma unroll
            for (int l = 0; l < 16; ++l) {
              const int k = (kvb * TKV + v) * 16 + l;
              r[l] = k < K ? lanes_below(vload16(0, src + (size_t)k * Hout * Wout), nq) : (real16)0;
            }
            transpose16(r);
#pragma unroll 1
            for (int q = 0; q < nq; ++q) dblk[jb - j0 + q][v] = r[q];
          }
        }
    }
#else
    __global const real* dp = dyt + dyt_panel_offset(n, kvb * TKV * 16, Kpad, TKV * 16, plane_dy / Wq, Wq);
#endif
#pragma unroll 1
    WG_FOR_EACH_BLOCK {
#pragma unroll 1
      for (int t0 = 0; t0 < TTR; t0 += TTP) {
        real16 acc[TTP][TKV][TCB];
        __global const real* xp[TTP][TCB];
#pragma unroll
        for (int q = 0; q < TTP; ++q)
#pragma unroll
          for (int v = 0; v < TKV; ++v)
#pragma unroll
            for (int c = 0; c < TCB; ++c) acc[q][v][c] = saved[g][t0 + q][v][c];
#pragma unroll
        for (int q = 0; q < TTP; ++q)
#pragma unroll
          for (int c = 0; c < TCB; ++c) xp[q][c] = xq + (size_t)(n * C + cidx[g][c]) * nph * plane_x + offs[t0 + q];
        // Row by row over the real columns only: dy is zero in the grid's
        // Wq - Wout dropped columns (2 of 12 at 8x10, where they would be a
        // sixth of the FMAs). Reading x in place (direct_h > 0, Wq == Wout),
        // only over the outputs whose pixel of some tap of the pass lies
        // inside x: the padding's products are zeros.
#define WG_T_POSITION(INSIDE)                                                                      \
  {                                                                                                \
    real16 d[TKV];                                                                                 \
    WG_T_DY_LOADS                                                                                  \
    _Pragma("unroll") for (int q = 0; q < TTP; ++q) {                                              \
      const bool inside = (INSIDE);                                                                \
      _Pragma("unroll") for (int c = 0; c < TCB; ++c) {                                            \
        const real xs = *(inside ? xp[q][c] + WG_X_INDEX(row, j) : xp[q][c] - offs[t0 + q]);        \
        const real16 xv = (real16)(inside ? xs : (real)0);                                         \
        _Pragma("unroll") for (int v = 0; v < TKV; ++v) acc[q][v][c] = fma(d[v], xv, acc[q][v][c]); \
      }                                                                                            \
    }                                                                                              \
  }
#if TTP == 1
        // One tap: its rows and columns inside bound the loops. (The
        // several taps' loop below, run with one, has LLVM spill an
        // accumulator in the position loop.)
        const int tdy = t0 / KW_ - direct_pad_t, tdx = t0 % KW_ - direct_pad_l;
        const int col_lo = WG_TAP_COL_LO(tdx), col_hi = WG_TAP_COL_HI(tdx);
        for (int row = j0 / Wq; row * Wq < j1; ++row)
        if (WG_TAP_ROW_IN(row, tdy))
        for (int j = max(j0, row * Wq + col_lo); j < min(j1, row * Wq + col_hi); ++j) WG_T_POSITION(true)
#else
        // Several taps (a 7x7 stem's few channels): where every tap's pixel
        // is inside, plainly; else (at a row's ends, and in the rows where
        // only some taps are inside) each tap's broadcast is zeroed where it
        // is outside, read from the channel's first element instead.
        int tdy[TTP], col_lo[TTP], col_hi[TTP];
        int lo_any = Wout, hi_any = 0, lo_all = 0, hi_all = Wout;
#pragma unroll
        for (int q = 0; q < TTP; ++q) {
          const int tap = min(t0 + q, TT - 1);
          const int tdx = tap % KW_ - direct_pad_l;
          tdy[q] = tap / KW_ - direct_pad_t;
          col_lo[q] = WG_TAP_COL_LO(tdx), col_hi[q] = WG_TAP_COL_HI(tdx);
          lo_any = min(lo_any, col_lo[q]), hi_any = max(hi_any, col_hi[q]);
          lo_all = max(lo_all, col_lo[q]), hi_all = min(hi_all, col_hi[q]);
        }
#pragma unroll 1
        for (int row = j0 / Wq; row * Wq < j1; ++row) {
          bool row_in[TTP];
          bool any_in = false, all_in = true;
#pragma unroll
          for (int q = 0; q < TTP; ++q) {
            row_in[q] = WG_TAP_ROW_IN(row, tdy[q]);
            any_in |= row_in[q], all_in &= row_in[q];
          }
          if (!any_in) continue;
          const int base = row * Wq, ja = max(j0, base + lo_any), jz = min(j1, base + hi_any);
          const int pa = all_in ? min(jz, max(ja, base + lo_all)) : jz;
          const int pz = max(pa, min(jz, base + hi_all));
#define WG_T_TAP_INSIDE (row_in[q] && j - base >= col_lo[q] && j - base < col_hi[q])
#pragma unroll 1
          for (int j = ja; j < pa; ++j) WG_T_POSITION(WG_T_TAP_INSIDE)
#pragma unroll 1
          for (int j = pa; j < pz; ++j) WG_T_POSITION(true)
#pragma unroll 1
          for (int j = pz; j < jz; ++j) WG_T_POSITION(WG_T_TAP_INSIDE)
#undef WG_T_TAP_INSIDE
        }
#endif
#undef WG_T_POSITION
#pragma unroll
        for (int q = 0; q < TTP; ++q)
#pragma unroll
          for (int v = 0; v < TKV; ++v)
#pragma unroll
            for (int c = 0; c < TCB; ++c) saved[g][t0 + q][v][c] = acc[q][v][c];
      }
    }
    b0 += j1 - j0;
  }
  // Written in dw's order: per output channel, the tile's (c, tap) block is
  // one contiguous run of TCB*TT values.
  __global real* restrict pc = partial + (size_t)chunk * K * C * TT;
  WG_FOR_EACH_BLOCK {
    const int cb = cbg * WG_CBG + g;
    const int nc = min(TCB, C - cb * TCB);
    for (int v = 0; v < TKV; ++v)
      for (int l = 0; l < 16; ++l) {
        const int k = (kvb * TKV + v) * 16 + l;
        if (k >= K) break;
        __global real* restrict row = pc + ((size_t)k * C + cb * TCB) * TT;
        for (int c = 0; c < nc; ++c)
          for (int tap = 0; tap < TT; ++tap) row[c * TT + tap] = ((const real*)&saved[g][tap][v][c])[l];
      }
  }
}
#undef TTR
#undef SUB
#undef WG_CBG
#undef WG_FOR_EACH_BLOCK
#endif

#ifndef CONV_VARIANT
// dy [N][K][Hout][Wout] -> dyt [N][Kpad/KG][Hout*Wq][KG], zeros in the
// columns ox >= Wout and the channels k >= K: panels of KG channels (the
// weight gradient's TKV vectors), so that its block of SUB positions is
// one contiguous run. Rows of all Kpad channels would put that block's
// lines Kpad*4 bytes apart, into a half (Kpad 128) or a quarter (256) of
// L1's sets, more lines a set than its 12 ways: the kernel would re-read
// them from L2 at every tap: the panels take 13% off conv_wgrad_t at layer
// 3's 256-channel 3x3 (16x20), 30% at its 1x1 stride-2. One work-item per
// block of 16 channels and run of rows_per_item output rows (work-groups of one): 16 x
// 16 blocks are read as 16 row vectors, transposed in registers and written
// as 16 channel vectors (element-by-element stores 256 bytes apart run at
// 6-8 GB/s). Each of a work-item's 16 read streams runs on through its
// rows, which the prefetchers follow (a work-item per row, switching
// channel blocks every few lines, runs 20-25% slower at 64x80 and 32x40).
// The ends of rows, and the channels past K, take the same unrolled code
// with masks: with a rolled loop there, the block goes through the stack
// (0.68 against 0.54 ms at 128 channels and 32x40, whose rows end in 8 of
// 16 columns).
__kernel void conv_dy_channels_last(CLG_PARAMS_conv_dy_channels_last) {
  const int oy0 = get_global_id(0) * rows_per_item, k0 = get_global_id(1) * 16, n = get_global_id(2);
  const int oy1 = min(Hout, oy0 + rows_per_item);
  const size_t kstride = (size_t)Hout * Wout;
  const int kn = min(16, K - k0);
  const size_t panel_offset = dyt_panel_offset(n, k0, Kpad, KG, Hout, Wq);
  for (int oy = oy0; oy < oy1; ++oy)
  for (int x0 = 0; x0 < Wq; x0 += 16) {
    __global real* restrict dst = dyt + panel_offset + ((size_t)oy * Wq + x0) * KG;
    __global const real* restrict src = dy + (((size_t)n * K + k0) * Hout + oy) * Wout + x0;
    real16 b[16];
    const int xn = clamp(Wout - x0, 0, 16);
    if (kn == 16 && xn == 16) {
#pragma unroll
      for (int k = 0; k < 16; ++k) b[k] = vload16(0, src + k * kstride);
    } else {
#pragma unroll
      for (int k = 0; k < 16; ++k) b[k] = k < kn ? lanes_below(vload16(0, src + k * kstride), xn) : (real16)0;
    }
    transpose16(b);
    const int xw = min(16, Wq - x0);
    if (xw == 16) {
#pragma unroll
      for (int x = 0; x < 16; ++x) vstore16(b[x], 0, dst + (size_t)x * KG);
    } else {
#pragma unroll
      for (int x = 0; x < 16; ++x)
        if (x < xw) vstore16(b[x], 0, dst + (size_t)x * KG);
    }
  }
}

// The same copy element by element: a cold start's first steps run it
// (EmitContext::kernel's generic build), 0.15 s of code generation fewer.
__kernel void conv_dy_channels_last_plain(CLG_PARAMS_conv_dy_channels_last) {
  const int oy0 = get_global_id(0) * rows_per_item, k0 = get_global_id(1) * 16, n = get_global_id(2);
  const size_t kstride = (size_t)Hout * Wout;
  for (int oy = oy0; oy < min(Hout, oy0 + rows_per_item); ++oy) {
    __global real* restrict dst = dyt + dyt_panel_offset(n, k0, Kpad, KG, Hout, Wq) + (size_t)oy * Wq * KG;
    __global const real* restrict src = dy + ((size_t)n * K * Hout + oy) * Wout;
    for (int x = 0; x < Wq; ++x)
      for (int k = k0; k < k0 + 16; ++k) {
        real v = (real)0;
        if (x < Wout && k < K) v = src[k * kstride + x];
        dst[(size_t)x * KG + k - k0] = v;
      }
  }
}

// Weight gradient, second pass: dw = the sum of the chunks' partials, in
// chunk order. A work-item covers a run of dw (launch_chunks) and adds one
// chunk's partials into it at a time, a loop LLVM vectorises (a loop over
// the chunks per element runs scalar, at 3.5 GB/s).
__kernel void conv_wgrad_reduce(CLG_PARAMS_conv_wgrad_reduce) {
  int lo, hi;
  chunk_range(n, chunk, &lo, &hi);
  for (int i = lo; i < hi; ++i) dw[i] = (real)0 + partial[i];
  for (int ch = 1; ch < nchunks; ++ch) {
    __global const real* restrict pc = partial + (size_t)ch * n;
    for (int i = lo; i < hi; ++i) dw[i] += pc[i];
  }
}

// ---------------------------------------------------------------------------
// Reflection padding as PyTorch's ReflectionPad2d (the edge is not repeated).
// Both run on (column, row, plane) launches of their output: no work-item
// divides to find its pixel (the flat version did not vectorise).
__kernel void reflect_pad2d_fwd(CLG_PARAMS_reflect_pad2d_fwd) {
  const int X = get_global_id(0), Y = get_global_id(1), q = get_global_id(2);
  const int Wp = W + 2 * pad, Hp = H + 2 * pad;
  if (X >= Wp || Y >= Hp) return;
  int yi = Y - pad, xi = X - pad;
  yi = yi < 0 ? -yi : (yi >= H ? 2 * (H - 1) - yi : yi);
  xi = xi < 0 ? -xi : (xi >= W ? 2 * (W - 1) - xi : xi);
  y[((size_t)q * Hp + Y) * Wp + X] = x[((size_t)q * H + yi) * W + xi];
}
// One padded row folded into one row of dx: its interior, then the
// columns the reflection copied (1..pad from the left pad, W-1-pad..W-2
// from the right one). `add` accumulates rather than assigns. Not inlined:
// the kernel runs one work-item per plane (nothing to vectorise across
// work-items), and its three inlined copies, each with vectorised loops and
// their remainders, would cost 0.56 s of code generation.
__attribute__((noinline)) void reflect_fold_row(__global real* restrict d, __global const real* restrict g, const int W, const int pad,
                                 const int add) {
  if (add)
    for (int x = 0; x < W; ++x) d[x] += g[x + pad];
  else
    for (int x = 0; x < W; ++x) d[x] = g[x + pad];
  for (int x = 1; x <= pad; ++x) d[x] += g[pad - x];
  for (int x = W - 1 - pad; x <= W - 2; ++x) d[x] += g[2 * (W - 1) - x + pad];
}

// Gradient of reflection padding: each input pixel sums the (up to 3 x 3)
// padded pixels that copy it. One work-item per plane folds whole rows:
// contiguous copies that LLVM vectorises, where a work-item per pixel with
// nine conditional loads runs at 2-5 GB/s (gathers).
__kernel void reflect_pad2d_bwd(CLG_PARAMS_reflect_pad2d_bwd) {
  const int q = get_global_id(0);
  if (q >= planes) return;
  const int Wp = W + 2 * pad, Hp = H + 2 * pad;
  __global const real* restrict g = dy + (size_t)q * Hp * Wp;
  __global real* restrict d = dx + (size_t)q * H * W;
  for (int y = 0; y < H; ++y) reflect_fold_row(d + y * W, g + (y + pad) * Wp, W, pad, 0);
  for (int y = 1; y <= pad; ++y) reflect_fold_row(d + y * W, g + (pad - y) * Wp, W, pad, 1);
  for (int y = H - 1 - pad; y <= H - 2; ++y) reflect_fold_row(d + y * W, g + (2 * (H - 1) - y + pad) * Wp, W, pad, 1);
}
#endif  // CONV_VARIANT
