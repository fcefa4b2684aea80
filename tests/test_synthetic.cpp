// The embedded synthetic room: geometry of the GT depth, consistency of
// depth + poses with the rendered colours, camera motion, determinism.
#include <gtest/gtest.h>

#include <Eigen/Geometry>
#include <Eigen/LU>
#include <chrono>
#include <cmath>
#include <opencv2/imgproc.hpp>

#include "train/dataset.h"
#include "train/eval_metrics.h"
#include "train/synthetic_scene.h"

using namespace clg::data;

namespace {

const Sequence& default_sequence() {
  static const Sequence s = [] {
    SyntheticOptions o;  // the defaults: 90 frames of 256x320
    auto t0 = std::chrono::steady_clock::now();
    Sequence q = open_dataset("synthetic", [&] { ReaderOptions r; r.synthetic = o; return r; }()).at(0);
    const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::printf("[synthetic] rendered %zu frames of %dx%d in %.2f s\n", q.size(), q.width, q.height, sec);
    return q;
  }();
  return s;
}

cv::Vec3f bilinear(const cv::Mat& img, double x, double y) {
  const int x0 = static_cast<int>(std::floor(x)), y0 = static_cast<int>(std::floor(y));
  const double ax = x - x0, ay = y - y0;
  cv::Vec3f out(0, 0, 0);
  for (int dy = 0; dy < 2; ++dy)
    for (int dx = 0; dx < 2; ++dx) {
      const double w = (dx ? ax : 1 - ax) * (dy ? ay : 1 - ay);
      const cv::Vec3b p = img.at<cv::Vec3b>(std::min(img.rows - 1, y0 + dy), std::min(img.cols - 1, x0 + dx));
      for (int c = 0; c < 3; ++c) out[c] += static_cast<float>(w * p[c]);
    }
  return out;
}

struct WarpStats {
  double mean_abs = 0;      // colour difference, 0..255
  double visible = 0;       // fraction of pixels that land in the image, unoccluded
};

// Warps frame a into frame b with a's GT depth and the relative pose rel
// (cam_a -> cam_b), comparing colours where b's depth agrees.
WarpStats warp_compare(const Sequence& s, size_t a, size_t b, const Eigen::Matrix4d& rel) {
  const cv::Mat ia = s.load_image(a), ib = s.load_image(b), da = s.load_depth(a), db = s.load_depth(b);
  const Eigen::Matrix3d K = s.K, Ki = K.inverse();
  double sum = 0;
  size_t n = 0, total = 0;
  for (int v = 4; v < s.height - 4; v += 3)
    for (int u = 4; u < s.width - 4; u += 3) {
      ++total;
      const double z = da.at<float>(v, u);
      Eigen::Vector4d X;
      X << z * (Ki * Eigen::Vector3d(u, v, 1.0)), 1.0;
      const Eigen::Vector4d Y = rel * X;
      if (Y.z() <= 0.05) continue;
      const Eigen::Vector3d p = K * Y.head<3>();
      const double x = p.x() / p.z(), y = p.y() / p.z();
      if (x < 0 || y < 0 || x > s.width - 2 || y > s.height - 2) continue;
      const double zb = db.at<float>(static_cast<int>(std::lround(y)), static_cast<int>(std::lround(x)));
      if (std::abs(zb - Y.z()) > 0.02 * Y.z()) continue;  // occluded in b
      const cv::Vec3f cb = bilinear(ib, x, y);
      const cv::Vec3b ca = ia.at<cv::Vec3b>(v, u);
      for (int c = 0; c < 3; ++c) sum += std::abs(cb[c] - ca[c]) / 3.0;
      ++n;
    }
  WarpStats w;
  w.mean_abs = n ? sum / static_cast<double>(n) : 1e9;
  w.visible = static_cast<double>(n) / static_cast<double>(total);
  return w;
}

}  // namespace

TEST(Synthetic, DefaultSequenceThroughTheSequenceInterface) {
  const Sequence& s = default_sequence();
  EXPECT_EQ(s.format, DatasetFormat::Synthetic);
  ASSERT_EQ(s.size(), 90u);
  EXPECT_EQ(s.width, 320);
  EXPECT_EQ(s.height, 256);
  EXPECT_EQ(s.count_poses(), 90u);
  for (size_t i = 0; i < s.size(); i += 17) {
    cv::Mat img = s.load_image(i), d = s.load_depth(i);
    ASSERT_TRUE(s.has_depth(i));
    EXPECT_EQ(img.type(), CV_8UC3);
    EXPECT_EQ(img.size(), cv::Size(320, 256));
    EXPECT_EQ(d.type(), CV_32F);
    double mn, mx;
    cv::minMaxLoc(d, &mn, &mx);
    EXPECT_GT(mn, 0.2) << "the camera must stay clear of every surface (frame " << i << ")";
    EXPECT_LT(mx, 12.0);
  }
}

