// Geometry of view synthesis (spec 1.7, 1.8, 2.6): backprojection, projection,
// pose algebra (Rodrigues, rigid transforms), bilinear sampling with border
// padding, bilinear upsampling. Pixel coordinates are pixel indices: (0, 0) is
// the centre of the top-left pixel, with no half-pixel offset.
//
// Batched 4x4 matrices are row-major, 16 reals per batch entry. Per-pixel
// kernels run over (pixel, batch); on CPUs the hot ones loop over runs of
// pixels or rows themselves (launch_chunks, launch_tiles), so that LLVM
// vectorises the pixel loop (docs/writing_ops.md).

// ---------------------------------------------------------------- backproject

// Both run over row tiles (launch_tiles: cw x ch pixels a work-item), so
// that a pixel's column and row come from the loops, not from a division of
// its flat index (which does not vectorise: p % W and p / W had PoCL gather).
__kernel void backproject(CLG_PARAMS_backproject) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, n = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, P / W);
  __global const real* k = invK + n * 16;
  __global real* o = out + n * 4 * P;
  for (int y = y0; y < y1; ++y) {
    const real v = (real)y;
    for (int x = x0; x < x1; ++x) {
      const int p = y * W + x;
      const real u = (real)x;
      const real d = depth[n * P + p];
      o[p] = d * (k[0] * u + k[1] * v + k[2]);
      o[P + p] = d * (k[4] * u + k[5] * v + k[6]);
      o[2 * P + p] = d * (k[8] * u + k[9] * v + k[10]);
      o[3 * P + p] = (real)1;
    }
  }
}

__kernel void backproject_grad_depth(CLG_PARAMS_backproject_grad_depth) {
  const int x0 = get_global_id(0) * cw, y0 = get_global_id(1) * ch, n = get_global_id(2);
  const int x1 = min(x0 + cw, W), y1 = min(y0 + ch, P / W);
  __global const real* k = invK + n * 16;
  __global const real* gp = g + n * 4 * P;
  for (int y = y0; y < y1; ++y) {
    const real v = (real)y;
    for (int x = x0; x < x1; ++x) {
      const int p = y * W + x;
      const real u = (real)x;
      gdepth[n * P + p] = gp[p] * (k[0] * u + k[1] * v + k[2]) + gp[P + p] * (k[4] * u + k[5] * v + k[6]) +
                          gp[2 * P + p] * (k[8] * u + k[9] * v + k[10]);
    }
  }
}

// Pass 1 of the inv_K gradient: each work-item sums its chunk of pixels into
// 9 partials (no float atomics; pass 2 adds the chunks in a fixed order).
__kernel void backproject_grad_invk_partial(CLG_PARAMS_backproject_grad_invk_partial) {
  const int b = get_global_id(0), n = get_global_id(1);
  if (b >= G) return;
  __global const real* gp = g + n * 4 * P;
  real acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
  const int end = min(P, (b + 1) * chunk);
  for (int p = b * chunk; p < end; ++p) {
    const real d = depth[n * P + p];
    const real pix[3] = {(real)(p % W), (real)(p / W), (real)1};
    for (int i = 0; i < 3; ++i) {
      const real gd = gp[i * P + p] * d;
      for (int j = 0; j < 3; ++j) acc[i * 3 + j] += gd * pix[j];
    }
  }
  __global real* out = partial + (n * G + b) * 9;
  for (int i = 0; i < 9; ++i) out[i] = acc[i];
}

__kernel void backproject_grad_invk_final(CLG_PARAMS_backproject_grad_invk_final) {
  const int n = get_global_id(0);
  if (n >= N) return;
  real acc[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
  for (int b = 0; b < G; ++b)
    for (int i = 0; i < 9; ++i) acc[i] += partial[(n * G + b) * 9 + i];
  __global real* o = ginvK + n * 16;
  for (int i = 0; i < 16; ++i) o[i] = (real)0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) o[i * 4 + j] = acc[i * 3 + j];
}

// ---------------------------------------------------------------- project

#define PROJ_EPS ((real)1e-7)

// P = (K T)[:3, :], recomputed per work-item: 36 multiply-adds are cheaper
// than another launch and a round trip through memory.
CLG_INLINE void proj_matrix(__global const real* K, __global const real* T, real* Pm) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c)
      Pm[r * 4 + c] = K[r * 4 + 0] * T[c] + K[r * 4 + 1] * T[4 + c] + K[r * 4 + 2] * T[8 + c] + K[r * 4 + 3] * T[12 + c];
}

