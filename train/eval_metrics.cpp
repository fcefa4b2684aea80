#include "train/eval_metrics.h"

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <algorithm>
#include <cmath>
#include <numeric>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

namespace clg::data {

double median(std::vector<double> v) {
  if (v.empty()) throw std::invalid_argument("median of an empty set");
  const size_t m = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<long>(m), v.end());
  const double hi = v[m];
  if (v.size() % 2) return hi;
  const double lo = *std::max_element(v.begin(), v.begin() + static_cast<long>(m));
  return 0.5 * (lo + hi);
}

DepthMetrics compute_depth_metrics(const std::vector<double>& gt, const std::vector<double>& pred) {
  if (gt.size() != pred.size() || gt.empty())
    throw std::invalid_argument("compute_depth_metrics: need the same, non-zero number of GT and predicted values (got " +
                                std::to_string(gt.size()) + " and " + std::to_string(pred.size()) + ")");
  DepthMetrics m;
  double se = 0, sel = 0;
  size_t c1 = 0, c2 = 0, c3 = 0;
  for (size_t i = 0; i < gt.size(); ++i) {
    const double g = gt[i], p = pred[i];
    const double th = std::max(g / p, p / g);
    c1 += th < 1.25;
    c2 += th < 1.25 * 1.25;
    c3 += th < 1.25 * 1.25 * 1.25;
    m.abs_rel += std::abs(g - p) / g;
    m.sq_rel += (g - p) * (g - p) / g;
    se += (g - p) * (g - p);
    sel += (std::log(g) - std::log(p)) * (std::log(g) - std::log(p));
    m.log10 += std::abs(std::log10(g) - std::log10(p));
  }
  const double n = static_cast<double>(gt.size());
  m.abs_rel /= n;
  m.sq_rel /= n;
  m.log10 /= n;
  m.rmse = std::sqrt(se / n);
  m.rmse_log = std::sqrt(sel / n);
  m.a1 = static_cast<double>(c1) / n;
  m.a2 = static_cast<double>(c2) / n;
  m.a3 = static_cast<double>(c3) / n;
  return m;
}

DepthProtocol depth_protocol(const std::string& name, double cap) {
  DepthProtocol p;
  p.name = name;
  if (name == "nyu") {
    p.min_depth = 0.1;
    p.max_depth = 10.0;
    p.clamp_min = 0.1;
    p.clamp_max = 10.0;
    p.crop = true;
    p.crop_ref_h = 480;
    p.crop_ref_w = 640;
    p.r0 = 45, p.r1 = 471, p.c0 = 41, p.c1 = 601;
  } else if (name == "euroc" || name == "scannet" || name == "7scenes") {
    // [DECISION] (spec 3): no crop, valid (0.1, 10), clamp [0.1, 10].
    p.min_depth = 0.1;
    p.max_depth = 10.0;
    p.clamp_min = 0.1;
    p.clamp_max = 10.0;
  } else if (name == "kitti") {
    p.min_depth = 1e-3;
    p.max_depth = 80.0;
    p.clamp_min = 1e-3;
    p.clamp_max = 80.0;
    p.fractional_crop = true;
    p.fr0 = 0.40810811, p.fr1 = 0.99189189, p.fc0 = 0.03594771, p.fc1 = 0.96405229;
  } else if (name == "generic") {
    p.min_depth = 0.0;
    p.max_depth = 1e30;
    p.clamp_min = 1e-3;
    p.clamp_max = 1e30;
  } else {
    throw std::invalid_argument("unknown depth protocol '" + name + "' (valid: nyu, euroc, scannet, 7scenes, kitti, generic)");
  }
  if (cap > 0) {
    p.max_depth = cap;
    p.clamp_max = cap;
  }
  return p;
}

