// Register-tiled GEMM: C[z] = op(A[z]) * op(B[z]), row-major, over `real`.
//
// Each work-item owns a TM x 32 tile of C held in 2*TM real16 accumulators
// (12 AVX-512 registers in single precision, 24 in double) and walks K doing
// two vector loads of a B row and TM scalar broadcasts of A. On a CPU driver
// such as PoCL a work-group becomes a loop over work-items, so the explicit
// vectors are what reaches the FMA units; there is no local memory and no
// barrier, and the host launches one work-item per group, which keeps PoCL
// from trying to vectorise across work-items on top of the explicit vectors.
//
// B is always repacked first (gemm_pack_b) into 32-wide panels, zero-padded
// in N: a B row pitch that is a multiple of 4 KiB (N = 1024, 5120, ...) maps
// every k of a panel onto the same L1 sets and a fresh page, which halved the
// speed; the panels also absorb a transposed B and let the tile kernel load B
// without bounds checks. A is read in place through two element strides
// (A(m,k) = A[m*am + k*ak]), so a transposed A costs nothing. Rows of A past M
// re-read row M-1 and their results are dropped at the store, which keeps the
// K loop branch-free for M not a multiple of TM.
//
// GEMM_K and GEMM_AK can be build-time constants: the constant trip count
// and stride let the compiler use one induction variable and constant
// offsets in the K loop (about 10% on PoCL), at the cost of one program per
// (K, ak). The host sets them only for products large enough for that to
// pay (graph/ops/matmul.cpp); without them K and ak are arguments, and every
// small product shares one program.

// TM and PACK_ROWS are build constants that the host sets where a device's
// tuning (graph/tuning.h) chose other values than these defaults
// (graph/ops/matmul.cpp: GemmTiles). TN is the two 16-wide vectors below.
#ifndef TM
#define TM 6
#endif
#define TN 32
#ifndef PACK_ROWS
#define PACK_ROWS 64  // rows of B per gemm_pack_b work-item
#endif

#if defined(GEMM_K) != defined(GEMM_AK)
#error "GEMM_K and GEMM_AK are set together"
#endif

#if TM < 1 || TM > 14
#error "TM must be in 1..14"
#endif

#if PACK_ROWS < 1
#error "PACK_ROWS must be positive"
#endif

// Bp[z][nb][k][j] = B(k, nb*32 + j) with B(k, n) = B[k*bk + n*bn], zero where
// nb*32 + j >= N. Each panel row of an untransposed B is copied with two
// vector loads; a transposed one is gathered, the work-item's consecutive
// rows reading consecutive addresses of each of the 32 columns.
// Global: (ceil(K/PACK_ROWS), ceil(N/32), batch).
__kernel void gemm_pack_b(CLG_PARAMS_gemm_pack_b) {
  // A work-item packs PACK_ROWS rows of one panel (work-groups of one on
  // CPUs): one work-group size for every GEMM, so PoCL generates this
  // kernel's code once, and enough work per work-group to pay for it.
  const int kc = get_global_id(0);
  const int nb = get_global_id(1);
  const int z = get_global_id(2);
  const int n0 = nb * TN;
  if (n0 >= N) return;
  for (int k = kc * PACK_ROWS; k < min(K, (kc + 1) * PACK_ROWS); ++k) {
    const __global real* src = B + z * b_batch + (long)k * bk + (long)n0 * bn;
    __global real* dst = Bp + (long)z * ((N + TN - 1) / TN) * TN * K + ((long)nb * K + k) * TN;
    if (bn == 1 && n0 + TN <= N) {
      vstore16(vload16(0, src), 0, dst);
      vstore16(vload16(1, src), 1, dst);
    } else {
      for (int j = 0; j < TN; ++j) dst[j] = n0 + j < N ? src[(long)j * bn] : (real)0;
    }
  }
}

// Global: (ceil(M/TM), ceil(N/32), batch); Bp is gemm_pack_b's output with
// b_batch its per-batch stride (0 for a B shared by the batch).
__kernel void gemm_tile(CLG_PARAMS_gemm_tile) {
#ifdef GEMM_K
  const int K = GEMM_K;
  const int ak = GEMM_AK;
#else
  const int K = K_arg;
  const int ak = ak_arg;
#endif
  const int mb = get_global_id(0);
  const int nb = get_global_id(1);
  const int z = get_global_id(2);
  const int m0 = mb * TM, n0 = nb * TN;
  if (m0 >= M || n0 >= N) return;
  A += z * a_batch + (long)mb * apanel;
  const __global real* B = Bp + z * b_batch + (long)nb * K * TN;
  C += z * c_batch;
  const __global real* arow[TM];
#pragma unroll
  for (int i = 0; i < TM; ++i) arow[i] = A + (long)min(i, M - 1 - m0) * am;
  real16 acc[TM][2];
#pragma unroll
  for (int i = 0; i < TM; ++i) acc[i][0] = acc[i][1] = (real16)(0);
#ifdef GEMM_K
  // (With K an argument LLVM declines the request and PoCL prints a warning.)
#pragma unroll 2
#endif
  for (int k = 0; k < K; ++k) {
    const real16 b0 = vload16(0, B + k * TN);
    const real16 b1 = vload16(1, B + k * TN);
#pragma unroll
    for (int i = 0; i < TM; ++i) {
      const real16 x = (real16)(arow[i][(long)k * ak]);
      acc[i][0] = fma(x, b0, acc[i][0]);
      acc[i][1] = fma(x, b1, acc[i][1]);
    }
  }
  if (m0 + TM <= M && n0 + TN <= N) {
#pragma unroll
    for (int i = 0; i < TM; ++i) {
      vstore16(acc[i][0], 0, C + (long)(m0 + i) * ldc + n0);
      vstore16(acc[i][1], 1, C + (long)(m0 + i) * ldc + n0);
    }
  } else {
#pragma unroll
    for (int i = 0; i < TM; ++i) {
      if (m0 + i < M) {
        real t[TN];
        vstore16(acc[i][0], 0, t);
        vstore16(acc[i][1], 1, t);
        __global real* crow = C + (long)(m0 + i) * ldc + n0;
        for (int j = 0; j < TN && n0 + j < N; ++j) crow[j] = t[j];
      }
    }
  }
}