__kernel void project(CLG_PARAMS_project) {
  const int n = get_global_id(2);
  int p0, p1;
  chunk_range(P, chunk, &p0, &p1);
  real Pm[12];
  __global const real* t = T + n * 16;
  proj_matrix(K + n * 16, t, Pm);
  __global const real* x = X + n * 4 * P;
  for (int p = p0; p < p1; ++p) {
    const real X0 = x[p], X1 = x[P + p], X2 = x[2 * P + p], X3 = x[3 * P + p];
    const real x0 = Pm[0] * X0 + Pm[1] * X1 + Pm[2] * X2 + Pm[3] * X3;
    const real x1 = Pm[4] * X0 + Pm[5] * X1 + Pm[6] * X2 + Pm[7] * X3;
    const real x2 = Pm[8] * X0 + Pm[9] * X1 + Pm[10] * X2 + Pm[11] * X3;
    const real den = x2 + PROJ_EPS;
    coords[(n * P + p) * 2] = x0 / den;
    coords[(n * P + p) * 2 + 1] = x1 / den;
    z[n * P + p] = t[8] * X0 + t[9] * X1 + t[10] * X2 + t[11] * X3;
  }
}

// d loss / d (x0, x1, x2) of one pixel, from the gradients of (u', v').
CLG_INLINE void proj_dx(const real* Pm, const real X0, const real X1, const real X2, const real X3, const real gu,
                        const real gv, real* gx) {
  const real x0 = Pm[0] * X0 + Pm[1] * X1 + Pm[2] * X2 + Pm[3] * X3;
  const real x1 = Pm[4] * X0 + Pm[5] * X1 + Pm[6] * X2 + Pm[7] * X3;
  const real x2 = Pm[8] * X0 + Pm[9] * X1 + Pm[10] * X2 + Pm[11] * X3;
  const real inv = (real)1 / (x2 + PROJ_EPS);
  gx[0] = gu * inv;
  gx[1] = gv * inv;
  gx[2] = -(gu * x0 + gv * x1) * inv * inv;
}

__kernel void project_grad_points(CLG_PARAMS_project_grad_points) {
  const int n = get_global_id(2);
  int p0, p1;
  chunk_range(P, chunk, &p0, &p1);
  real Pm[12];
  __global const real* t = T + n * 16;
  proj_matrix(K + n * 16, t, Pm);
  __global const real* x = X + n * 4 * P;
  __global real* o = gX + n * 4 * P;
  for (int p = p0; p < p1; ++p) {
    real gx[3];
    proj_dx(Pm, x[p], x[P + p], x[2 * P + p], x[3 * P + p], gc[(n * P + p) * 2], gc[(n * P + p) * 2 + 1], gx);
    const real gzp = has_gz ? gz[n * P + p] : (real)0;
#pragma unroll
    for (int j = 0; j < 4; ++j) o[j * P + p] = gx[0] * Pm[j] + gx[1] * Pm[4 + j] + gx[2] * Pm[8 + j] + gzp * t[8 + j];
  }
}

// Pass 1 of the pose gradient: per chunk of pixels, the 12 sums
// d loss / d P[r][j] = sum_p gx_r X_j and the 4 sums of gz X_j.
__kernel void project_grad_pose_partial(CLG_PARAMS_project_grad_pose_partial) {
  const int b = get_global_id(0), n = get_global_id(1);
  if (b >= G) return;
  real Pm[12];
  proj_matrix(K + n * 16, T + n * 16, Pm);
  __global const real* x = X + n * 4 * P;
  real acc[16];
  for (int i = 0; i < 16; ++i) acc[i] = (real)0;
  const int end = min(P, (b + 1) * chunk);
  for (int p = b * chunk; p < end; ++p) {
    const real Xp[4] = {x[p], x[P + p], x[2 * P + p], x[3 * P + p]};
    real gx[3];
    proj_dx(Pm, Xp[0], Xp[1], Xp[2], Xp[3], gc[(n * P + p) * 2], gc[(n * P + p) * 2 + 1], gx);
    const real gzp = has_gz ? gz[n * P + p] : (real)0;
    for (int j = 0; j < 4; ++j) {
      acc[j] += gx[0] * Xp[j];
      acc[4 + j] += gx[1] * Xp[j];
      acc[8 + j] += gx[2] * Xp[j];
      acc[12 + j] += gzp * Xp[j];
    }
  }
  __global real* out = partial + (n * G + b) * 16;
  for (int i = 0; i < 16; ++i) out[i] = acc[i];
}

