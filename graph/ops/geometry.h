#pragma once
// Geometry of view synthesis for self-supervised depth (spec 1.5, 1.7, 1.8,
// 2.2, 2.6): depth from disparity, backprojection and projection, pose
// algebra, bilinear sampling with border padding and bilinear upsampling.
// Ops: graph/ops/geometry.cpp, kernels: kernels/geometry.cl.
//
// Conventions: images N x C x H x W; 4x4 matrices [N, 4, 4] row-major; pixel
// coordinates are pixel indices (u = column, v = row, no half-pixel offset);
// poses follow Monodepth2: T maps target-camera points into the source
// camera, X_src = T X_tgt.
#include <cstdint>

#include "graph/graph.h"

namespace clg {

// --- depth from the sigmoid output (spec 1.5, 2.2) --------------------------
struct DispDepth {
  Tensor disp, depth;
};
// disp = 1/d_max + (1/d_min - 1/d_max) sigma, depth = 1/disp.
DispDepth disp_to_depth(Tensor sigma, double min_depth, double max_depth);
// Spec 2.2 default: D = S * disp_to_depth(sigma; r_min, 1).depth, with one
// scale S per image ([N], [N,1] or [N,1,1,1]) broadcast over sigma [N,1,H,W].
Tensor factorised_depth(Tensor sigma, Tensor scale, double r_min = 0.01);
// Spec 2.2 alternative B: S replaces d_max,
// disp = 1/S + (1/d_min - 1/S) sigma, depth = 1/disp.
DispDepth disp_to_depth_scale_max(Tensor sigma, Tensor scale, double min_depth);

// --- camera model (spec 1.8) ------------------------------------------------
// depth [N,1,H,W], inv_K [N,4,4] -> homogeneous points [N,4,H*W]:
// X = D(u,v) inv_K[:3,:3] [u, v, 1]^T, then a row of ones.
Tensor backproject(Tensor depth, Tensor inv_K);
struct Projection {
  Tensor coords;  // [N,H,W,2]: (u', v') = (x0, x1) / (x2 + 1e-7), x = (K T)[:3,:] X
  Tensor depth;   // [N,1,H,W]: z = (T X)_z, the point's depth in the source camera
};
// points [N,4,H*W], K and T [N,4,4]; height * width must equal H*W.
Projection project_with_depth(Tensor points, Tensor K, Tensor T, int64_t height, int64_t width);
Tensor project(Tensor points, Tensor K, Tensor T, int64_t height, int64_t width);

// --- pose algebra (spec 1.7) ------------------------------------------------
// axisangle [N,1,3] (or [N,3]) -> [N,4,4] with R in the top-left block.
Tensor axisangle_to_rotation(Tensor axisangle);
// axisangle, translation [N,1,3] (or [N,3]) -> [R | t] or, with invert,
// [R^T | -R^T t] (used for frame -1).
Tensor transformation_from_parameters(Tensor axisangle, Tensor translation, bool invert);
// Batched 4x4 product op(a) op(b); either operand may be [4,4] or [1,4,4],
// shared across the batch.
Tensor mat4_mul(Tensor a, Tensor b, bool trans_a = false, bool trans_b = false);
inline Tensor compose(Tensor a, Tensor b) { return mat4_mul(a, b); }
// Inverse of rigid transforms [R | t; 0 0 0 1] -> [R^T | -R^T t] (the last
// row of the input is assumed to be 0 0 0 1 and gets no gradient).
Tensor rigid_inverse(Tensor m);

// --- sampling (spec 1.8) ----------------------------------------------------
// image [N,C,Hs,Ws], coords [N,Ho,Wo,2] in pixel units -> [N,C,Ho,Wo].
// Bilinear with border padding: coordinates are clamped to [0,Ws-1] x
// [0,Hs-1], exactly grid_sample(padding_mode='border', align_corners=True)
// on the grid 2u/(Ws-1) - 1, 2v/(Hs-1) - 1, including its zero coordinate
// gradient where clamped. Gradients to the image and the coordinates.
Tensor bilinear_sample(Tensor image, Tensor coords);
// Bilinear resize of [N,C,H,W] to [N,C,height,width] with align_corners=False
// (F.interpolate(mode='bilinear', align_corners=False), spec 1.8).
Tensor upsample_bilinear_to(Tensor x, int64_t height, int64_t width);
// Not differentiable: 1 where coords [N,H,W,2] lie inside [0,width-1] x
// [0,height-1] (and z > 0 when z [N,1,H,W] is given), else 0; [N,1,H,W].
Tensor inside_image_mask(Tensor coords, int64_t height, int64_t width, Tensor z = {});

// The whole view synthesis of spec 1.8: samples `source` [N,C,H,W] at the
// projection of the target pixels with depth [N,1,H,W] through T, K.
Tensor warp(Tensor source, Tensor depth, Tensor K, Tensor inv_K, Tensor T);

}  // namespace clg
