#pragma once
// Spatial self-attention with 2-D relative-position logits (spec 2.3 steps
// 1-4, exact form in 2.8): graph/ops/attention.cpp, kernels/attention.cl.
#include <cstdint>
#include <string>

#include "graph/graph.h"

namespace clg {

// logits[b, i, j] = q[b,i] . r_h[y_j - y_i + Hm - 1] + q[b,i] . r_w[x_j - x_i + Wm - 1]
// q: [B, H*W, dk] (tokens in row-major order, i = y*W + x), r_h: [2Hm-1, dk],
// r_w: [2Wm-1, dk] with Hm x Wm the largest map the tables cover; H > Hm or
// W > Wm is an error. Result [B, H*W, H*W]. Gradients to q, r_h and r_w.
Tensor rel_pos_logits(Tensor q, Tensor r_h, Tensor r_w, int64_t height, int64_t width);

// The 1x1 projections (as linears over channels: weight [out, in], bias
// [out]; a PyTorch Conv2d 1x1 weight [out, in, 1, 1] reshapes to this) and
// the relative tables, shared by all heads.
struct AttentionParams {
  Tensor wq, bq;  // D -> dk
  Tensor wk, bk;  // D -> dk
  Tensor wv, bv;  // D -> D
  Tensor wo, bo;  // W_SF: D -> D
  Tensor r_h;     // [2Hm-1, dk/heads]
  Tensor r_w;     // [2Wm-1, dk/heads]
};

struct AttentionOptions {
  int heads = 1;             // q, k, v split along channels; dk and D divisible by heads
  bool scale_logits = false; // multiply the logits by 1/sqrt(dk/heads) (off: the non-local form)
};

// Parameters named <prefix>.{query,key,value,out}.{weight,bias}, <prefix>.rel_h,
// <prefix>.rel_w. Projections use PyTorch's Conv2d/Linear default init
// (U(+-1/sqrt(D)) for weight and bias); tables N(0, 1/dkh) with dkh = dk/heads.
// Each parameter's draw depends on the seed and its name only.
AttentionParams make_attention_params(Graph& g, const std::string& prefix, int64_t channels, int64_t dk,
                                      int64_t h_max, int64_t w_max, int heads, uint64_t seed);

// F [N, D, H, W] -> W_SF . G + F with G_i = sum_j softmax_j(logit(i, j)) v_j,
// logit(i, j) = q_i . k_j + relative terms (rel_pos_logits), per head.
Tensor spatial_self_attention(Tensor f, const AttentionParams& p, const AttentionOptions& opts = {});

}  // namespace clg