ImageDepthResult evaluate_depth(const cv::Mat& gt, const cv::Mat& pred, const DepthProtocol& p) {
  if (gt.type() != CV_32F || pred.type() != CV_32F)
    throw std::invalid_argument("evaluate_depth: GT and prediction must be CV_32F depth in metres");
  if (gt.size() != pred.size())
    throw std::invalid_argument("evaluate_depth: prediction is " + std::to_string(pred.cols) + "x" +
                                std::to_string(pred.rows) + " but GT is " + std::to_string(gt.cols) + "x" +
                                std::to_string(gt.rows) + "; resize it first (prediction_to_gt_depth)");
  int r0 = 0, r1 = gt.rows, c0 = 0, c1 = gt.cols;
  if (p.crop) {
    const double sy = static_cast<double>(gt.rows) / p.crop_ref_h, sx = static_cast<double>(gt.cols) / p.crop_ref_w;
    r0 = static_cast<int>(p.r0 * sy), r1 = static_cast<int>(p.r1 * sy);
    c0 = static_cast<int>(p.c0 * sx), c1 = static_cast<int>(p.c1 * sx);
  } else if (p.fractional_crop) {
    r0 = static_cast<int>(p.fr0 * gt.rows), r1 = static_cast<int>(p.fr1 * gt.rows);
    c0 = static_cast<int>(p.fc0 * gt.cols), c1 = static_cast<int>(p.fc1 * gt.cols);
  }
  std::vector<double> g, q;
  for (int r = r0; r < r1; ++r) {
    const float* gr = gt.ptr<float>(r);
    const float* pr = pred.ptr<float>(r);
    for (int c = c0; c < c1; ++c)
      if (gr[c] > p.min_depth && gr[c] < p.max_depth && std::isfinite(gr[c])) {
        g.push_back(gr[c]);
        q.push_back(pr[c]);
      }
  }
  ImageDepthResult res;
  res.valid = g.size();
  if (g.empty()) return res;
  if (p.median_scaling) {
    res.ratio = median(g) / median(q);
    for (double& v : q) v *= res.ratio;
  }
  for (double& v : q) v = std::clamp(v, p.clamp_min, p.clamp_max);
  res.metrics = compute_depth_metrics(g, q);
  return res;
}

cv::Mat prediction_to_gt_depth(const cv::Mat& disp, cv::Size gt_size) {
  cv::Mat d, r;
  disp.convertTo(d, CV_32F);
  cv::resize(d, r, gt_size, 0, 0, cv::INTER_LINEAR);
  return 1.0f / r;
}

bool DepthEvaluator::add(const cv::Mat& gt, const cv::Mat& pred) {
  ImageDepthResult r = evaluate_depth(gt, pred, p_);
  if (r.valid == 0) return false;
  const DepthMetrics& m = r.metrics;
  sum_.abs_rel += m.abs_rel, sum_.sq_rel += m.sq_rel, sum_.rmse += m.rmse, sum_.rmse_log += m.rmse_log;
  sum_.log10 += m.log10, sum_.a1 += m.a1, sum_.a2 += m.a2, sum_.a3 += m.a3;
  ratios_.push_back(r.ratio);
  ++n_;
  return true;
}

DepthMetrics DepthEvaluator::mean() const {
  if (n_ == 0) throw std::runtime_error("DepthEvaluator: no image had a valid GT pixel");
  DepthMetrics m = sum_;
  const double n = static_cast<double>(n_);
  m.abs_rel /= n, m.sq_rel /= n, m.rmse /= n, m.rmse_log /= n, m.log10 /= n, m.a1 /= n, m.a2 /= n, m.a3 /= n;
  return m;
}

double DepthEvaluator::ratio_median() const { return median(ratios_); }

double DepthEvaluator::ratio_std() const {
  if (ratios_.empty()) return 0.0;
  const double mu = std::accumulate(ratios_.begin(), ratios_.end(), 0.0) / static_cast<double>(ratios_.size());
  double s = 0;
  for (double r : ratios_) s += (r - mu) * (r - mu);
  return std::sqrt(s / static_cast<double>(ratios_.size()));
}

// ---- poses ----

