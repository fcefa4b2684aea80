#include "train/evaluate.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <Eigen/LU>
#include <filesystem>

#include "runtime/cl_error.h"
#include "train/eval_io.h"

namespace clg {

nlohmann::json EvalReport::to_json() const {
  nlohmann::json j = {{"depth",
                       {{"images", depth_images},
                        {"abs_rel", depth.abs_rel},
                        {"sq_rel", depth.sq_rel},
                        {"rmse", depth.rmse},
                        {"rmse_log", depth.rmse_log},
                        {"log10", depth.log10},
                        {"delta1", depth.a1},
                        {"delta2", depth.a2},
                        {"delta3", depth.a3},
                        {"scale_ratio_median", scale_ratio_median},
                        {"scale_ratio_std", scale_ratio_std}}}};
  if (has_pose)
    j["pose"] = {{"pairs", pose_pairs},
                 {"ate_rmse_m", ate.rmse},
                 {"snippet_ate_mean", snippet_ate.mean},
                 {"snippet_ate_std", snippet_ate.std},
                 {"rpe_trans_rmse_m", rpe.trans_rmse},
                 {"rpe_rot_rmse_deg", rpe.rot_rmse}};
  return j;
}

std::string EvalReport::to_text() const {
  char buf[512];
  std::snprintf(buf, sizeof buf,
                "depth (%zu images): abs_rel %.4f  sq_rel %.4f  rmse %.4f  rmse_log %.4f  log10 %.4f  "
                "d1 %.4f  d2 %.4f  d3 %.4f\n",
                depth_images, depth.abs_rel, depth.sq_rel, depth.rmse, depth.rmse_log, depth.log10, depth.a1, depth.a2,
                depth.a3);
  std::string out = buf;
  if (has_pose) {
    std::snprintf(buf, sizeof buf,
                  "pose (%zu pairs): ATE %.4f m (Sim3-aligned)  snippet ATE %.4f +- %.4f  RPE %.4f m / %.3f deg\n",
                  pose_pairs, ate.rmse, snippet_ate.mean, snippet_ate.std, rpe.trans_rmse, rpe.rot_rmse);
    out += buf;
  }
  return out;
}

namespace {

// The frames of a sequence that are scored: all, or max_frames of them spread
// evenly over it.
std::vector<size_t> scored_frames(size_t n, int max_frames) {
  std::vector<size_t> frames;
  const size_t step = max_frames > 0 && n > static_cast<size_t>(max_frames) ? n / static_cast<size_t>(max_frames) : 1;
  for (size_t i = 0; i < n && (max_frames <= 0 || frames.size() < static_cast<size_t>(max_frames)); i += step)
    frames.push_back(i);
  return frames;
}

void score_depth(Predictor& model, const data::Sequence& seq, const EvalOptions& opts, data::DepthEvaluator& depth_eval) {
  for (size_t i : scored_frames(seq.size(), opts.max_frames)) {
    if (!seq.has_depth(i) && opts.save_pred_dir.empty()) continue;
    cv::Mat rgb = seq.load_image(i);
    cv::Mat disp;  // spec 1.14: the scaled disparity (1/depth) is resized, then inverted
    if (opts.constant_baseline)
      disp = cv::Mat::ones(static_cast<int>(model.config().height), static_cast<int>(model.config().width), CV_32F);
    else
      disp = 1.0 / model.depth(rgb).depth;
    if (!opts.save_pred_dir.empty()) {
      cv::Mat depth_full = data::prediction_to_gt_depth(disp, rgb.size());
      std::string name = seq.frames[i].name.empty() ? std::to_string(i) : seq.frames[i].name;
      data::save_npy(opts.save_pred_dir + "/" + name + ".npy", depth_full.ptr<float>(), {depth_full.rows, depth_full.cols});
    }
    if (!seq.has_depth(i)) continue;
    cv::Mat gt = seq.load_depth(i);
    depth_eval.add(gt, data::prediction_to_gt_depth(disp, gt.size()));
  }
}

// Pose metrics of one sequence, over its first consecutive frames with GT
// poses (the evaluated stretch).
struct SequencePose {
  bool valid = false;
  std::vector<Eigen::Matrix4d> rel, gt;
};

SequencePose predict_poses(Predictor& model, const data::Sequence& seq, const EvalOptions& opts) {
  SequencePose sp;
  const size_t n = seq.size();
  if (!opts.pose || !seq.temporal || seq.count_poses() < 3 || n == 0) return sp;
  const size_t count = opts.max_frames > 0 ? std::min<size_t>(n, static_cast<size_t>(opts.max_frames) + 1) : n;
  cv::Mat prev = seq.load_image(0);
  sp.gt.push_back(seq.frames[0].cam_to_world);
  for (size_t i = 1; i < count; ++i) {
    if (!seq.frames[i].has_pose) break;
    cv::Mat cur = seq.load_image(i);
    sp.rel.push_back(opts.constant_baseline ? Eigen::Matrix4d::Identity() : model.relative_pose(prev, cur, seq.K));
    sp.gt.push_back(seq.frames[i].cam_to_world);
    prev = cur;
  }
  sp.valid = sp.rel.size() >= 2;
  return sp;
}

// Several sequences' pose metrics as one: RMSEs pooled over all pairs, means
// weighted by pairs, the snippets together. Each sequence is aligned on its
// own (their world frames are unrelated).
struct PoseTotals {
  double ate_sq = 0, ate_sum = 0, ate_max = 0, rpe_t_sq = 0, rpe_t_sum = 0, rpe_r_sq = 0, rpe_r_sum = 0;
  size_t ate_n = 0, rpe_n = 0;
  std::vector<double> snippets;

