// 2-D relative-position attention logits (Bello et al. 2019; spec 2.3/2.8):
//   out[b, i, j] = q[b,i] . r_h[y_j - y_i + Hm - 1] + q[b,i] . r_w[x_j - x_i + Wm - 1]
// for tokens i = y_i * W + x_i of an H x W map and tables of 2Hm-1 / 2Wm-1
// rows (H <= Hm, W <= Wm). Only the 2H-1 + 2W-1 table rows of offsets that
// occur are used, so the work is factored through
//   P[b, i, r] = q[b,i] . T[r]      (r < RH: rows of r_h, else rows of r_w)
// with RH = 2H-1, RW = 2W-1: the forward projects then expands, the backward
// reduces the incoming gradient to P-space and contracts it with q or T.
// Every pass is a gather; nothing is accumulated atomically.

// The table row of P-column r (r < RH: height table, else width table).
CLG_INLINE __global const real* table_row(const int r, const int RH, const int H, const int W, const int Hm,
                                          const int Wm, const int dk, __global const real* restrict rh,
                                          __global const real* restrict rw) {
  return r < RH ? rh + (size_t)(Hm - H + r) * dk : rw + (size_t)(Wm - W + r - RH) * dk;
}

// P[bi, r] for bi over B*HW query rows, r over RH + RW used offsets.
__kernel void rel_pos_project(CLG_PARAMS_rel_pos_project) {
  const int r = get_global_id(0);
  const int bi = get_global_id(1);
  const int RH = 2 * H - 1, R = RH + 2 * W - 1;
  if (r >= R || bi >= rows) return;
  __global const real* t = table_row(r, RH, H, W, Hm, Wm, dk, rh, rw);
  __global const real* qi = q + (size_t)bi * dk;
  real acc = (real)0;
  for (int d = 0; d < dk; ++d) acc += qi[d] * t[d];
  P[(size_t)bi * R + r] = acc;
}

// out[bi, j] = P[bi, y_j - y_i + H - 1] + P[bi, RH + x_j - x_i + W - 1]
__kernel void rel_pos_expand(CLG_PARAMS_rel_pos_expand) {
  const int j = get_global_id(0);
  const int bi = get_global_id(1);
  const int HW = H * W;
  if (j >= HW || bi >= rows) return;
  const int RH = 2 * H - 1, R = RH + 2 * W - 1;
  const int i = bi % HW;
  const int yi = i / W, xi = i - yi * W;
  const int yj = j / W, xj = j - yj * W;
  __global const real* p = P + (size_t)bi * R;
  out[(size_t)bi * HW + j] = p[yj - yi + H - 1] + p[RH + xj - xi + W - 1];
}

// Gp[bi, r]: the sum of g[bi, j] over the keys j at offset r from query i
// (a row of keys for a height offset, a column for a width offset).
__kernel void rel_pos_reduce(CLG_PARAMS_rel_pos_reduce) {
  const int r = get_global_id(0);
  const int bi = get_global_id(1);
  const int RH = 2 * H - 1, R = RH + 2 * W - 1;
  if (r >= R || bi >= rows) return;
  const int HW = H * W;
  const int i = bi % HW;
  const int yi = i / W, xi = i - yi * W;
  __global const real* gi = g + (size_t)bi * HW;
  real acc = (real)0;
  if (r < RH) {
    const int yj = yi + r - (H - 1);
    if (yj >= 0 && yj < H)
      for (int xj = 0; xj < W; ++xj) acc += gi[yj * W + xj];
  } else {
    const int xj = xi + (r - RH) - (W - 1);
    if (xj >= 0 && xj < W)
      for (int yj = 0; yj < H; ++yj) acc += gi[yj * W + xj];
  }
  Gp[(size_t)bi * R + r] = acc;
}

// dq[bi, d] = sum_r Gp[bi, r] T[r, d]
__kernel void rel_pos_grad_q(CLG_PARAMS_rel_pos_grad_q) {
  const int d = get_global_id(0);
  const int bi = get_global_id(1);
  if (d >= dk || bi >= rows) return;
  const int RH = 2 * H - 1, R = RH + 2 * W - 1;
  __global const real* gp = Gp + (size_t)bi * R;
  real acc = (real)0;
  for (int r = 0; r < R; ++r) acc += gp[r] * table_row(r, RH, H, W, Hm, Wm, dk, rh, rw)[d];
  dq[(size_t)bi * dk + d] = acc;
}

// d table[row, d] = sum_bi Gp[bi, r(row)] q[bi, d]; rows of offsets that do
// not occur on an H x W map get zero. Launched over both tables' rows.
__kernel void rel_pos_grad_tables(CLG_PARAMS_rel_pos_grad_tables) {
  const int d = get_global_id(0);
  const int trow = get_global_id(1);  // [0, 2Hm-1) height table, then width table
  const int TH = 2 * Hm - 1, TW = 2 * Wm - 1;
  if (d >= dk || trow >= TH + TW) return;
  const int RH = 2 * H - 1, R = RH + 2 * W - 1;
  const bool is_h = trow < TH;
  const int off = is_h ? trow - (Hm - H) : trow - TH - (Wm - W);  // P-column within its table
  const int n_used = is_h ? RH : 2 * W - 1;
  real acc = (real)0;
  if (off >= 0 && off < n_used) {
    const int r = is_h ? off : RH + off;
    for (int bi = 0; bi < rows; ++bi) acc += Gp[(size_t)bi * R + r] * q[(size_t)bi * dk + d];
  }
  if (is_h)
    drh[(size_t)trow * dk + d] = acc;
  else
    drw[(size_t)(trow - TH) * dk + d] = acc;
}
