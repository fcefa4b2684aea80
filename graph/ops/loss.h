#pragma once
// Self-supervised losses of Monodepth2 / MonoIndoor++ (spec 1.9-1.12, 2.6).
// Ops: graph/ops/loss.cpp, kernels: kernels/loss.cl.
#include <cstdint>

#include "graph/graph.h"

namespace clg {

// Spec 1.9, per channel: clamp((1 - SSIM) / 2, 0, 1) with reflection padding
// by 1, 3x3 mean pools, C1 = 0.01^2, C2 = 0.03^2. x, y [N,C,H,W] (H, W >= 2)
// -> [N,C,H,W]. One fused op with a fused two-kernel backward.
Tensor ssim(Tensor x, Tensor y);

// Spec 1.9: alpha mean_c(ssim(pred, target)) + (1 - alpha) mean_c |pred -
// target| -> [N,1,H,W], fused (alpha = 0.85 in MonoIndoor Eq. 3).
Tensor photometric_error(Tensor pred, Tensor target, double alpha = 0.85);

// Spec 1.10: the per-pixel minimum over the candidates {identity terms (with
// tie-breaking noise), reprojection terms} and the auto-mask.
struct AutomaskOptions {
  // Standard deviation of the N(0,1) noise added to the identity terms;
  // 0 switches it off. The noise is a stateless hash of (seed, counter,
  // element), so forward and backward agree and runs are reproducible.
  double noise_std = 1e-5;
  uint32_t seed = 0;
  // Optional [1] tensor (e.g. the training step, as a float) mixed into the
  // noise so that it changes from step to step, like torch.randn; without
  // it the noise is the same in every run.
  Tensor counter;
};
struct MinReprojection {
  Tensor min;   // [N,1,H,W]: the smallest candidate; its gradient goes to the winner (first on ties)
  Tensor mask;  // [N,1,H,W]: 1 where a reprojection term wins (not differentiable)
};
// identity [N,Ki,H,W] (may be invalid: no auto-masking), reprojection
// [N,Kr,H,W]. Candidates are ordered identity first, as Monodepth2's cat.
MinReprojection min_reprojection(Tensor identity, Tensor reprojection, const AutomaskOptions& opts = {});

// Spec 1.11: d* = disp / (mean_{H,W} disp + 1e-7) per image, then
// mean(|d*(x) - d*(x+1)| exp(-mean_c |I(x) - I(x+1)|)) + the same along y.
// disp [N,1,h,w], image [N,C,h,w] -> [1]. Gradients to both.
Tensor edge_aware_smoothness(Tensor disp, Tensor image);

// Spec 2.6 (after SC-Depth).
struct DepthConsistencyOptions {
  // Spec: valid = projected inside the image. Option: also require z > 0,
  // i.e. the point in front of the source camera.
  bool require_positive_z = false;
};
struct DepthConsistency {
  Tensor loss;   // [1]: mean over valid pixels (over N x H x W) of |z - D_src| / (z + D_src)
  Tensor valid;  // [N,1,H,W]: 1 where the target pixel projects inside the source image
  Tensor map;    // [N,1,H,W]: the per-pixel term, 0 where not valid
};
// depth_target, depth_source [N,1,H,W]; K, inv_K, T [N,4,4] with
// X_src = T X_tgt. z = (T X_tgt)_z, D_src sampled bilinearly (border) at
// the projection; gradients flow to both depths and to T.
DepthConsistency depth_consistency(Tensor depth_target, Tensor depth_source, Tensor K, Tensor inv_K, Tensor T,
                                   const DepthConsistencyOptions& opts = {});
// The fused per-pixel term: mask |z - s| / (z + s), exactly 0 where mask = 0.
Tensor depth_consistency_map(Tensor z, Tensor sampled, Tensor mask);

}  // namespace clg