// Pass 2: with M = K T, dL/dM has rows 0-2 from the partials and row 3 zero;
// dL/dT = K^T dL/dM (+ the z row), dL/dK = dL/dM T^T.
__kernel void project_grad_pose_final(CLG_PARAMS_project_grad_pose_final) {
  const int n = get_global_id(0);
  if (n >= N) return;
  real acc[16];
  for (int i = 0; i < 16; ++i) acc[i] = (real)0;
  for (int b = 0; b < G; ++b)
    for (int i = 0; i < 16; ++i) acc[i] += partial[(n * G + b) * 16 + i];
  __global const real* k = K + n * 16;
  __global const real* t = T + n * 16;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      real s = k[0 * 4 + i] * acc[j] + k[1 * 4 + i] * acc[4 + j] + k[2 * 4 + i] * acc[8 + j];
      if (i == 2) s += acc[12 + j];
      gT[n * 16 + i * 4 + j] = s;
      real q = (real)0;
      if (i < 3)
        for (int c = 0; c < 4; ++c) q += acc[i * 4 + c] * t[j * 4 + c];
      gK[n * 16 + i * 4 + j] = q;
    }
}

// ---------------------------------------------------------------- pose algebra

#define ROD_EPS ((real)1e-7)

// Spec 1.7, as Monodepth2's rot_from_axisangle: theta = |v|,
// a = v / (theta + 1e-7), R = cos I + (1 - cos) a a^T + sin [a]x.
CLG_INLINE void rodrigues(const real vx, const real vy, const real vz, real* R) {
  const real th = sqrt(vx * vx + vy * vy + vz * vz);
  const real s = th + ROD_EPS;
  const real ax = vx / s, ay = vy / s, az = vz / s;
  const real ca = cos(th), sa = sin(th), C = (real)1 - ca;
  R[0] = ax * ax * C + ca;
  R[1] = ax * ay * C - az * sa;
  R[2] = ax * az * C + ay * sa;
  R[3] = ay * ax * C + az * sa;
  R[4] = ay * ay * C + ca;
  R[5] = ay * az * C - ax * sa;
  R[6] = az * ax * C - ay * sa;
  R[7] = az * ay * C + ax * sa;
  R[8] = az * az * C + ca;
}

// Gradient of rodrigues() given G = dL/dR (3x3). At theta = 0 the norm's
// derivative is taken as 0 (PyTorch's convention), which is also the limit:
// every term of R - I is O(theta^2 / 1e-7) there.
CLG_INLINE void rodrigues_grad(const real vx, const real vy, const real vz, const real* G, real* gv) {
  const real th = sqrt(vx * vx + vy * vy + vz * vz);
  const real s = th + ROD_EPS;
  const real a[3] = {vx / s, vy / s, vz / s};
  const real ca = cos(th), sa = sin(th), C = (real)1 - ca;
  const real w[3] = {G[7] - G[5], G[2] - G[6], G[3] - G[1]};
  const real gc = G[0] + G[4] + G[8];
  real gC = (real)0;
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) gC += G[i * 3 + j] * a[i] * a[j];
  const real gS = w[0] * a[0] + w[1] * a[1] + w[2] * a[2];
  real ga[3];
  for (int k = 0; k < 3; ++k) {
    real sym = (real)0;
    for (int j = 0; j < 3; ++j) sym += (G[k * 3 + j] + G[j * 3 + k]) * a[j];
    ga[k] = C * sym + sa * w[k];
  }
  const real gth = -sa * gc + sa * gC + ca * gS;
  const real inv_th = th > (real)0 ? (real)1 / th : (real)0;
  const real v[3] = {vx, vy, vz};
  const real gav = ga[0] * v[0] + ga[1] * v[1] + ga[2] * v[2];
  for (int k = 0; k < 3; ++k) gv[k] = ga[k] / s + (gth - gav / (s * s)) * v[k] * inv_th;
}

__kernel void axisangle_to_rotation(CLG_PARAMS_axisangle_to_rotation) {
  const int n = get_global_id(0);
  if (n >= N) return;
  real R[9];
  rodrigues(V[n * 3], V[n * 3 + 1], V[n * 3 + 2], R);
  __global real* o = out + n * 16;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) o[i * 4 + j] = R[i * 3 + j];
    o[i * 4 + 3] = (real)0;
    o[12 + i] = (real)0;
  }
  o[15] = (real)1;
}