TEST(Synthetic, TexturesHaveHighFrequencyDetail) {
  const Sequence& s = default_sequence();
  for (size_t i = 0; i < s.size(); i += 10) {
    cv::Mat g;
    cv::cvtColor(s.load_image(i), g, cv::COLOR_RGB2GRAY);
    double sum = 0;
    for (int y = 0; y < g.rows; ++y)
      for (int x = 0; x + 1 < g.cols; ++x) sum += std::abs(int(g.at<uint8_t>(y, x + 1)) - int(g.at<uint8_t>(y, x)));
    const double mean_grad = sum / (g.rows * (g.cols - 1.0));
    EXPECT_GT(mean_grad, 3.0) << "frame " << i << " is too smooth for a photometric loss";
    cv::Scalar mean, sd;
    cv::meanStdDev(g, mean, sd);
    EXPECT_GT(sd[0], 15.0) << "frame " << i << " has little contrast";
  }
}

// The walk that makes the room learnable: a few centimetres and about a
// degree a frame, across the back of the room.
TEST(Synthetic, CameraWalksAFewCentimetresAndAboutADegreePerFrame) {
  const Sequence& s = default_sequence();
  double rot_sum = 0, rot_max = 0, tr_sum = 0, tr_max = 0;
  for (size_t i = 0; i + 1 < s.size(); ++i) {
    const Eigen::Matrix4d rel = s.frames[i].cam_to_world.inverse() * s.frames[i + 1].cam_to_world;
    const double r = rotation_angle_deg(rel.topLeftCorner<3, 3>()), t = rel.topRightCorner<3, 1>().norm();
    rot_sum += r, rot_max = std::max(rot_max, r), tr_sum += t, tr_max = std::max(tr_max, t);
    const Eigen::Vector3d c = s.frames[i].cam_to_world.topRightCorner<3, 1>();
    // Looks mostly forward: the optical axis stays within 30 degrees of horizontal.
    const Eigen::Vector3d fwd = s.frames[i].cam_to_world.block<3, 1>(0, 2);
    EXPECT_LT(std::abs(std::asin(fwd.y())) * 180 / M_PI, 30.0);
    EXPECT_LE(std::abs(c.x()), SyntheticScene::kWalkHalfWidth + 1e-9) << "frame " << i;
    EXPECT_LE(std::abs(c.z() - SyntheticScene::kWalkCentreZ), SyntheticScene::kWalkHalfDepth + 1e-9) << "frame " << i;
  }
  const double n = s.size() - 1.0;
  std::printf("[synthetic] per frame: rotation mean %.2f max %.2f deg, translation mean %.3f max %.3f m\n", rot_sum / n,
              rot_max, tr_sum / n, tr_max);
  EXPECT_GT(rot_sum / n, 0.2);
  EXPECT_LT(rot_max, 2.0);
  EXPECT_GT(tr_sum / n, 0.03);
  EXPECT_LT(tr_max, 0.15);
}

// The motion between neighbouring frames does not depend on how many frames
// are rendered: a short sequence is the start of a long one.
TEST(Synthetic, ShortWalkIsTheStartOfALongOne) {
  SyntheticScene scene(4);
  const auto short_walk = scene.camera_path(12, 9), long_walk = scene.camera_path(300, 9);
  for (size_t i = 0; i < short_walk.size(); ++i) EXPECT_TRUE(short_walk[i].isApprox(long_walk[i], 1e-12)) << i;
}

// Objects stand in front of walls: every frame spans near and far depths,
// so a constant depth is a poor answer (the baseline a model has to beat).
TEST(Synthetic, EveryFrameSpansNearAndFarDepths) {
  const Sequence& s = default_sequence();
  for (size_t i = 0; i < s.size(); i += 9) {
    cv::Mat d = s.load_depth(i);
    std::vector<float> v(d.begin<float>(), d.end<float>());
    std::sort(v.begin(), v.end());
    const double p10 = v[v.size() / 10], p90 = v[v.size() * 9 / 10];
    EXPECT_GT(p90 / p10, 1.8) << "frame " << i << ": depths " << p10 << "-" << p90 << " m";
  }
}

// A held-out walk sees the same room from other places.
TEST(Synthetic, OtherWalksThroughTheSameRoom) {
  SyntheticOptions o;
  o.frames = 4;
  o.height = 32;
  o.width = 48;
  const Sequence a = make_synthetic_sequence(o);
  o.walk = 1;
  const Sequence b = make_synthetic_sequence(o);
  EXPECT_NE(a.name, b.name);
  EXPECT_FALSE(a.frames[0].cam_to_world.isApprox(b.frames[0].cam_to_world, 1e-3));
  o.walk = -1;
  EXPECT_THROW(make_synthetic_sequence(o), DatasetError);
}