Sim3 umeyama_alignment(const std::vector<Eigen::Vector3d>& src, const std::vector<Eigen::Vector3d>& dst, bool with_scale) {
  if (src.size() != dst.size() || src.size() < 3)
    throw std::invalid_argument("umeyama_alignment: need >= 3 matched points (got " + std::to_string(src.size()) + " and " +
                                std::to_string(dst.size()) + ")");
  Eigen::Matrix3Xd a(3, src.size()), b(3, dst.size());
  for (size_t i = 0; i < src.size(); ++i) {
    a.col(static_cast<long>(i)) = src[i];
    b.col(static_cast<long>(i)) = dst[i];
  }
  Sim3 s;
  // A trajectory that does not move (the zero-motion baseline) has no
  // rotation to fit: the best similarity maps it onto the GT centroid.
  if ((a.colwise() - a.rowwise().mean()).squaredNorm() < 1e-24) {
    s.s = with_scale ? 0.0 : 1.0;
    s.R = Eigen::Matrix3d::Identity();
    s.t = b.rowwise().mean() - s.s * a.col(0);
    return s;
  }
  const Eigen::Matrix4d T = Eigen::umeyama(a, b, with_scale);
  const Eigen::Matrix3d sR = T.topLeftCorner<3, 3>();
  s.s = std::cbrt(sR.determinant());
  s.R = sR / s.s;
  s.t = T.topRightCorner<3, 1>();
  return s;
}

AteResult ate(const std::vector<Eigen::Matrix4d>& pred, const std::vector<Eigen::Matrix4d>& gt, bool with_scale) {
  if (pred.size() != gt.size())
    throw std::invalid_argument("ate: " + std::to_string(pred.size()) + " predicted poses for " + std::to_string(gt.size()) +
                                " GT poses");
  std::vector<Eigen::Vector3d> p, g;
  for (size_t i = 0; i < pred.size(); ++i) {
    p.push_back(pred[i].topRightCorner<3, 1>());
    g.push_back(gt[i].topRightCorner<3, 1>());
  }
  AteResult r;
  r.alignment = umeyama_alignment(p, g, with_scale);
  r.n = p.size();
  std::vector<double> e;
  double se = 0;
  for (size_t i = 0; i < p.size(); ++i) {
    e.push_back((r.alignment.apply(p[i]) - g[i]).norm());
    se += e.back() * e.back();
    r.mean += e.back();
    r.max = std::max(r.max, e.back());
  }
  r.rmse = std::sqrt(se / static_cast<double>(e.size()));
  r.mean /= static_cast<double>(e.size());
  r.median = median(e);
  return r;
}

std::vector<Eigen::Vector3d> dump_xyz(const std::vector<Eigen::Matrix4d>& transforms) {
  std::vector<Eigen::Vector3d> xyz;
  Eigen::Matrix4d cam_to_world = Eigen::Matrix4d::Identity();
  xyz.push_back(cam_to_world.topRightCorner<3, 1>());
  for (const auto& T : transforms) {
    cam_to_world = cam_to_world * T;
    xyz.push_back(cam_to_world.topRightCorner<3, 1>());
  }
  return xyz;
}

double snippet_ate_single(const std::vector<Eigen::Vector3d>& gt_xyz, const std::vector<Eigen::Vector3d>& pred_xyz) {
  if (gt_xyz.size() != pred_xyz.size() || gt_xyz.empty())
    throw std::invalid_argument("snippet_ate_single: GT and prediction need the same, non-zero number of points");
  const Eigen::Vector3d offset = gt_xyz[0] - pred_xyz[0];
  double num = 0, den = 0;
  std::vector<Eigen::Vector3d> p;
  for (const auto& x : pred_xyz) p.push_back(x + offset);
  for (size_t i = 0; i < p.size(); ++i) {
    num += gt_xyz[i].dot(p[i]);
    den += p[i].squaredNorm();
  }
  const double scale = den > 0 ? num / den : 0.0;
  double se = 0;
  for (size_t i = 0; i < p.size(); ++i) se += (p[i] * scale - gt_xyz[i]).squaredNorm();
  // sqrt(sum)/N as evaluate_pose.py, not an RMS.
  return std::sqrt(se) / static_cast<double>(gt_xyz.size());
}