__kernel void axisangle_to_rotation_grad(CLG_PARAMS_axisangle_to_rotation_grad) {
  const int n = get_global_id(0);
  if (n >= N) return;
  real g3[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) g3[i * 3 + j] = G[n * 16 + i * 4 + j];
  real gv[3];
  rodrigues_grad(V[n * 3], V[n * 3 + 1], V[n * 3 + 2], g3, gv);
  for (int k = 0; k < 3; ++k) gV[n * 3 + k] = gv[k];
}

// M = [R | t] or, inverted, [R^T | -R^T t].
__kernel void transformation_from_parameters(CLG_PARAMS_transformation_from_parameters) {
  const int n = get_global_id(0);
  if (n >= N) return;
  real R[9];
  rodrigues(V[n * 3], V[n * 3 + 1], V[n * 3 + 2], R);
  const real t[3] = {Tr[n * 3], Tr[n * 3 + 1], Tr[n * 3 + 2]};
  __global real* o = out + n * 16;
  for (int i = 0; i < 3; ++i) {
    real ti = (real)0;
    for (int j = 0; j < 3; ++j) {
      o[i * 4 + j] = invert ? R[j * 3 + i] : R[i * 3 + j];
      ti -= R[j * 3 + i] * t[j];
    }
    o[i * 4 + 3] = invert ? ti : t[i];
    o[12 + i] = (real)0;
  }
  o[15] = (real)1;
}

__kernel void transformation_from_parameters_grad(CLG_PARAMS_transformation_from_parameters_grad) {
  const int n = get_global_id(0);
  if (n >= N) return;
  __global const real* g = G + n * 16;
  const real t[3] = {Tr[n * 3], Tr[n * 3 + 1], Tr[n * 3 + 2]};
  real gR[9];
  if (invert) {
    real R[9];
    rodrigues(V[n * 3], V[n * 3 + 1], V[n * 3 + 2], R);
    // M_ij = R_ji and M_i3 = -sum_k R_ki t_k.
    for (int k = 0; k < 3; ++k)
      for (int i = 0; i < 3; ++i) gR[k * 3 + i] = g[i * 4 + k] - g[i * 4 + 3] * t[k];
    for (int k = 0; k < 3; ++k) {
      real s = (real)0;
      for (int i = 0; i < 3; ++i) s -= g[i * 4 + 3] * R[k * 3 + i];
      gT[n * 3 + k] = s;
    }
  } else {
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) gR[i * 3 + j] = g[i * 4 + j];
      gT[n * 3 + i] = g[i * 4 + 3];
    }
  }
  real gv[3];
  rodrigues_grad(V[n * 3], V[n * 3 + 1], V[n * 3 + 2], gR, gv);
  for (int k = 0; k < 3; ++k) gV[n * 3 + k] = gv[k];
}

// C = op(A) op(B) for batched 4x4 matrices; a batch stride of 0 shares one
// matrix across the batch.
__kernel void mat4_mul(CLG_PARAMS_mat4_mul) {
  const int e = get_global_id(0);
  if (e >= N * 16) return;
  const int n = e / 16, i = (e / 4) % 4, j = e % 4;
  __global const real* a = A + n * sa;
  __global const real* b = B + n * sb;
  real s = (real)0;
  for (int k = 0; k < 4; ++k) s += (ta ? a[k * 4 + i] : a[i * 4 + k]) * (tb ? b[j * 4 + k] : b[k * 4 + j]);
  C[e] = s;
}

// Inverse of a rigid transform [R | t; 0 0 0 1]: [R^T | -R^T t].
__kernel void rigid_inverse(CLG_PARAMS_rigid_inverse) {
  const int n = get_global_id(0);
  if (n >= N) return;
  __global const real* m = M + n * 16;
  __global real* o = out + n * 16;
  for (int i = 0; i < 3; ++i) {
    real ti = (real)0;
    for (int j = 0; j < 3; ++j) {
      o[i * 4 + j] = m[j * 4 + i];
      ti -= m[j * 4 + i] * m[j * 4 + 3];
    }
    o[i * 4 + 3] = ti;
    o[12 + i] = (real)0;
  }
  o[15] = (real)1;
}

