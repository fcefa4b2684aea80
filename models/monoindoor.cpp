#include "models/monoindoor.h"

#include <cmath>
#include <functional>
#include <limits>
#include <type_traits>
#include <map>

#include "graph/op.h"
#include "graph/ops.h"
#include "graph/ops/geometry.h"
#include "graph/ops/loss.h"
#include "graph/ops/resample.h"

namespace clg::models {

MonoIndoorConfig MonoIndoorConfig::monodepth2() {
  MonoIndoorConfig c;
  c.residual_pose = false;
  c.depth_factorization = false;
  c.coord_encoding = false;
  c.depth_consistency = false;
  c.scale.attention = false;
  c.scale.probabilistic = false;
  return c;
}

nlohmann::json MonoIndoorConfig::to_json() const {
  return {{"height", height},
          {"width", width},
          {"batch", batch},
          {"num_scales", num_scales},
          {"residual_pose", residual_pose},
          {"residual_iterations", residual_iterations},
          {"depth_factorization", depth_factorization},
          {"factorization_alt_b", factorization_alt_b},
          {"coord_encoding", coord_encoding},
          {"depth_consistency", depth_consistency},
          {"consistency_weight", consistency_weight},
          {"scale_attention", scale.attention},
          {"scale_probabilistic", scale.probabilistic},
          {"scale_d_max", scale.d_max},
          {"scale_bins", scale.bins},
          {"attention_heads", scale.heads},
          {"attention_key_dim", scale.key_dim},
          {"attention_scale_logits", scale.scale_logits},
          {"scale_dropout", scale.dropout},
          {"scale_min_fraction", scale.min_scale_fraction},
          {"ssim_weight", ssim_weight},
          {"smoothness_weight", smoothness_weight},
          {"min_depth", min_depth},
          {"max_depth", max_depth},
          {"relative_min_depth", relative_min_depth},
          {"automask_noise", automask_noise},
          {"automask_noise_std", automask_noise_std},
          {"coarse_photometric_scale", coarse_photometric_scale},
          {"coarse_photometric_weight", coarse_photometric_weight},
          {"detach_virtual_views", detach_virtual_views},
          {"intermediate_view_loss", intermediate_view_loss},
          {"random_coord_init", random_coord_init},
          {"batch_pose_calls", batch_pose_calls},
          {"seed", seed}};
}

namespace {

// A JSON integer that fits T. Anything else (1.5, 1e300, "3") is refused
// before a conversion whose overflow would be undefined: the configuration
// comes from files (--config, a weights file's metadata).
template <class T>
T whole(const nlohmann::json& v, const std::string& key) {
  const auto refuse = [&](const std::string& why) -> T {
    throw GraphError("model setting '" + key + "' has the wrong type: expected " + why + ", got " + v.dump());
  };
  if (!v.is_number_integer()) return refuse("an integer");
  constexpr auto lo = std::numeric_limits<T>::min();
  constexpr auto hi = std::numeric_limits<T>::max();
  const std::string range = "an integer in [" + std::to_string(lo) + ", " + std::to_string(hi) + "]";
  if (v.is_number_unsigned()) {
    const uint64_t u = v.get<uint64_t>();
    return u > static_cast<uint64_t>(hi) ? refuse(range) : static_cast<T>(u);
  }
  const int64_t i = v.get<int64_t>();
  if constexpr (std::is_unsigned_v<T>) {
    return i < 0 ? refuse(range) : static_cast<T>(i);
  } else {
    return i < static_cast<int64_t>(lo) || i > static_cast<int64_t>(hi) ? refuse(range) : static_cast<T>(i);
  }
}

}  // namespace

MonoIndoorConfig MonoIndoorConfig::from_json(const nlohmann::json& j) {
  MonoIndoorConfig c;
  if (!j.is_object()) throw GraphError("model configuration must be a JSON object");
  std::map<std::string, std::function<void(const nlohmann::json&)>> set = {
      {"height", [&](const auto& v) { c.height = whole<int64_t>(v, "height"); }},
      {"width", [&](const auto& v) { c.width = whole<int64_t>(v, "width"); }},
      {"batch", [&](const auto& v) { c.batch = whole<int64_t>(v, "batch"); }},
      {"num_scales", [&](const auto& v) { c.num_scales = whole<int>(v, "num_scales"); }},
      {"residual_pose", [&](const auto& v) { c.residual_pose = v.template get<bool>(); }},
      {"residual_iterations", [&](const auto& v) { c.residual_iterations = whole<int>(v, "residual_iterations"); }},
      {"depth_factorization", [&](const auto& v) { c.depth_factorization = v.template get<bool>(); }},
      {"factorization_alt_b", [&](const auto& v) { c.factorization_alt_b = v.template get<bool>(); }},
      {"coord_encoding", [&](const auto& v) { c.coord_encoding = v.template get<bool>(); }},
      {"depth_consistency", [&](const auto& v) { c.depth_consistency = v.template get<bool>(); }},
      {"consistency_weight", [&](const auto& v) { c.consistency_weight = v.template get<double>(); }},
      {"scale_attention", [&](const auto& v) { c.scale.attention = v.template get<bool>(); }},
      {"scale_probabilistic", [&](const auto& v) { c.scale.probabilistic = v.template get<bool>(); }},
      {"scale_d_max", [&](const auto& v) { c.scale.d_max = v.template get<double>(); }},
      {"scale_bins", [&](const auto& v) { c.scale.bins = whole<int64_t>(v, "scale_bins"); }},
      {"attention_heads", [&](const auto& v) { c.scale.heads = whole<int>(v, "attention_heads"); }},
      {"attention_key_dim", [&](const auto& v) { c.scale.key_dim = whole<int64_t>(v, "attention_key_dim"); }},
      {"attention_scale_logits", [&](const auto& v) { c.scale.scale_logits = v.template get<bool>(); }},
      {"scale_dropout", [&](const auto& v) { c.scale.dropout = v.template get<double>(); }},
      {"scale_min_fraction", [&](const auto& v) { c.scale.min_scale_fraction = v.template get<double>(); }},
      {"ssim_weight", [&](const auto& v) { c.ssim_weight = v.template get<double>(); }},
      {"smoothness_weight", [&](const auto& v) { c.smoothness_weight = v.template get<double>(); }},
      {"min_depth", [&](const auto& v) { c.min_depth = v.template get<double>(); }},
      {"max_depth", [&](const auto& v) { c.max_depth = v.template get<double>(); }},
      {"relative_min_depth", [&](const auto& v) { c.relative_min_depth = v.template get<double>(); }},
      {"automask_noise", [&](const auto& v) { c.automask_noise = v.template get<bool>(); }},
      {"automask_noise_std", [&](const auto& v) { c.automask_noise_std = v.template get<double>(); }},
      {"coarse_photometric_scale",
       [&](const auto& v) { c.coarse_photometric_scale = whole<int>(v, "coarse_photometric_scale"); }},
      {"coarse_photometric_weight", [&](const auto& v) { c.coarse_photometric_weight = v.template get<double>(); }},
      {"detach_virtual_views", [&](const auto& v) { c.detach_virtual_views = v.template get<bool>(); }},
      {"intermediate_view_loss", [&](const auto& v) { c.intermediate_view_loss = v.template get<bool>(); }},
      {"random_coord_init", [&](const auto& v) { c.random_coord_init = v.template get<bool>(); }},
      {"batch_pose_calls", [&](const auto& v) { c.batch_pose_calls = v.template get<bool>(); }},
      {"seed", [&](const auto& v) { c.seed = whole<uint64_t>(v, "seed"); }},
  };
  for (auto it = j.begin(); it != j.end(); ++it) {
    auto s = set.find(it.key());
    if (s == set.end()) throw GraphError("unknown model setting '" + it.key() + "'");
    try {
      s->second(it.value());
    } catch (const nlohmann::json::exception& e) {
      throw GraphError("model setting '" + it.key() + "' has the wrong type: " + e.what());
    }
  }
  c.validate();
  return c;
}

namespace {

void validate_scale_network(const ScaleRegressorOptions& scale) {
  auto bad = [](const std::string& m) { throw GraphError("model configuration: " + m); };
  if (scale.bins < 2 && scale.probabilistic) bad("the probabilistic scale head needs at least 2 bins");
  if (scale.dropout < 0 || scale.dropout >= 1) bad("scale_dropout must lie in [0, 1)");
  if (scale.heads < 1 || scale.key_dim < 1) bad("attention_heads and attention_key_dim must be at least 1");
  if (scale.key_dim % scale.heads || 512 % scale.heads) bad("attention_key_dim and 512 must be divisible by the heads");
}

}  // namespace

void MonoIndoorConfig::validate() const {
  auto bad = [](const std::string& m) { throw GraphError("model configuration: " + m); };
  if (height <= 0 || width <= 0 || height % 32 || width % 32 || height > 4096 || width > 4096)
    bad("height and width must be positive multiples of 32 up to 4096, got " + std::to_string(height) + "x" +
        std::to_string(width));
  if (batch < 1 || batch > 1024) bad("batch must be 1 to 1024");
  if (num_scales < 1 || num_scales > 4) bad("num_scales must be 1 to 4");
  if (coarse_photometric_scale < 0 || coarse_photometric_scale > 5)
    bad("coarse_photometric_scale must be 0 (off) to 5, got " + std::to_string(coarse_photometric_scale));
  if (!(coarse_photometric_weight >= 0 && coarse_photometric_weight <= 100))
    bad("coarse_photometric_weight must lie in [0, 100]");
  if (residual_pose && residual_iterations < 1) bad("residual_iterations must be at least 1");
  if (!(min_depth > 0 && max_depth > min_depth)) bad("need 0 < min_depth < max_depth");
  if (!(relative_min_depth > 0 && relative_min_depth < 1)) bad("relative_min_depth must lie in (0, 1)");
  validate_scale_network(scale);
}

namespace {

Tensor normalise(Tensor x) { return (x - 0.45) * (1.0 / 0.225); }

// Pose encoder conv1 of a multi-image input with coordinate channels: the
// RGB kernels are drawn as torchvision does, the coordinate ones start at 0.
void zero_coordinate_kernels(Graph& g, const ResNet18& enc) {
  TensorInfo& w = g.tensor_mut(enc.conv1.weight.id());
  auto values = w.init.materialise(numel(w.shape));
  int64_t out = w.shape[0], in = w.shape[1], k2 = w.shape[2] * w.shape[3];
  for (int64_t o = 0; o < out; ++o)
    for (int64_t c = in - 2; c < in; ++c)
      for (int64_t i = 0; i < k2; ++i) values[static_cast<size_t>((o * in + c) * k2 + i)] = 0.0;
  w.init = Init::values(std::move(values));
}

}  // namespace

MonoIndoorNets make_monoindoor_nets(Graph& g, const MonoIndoorConfig& cfg) {
  cfg.validate();
  MonoIndoorNets n;
  n.cfg = cfg;
  n.encoder = make_resnet18(g, "encoder", 3, cfg.seed);
  n.depth_decoder = make_depth_decoder(g, "decoder", ResNet18::kChannels, cfg.seed);
  if (cfg.depth_factorization)
    n.scale = make_scale_regressor(g, "scale", 512, cfg.height / 32, cfg.width / 32, cfg.scale, cfg.seed);
  n.pose_encoder = make_resnet18(g, "pose_encoder.encoder", cfg.pose_input_channels(), cfg.seed);
  if (cfg.coord_encoding && !cfg.random_coord_init) zero_coordinate_kernels(g, n.pose_encoder);
  n.pose = make_pose_decoder(g, "pose", 512, cfg.seed);
  if (cfg.residual_pose) n.pose_residual = make_pose_decoder(g, "pose_residual", 512, cfg.seed);
  return n;
}

std::vector<std::string> depth_parameter_prefixes() { return {"encoder.", "decoder.", "scale."}; }

MonoIndoorInputs make_monoindoor_inputs(Graph& g, const MonoIndoorConfig& cfg) {
  MonoIndoorInputs in;
  const char* names[3] = {"0", "-1", "+1"};
  for (int f = 0; f < 3; ++f) {
    in.color[static_cast<size_t>(f)] = g.input(std::string("color_") + names[f], {cfg.batch, 3, cfg.height, cfg.width});
    in.color_aug[static_cast<size_t>(f)] =
        g.input(std::string("color_aug_") + names[f], {cfg.batch, 3, cfg.height, cfg.width});
  }
  in.target_scaled[0] = in.color[0];
  for (int s = 1; s < 4; ++s)
    in.target_scaled[static_cast<size_t>(s)] =
        g.input("color_0_scale" + std::to_string(s), {cfg.batch, 3, cfg.height >> s, cfg.width >> s});
  in.K = g.input("K", {cfg.batch, 4, 4});
  in.inv_K = g.input("inv_K", {cfg.batch, 4, 4});
  in.step = g.input("step", {1});
  return in;
}

DepthPrediction predict_depth(const MonoIndoorNets& nets, Tensor color_aug, bool training, int num_scales) {
  Graph& g = color_aug.graph();
  const auto& cfg = nets.cfg;
  DepthPrediction p;
  std::vector<Tensor> feats;
  {
    Graph::Scope s(g, "depth_encoder");
    feats = nets.encoder(normalise(color_aug), training);
  }
  std::vector<Tensor> disps = nets.depth_decoder(feats);
  if (nets.scale) p.scale = (*nets.scale)(feats[4], training, cfg.seed + 17);
  int64_t h = color_aug.dim(2), w = color_aug.dim(3);
  Graph::Scope s(g, "depth");
  for (int sc = 0; sc < num_scales; ++sc) {
    Tensor d = disps[static_cast<size_t>(sc)];
    p.disp.push_back(d);
    // Spec 1.8: coarse disparities are upsampled before disp_to_depth.
    Tensor up = sc == 0 ? d : resize_bilinear(d, h, w);
    Tensor depth;
    if (!cfg.depth_factorization)
      depth = disp_to_depth(up, cfg.min_depth, cfg.max_depth).depth;
    else if (cfg.factorization_alt_b)
      depth = disp_to_depth_scale_max(up, p.scale, cfg.min_depth).depth;
    else
      depth = factorised_depth(up, p.scale, cfg.relative_min_depth);
    p.depth.push_back(depth);
  }
  return p;
}

std::vector<Tensor> pose_chain(const MonoIndoorNets& nets, Tensor target_aug, Tensor source_aug, bool source_before,
                               Tensor depth_t, Tensor K, Tensor inv_K, bool training) {
  Graph& g = target_aug.graph();
  const auto& cfg = nets.cfg;
  Tensor coords = cfg.coord_encoding ? coord_channels(g, target_aug.dim(0), target_aug.dim(2), target_aug.dim(3)) : Tensor();
  // The pose encoder on an ordered pair, then a decoder; returns [N,4,4].
  auto pose = [&](Tensor first, Tensor second, const PoseDecoder& decoder, bool invert) {
    Graph::Scope s(g, "pose");
    Tensor x = normalise(concat({first, second}, 1));
    if (coords.valid()) x = concat({x, coords}, 1);
    std::vector<Tensor> feats = nets.pose_encoder(x, training);
    auto out = decoder(feats[4]);
    return transformation_from_parameters(out.axisangle, out.translation, invert);
  };
  // Spec 1.3: pairs are always in temporal order; an earlier source's pose is inverted.
  Tensor t0 = source_before ? pose(source_aug, target_aug, nets.pose, true) : pose(target_aug, source_aug, nets.pose, false);
  std::vector<Tensor> chain = {t0};
  if (cfg.residual_pose) {
    Tensor total = t0, step_pose = t0, view = source_aug;
    for (int k = 0; k < cfg.residual_iterations; ++k) {
      Graph::Scope rs(g, "residual" + std::to_string(k + 1));
      view = warp(view, depth_t, K, inv_K, step_pose);
      if (cfg.detach_virtual_views) view = detach(view);
      // Spec 2.8: the residual pair is [target, virtual view]; its pose is used as is.
      Tensor delta = pose(target_aug, view, nets.pose_residual, false);
      total = compose(total, delta);
      chain.push_back(total);
      step_pose = delta;
    }
  }
  return chain;
}

std::array<std::vector<Tensor>, 2> pose_chains_batched(const MonoIndoorNets& nets, Tensor target_aug,
                                                       std::array<Tensor, 2> sources, Tensor depth_t, Tensor K,
                                                       Tensor inv_K, bool training) {
  Graph& g = target_aug.graph();
  const auto& cfg = nets.cfg;
  int64_t n = target_aug.dim(0);
  Tensor coords = cfg.coord_encoding ? coord_channels(g, n, target_aug.dim(2), target_aug.dim(3)) : Tensor();
  // Pose of two ordered pairs in one encoder call of batch 2N; returns the
  // two [N,1,3] parameter pairs.
  auto pose2 = [&](std::array<std::array<Tensor, 2>, 2> pairs, const PoseDecoder& decoder) {
    Graph::Scope s(g, "pose");
    std::vector<Tensor> inputs;
    for (auto& p : pairs) {
      Tensor x = normalise(concat({p[0], p[1]}, 1));
      if (coords.valid()) x = concat({x, coords}, 1);
      inputs.push_back(x);
    }
    auto out = decoder(nets.pose_encoder(concat(inputs, 0), training, 2)[4]);
    std::array<std::pair<Tensor, Tensor>, 2> r;
    for (int i = 0; i < 2; ++i)
      r[static_cast<size_t>(i)] = {slice(out.axisangle, 0, i * n, (i + 1) * n), slice(out.translation, 0, i * n, (i + 1) * n)};
    return r;
  };
  // Spec 1.3: temporal order; frame -1's pose is inverted.
  auto p0 = pose2({{{sources[0], target_aug}, {target_aug, sources[1]}}}, nets.pose);
  std::array<std::vector<Tensor>, 2> chain;
  std::array<Tensor, 2> total, step_pose, view;
  for (int s = 0; s < 2; ++s) {
    auto& pr = p0[static_cast<size_t>(s)];
    total[static_cast<size_t>(s)] = transformation_from_parameters(pr.first, pr.second, s == 0);
    chain[static_cast<size_t>(s)].push_back(total[static_cast<size_t>(s)]);
    step_pose[static_cast<size_t>(s)] = total[static_cast<size_t>(s)];
    view[static_cast<size_t>(s)] = sources[static_cast<size_t>(s)];
  }
  if (!cfg.residual_pose) return chain;
  for (int k = 0; k < cfg.residual_iterations; ++k) {
    Graph::Scope rs(g, "residual" + std::to_string(k + 1));
    for (int s = 0; s < 2; ++s) {
      view[static_cast<size_t>(s)] = warp(view[static_cast<size_t>(s)], depth_t, K, inv_K, step_pose[static_cast<size_t>(s)]);
      if (cfg.detach_virtual_views) view[static_cast<size_t>(s)] = detach(view[static_cast<size_t>(s)]);
    }
    auto d = pose2({{{target_aug, view[0]}, {target_aug, view[1]}}}, nets.pose_residual);
    for (int s = 0; s < 2; ++s) {
      Tensor delta = transformation_from_parameters(d[static_cast<size_t>(s)].first, d[static_cast<size_t>(s)].second, false);
      total[static_cast<size_t>(s)] = compose(total[static_cast<size_t>(s)], delta);
      chain[static_cast<size_t>(s)].push_back(total[static_cast<size_t>(s)]);
      step_pose[static_cast<size_t>(s)] = delta;
    }
  }
  return chain;
}

namespace {

// x averaged down by 2^s: each halving by bilinear resampling at
// align_corners=False reads the four pixels under each output equally.
Tensor average_down(Tensor x, int s) {
  for (int i = 0; i < s; ++i) x = resize_bilinear(x, x.dim(2) / 2, x.dim(3) / 2);
  return x;
}

// The automasked minimum reprojection error at 1 / 2^s of the input size:
// images and the target's depth averaged down, K's first two rows divided
// by 2^s (inv_K's first two columns multiplied), the final poses.
Tensor coarse_photometric(const MonoIndoorConfig& cfg, const MonoIndoorInputs& in, Tensor depth,
                          const std::array<Tensor, 2>& poses, const AutomaskOptions& mask_opts) {
  Graph& g = depth.graph();
  Graph::Scope cs(g, "coarse");
  const int s = cfg.coarse_photometric_scale;
  const double f = std::pow(2.0, s);
  std::vector<double> rows(16, 1.0), cols(16, 1.0);
  for (int j = 0; j < 4; ++j) rows[static_cast<size_t>(j)] = rows[static_cast<size_t>(4 + j)] = 1.0 / f;
  for (int i = 0; i < 4; ++i) cols[static_cast<size_t>(4 * i)] = cols[static_cast<size_t>(4 * i + 1)] = f;
  Tensor K = in.K * g.constant("coarse_K_rows", {4, 4}, rows);
  Tensor inv_K = in.inv_K * g.constant("coarse_inv_K_cols", {4, 4}, cols);
  Tensor target = average_down(in.color[0], s), d = average_down(depth, s);
  std::vector<Tensor> identity, reproj;
  for (size_t k = 0; k < 2; ++k) {
    Tensor source = average_down(in.color[k + 1], s);
    identity.push_back(photometric_error(source, target, cfg.ssim_weight));
    reproj.push_back(photometric_error(warp(source, d, K, inv_K, poses[k]), target, cfg.ssim_weight));
  }
  return mean(min_reprojection(concat(identity, 1), concat(reproj, 1), mask_opts).min);
}

}  // namespace

MonoIndoorStep build_monoindoor_step(Graph& g, const MonoIndoorNets& nets, const MonoIndoorInputs& in) {
  const auto& cfg = nets.cfg;
  MonoIndoorStep st;
  const bool training = true;
  st.target = predict_depth(nets, in.color_aug[0], training, cfg.num_scales);
  Tensor depth_t = st.target.depth[0];

  // Every candidate pose used by the loss, per source: T_0, T_0 dT_1, ..., T_final.
  std::array<std::vector<Tensor>, 2> chain =
      cfg.batch_pose_calls ? pose_chains_batched(nets, in.color_aug[0], {in.color_aug[1], in.color_aug[2]}, depth_t, in.K,
                                                 in.inv_K, training)
                           : std::array<std::vector<Tensor>, 2>{};
  for (int s = 0; s < 2; ++s) {
    if (!cfg.batch_pose_calls)
      chain[static_cast<size_t>(s)] = pose_chain(nets, in.color_aug[0], in.color_aug[static_cast<size_t>(s + 1)], s == 0,
                                                 depth_t, in.K, in.inv_K, training);
    st.initial_pose[static_cast<size_t>(s)] = chain[static_cast<size_t>(s)].front();
    st.pose[static_cast<size_t>(s)] = chain[static_cast<size_t>(s)].back();
  }

  // Depth of the sources (spec 2.6), one depth-network call per frame.
  std::array<DepthPrediction, 2> source_depth;
  if (cfg.depth_consistency)
    for (int s = 0; s < 2; ++s) {
      Graph::Scope sc(g, s == 0 ? "source_-1" : "source_+1");
      source_depth[static_cast<size_t>(s)] = predict_depth(nets, in.color_aug[static_cast<size_t>(s + 1)], training, cfg.num_scales);
    }

  Graph::Scope ls(g, "loss");
  // Identity reprojection: the raw sources against the target (spec 1.10).
  Tensor identity = concat({photometric_error(in.color[1], in.color[0], cfg.ssim_weight),
                            photometric_error(in.color[2], in.color[0], cfg.ssim_weight)},
                           1);
  AutomaskOptions mask_opts;
  mask_opts.noise_std = cfg.automask_noise ? cfg.automask_noise_std : 0.0;
  mask_opts.seed = static_cast<uint32_t>(cfg.seed);
  mask_opts.counter = in.step;
  std::vector<Tensor> photometric, smoothness, consistency;
  for (int sc = 0; sc < cfg.num_scales; ++sc) {
    Graph::Scope ss(g, "scale" + std::to_string(sc));
    Tensor depth = st.target.depth[static_cast<size_t>(sc)];
    std::vector<Tensor> reproj;
    for (int s = 0; s < 2; ++s) {
      const auto& poses = chain[static_cast<size_t>(s)];
      // The final pose always; the intermediate ones only with the option.
      size_t first = cfg.intermediate_view_loss ? 0 : poses.size() - 1;
      for (size_t k = first; k < poses.size(); ++k)
        reproj.push_back(photometric_error(warp(in.color[static_cast<size_t>(s + 1)], depth, in.K, in.inv_K, poses[k]),
                                           in.color[0], cfg.ssim_weight));
    }
    auto m = min_reprojection(identity, concat(reproj, 1), mask_opts);
    if (sc == 0) st.automask = m.mask;
    Tensor loss_s = mean(m.min);
    photometric.push_back(loss_s);
    Tensor smooth_s = edge_aware_smoothness(st.target.disp[static_cast<size_t>(sc)], in.target_scaled[static_cast<size_t>(sc)]);
    smoothness.push_back(smooth_s);
    Tensor total_s = loss_s + smooth_s * (cfg.smoothness_weight / std::pow(2.0, sc));
    if (cfg.depth_consistency) {
      Tensor ld = (depth_consistency(depth, source_depth[0].depth[static_cast<size_t>(sc)], in.K, in.inv_K, st.pose[0]).loss +
                   depth_consistency(depth, source_depth[1].depth[static_cast<size_t>(sc)], in.K, in.inv_K, st.pose[1]).loss) *
                  0.5;
      consistency.push_back(ld);
      total_s = total_s + ld * cfg.consistency_weight;
    }
    st.scale_losses.push_back(total_s);
  }
  auto average = [](const std::vector<Tensor>& v) {
    Tensor s = v[0];
    for (size_t i = 1; i < v.size(); ++i) s = s + v[i];
    return s * (1.0 / static_cast<double>(v.size()));
  };
  st.loss = average(st.scale_losses);
  if (cfg.coarse_photometric_scale > 0)
    st.loss = st.loss + coarse_photometric(cfg, in, depth_t, st.pose, mask_opts) * cfg.coarse_photometric_weight;
  st.photometric = average(photometric);
  st.smoothness = average(smoothness);
  if (!consistency.empty()) st.consistency = average(consistency);
  return st;
}

std::vector<std::pair<std::string, int64_t>> parameter_counts(const Graph& g) {
  std::vector<std::pair<std::string, int64_t>> out;
  std::map<std::string, size_t> index;
  for (const auto& t : g.tensors()) {
    if (t.kind != TensorKind::Param) continue;
    std::string module = t.name.substr(0, t.name.find('.'));
    if (!index.count(module)) {
      index[module] = out.size();
      out.emplace_back(module, 0);
    }
    out[index[module]].second += numel(t.shape);
  }
  return out;
}

}  // namespace clg::models
