// The geometry ops on real data (shared/data/hololens_dvmvs_000: HoloLens RGB
// frames with ground-truth depth, camera-to-world poses and intrinsics):
// warping a neighbouring frame into the target with the ground-truth depth
// and relative pose must lower the photometric error on valid pixels well
// below that of the unwarped neighbour; the inverted pose must not.
//
// Needs OpenCV's imgcodecs to read the PNGs. Where the build does not
// provide it (tests/CMakeLists.txt has no find_package(OpenCV) yet) the test
// skips with a message saying so.
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>

#include "graph/ops/geometry.h"
#include "graph/ops/loss.h"
#include "op_test_util.h"

#if __has_include(<opencv2/imgcodecs.hpp>)
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#define CLG_HAVE_OPENCV 1
#endif

namespace clg::test {
namespace {

namespace fs = std::filesystem;

// The folder holding data/ (op_test_util.h, shared_data_dir).
fs::path shared_dir() { return fs::path(shared_data_dir()).parent_path(); }

#ifdef CLG_HAVE_OPENCV

struct Frame {
  std::vector<double> rgb;    // [3,H,W] in [0,1]
  std::vector<double> depth;  // [1,H,W] metres, 0 = invalid
  std::vector<double> filled;  // depth with its holes filled from valid neighbours
  std::vector<double> pose;   // camera-to-world, row-major 4x4
};

std::vector<std::vector<double>> read_rows(const fs::path& p, size_t per_row) {
  std::ifstream f(p);
  if (!f) throw std::runtime_error("cannot read " + p.string());
  std::vector<std::vector<double>> rows;
  std::vector<double> cur;
  double v;
  while (f >> v) {
    cur.push_back(v);
    if (cur.size() == per_row) rows.push_back(std::move(cur)), cur.clear();
  }
  return rows;
}

// The sensor's depth, reprojected into the colour camera, has a grid of
// holes next to most valid pixels. The warped colour of a hole is garbage,
// and SSIM's 3x3 window of a valid pixel reads its neighbours: so the warp
// uses depth whose holes take the largest neighbouring depth (3x3
// dilation, repeated), while the error is still measured on pixels whose own
// depth is ground truth.
std::vector<double> fill_holes(std::vector<double> d, int H, int W) {
  cv::Mat m(H, W, CV_64F, d.data());
  for (int it = 0; it < 6; ++it) {
    cv::Mat dil;
    cv::dilate(m, dil, cv::Mat::ones(3, 3, CV_8U));
    for (int r = 0; r < H; ++r)
      for (int c = 0; c < W; ++c)
        if (m.at<double>(r, c) == 0) m.at<double>(r, c) = dil.at<double>(r, c);
  }
  return d;
}

Frame load_frame(const fs::path& dir, int index, int H, int W, const std::vector<std::vector<double>>& poses) {
  char name[32];
  std::snprintf(name, sizeof name, "%05d.png", index);
  cv::Mat bgr = cv::imread((dir / "images" / name).string(), cv::IMREAD_COLOR);
  cv::Mat dep = cv::imread((dir / "depth" / name).string(), cv::IMREAD_UNCHANGED);
  if (bgr.empty() || dep.empty()) throw std::runtime_error(std::string("cannot read frame ") + name);
  if (bgr.rows != H || bgr.cols != W || dep.rows != H || dep.cols != W || dep.type() != CV_16UC1)
    throw std::runtime_error(std::string("unexpected image size or depth type in ") + name);
  Frame f;
  f.rgb.resize(static_cast<size_t>(3 * H * W));
  f.depth.resize(static_cast<size_t>(H * W));
  for (int r = 0; r < H; ++r)
    for (int c = 0; c < W; ++c) {
      cv::Vec3b px = bgr.at<cv::Vec3b>(r, c);
      for (int ch = 0; ch < 3; ++ch) f.rgb[static_cast<size_t>((ch * H + r) * W + c)] = px[2 - ch] / 255.0;
      f.depth[static_cast<size_t>(r * W + c)] = dep.at<uint16_t>(r, c) / 1000.0;
    }
  f.filled = fill_holes(f.depth, H, W);
  f.pose = poses.at(static_cast<size_t>(index - 3));  // frames 00003.png .. 00042.png, one pose line each
  return f;
}

struct Errors {
  double warped = 0, unwarped = 0, inverted = 0, valid_fraction = 0;
};

// Target frame t, sources t - step and t + step as a batch of 2.
Errors measure(const fs::path& dir, int t, int step) {
  const int H = 360, W = 540, N = 2;
  auto Krows = read_rows(dir / "K.txt", 3);
  auto poses = read_rows(dir / "poses.txt", 16);
  std::vector<double> K = {Krows[0][0], Krows[0][1], Krows[0][2], 0, Krows[1][0], Krows[1][1], Krows[1][2], 0,
                           0,           0,           1,           0, 0,          0,          0,           1};
  double fx = K[0], fy = K[5], cx = K[2], cy = K[6];
  std::vector<double> iK = {1 / fx, 0, -cx / fx, 0, 0, 1 / fy, -cy / fy, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  Frame tgt = load_frame(dir, t, H, W, poses);
  Frame src[2] = {load_frame(dir, t - step, H, W, poses), load_frame(dir, t + step, H, W, poses)};

  Graph g(DType::F32);
  auto twice = [](const std::vector<double>& v) {
    std::vector<double> o = v;
    o.insert(o.end(), v.begin(), v.end());
    return o;
  };
  Tensor Kt = g.constant("K", {N, 4, 4}, twice(K)), iKt = g.constant("inv_K", {N, 4, 4}, twice(iK));
  Tensor I0 = g.constant("target", {N, 3, H, W}, twice(tgt.rgb));
  Tensor D0 = g.constant("depth", {N, 1, H, W}, twice(tgt.filled));
  Tensor has_gt = sign(g.constant("raw_depth", {N, 1, H, W}, twice(tgt.depth)));
  std::vector<double> srgb = src[0].rgb, spose = src[0].pose;
  srgb.insert(srgb.end(), src[1].rgb.begin(), src[1].rgb.end());
  spose.insert(spose.end(), src[1].pose.begin(), src[1].pose.end());
  Tensor Is = g.constant("sources", {N, 3, H, W}, srgb);
  // Camera-to-world poses: X_src = inv(P_src) P_tgt X_tgt (Monodepth2's target-to-source T).
  Tensor T = compose(rigid_inverse(g.constant("P_src", {N, 4, 4}, spose)), g.constant("P_tgt", {N, 4, 4}, twice(tgt.pose)));
  Projection pr = project_with_depth(backproject(D0, iKt), Kt, T, H, W);
  Tensor warped = bilinear_sample(Is, pr.coords);
  Tensor inverted = warp(Is, D0, Kt, iKt, rigid_inverse(T));
  // Valid: ground-truth depth, projected inside the source, in front of it.
  Tensor valid = mul(inside_image_mask(pr.coords, H, W, pr.depth), has_gt);
  auto masked_mean = [&](Tensor pe) { return div(sum(mul(pe, valid)), sum(valid)); };
  Tensor e_w = masked_mean(photometric_error(warped, I0));
  Tensor e_u = masked_mean(photometric_error(Is, I0));
  Tensor e_i = masked_mean(photometric_error(inverted, I0));
  Tensor frac = mean(valid);
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{e_w, e_u, e_i, frac}});
  exe.run();
  return {exe.read(e_w)[0], exe.read(e_u)[0], exe.read(e_i)[0], exe.read(frac)[0]};
}

#endif

TEST(GeometryRealData, GroundTruthWarpLowersThePhotometricError) {
  fs::path dir = shared_dir() / "data" / "hololens_dvmvs_000";
  if (!fs::exists(dir / "K.txt"))
    GTEST_SKIP() << "real data not found at " << dir.string()
                 << " (set CLGRAPH_SHARED_DIR to the folder holding data/hololens_dvmvs_000)";
#ifndef CLG_HAVE_OPENCV
  GTEST_SKIP() << "built without OpenCV (opencv2/imgcodecs.hpp not on the include path): this test needs "
                  "find_package(OpenCV COMPONENTS core imgcodecs) and ${OpenCV_LIBS} linked into "
                  "test_geometry_realdata";
#else
  // Measured on this data (PoCL on the CPU, fp32), target 00010, mean
  // photometric error (0.85 SSIM + 0.15 L1) over pixels with ground-truth
  // depth that project inside the source:
  //   sources 00009, 00011: warped 0.0242, unwarped 0.1276, inverted pose 0.1394 (74.1 % valid)
  //   sources 00007, 00013: warped 0.0296, unwarped 0.1601, inverted pose 0.1873 (64.9 % valid)
  for (int step : {1, 3}) {
    Errors e = measure(dir, 10, step);
    std::printf("target 00010, sources +-%d: photometric error on valid pixels: warped %.4f, unwarped %.4f, "
                "inverted pose %.4f (valid %.1f %%)\n",
                step, e.warped, e.unwarped, e.inverted, 100 * e.valid_fraction);
    EXPECT_GT(e.valid_fraction, 0.4) << "step " << step;
    EXPECT_LT(e.warped, 0.3 * e.unwarped) << "step " << step;
    EXPECT_GT(e.inverted, 0.9 * e.unwarped) << "step " << step;
    EXPECT_GT(e.inverted, 3 * e.warped) << "step " << step;
  }
#endif
}

// tools/motion_stats.py on the same walk: the ground-truth warp explains
// more of the colour error than the pose over a constant depth, which
// explains more than no warp; the camera moves by pixels and degrees.
TEST(GeometryRealData, MotionStatsOrderTheWarpsAndMeasureTheMotion) {
  fs::path dir = shared_dir() / "data" / "hololens_dvmvs_000";
  if (!fs::exists(dir / "K.txt"))
    GTEST_SKIP() << "real data not found at " << dir.string()
                 << " (set CLGRAPH_SHARED_DIR to the folder holding data/hololens_dvmvs_000)";
  if (run_command(std::string(kPython) + " -c 'import numpy, PIL'").code != 0)
    GTEST_SKIP() << kPython << " cannot import numpy and PIL (Debian: python3-numpy python3-pil)";
  const CommandResult r = run_command(std::string(kPython) + " " + source_dir() + "/tools/motion_stats.py " +
                                      dir.string() + " --stride 2 --pairs 4 --height 64 --width 96 --json");
  ASSERT_EQ(r.code, 0) << r.out;
  const auto j = nlohmann::json::parse(r.out.substr(r.out.find('{')));
  const auto& m = j.at("mean");
  EXPECT_EQ(j.at("pairs").get<int>(), 4);
  EXPECT_LT(m.at("gt_depth_pose").get<double>(), m.at("flat_depth_pose").get<double>()) << r.out;
  EXPECT_LT(m.at("flat_depth_pose").get<double>(), m.at("flat_rotation").get<double>()) << r.out;
  EXPECT_LT(m.at("flat_rotation").get<double>(), m.at("identity").get<double>()) << r.out;
  EXPECT_GT(m.at("flow_px").get<double>(), 1.0) << r.out;
  EXPECT_GT(m.at("rotation_deg").get<double>(), 0.5) << r.out;
  const CommandResult bad = run_command(std::string(kPython) + " " + source_dir() + "/tools/motion_stats.py " +
                                        dir.string() + " --stride 40");
  EXPECT_NE(bad.code, 0);
  EXPECT_NE(bad.out.find("too few for --stride 40"), std::string::npos) << bad.out;
}

}  // namespace
}  // namespace clg::test