__kernel void rigid_inverse_grad(CLG_PARAMS_rigid_inverse_grad) {
  const int n = get_global_id(0);
  if (n >= N) return;
  __global const real* m = M + n * 16;
  __global const real* g = G + n * 16;
  __global real* o = gM + n * 16;
  for (int k = 0; k < 3; ++k) {
    for (int i = 0; i < 3; ++i) o[k * 4 + i] = g[i * 4 + k] - g[i * 4 + 3] * m[k * 4 + 3];
    real s = (real)0;
    for (int i = 0; i < 3; ++i) s -= g[i * 4 + 3] * m[k * 4 + i];
    o[k * 4 + 3] = s;
  }
  for (int j = 0; j < 4; ++j) o[12 + j] = (real)0;
}

// ---------------------------------------------------------------- bilinear sampling

// Border padding as grid_sample(padding_mode='border', align_corners=True):
// the coordinate is clamped to [0, size-1]; its gradient is 0 when clamped,
// including exactly on the border, as in PyTorch's clip_coordinates_set_grad.
CLG_INLINE void border_tap(const real c, const int size, int* i0, int* i1, real* w, real* mask) {
  const real hi = (real)(size - 1);
  const real cc = fmin(fmax(c, (real)0), hi);  // fmax maps NaN to 0
  int i = (int)floor(cc);
  i = min(i, size - 1);
  *i0 = i;
  *i1 = min(i + 1, size - 1);
  *w = cc - (real)i;
  *mask = (c > (real)0 && c < hi) ? (real)1 : (real)0;
}

// Bilinear sampling loops over the image's channels. In a launch_chunks
// loop over pixels (graph/ops/launch.h) the pixel loop must be the innermost
// one for LLVM to vectorise it, so the kernels come twice: up to
// kUnrolledChannels channels with the loop unrolled (the channels past C
// skipped), and any C (the _any kernels, scalar).
#define kUnrolledChannels 4

// A channel at a time over the work-item's pixels: the taps are found again
// for each channel (a few operations against four gathered loads), and each
// loop stores into one plane (stores into the C planes from one loop were
// "unsafe dependent memory operations" to LLVM, whose distance Po it cannot
// know, and the loop stayed scalar).
CLG_INLINE void bilinear_sample_pixels(const int C, const int Hs, const int Ws, const int Po,
                                       __global const real* restrict img, __global const real* restrict coords,
                                       __global real* restrict out, const int chunk, const int max_channels) {
  const int n = get_global_id(2);
  int p0, p1;
  chunk_range(Po, chunk, &p0, &p1);
  const int Ps = Hs * Ws;
  __global const real* restrict cn = coords + (size_t)n * Po * 2;
#pragma unroll
  for (int c = 0; c < max_channels; ++c) {
    if (c < C) {
      __global const real* restrict I = img + (size_t)(n * C + c) * Ps;
      __global real* restrict o = out + (size_t)(n * C + c) * Po;
      for (int p = p0; p < p1; ++p) {
        int x0, x1, y0, y1;
        real wx, wy, mx, my;
        border_tap(cn[p * 2], Ws, &x0, &x1, &wx, &mx);
        border_tap(cn[p * 2 + 1], Hs, &y0, &y1, &wy, &my);
        const real top = I[y0 * Ws + x0] + wx * (I[y0 * Ws + x1] - I[y0 * Ws + x0]);
        const real bot = I[y1 * Ws + x0] + wx * (I[y1 * Ws + x1] - I[y1 * Ws + x0]);
        o[p] = top + wy * (bot - top);
      }
    }
  }
}

__kernel void bilinear_sample(CLG_PARAMS_bilinear_sample) {
  bilinear_sample_pixels(C, Hs, Ws, Po, img, coords, out, chunk, kUnrolledChannels);
}

__kernel void bilinear_sample_any(CLG_PARAMS_bilinear_sample) {
  bilinear_sample_pixels(C, Hs, Ws, Po, img, coords, out, chunk, C);
}