  void add(const data::AteResult& a, const data::RpeResult& r, const data::SnippetAteResult& s) {
    const double na = static_cast<double>(a.n), nr = static_cast<double>(r.n);
    ate_sq += a.rmse * a.rmse * na, ate_sum += a.mean * na, ate_max = std::max(ate_max, a.max), ate_n += a.n;
    rpe_t_sq += r.trans_rmse * r.trans_rmse * nr, rpe_t_sum += r.trans_mean * nr;
    rpe_r_sq += r.rot_rmse * r.rot_rmse * nr, rpe_r_sum += r.rot_mean * nr, rpe_n += r.n;
    snippets.insert(snippets.end(), s.per_snippet.begin(), s.per_snippet.end());
  }
  void into(EvalReport& rep) const {
    const double na = std::max<double>(1, static_cast<double>(ate_n)), nr = std::max<double>(1, static_cast<double>(rpe_n));
    rep.ate.rmse = std::sqrt(ate_sq / na), rep.ate.mean = ate_sum / na, rep.ate.max = ate_max, rep.ate.n = ate_n;
    rep.rpe.trans_rmse = std::sqrt(rpe_t_sq / nr), rep.rpe.trans_mean = rpe_t_sum / nr;
    rep.rpe.rot_rmse = std::sqrt(rpe_r_sq / nr), rep.rpe.rot_mean = rpe_r_sum / nr, rep.rpe.n = rpe_n;
    rep.snippet_ate.per_snippet = snippets;
    double mean = 0, var = 0;
    for (double v : snippets) mean += v;
    mean /= std::max<double>(1, static_cast<double>(snippets.size()));
    for (double v : snippets) var += (v - mean) * (v - mean);
    rep.snippet_ate.mean = mean;
    rep.snippet_ate.std = std::sqrt(var / std::max<double>(1, static_cast<double>(snippets.size())));
  }
};

}  // namespace

EvalReport evaluate(Predictor& model, const std::vector<data::Sequence>& seqs, const EvalOptions& opts) {
  data::DepthEvaluator depth_eval(data::depth_protocol(opts.protocol, opts.cap));
  EvalReport rep;
  if (!opts.save_pred_dir.empty()) std::filesystem::create_directories(opts.save_pred_dir);
  PoseTotals totals;
  size_t posed_sequences = 0;
  for (const auto& seq : seqs) {
    if (seq.size() == 0) continue;
    score_depth(model, seq, opts, depth_eval);
    const SequencePose sp = predict_poses(model, seq, opts);
    if (!sp.valid) continue;
    // X_{i+1} = T X_i, so camera i+1 sits at cam_to_world_i * T^-1.
    std::vector<Eigen::Matrix4d> traj = {Eigen::Matrix4d::Identity()};
    for (const auto& T : sp.rel) traj.push_back(traj.back() * T.inverse());
    const data::AteResult a = data::ate(traj, sp.gt, true);
    const data::RpeResult r = data::rpe(traj, sp.gt, true);
    const data::SnippetAteResult sn = data::snippet_ate(sp.rel, sp.gt);
    if (++posed_sequences == 1) rep.ate = a, rep.rpe = r, rep.snippet_ate = sn;
    totals.add(a, r, sn);
    rep.pose_pairs += sp.rel.size();
    rep.has_pose = true;
  }
  // One sequence keeps its exact metrics (the median and alignment too).
  if (posed_sequences > 1) totals.into(rep);
  rep.depth = depth_eval.mean();
  rep.depth_images = depth_eval.images();
  if (rep.depth_images) {
    rep.scale_ratio_median = depth_eval.ratio_median();
    rep.scale_ratio_std = depth_eval.ratio_std();
  }
  return rep;
}

}  // namespace clg