std::vector<Eigen::Matrix4d> gt_local_poses(const std::vector<Eigen::Matrix4d>& G) {
  std::vector<Eigen::Matrix4d> out;
  for (size_t i = 1; i < G.size(); ++i) out.push_back((G[i - 1].inverse() * G[i]).inverse());
  return out;
}

SnippetAteResult snippet_ate(const std::vector<Eigen::Matrix4d>& pred_relative, const std::vector<Eigen::Matrix4d>& gt_global,
                             int track_length) {
  if (gt_global.size() < 2 || pred_relative.size() + 1 != gt_global.size())
    throw std::invalid_argument("snippet_ate: need N >= 2 GT poses and N-1 predicted relative poses (got " +
                                std::to_string(gt_global.size()) + " and " + std::to_string(pred_relative.size()) + ")");
  if (track_length < 2) throw std::invalid_argument("snippet_ate: track_length must be >= 2");
  const auto gt_local = gt_local_poses(gt_global);
  SnippetAteResult r;
  const size_t L = static_cast<size_t>(track_length - 1);
  for (size_t i = 0; i + 1 < gt_global.size(); ++i) {
    const size_t e = std::min(pred_relative.size(), i + L);
    std::vector<Eigen::Matrix4d> ps(pred_relative.begin() + static_cast<long>(i), pred_relative.begin() + static_cast<long>(e));
    std::vector<Eigen::Matrix4d> gs(gt_local.begin() + static_cast<long>(i), gt_local.begin() + static_cast<long>(e));
    r.per_snippet.push_back(snippet_ate_single(dump_xyz(gs), dump_xyz(ps)));
  }
  const double n = static_cast<double>(r.per_snippet.size());
  r.mean = std::accumulate(r.per_snippet.begin(), r.per_snippet.end(), 0.0) / n;
  double s = 0;
  for (double v : r.per_snippet) s += (v - r.mean) * (v - r.mean);
  r.std = std::sqrt(s / n);
  return r;
}

double rotation_angle_deg(const Eigen::Matrix3d& R) {
  const double c = std::clamp((R.trace() - 1.0) / 2.0, -1.0, 1.0);
  return std::acos(c) * 180.0 / M_PI;
}

RpeResult rpe(const std::vector<Eigen::Matrix4d>& pred, const std::vector<Eigen::Matrix4d>& gt, bool align_scale) {
  if (pred.size() != gt.size() || pred.size() < 2)
    throw std::invalid_argument("rpe: need the same number (>= 2) of predicted and GT poses (got " +
                                std::to_string(pred.size()) + " and " + std::to_string(gt.size()) + ")");
  double s = 1.0;
  if (align_scale && pred.size() >= 3) s = ate(pred, gt, true).alignment.s;
  RpeResult r;
  double st = 0, sr = 0;
  for (size_t i = 0; i + 1 < pred.size(); ++i) {
    Eigen::Matrix4d dp = pred[i].inverse() * pred[i + 1];
    dp.topRightCorner<3, 1>() *= s;
    const Eigen::Matrix4d dg = gt[i].inverse() * gt[i + 1];
    const Eigen::Matrix4d E = dg.inverse() * dp;
    const double et = E.topRightCorner<3, 1>().norm(), er = rotation_angle_deg(E.topLeftCorner<3, 3>());
    st += et * et;
    sr += er * er;
    r.trans_mean += et;
    r.rot_mean += er;
    ++r.n;
  }
  const double n = static_cast<double>(r.n);
  r.trans_rmse = std::sqrt(st / n);
  r.rot_rmse = std::sqrt(sr / n);
  r.trans_mean /= n;
  r.rot_mean /= n;
  return r;
}

}  // namespace clg::data