CLG_INLINE void bilinear_sample_grad_coords_pixels(const int C, const int Hs, const int Ws, const int Po,
                                                   __global const real* restrict img,
                                                   __global const real* restrict coords,
                                                   __global const real* restrict g,
                                                   __global real* restrict gcoords, const int chunk,
                                                   const int max_channels) {
  const int n = get_global_id(2);
  int p0, p1;
  chunk_range(Po, chunk, &p0, &p1);
  const int Ps = Hs * Ws;
  for (int p = p0; p < p1; ++p) {
    int x0, x1, y0, y1;
    real wx, wy, mx, my;
    border_tap(coords[(n * Po + p) * 2], Ws, &x0, &x1, &wx, &mx);
    border_tap(coords[(n * Po + p) * 2 + 1], Hs, &y0, &y1, &wy, &my);
    real gu = (real)0, gv = (real)0;
    // Channels past C read channel C - 1 and add nothing: a branch in the
    // loop body kept LLVM from vectorising it ("loop control flow is not
    // understood").
#pragma unroll
    for (int c = 0; c < max_channels; ++c) {
      const int cc = min(c, C - 1);
      __global const real* I = img + (n * C + cc) * Ps;
      const real i00 = I[y0 * Ws + x0], i01 = I[y0 * Ws + x1], i10 = I[y1 * Ws + x0], i11 = I[y1 * Ws + x1];
      const real go = g[(n * C + cc) * Po + p];
      const real du = go * (((real)1 - wy) * (i01 - i00) + wy * (i11 - i10));
      const real dv = go * (((real)1 - wx) * (i10 - i00) + wx * (i11 - i01));
      gu += c < C ? du : (real)0;
      gv += c < C ? dv : (real)0;
    }
    gcoords[(n * Po + p) * 2] = gu * mx;
    gcoords[(n * Po + p) * 2 + 1] = gv * my;
  }
}

__kernel void bilinear_sample_grad_coords(CLG_PARAMS_bilinear_sample_grad_coords) {
  bilinear_sample_grad_coords_pixels(C, Hs, Ws, Po, img, coords, g, gcoords, chunk, kUnrolledChannels);
}

__kernel void bilinear_sample_grad_coords_any(CLG_PARAMS_bilinear_sample_grad_coords) {
  bilinear_sample_grad_coords_pixels(C, Hs, Ws, Po, img, coords, g, gcoords, chunk, C);
}

// Image gradient, pass 1: one work-item per (band of output rows, image)
// walks its samples in order and adds their four weighted taps into its own
// zeroed partial image. Without float atomics this is the deterministic
// scatter; bands give parallelism beyond the batch on devices with many
// compute units. Samples of neighbouring output pixels land close together,
// so the read-modify-writes stay in cache.
__kernel void bilinear_sample_grad_image_partial(CLG_PARAMS_bilinear_sample_grad_image_partial) {
  const int b = get_global_id(0), n = get_global_id(1);
  if (b >= bands) return;
  const int Ps = Hs * Ws;
  __global real* acc = partial + (n * bands + b) * C * Ps;
  const int end = min(Po, (b + 1) * band_len);
  for (int p = b * band_len; p < end; ++p) {
    int x0, x1, y0, y1;
    real wx, wy, mx, my;
    border_tap(coords[(n * Po + p) * 2], Ws, &x0, &x1, &wx, &mx);
    border_tap(coords[(n * Po + p) * 2 + 1], Hs, &y0, &y1, &wy, &my);
    const real w00 = ((real)1 - wx) * ((real)1 - wy), w01 = wx * ((real)1 - wy);
    const real w10 = ((real)1 - wx) * wy, w11 = wx * wy;
    for (int c = 0; c < C; ++c) {
      const real go = g[(n * C + c) * Po + p];
      __global real* a = acc + c * Ps;
      a[y0 * Ws + x0] += w00 * go;
      a[y0 * Ws + x1] += w01 * go;
      a[y1 * Ws + x0] += w10 * go;
      a[y1 * Ws + x1] += w11 * go;
    }
  }
}

// Pass 2 (only with several bands): the partials summed in band order.
__kernel void sum_bands(CLG_PARAMS_sum_bands) {
  const int i = flat_global_id(), n = get_global_id(2);
  if (i >= count) return;
  real s = (real)0;
  for (int b = 0; b < bands; ++b) s += partial[(n * bands + b) * count + i];
  out[n * count + i] = s;
}

// ---------------------------------------------------------------- bilinear resize (align_corners=False)

// ---------------------------------------------------------------- validity

// 1 where the projected pixel lies inside [0, W-1] x [0, H-1] (and, when
// asked, the point is in front of the source camera).
__kernel void inside_image_mask(CLG_PARAMS_inside_image_mask) {
  const int i = flat_global_id();
  if (i >= P) return;
  const real u = coords[i * 2], v = coords[i * 2 + 1];
  bool ok = u >= (real)0 && u <= (real)(Ws - 1) && v >= (real)0 && v <= (real)(Hs - 1);
  if (use_z) ok = ok && z[i] > (real)0;
  mask[i] = ok ? (real)1 : (real)0;
}
