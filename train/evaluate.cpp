#include "train/evaluate.h"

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

EvalReport evaluate(Predictor& model, const std::vector<data::Sequence>& seqs, const EvalOptions& opts) {
  data::DepthEvaluator depth_eval(data::depth_protocol(opts.protocol, opts.cap));
  EvalReport rep;
  std::vector<Eigen::Matrix4d> all_pred_rel, all_gt;
  if (!opts.save_pred_dir.empty()) std::filesystem::create_directories(opts.save_pred_dir);
  for (const auto& seq : seqs) {
    size_t n = seq.size();
    if (n == 0) continue;
    std::vector<size_t> frames;
    size_t step = opts.max_frames > 0 && n > static_cast<size_t>(opts.max_frames) ? n / static_cast<size_t>(opts.max_frames) : 1;
    for (size_t i = 0; i < n && (opts.max_frames <= 0 || frames.size() < static_cast<size_t>(opts.max_frames)); i += step)
      frames.push_back(i);
    for (size_t i : frames) {
      if (!seq.has_depth(i) && opts.save_pred_dir.empty()) continue;
      cv::Mat rgb = seq.load_image(i);
      cv::Mat disp;  // spec 1.14: the scaled disparity (1/depth) is resized, then inverted
      if (opts.constant_baseline) {
        disp = cv::Mat::ones(static_cast<int>(model.config().height), static_cast<int>(model.config().width), CV_32F);
      } else {
        disp = 1.0 / model.depth(rgb).depth;
      }
      if (!opts.save_pred_dir.empty()) {
        cv::Mat full = 1.0 / data::prediction_to_gt_depth(disp, rgb.size());
        cv::Mat depth_full = 1.0 / full;
        std::string name = seq.frames[i].name.empty() ? std::to_string(i) : seq.frames[i].name;
        data::save_npy(opts.save_pred_dir + "/" + name + ".npy", depth_full.ptr<float>(),
                       {depth_full.rows, depth_full.cols});
      }
      if (!seq.has_depth(i)) continue;
      cv::Mat gt = seq.load_depth(i);
      depth_eval.add(gt, data::prediction_to_gt_depth(disp, gt.size()));
    }
    // Pose over consecutive frames with GT poses (the evaluated stretch).
    if (!opts.pose || !seq.temporal || seq.count_poses() < 3) continue;
    size_t count = opts.max_frames > 0 ? std::min<size_t>(n, static_cast<size_t>(opts.max_frames) + 1) : n;
    std::vector<Eigen::Matrix4d> rel, gt;
    cv::Mat prev = seq.load_image(0);
    gt.push_back(seq.frames[0].cam_to_world);
    for (size_t i = 1; i < count; ++i) {
      if (!seq.frames[i].has_pose) break;
      cv::Mat cur = seq.load_image(i);
      rel.push_back(opts.constant_baseline ? Eigen::Matrix4d::Identity() : model.relative_pose(prev, cur, seq.K));
      gt.push_back(seq.frames[i].cam_to_world);
      prev = cur;
    }
    if (rel.size() < 2) continue;
    // X_{i+1} = T X_i, so camera i+1 sits at cam_to_world_i * T^-1.
    std::vector<Eigen::Matrix4d> traj = {Eigen::Matrix4d::Identity()};
    for (const auto& T : rel) traj.push_back(traj.back() * T.inverse());
    rep.ate = data::ate(traj, gt, true);
    rep.rpe = data::rpe(traj, gt, true);
    rep.snippet_ate = data::snippet_ate(rel, gt);
    rep.pose_pairs += rel.size();
    rep.has_pose = true;
  }
  rep.depth = depth_eval.mean();
  rep.depth_images = depth_eval.images();
  if (rep.depth_images) {
    rep.scale_ratio_median = depth_eval.ratio_median();
    rep.scale_ratio_std = depth_eval.ratio_std();
  }
  return rep;
}

}  // namespace clg
