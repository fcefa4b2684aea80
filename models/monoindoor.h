#pragma once
// MonoIndoor++ (spec sections 1 and 2) as clgraph graphs: the networks, the
// complete self-supervised loss and every ablation switch of spec 2.7. With
// every switch off the model is exactly Monodepth2 (indoor depth range).
#include <array>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <vector>

#include "models/depth_decoder.h"
#include "models/pose.h"
#include "models/resnet.h"
#include "models/scale_regressor.h"

namespace clg::models {

struct MonoIndoorConfig {
  int64_t height = 256, width = 320;  // H x W of the network input, multiples of 32
  int64_t batch = 12;
  int num_scales = 4;  // losses at scales 0..num_scales-1

  // Ablation switches (spec 2.7).
  bool residual_pose = true;
  int residual_iterations = 1;  // [DECISION] k
  bool depth_factorization = true;
  bool factorization_alt_b = false;  // [DECISION] option: S replaces d_max (spec 2.2 B)
  bool coord_encoding = true;
  bool depth_consistency = true;
  double consistency_weight = 0.035;  // gamma: 0.035 NYU/ScanNet/7-Scenes, 0.1 EuRoC
  ScaleRegressorOptions scale;        // attention and probabilistic switches live here

  // Loss and depth range.
  double ssim_weight = 0.85;        // alpha
  double smoothness_weight = 1e-3;  // tau
  double min_depth = 0.1, max_depth = 10.0;  // used when depth factorization is off
  double relative_min_depth = 0.01;          // [DECISION] r_min of D_rel
  bool automask_noise = true;                // N(0,1) 1e-5 tie-breaking on the identity terms
  double automask_noise_std = 1e-5;
  // Not in the papers: an extra photometric term (automasked minimum
  // reprojection, final pose) on images, depth and K averaged down to
  // 1 / 2^coarse_photometric_scale, added to the loss with its weight; 0
  // leaves it out. Its pixels span 2^s of the full-resolution ones, so its
  // gradient points the pose towards motions that are many full-resolution
  // pixels away, which the full-resolution terms do not see.
  int coarse_photometric_scale = 0;
  double coarse_photometric_weight = 1.0;

  // Residual pose options (spec 2.4).
  bool detach_virtual_views = false;   // [DECISION] off: gradients flow through virtual views
  bool intermediate_view_loss = false; // [DECISION] off: only the final pose is warped for the loss
  bool random_coord_init = false;      // [DECISION] off: coordinate kernels of conv1 start at zero
  // Both sources' pose-encoder calls of a stage run as one batch of 2N, with
  // batch norm still taking statistics per call: the same maths as separate
  // calls (spec section 5: the pose encoder is most of the cost).
  bool batch_pose_calls = true;

  uint64_t seed = 0;

  // Monodepth2 on indoor data: every MonoIndoor++ switch off.
  static MonoIndoorConfig monodepth2();
  nlohmann::json to_json() const;
  // Unknown keys are errors (they are usually typos).
  static MonoIndoorConfig from_json(const nlohmann::json& j);
  void validate() const;  // throws GraphError naming the bad setting
  int64_t pose_input_channels() const { return coord_encoding ? 8 : 6; }
};

// The networks, their parameters created once and shared by every call.
struct MonoIndoorNets {
  MonoIndoorConfig cfg;
  ResNet18 encoder, pose_encoder;
  DepthDecoder depth_decoder;
  std::optional<ScaleRegressor> scale;
  PoseDecoder pose, pose_residual;
};
MonoIndoorNets make_monoindoor_nets(Graph& g, const MonoIndoorConfig& cfg);
// Name prefixes of the depth path's parameters (the encoder, the depth
// decoder and the scale network), as make_monoindoor_nets names them.
std::vector<std::string> depth_parameter_prefixes();

// Frames: index 0 is the target, 1 the source -1, 2 the source +1.
struct MonoIndoorInputs {
  std::array<Tensor, 3> color;      // [N,3,H,W] in [0,1], not augmented (loss targets, warping)
  std::array<Tensor, 3> color_aug;  // [N,3,H,W], colour-jittered (network input only)
  std::array<Tensor, 4> target_scaled;  // frame 0's `color` at scale s (smoothness edges); [0] = color[0]
  Tensor K, inv_K;                  // [N,4,4] at scale 0
  Tensor step;                      // [1] step counter that varies the tie-breaking noise
};
MonoIndoorInputs make_monoindoor_inputs(Graph& g, const MonoIndoorConfig& cfg);

struct DepthPrediction {
  std::vector<Tensor> disp;        // sigmoid outputs at their own scale, [N,1,H/2^s,W/2^s]
  std::vector<Tensor> depth;       // full-resolution depth per scale (spec 1.8)
  Tensor scale;                    // [N,1,1,1] (invalid without depth factorization)
};
// The depth network (+ scale network) on one image batch.
DepthPrediction predict_depth(const MonoIndoorNets& nets, Tensor color_aug, bool training, int num_scales);

// The poses of an ordered pair (target, source), target-to-source (X_src =
// T X_tgt), as used by the loss: {T_0, T_0 dT_1, ..., T_final}; one entry
// without residual pose. depth_t [N,1,H,W] is the target's full-resolution
// depth (for the virtual views of the residual stages).
std::vector<Tensor> pose_chain(const MonoIndoorNets& nets, Tensor target_aug, Tensor source_aug, bool source_before,
                               Tensor depth_t, Tensor K, Tensor inv_K, bool training);

// pose_chain for the two sources {-1, +1} at once: each stage's two
// pose-encoder calls run as one batch (grouped batch norm keeps the maths).
std::array<std::vector<Tensor>, 2> pose_chains_batched(const MonoIndoorNets& nets, Tensor target_aug,
                                                       std::array<Tensor, 2> sources, Tensor depth_t, Tensor K,
                                                       Tensor inv_K, bool training);

struct MonoIndoorStep {
  DepthPrediction target;
  std::array<Tensor, 2> pose;           // final target-to-source transforms [N,4,4] for -1 and +1
  std::array<Tensor, 2> initial_pose;   // T_0 for -1 and +1
  Tensor loss;                          // [1] L = L_A + tau L_s + gamma L_d
  Tensor photometric, smoothness, consistency;  // [1] each (scale averages; consistency invalid when off)
  std::vector<Tensor> scale_losses;     // [1] per scale: loss_s + tau smooth_s / 2^s + gamma Ld_s
  Tensor automask;                      // [N,1,H,W] at scale 0: 1 where reprojection wins
};
// One training step's forward pass and loss (spec 1.9-1.12, 2.1-2.6).
MonoIndoorStep build_monoindoor_step(Graph& g, const MonoIndoorNets& nets, const MonoIndoorInputs& in);

// Parameter counts per module (encoder, depth_decoder, scale, pose_encoder, pose, pose_residual).
std::vector<std::pair<std::string, int64_t>> parameter_counts(const Graph& g);

}  // namespace clg::models
