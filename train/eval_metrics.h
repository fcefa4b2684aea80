#pragma once
// Evaluation maths on the host: depth metrics with the datasets' protocols
// (spec 1.14 and 3) and pose metrics (spec 1.15 and 3).
#include <Eigen/Core>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace clg::data {

struct DepthMetrics {
  double abs_rel = 0, sq_rel = 0, rmse = 0, rmse_log = 0, log10 = 0, a1 = 0, a2 = 0, a3 = 0;
};

// The formulas of spec 1.14 step 7 on already masked, scaled and clamped values.
DepthMetrics compute_depth_metrics(const std::vector<double>& gt, const std::vector<double>& pred);

struct DepthProtocol {
  std::string name = "generic";
  // Valid GT: min_depth < gt < max_depth (open interval, as gt > MIN & gt < MAX).
  double min_depth = 0.0, max_depth = 1e30;
  // Prediction clamp after scaling.
  double clamp_min = 1e-3, clamp_max = 1e30;
  bool median_scaling = true;
  // Crop, half-open rows [r0, r1) cols [c0, c1), given for an image of
  // crop_ref_h x crop_ref_w and scaled proportionally for other sizes.
  bool crop = false;
  int crop_ref_h = 0, crop_ref_w = 0;
  int r0 = 0, r1 = 0, c0 = 0, c1 = 0;
  // KITTI's Garg crop is given in fractions of the image size instead.
  bool fractional_crop = false;
  double fr0 = 0, fr1 = 0, fc0 = 0, fc1 = 0;
};

// "nyu" (Eigen crop 45:471 x 41:601 at 640x480, valid (0.1,10), clamp [0.1,10]),
// "euroc" ([DECISION] no crop, valid (0.1,10), clamp [0.1,10]), "scannet" and
// "7scenes" ([DECISION] NYU-style without crop, 10 m cap), "kitti" (Garg crop,
// (1e-3,80)), "generic" (GT > 0, clamp [1e-3, cap]). `cap` > 0 overrides the
// protocol's upper valid depth and clamp.
DepthProtocol depth_protocol(const std::string& name, double cap = 0.0);

struct ImageDepthResult {
  DepthMetrics metrics;
  double ratio = 1.0;   // median(gt) / median(pred) (1 without median scaling)
  size_t valid = 0;     // pixels evaluated; 0 = nothing valid, metrics unset
};

// gt and pred: CV_32F metres of the same size (resize the prediction first, see
// prediction_to_gt_depth).
ImageDepthResult evaluate_depth(const cv::Mat& gt, const cv::Mat& pred, const DepthProtocol& p);

// Spec 1.14 step 2: bilinear resize of the disparity to the GT size, then 1/disp.
cv::Mat prediction_to_gt_depth(const cv::Mat& disp, cv::Size gt_size);

// Averages per-image metrics over images (spec 1.14 step 6).
class DepthEvaluator {
 public:
  explicit DepthEvaluator(DepthProtocol p) : p_(std::move(p)) {}
  // Returns false (and counts nothing) when the image has no valid pixel.
  bool add(const cv::Mat& gt, const cv::Mat& pred);
  DepthMetrics mean() const;
  size_t images() const { return n_; }
  double ratio_median() const;
  double ratio_std() const;
  const DepthProtocol& protocol() const { return p_; }

 private:
  DepthProtocol p_;
  DepthMetrics sum_;
  size_t n_ = 0;
  std::vector<double> ratios_;
};

// numpy.median (mean of the two middle values for even counts).
double median(std::vector<double> v);

// ---- poses ----

struct Sim3 {
  double s = 1.0;
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();
  Eigen::Vector3d apply(const Eigen::Vector3d& x) const { return s * R * x + t; }
};

// Least-squares dst ~ s R src + t (Umeyama 1991); with_scale false gives SE(3).
Sim3 umeyama_alignment(const std::vector<Eigen::Vector3d>& src, const std::vector<Eigen::Vector3d>& dst, bool with_scale);

struct AteResult {
  double rmse = 0, mean = 0, median = 0, max = 0;
  Sim3 alignment;
  size_t n = 0;
};
// Whole-trajectory ATE of the camera centres after Sim(3) (or SE(3)) alignment.
AteResult ate(const std::vector<Eigen::Matrix4d>& pred_cam_to_world, const std::vector<Eigen::Matrix4d>& gt_cam_to_world,
              bool with_scale = true);

// Monodepth2's compute_ate for one snippet: shift pred so its first point is
// GT's, fit s = sum(gt.pred)/sum(pred^2), return sqrt(sum |s pred - gt|^2) / N.
double snippet_ate_single(const std::vector<Eigen::Vector3d>& gt_xyz, const std::vector<Eigen::Vector3d>& pred_xyz);
// Positions of poses chained from the identity: cam_to_world <- cam_to_world * T.
std::vector<Eigen::Vector3d> dump_xyz(const std::vector<Eigen::Matrix4d>& transforms);

struct SnippetAteResult {
  double mean = 0, std = 0;  // numpy std (ddof = 0)
  std::vector<double> per_snippet;
};
// Spec 1.15 exactly: pred_relative[i] is the network's T for the pair (i, i+1)
// (N-1 of them for N GT poses); GT relatives are inv(inv(G_{i-1}) G_i); one
// snippet per start index i = 0..N-2 of up to track_length poses (shorter at
// the end, as evaluate_pose.py).
SnippetAteResult snippet_ate(const std::vector<Eigen::Matrix4d>& pred_relative,
                             const std::vector<Eigen::Matrix4d>& gt_global, int track_length = 5);
// GT relative poses as evaluate_pose.py builds them.
std::vector<Eigen::Matrix4d> gt_local_poses(const std::vector<Eigen::Matrix4d>& gt_global);

struct RpeResult {
  double trans_rmse = 0, trans_mean = 0;  // metres
  double rot_rmse = 0, rot_mean = 0;      // degrees
  size_t n = 0;
};
// Frame-to-frame relative pose error between trajectories of camera-to-world
// poses. With align_scale the predicted translations are first multiplied by
// the Sim(3) scale of the whole-trajectory alignment (monocular predictions).
RpeResult rpe(const std::vector<Eigen::Matrix4d>& pred_cam_to_world, const std::vector<Eigen::Matrix4d>& gt_cam_to_world,
              bool align_scale = true);
// Rotation angle of R in degrees.
double rotation_angle_deg(const Eigen::Matrix3d& R);

}  // namespace clg::data