TEST(Synthetic, DepthIsZDepthOfTheKnownWall) {
  SyntheticScene scene(3);
  scene.clear_furniture();
  const int H = 64, W = 80;
  const Eigen::Matrix3d K = SyntheticScene::default_intrinsics(H, W);
  Eigen::Matrix4d pose = Eigen::Matrix4d::Identity();
  pose(0, 3) = 0.3;
  pose(2, 3) = -0.5;  // camera at z = -0.5 looking along +z at the wall z = room_hi.z
  cv::Mat rgb, depth;
  scene.render(pose, K, H, W, 1, 2, &rgb, &depth);
  const double wall = scene.room_hi().z() - pose(2, 3);
  // The central band sees the far wall: a fronto-parallel plane has the same
  // z-depth at every pixel, although the rays are of different lengths.
  for (int v = 24; v <= 40; v += 4)
    for (int u = 0; u < W; u += 7) EXPECT_NEAR(depth.at<float>(v, u), wall, 1e-4) << u << "," << v;
  // The bottom row's centre sees the floor: y = floor height at t = h / dy.
  const double dy = (H - 1 - K(1, 2)) / K(1, 1);
  const double floor_z = (scene.room_hi().y() - pose(1, 3)) / dy;
  ASSERT_LT(floor_z, wall);
  EXPECT_NEAR(depth.at<float>(H - 1, static_cast<int>(K(0, 2))), floor_z, 1e-4);
  // A box in front of the wall occludes it at its own depth.
  scene.add_box({Eigen::Vector3d(-0.2 + 0.3, -0.2, 1.5), Eigen::Vector3d(0.2 + 0.3, 0.2, 1.9), 6});
  scene.render(pose, K, H, W, 1, 1, &rgb, &depth);
  EXPECT_NEAR(depth.at<float>(static_cast<int>(K(1, 2)), static_cast<int>(K(0, 2))), 1.5 - pose(2, 3), 1e-4);
}

TEST(Synthetic, ReprojectionWithGTDepthAndPoseLandsOnTheSameColour) {
  const Sequence& s = default_sequence();
  double worst = 0;
  for (size_t t : {0u, 30u, 61u}) {
    const Eigen::Matrix4d rel = s.frames[t + 1].cam_to_world.inverse() * s.frames[t].cam_to_world;
    const WarpStats w = warp_compare(s, t, t + 1, rel);
    const WarpStats none = warp_compare(s, t, t + 1, Eigen::Matrix4d::Identity());
    std::printf("[synthetic] frame %zu->%zu: GT warp error %.2f (visible %.2f), identity warp error %.2f\n", t, t + 1,
                w.mean_abs, w.visible, none.mean_abs);
    EXPECT_GT(w.visible, 0.7) << "GT depth/pose disagree with the next frame's depth";
    EXPECT_LT(w.mean_abs, 8.0);
    EXPECT_GT(none.mean_abs, 2.0 * w.mean_abs) << "the motion must be visible photometrically";
    worst = std::max(worst, w.mean_abs);
  }
  EXPECT_GT(worst, 0.0);
}

TEST(Synthetic, DeterministicBySeed) {
  SyntheticOptions o;
  o.frames = 3;
  o.height = 64;
  o.width = 96;
  Sequence a = make_synthetic_sequence(o), b = make_synthetic_sequence(o);
  o.seed = 2;
  Sequence c = make_synthetic_sequence(o);
  for (size_t i = 0; i < 3; ++i) {
    EXPECT_EQ(cv::norm(a.load_image(i), b.load_image(i), cv::NORM_INF), 0.0);
    EXPECT_EQ(cv::norm(a.load_depth(i), b.load_depth(i), cv::NORM_INF), 0.0);
    EXPECT_TRUE(a.frames[i].cam_to_world.isApprox(b.frames[i].cam_to_world, 0));
  }
  EXPECT_GT(cv::norm(a.load_image(1), c.load_image(1), cv::NORM_L1), 0.0);
  EXPECT_FALSE(a.frames[1].cam_to_world.isApprox(c.frames[1].cam_to_world, 1e-6));
}

TEST(Synthetic, RejectsBadOptions) {
  SyntheticOptions o;
  o.frames = 0;
  try {
    make_synthetic_sequence(o);
    FAIL() << "expected an error";
  } catch (const DatasetError& e) {
    EXPECT_NE(std::string(e.what()).find("frames"), std::string::npos) << e.what();
  }
}
