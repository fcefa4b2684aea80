// Evaluation maths against hand-computed values, and the .npy / PNG / PLY writers.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>

#include "train/eval_io.h"
#include "train/eval_metrics.h"

using namespace clg::data;
namespace fs = std::filesystem;

namespace {

fs::path temp_dir(const std::string& name) {
  fs::path p = fs::temp_directory_path() / ("clgraph_eval_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

Eigen::Matrix4d pose(const Eigen::Matrix3d& R, const Eigen::Vector3d& t) {
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
  T.topLeftCorner<3, 3>() = R;
  T.topRightCorner<3, 1>() = t;
  return T;
}

Eigen::Matrix3d rot(double deg, const Eigen::Vector3d& axis) {
  return Eigen::AngleAxisd(deg * M_PI / 180.0, axis.normalized()).toRotationMatrix();
}

}  // namespace

TEST(DepthMetrics, HandComputedValues) {
  // g = {1, 2, 4}, p = {1.25, 2, 2}
  const DepthMetrics m = compute_depth_metrics({1, 2, 4}, {1.25, 2, 2});
  EXPECT_NEAR(m.abs_rel, 0.25, 1e-12);                 // (0.25 + 0 + 0.5) / 3
  EXPECT_NEAR(m.sq_rel, 1.0625 / 3.0, 1e-12);          // (0.0625 + 0 + 1) / 3
  EXPECT_NEAR(m.rmse, std::sqrt(4.0625 / 3.0), 1e-12); // sqrt((0.0625 + 0 + 4) / 3)
  EXPECT_NEAR(m.rmse_log, 0.4204152, 1e-6);            // sqrt((ln 1.25^2 + ln 2^2) / 3)
  EXPECT_NEAR(m.log10, 0.1326467, 1e-6);               // (log10 1.25 + log10 2) / 3
  EXPECT_NEAR(m.a1, 1.0 / 3.0, 1e-12);  // ratio 1.25 is not < 1.25
  EXPECT_NEAR(m.a2, 2.0 / 3.0, 1e-12);
  EXPECT_NEAR(m.a3, 2.0 / 3.0, 1e-12);  // ratio 2 >= 1.953125
  EXPECT_THROW(compute_depth_metrics({1, 2}, {1}), std::invalid_argument);
}

TEST(DepthMetrics, NumpyMedian) {
  EXPECT_DOUBLE_EQ(median({3, 1, 2, 4}), 2.5);
  EXPECT_DOUBLE_EQ(median({5, 1, 3}), 3.0);
  EXPECT_DOUBLE_EQ(median({7}), 7.0);
}

TEST(DepthMetrics, MedianScalingGeneric) {
  // Four valid pixels g = {1, 2, 3, 4}, p = {1, 1, 1, 2}; one invalid (g = 0).
  cv::Mat g = (cv::Mat_<float>(1, 5) << 1, 2, 3, 4, 0);
  cv::Mat p = (cv::Mat_<float>(1, 5) << 1, 1, 1, 2, 50);
  const ImageDepthResult r = evaluate_depth(g, p, depth_protocol("generic"));
  EXPECT_EQ(r.valid, 4u);
  EXPECT_DOUBLE_EQ(r.ratio, 2.5);  // median(g) = 2.5, median(p) = 1
  // scaled p = {2.5, 2.5, 2.5, 5}: (1.5/1 + 0.5/2 + 0.5/3 + 1/4) / 4
  EXPECT_NEAR(r.metrics.abs_rel, (1.5 + 0.25 + 0.5 / 3.0 + 0.25) / 4.0, 1e-12);
}

TEST(DepthMetrics, NyuProtocolCropValidityAndClamp) {
  const DepthProtocol nyu = depth_protocol("nyu");
  cv::Mat g(480, 640, CV_32F, cv::Scalar(0)), p(480, 640, CV_32F, cv::Scalar(1));
  // Inside the Eigen crop (rows 45..470, cols 41..600): g = 9.5 at three pixels.
  g.at<float>(45, 41) = 9.5f;
  g.at<float>(470, 600) = 9.5f;
  g.at<float>(200, 300) = 9.5f;
  p.at<float>(200, 300) = 3.0f;
  // Outside the crop, or outside (0.1, 10): ignored.
  g.at<float>(44, 100) = 1.0f;
  g.at<float>(100, 601) = 1.0f;
  g.at<float>(100, 40) = 1.0f;
  g.at<float>(300, 300) = 10.0f;
  g.at<float>(301, 300) = 0.09f;  // (0.1f itself is 0.10000000149 > 0.1, valid in numpy too)
  const ImageDepthResult r = evaluate_depth(g, p, nyu);
  EXPECT_EQ(r.valid, 3u);
  EXPECT_DOUBLE_EQ(r.ratio, 9.5);  // median(g) / median({1, 1, 3})
  // scaled p = {9.5, 9.5, 28.5} clamped to 10: abs_rel = (0.5 / 9.5) / 3
  EXPECT_NEAR(r.metrics.abs_rel, 0.5 / 9.5 / 3.0, 1e-7);
  EXPECT_NEAR(r.metrics.a1, 1.0, 1e-12);
  // A configurable cap replaces both the upper validity bound and the clamp.
  const DepthProtocol capped = depth_protocol("generic", 5.0);
  EXPECT_DOUBLE_EQ(capped.max_depth, 5.0);
  EXPECT_DOUBLE_EQ(capped.clamp_max, 5.0);
  cv::Mat g2 = (cv::Mat_<float>(1, 4) << 4, 4, 4, 6), p2 = (cv::Mat_<float>(1, 4) << 1, 1, 2, 1);
  const ImageDepthResult rc = evaluate_depth(g2, p2, capped);
  EXPECT_EQ(rc.valid, 3u);       // g = 6 is beyond the cap
  EXPECT_DOUBLE_EQ(rc.ratio, 4.0);
  EXPECT_NEAR(rc.metrics.abs_rel, (1.0 / 4.0) / 3.0, 1e-12);  // scaled {4, 4, 8}, 8 clamped to 5
  EXPECT_THROW(depth_protocol("kitty"), std::invalid_argument);
  EXPECT_THROW(evaluate_depth(g, cv::Mat(10, 10, CV_32F), nyu), std::invalid_argument);
}

TEST(DepthMetrics, EvaluatorAveragesPerImage) {
  DepthEvaluator ev(depth_protocol("generic"));
  cv::Mat g1 = (cv::Mat_<float>(1, 2) << 1, 1), p1 = (cv::Mat_<float>(1, 2) << 1, 1);  // abs_rel 0
  cv::Mat g2 = (cv::Mat_<float>(1, 3) << 1, 2, 4), p2 = (cv::Mat_<float>(1, 3) << 0.5, 1, 1);
  // image 2: ratio 2, scaled {1, 2, 2}: abs_rel = (0 + 0 + 0.5) / 3
  EXPECT_TRUE(ev.add(g1, p1));
  EXPECT_TRUE(ev.add(g2, p2));
  EXPECT_FALSE(ev.add(cv::Mat(1, 2, CV_32F, cv::Scalar(0)), p1));  // nothing valid: not counted
  EXPECT_EQ(ev.images(), 2u);
  EXPECT_NEAR(ev.mean().abs_rel, (0.0 + 0.5 / 3.0) / 2.0, 1e-12);
  EXPECT_DOUBLE_EQ(ev.ratio_median(), 1.5);
  EXPECT_DOUBLE_EQ(ev.ratio_std(), 0.5);
}

TEST(DepthMetrics, PredictionResizeIsBilinearDisparity) {
  cv::Mat disp(2, 2, CV_32F, cv::Scalar(0.5f));
  cv::Mat d = prediction_to_gt_depth(disp, cv::Size(6, 4));
  ASSERT_EQ(d.size(), cv::Size(6, 4));
  EXPECT_NEAR(d.at<float>(3, 5), 2.0f, 1e-6);
}

TEST(PoseMetrics, UmeyamaRecoversSim3) {
  std::vector<Eigen::Vector3d> src, dst;
  const Eigen::Matrix3d R = rot(37, {1, 2, 3});
  const Eigen::Vector3d t(0.5, -2, 3);
  const double s = 2.5;
  for (int i = 0; i < 20; ++i) {
    Eigen::Vector3d x(std::sin(i * 0.7), std::cos(i * 1.3), 0.1 * i);
    src.push_back(x);
    dst.push_back(s * R * x + t);
  }
  const Sim3 a = umeyama_alignment(src, dst, true);
  EXPECT_NEAR(a.s, s, 1e-9);
  EXPECT_TRUE(a.R.isApprox(R, 1e-9));
  EXPECT_TRUE(a.t.isApprox(t, 1e-9));
  std::vector<Eigen::Matrix4d> pred, gt;
  for (size_t i = 0; i < src.size(); ++i) {
    pred.push_back(pose(Eigen::Matrix3d::Identity(), src[i]));
    gt.push_back(pose(Eigen::Matrix3d::Identity(), dst[i]));
  }
  EXPECT_NEAR(ate(pred, gt).rmse, 0.0, 1e-9);
  // SE(3) alignment cannot absorb the scale.
  EXPECT_GT(ate(pred, gt, false).rmse, 0.1);
}

TEST(PoseMetrics, AteHandComputed) {
  // GT at x = 0..3; the prediction is shifted by (5, 5, 5) with z offsets
  // {d, -d, -d, d}: zero mean and zero correlation with x, so no rotation or
  // shift can do better than leaving each point d away -> rmse = mean = d.
  std::vector<Eigen::Matrix4d> gt, pred;
  const double d = 0.3, dz[4] = {d, -d, -d, d};
  for (int i = 0; i < 4; ++i) {
    gt.push_back(pose(Eigen::Matrix3d::Identity(), Eigen::Vector3d(i, 0, 0)));
    pred.push_back(pose(Eigen::Matrix3d::Identity(), Eigen::Vector3d(i + 5, 5, 5 + dz[i])));
  }
  const AteResult r = ate(pred, gt, false);
  EXPECT_NEAR(r.rmse, d, 1e-9);
  EXPECT_NEAR(r.mean, d, 1e-9);
  EXPECT_NEAR(r.max, d, 1e-9);
  EXPECT_EQ(r.n, 4u);
  EXPECT_THROW(ate(pred, std::vector<Eigen::Matrix4d>(gt.begin(), gt.begin() + 3)), std::invalid_argument);
}

TEST(PoseMetrics, SnippetAteIsSqrtSumOverN) {
  // gt = {0, (1,0,0), (1,1,0)}, pred = {0, (1,0,0), (2,0,0)}:
  // scale = (1 + 2) / (1 + 4) = 0.6; residuals {0, 0.16, 0.04 + 1}; sqrt(1.2) / 3.
  std::vector<Eigen::Vector3d> gt = {{0, 0, 0}, {1, 0, 0}, {1, 1, 0}};
  std::vector<Eigen::Vector3d> pr = {{0, 0, 0}, {1, 0, 0}, {2, 0, 0}};
  EXPECT_NEAR(snippet_ate_single(gt, pr), std::sqrt(1.2) / 3.0, 1e-12);
  // The first point is aligned by a shift before the scale fit.
  std::vector<Eigen::Vector3d> shifted = {{1, 1, 1}, {2, 1, 1}, {3, 1, 1}};
  EXPECT_NEAR(snippet_ate_single(gt, shifted), std::sqrt(1.2) / 3.0, 1e-12);
  // Not the RMS, sqrt(1.2 / 3).
  EXPECT_GT(std::abs(snippet_ate_single(gt, pr) - std::sqrt(1.2 / 3.0)), 0.2);
}

TEST(PoseMetrics, SnippetAteOverATrajectory) {
  std::vector<Eigen::Matrix4d> G;
  for (int i = 0; i < 9; ++i) G.push_back(pose(rot(4.0 * i, {0, 1, 0.2}), Eigen::Vector3d(0.1 * i, 0.02 * i * i, 0.3 * i)));
  // Predictions that equal the GT relatives up to a global scale: zero error.
  auto rel = gt_local_poses(G);
  ASSERT_EQ(rel.size(), 8u);
  EXPECT_TRUE(rel[0].isApprox((G[0].inverse() * G[1]).inverse(), 1e-12));
  for (auto& T : rel) T.topRightCorner<3, 1>() *= 3.0;
  SnippetAteResult r = snippet_ate(rel, G);
  ASSERT_EQ(r.per_snippet.size(), 8u);  // one per start index 0..N-2, shorter at the end
  for (double v : r.per_snippet) EXPECT_NEAR(v, 0.0, 1e-9);
  // A prediction with no translation in one pose of the last snippet only.
  auto bad = gt_local_poses(G);
  bad[7].topRightCorner<3, 1>().setZero();
  r = snippet_ate(bad, G);
  // The last snippet has 2 points: gt {0, t}, pred {0, 0}: scale 0 -> sqrt(|t|^2) / 2.
  const double t = gt_local_poses(G)[7].topRightCorner<3, 1>().norm();
  EXPECT_NEAR(r.per_snippet.back(), t / 2.0, 1e-9);
  EXPECT_NEAR(r.per_snippet[0], 0.0, 1e-9);  // snippet 0 covers poses 0..3 only
  EXPECT_GT(r.mean, 0.0);
  EXPECT_THROW(snippet_ate(bad, std::vector<Eigen::Matrix4d>(G.begin(), G.begin() + 5)), std::invalid_argument);
}

TEST(PoseMetrics, RpeFrameToFrame) {
  std::vector<Eigen::Matrix4d> gt, pred;
  const int n = 6;
  for (int i = 0; i < n; ++i) {
    gt.push_back(pose(Eigen::Matrix3d::Identity(), Eigen::Vector3d(i, 0, 0)));
    // One extra degree of yaw per frame about the camera's own centre.
    pred.push_back(pose(rot(i, {0, 0, 1}), Eigen::Vector3d(i, 0, 0)));
  }
  const RpeResult r = rpe(pred, gt, false);
  EXPECT_EQ(r.n, 5u);
  EXPECT_NEAR(r.rot_mean, 1.0, 1e-9);
  EXPECT_NEAR(r.rot_rmse, 1.0, 1e-9);
  // Step i's translation, seen from the rotated frame: |R(-i deg) e_x - e_x| = 2 sin(i/2 deg).
  double mean = 0;
  for (int i = 0; i < n - 1; ++i) mean += 2.0 * std::sin(i * 0.5 * M_PI / 180.0) / (n - 1);
  EXPECT_NEAR(r.trans_mean, mean, 1e-9);
  // Scale alignment: a prediction at half scale with the right rotations is exact.
  std::vector<Eigen::Matrix4d> half;
  for (const auto& T : gt) {
    Eigen::Matrix4d H = T;
    H.topRightCorner<3, 1>() *= 0.5;
    half.push_back(H);
  }
  EXPECT_NEAR(rpe(half, gt, true).trans_rmse, 0.0, 1e-9);
  EXPECT_NEAR(rpe(half, gt, false).trans_rmse, 0.5, 1e-9);
}

TEST(EvalIo, NpyRoundTripAndHeader) {
  const fs::path dir = temp_dir("npy");
  std::vector<float> v(24);
  for (size_t i = 0; i < v.size(); ++i) v[i] = 0.5f * i - 3.0f;
  const std::string p = (dir / "a.npy").string();
  save_npy(p, v, {2, 3, 4});
  const std::string h = read_npy_header(p);
  EXPECT_EQ(h.substr(0, h.find('}') + 1), "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3, 4), }");
  EXPECT_EQ(h.back(), '\n');
  EXPECT_EQ((10 + h.size()) % 64, 0u) << "data must start 64-byte aligned";
  EXPECT_EQ(fs::file_size(p), 10 + h.size() + 24 * 4);
  // The raw preamble: magic, version 1.0, little-endian header length.
  std::ifstream f(p, std::ios::binary);
  unsigned char pre[10];
  f.read(reinterpret_cast<char*>(pre), 10);
  EXPECT_EQ(pre[0], 0x93);
  EXPECT_EQ(std::memcmp(pre + 1, "NUMPY", 5), 0);
  EXPECT_EQ(pre[6], 1);
  EXPECT_EQ(pre[7], 0);
  EXPECT_EQ(pre[8] | (pre[9] << 8), static_cast<int>(h.size()));
  const NpyArray a = load_npy(p);
  EXPECT_EQ(a.shape, (std::vector<int64_t>{2, 3, 4}));
  EXPECT_EQ(a.data, v);
  save_npy((dir / "b.npy").string(), v.data(), {5});
  EXPECT_NE(read_npy_header((dir / "b.npy").string()).find("'shape': (5,)"), std::string::npos);
  std::ofstream((dir / "bad.npy").string()) << "not numpy";
  try {
    load_npy((dir / "bad.npy").string());
    FAIL();
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("bad.npy"), std::string::npos);
  }
  fs::remove_all(dir);
}

TEST(EvalIo, DepthPng16) {
  const fs::path dir = temp_dir("png16");
  cv::Mat d = (cv::Mat_<float>(1, 5) << 1.2344f, 0.0f, -1.0f, 70.0f, std::nanf(""));
  save_depth_png16((dir / "d.png").string(), d);
  cv::Mat r = cv::imread((dir / "d.png").string(), cv::IMREAD_ANYDEPTH);
  ASSERT_EQ(r.type(), CV_16U);
  EXPECT_EQ(r.at<uint16_t>(0, 0), 1234);
  EXPECT_EQ(r.at<uint16_t>(0, 1), 0);
  EXPECT_EQ(r.at<uint16_t>(0, 2), 0);
  EXPECT_EQ(r.at<uint16_t>(0, 3), 65535);
  EXPECT_EQ(r.at<uint16_t>(0, 4), 0);
  save_depth_png16((dir / "d5000.png").string(), d, 5000.0);  // TUM's scale
  EXPECT_EQ(cv::imread((dir / "d5000.png").string(), cv::IMREAD_ANYDEPTH).at<uint16_t>(0, 0), 6172);
  fs::remove_all(dir);
}

TEST(EvalIo, PercentileAndMagma) {
  EXPECT_NEAR(percentile({1, 2, 3, 4}, 95), 3.85, 1e-6);  // numpy: 3 + 0.85 * (4 - 3)
  std::vector<float> r(101);
  for (int i = 0; i <= 100; ++i) r[i] = static_cast<float>(i);
  EXPECT_NEAR(percentile(r, 95), 95.0, 1e-6);
  // Shuffled values with ties and NaNs: numpy's interpolation between the
  // sorted finite values, at the ends and between them.
  std::vector<float> v;
  for (int i = 0; i < 997; ++i) v.push_back(static_cast<float>((i * 7919) % 613) * 0.25f);
  for (int i = 0; i < 9; ++i) v.insert(v.begin() + 100 * i, std::nanf(""));
  std::vector<float> sorted;
  for (float x : v)
    if (std::isfinite(x)) sorted.push_back(x);
  std::sort(sorted.begin(), sorted.end());
  for (double q : {0.0, 3.3, 50.0, 95.0, 99.9, 100.0}) {
    const double pos = q / 100.0 * static_cast<double>(sorted.size() - 1);
    const size_t lo = static_cast<size_t>(std::floor(pos)), hi = std::min(lo + 1, sorted.size() - 1);
    EXPECT_DOUBLE_EQ(percentile(v, q), sorted[lo] + (static_cast<double>(sorted[hi]) - sorted[lo]) * (pos - lo)) << q;
  }
  const cv::Vec3f m0 = magma(0.0), m1 = magma(1.0), mid = magma(128.0 / 255.0);
  EXPECT_NEAR(m0[0], 0.001462, 1e-6);
  EXPECT_NEAR(m1[2], 0.749504, 1e-6);
  EXPECT_NEAR(mid[0], 0.716387, 1e-6);  // entry 128 of matplotlib's table
  EXPECT_NEAR(mid[1], 0.214982, 1e-6);
  // Between nodes: close to matplotlib's entry 100 (0.537755, 0.156894, 0.506551).
  const cv::Vec3f m100 = magma(100.0 / 255.0);
  EXPECT_NEAR(m100[0], 0.537755, 2e-3);
  EXPECT_NEAR(m100[1], 0.156894, 2e-3);
}

TEST(EvalIo, ColormapUsesMinAnd95thPercentile) {
  cv::Mat disp(1, 101, CV_32F);
  for (int i = 0; i <= 100; ++i) disp.at<float>(0, i) = static_cast<float>(i);
  const cv::Mat c = colormap_disparity(disp);
  ASSERT_EQ(c.type(), CV_8UC3);
  EXPECT_EQ(c.at<cv::Vec3b>(0, 0), cv::Vec3b(0, 0, 3));          // magma(0) * 255, truncated
  EXPECT_EQ(c.at<cv::Vec3b>(0, 95), cv::Vec3b(251, 252, 191));   // vmax -> magma(1)
  EXPECT_EQ(c.at<cv::Vec3b>(0, 100), cv::Vec3b(251, 252, 191));  // above vmax saturates
  const cv::Vec3f half = magma(47.5 / 95.0);
  EXPECT_EQ(c.at<cv::Vec3b>(0, 47)[0], static_cast<uint8_t>(magma(47.0 / 95.0)[0] * 255.0f));
  EXPECT_GT(half[0], 0.3);
  const fs::path dir = temp_dir("cmap");
  save_colormapped_disparity((dir / "c.png").string(), disp);
  cv::Mat back = cv::imread((dir / "c.png").string());
  EXPECT_EQ(back.at<cv::Vec3b>(0, 0), cv::Vec3b(3, 0, 0));  // BGR on disk
  EXPECT_THROW(save_colormapped_disparity((dir / "missing" / "c.png").string(), disp), std::runtime_error);
  fs::remove_all(dir);
}

TEST(EvalIo, PlyPointCloud) {
  const fs::path dir = temp_dir("ply");
  cv::Mat d = (cv::Mat_<float>(2, 3) << 2, 0, 2, 4, 4, 4);
  cv::Mat rgb(2, 3, CV_8UC3, cv::Scalar(10, 20, 30));
  Eigen::Matrix3d K;
  K << 2, 0, 1, 0, 2, 0.5, 0, 0, 1;
  Eigen::Matrix4d T = Eigen::Matrix4d::Identity();
  T(0, 3) = 10;
  const std::string p = (dir / "c.ply").string();
  EXPECT_EQ(save_ply(p, d, K, &rgb, &T), 5u);
  std::ifstream f(p, std::ios::binary);
  std::string line, header;
  while (std::getline(f, line) && line != "end_header") header += line + "\n";
  EXPECT_NE(header.find("format binary_little_endian 1.0"), std::string::npos);
  EXPECT_NE(header.find("element vertex 5"), std::string::npos);
  EXPECT_NE(header.find("property uchar red"), std::string::npos);
  float xyz[3];
  unsigned char c[3];
  f.read(reinterpret_cast<char*>(xyz), 12);
  f.read(reinterpret_cast<char*>(c), 3);
  // Pixel (u=0, v=0), z = 2: x = (0 - 1) / 2 * 2 = -1 (+10 from the pose), y = (0 - 0.5) / 2 * 2.
  EXPECT_FLOAT_EQ(xyz[0], 9.0f);
  EXPECT_FLOAT_EQ(xyz[1], -0.5f);
  EXPECT_FLOAT_EQ(xyz[2], 2.0f);
  EXPECT_EQ(c[0], 10);
  EXPECT_EQ(c[2], 30);
  EXPECT_EQ(fs::file_size(p), static_cast<uintmax_t>(f.tellg()) - 15 + 5 * 15);
  EXPECT_EQ(save_ply((dir / "n.ply").string(), d, K, nullptr, nullptr, 3.0), 2u);  // max_depth drops z = 4
  fs::remove_all(dir);
}
