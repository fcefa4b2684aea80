// Dataset readers on fixtures written here, the real data in shared/data,
// error messages, training-sample construction (augmentation, flip, pyramid,
// intrinsics) and the threaded loader.
#include <gtest/gtest.h>
#include <unistd.h>

#include <Eigen/Geometry>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "op_test_util.h"
#include "train/augment.h"
#include "train/data_loader.h"
#include "train/dataset.h"
#include "train/eval_io.h"
#include "train/eval_metrics.h"
#include "train/synthetic_scene.h"

using namespace clg::data;
namespace fs = std::filesystem;

namespace {

struct TempDir {
  fs::path path;
  explicit TempDir(const std::string& name) {
    path = fs::temp_directory_path() / ("clgraph_ds_" + name + "_" + std::to_string(::getpid()));
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
  fs::path operator/(const std::string& s) const { return path / s; }
};

void write_text(const fs::path& p, const std::string& s) {
  fs::create_directories(p.parent_path());
  std::ofstream(p) << s;
}

cv::Mat random_bgr(int w, int h, int seed) {
  cv::Mat m(h, w, CV_8UC3);
  cv::RNG rng(static_cast<uint64>(seed) + 1);
  rng.fill(m, cv::RNG::UNIFORM, 0, 256);
  return m;
}

void write_image(const fs::path& p, int w, int h, int seed) {
  fs::create_directories(p.parent_path());
  ASSERT_TRUE(cv::imwrite(p.string(), random_bgr(w, h, seed))) << p;
}

// A flat image: cheap to write at full Kinect size.
void write_flat(const fs::path& p, int w, int h, int level) {
  fs::create_directories(p.parent_path());
  ASSERT_TRUE(cv::imwrite(p.string(), cv::Mat(h, w, CV_8UC3, cv::Scalar(level, level / 2, 255 - level)))) << p;
}

void write_depth16(const fs::path& p, int w, int h, uint16_t value) {
  fs::create_directories(p.parent_path());
  ASSERT_TRUE(cv::imwrite(p.string(), cv::Mat(h, w, CV_16U, cv::Scalar(value)))) << p;
}

std::string pose_line(double tx, double ty, double tz) {
  std::ostringstream o;
  o << "1 0 0 " << tx << " 0 1 0 " << ty << " 0 0 1 " << tz << " 0 0 0 1\n";
  return o.str();
}

// Expects `fn` to throw a DatasetError whose message contains every needle.
template <class F>
void expect_error(F&& fn, std::initializer_list<std::string> needles) {
  try {
    fn();
    ADD_FAILURE() << "expected a DatasetError";
  } catch (const DatasetError& e) {
    for (const auto& n : needles) EXPECT_NE(std::string(e.what()).find(n), std::string::npos) << e.what() << "\n  lacks: " << n;
  }
}

fs::path make_dvmvs(const TempDir& t, int n = 5) {
  const fs::path root = t / "dvmvs";
  std::string poses;
  for (int i = 0; i < n; ++i) {
    char name[32];
    std::snprintf(name, sizeof(name), "%05d.png", i);
    write_image(root / "images" / name, 40, 32, i);
    write_depth16(root / "depth" / name, 40, 32, 1500);
    poses += pose_line(0.1 * i, 0, 0);
  }
  write_text(root / "poses.txt", poses);
  write_text(root / "K.txt", "30 0 20\n0 31 16\n0 0 1\n");
  return root;
}

fs::path shared_data_dir() { return clg::test::shared_data_dir(); }

cv::Mat chw_to_mat(const Image& im) {
  cv::Mat m(im.h, im.w, CV_32FC3);
  for (int y = 0; y < im.h; ++y)
    for (int x = 0; x < im.w; ++x)
      for (int c = 0; c < 3; ++c) m.at<cv::Vec3f>(y, x)[c] = im.at(c, y, x);
  return m;
}

double max_diff(const Image& a, const Image& b) {
  EXPECT_EQ(a.data.size(), b.data.size());
  double m = 0;
  for (size_t i = 0; i < a.data.size(); ++i) m = std::max(m, static_cast<double>(std::abs(a.data[i] - b.data[i])));
  return m;
}

Sequence small_synthetic(int frames = 8) {
  SyntheticOptions o;
  o.frames = frames;
  o.height = 80;
  o.width = 100;
  return make_synthetic_sequence(o);
}

}  // namespace

// ---------------------------------------------------------------- readers

TEST(Readers, DeepVideoMVS) {
  TempDir t("dvmvs");
  const fs::path root = make_dvmvs(t);
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::DeepVideoMVS);
  auto seqs = open_dataset(root.string());
  ASSERT_EQ(seqs.size(), 1u);
  const Sequence& s = seqs[0];
  EXPECT_EQ(s.size(), 5u);
  EXPECT_EQ(s.width, 40);
  EXPECT_EQ(s.height, 32);
  EXPECT_DOUBLE_EQ(s.K(0, 0), 30);
  EXPECT_DOUBLE_EQ(s.K(1, 2), 16);
  EXPECT_EQ(s.count_poses(), 5u);
  EXPECT_NEAR(s.frames[3].cam_to_world(0, 3), 0.3, 1e-12);
  cv::Mat d = s.load_depth(2);
  EXPECT_FLOAT_EQ(d.at<float>(5, 7), 1.5f);
  // load_image returns RGB: compare with the BGR written.
  cv::Mat rgb = s.load_image(1), bgr = random_bgr(40, 32, 1);
  EXPECT_EQ(rgb.at<cv::Vec3b>(3, 4)[0], bgr.at<cv::Vec3b>(3, 4)[2]);
}

TEST(Readers, DeepVideoMVSErrorsNameTheFile) {
  TempDir t("dvmvs_err");
  const fs::path root = make_dvmvs(t);
  write_text(root / "poses.txt", pose_line(0, 0, 0) + pose_line(0, 0, 0) + pose_line(0, 0, 0) + pose_line(0, 0, 0));
  expect_error([&] { open_dataset(root.string()); }, {"poses.txt", "4 poses", "5 images"});
  write_text(root / "poses.txt", pose_line(0, 0, 0) + "1 2 3\n" + pose_line(0, 0, 0) + pose_line(0, 0, 0) + pose_line(0, 0, 0));
  expect_error([&] { open_dataset(root.string()); }, {"poses.txt", "line 2", "16 numbers"});
  write_text(root / "poses.txt", pose_line(0, 0, 0) + pose_line(0, 0, 0) + pose_line(0, 0, 0) + pose_line(0, 0, 0) + pose_line(0, 0, 0));
  fs::remove(root / "depth" / "00003.png");
  expect_error([&] { open_dataset(root.string()); }, {"00003.png", "depth"});
  write_depth16(root / "depth" / "00003.png", 20, 16, 1000);
  expect_error([&] { open_dataset(root.string()); }, {"00003.png", "20x16", "40x32"});
}

TEST(Readers, TUMAssociationAndUnits) {
  TempDir t("tum");
  const fs::path root = t / "rgbd_dataset_freiburg3_test";
  std::string rgb = "# color images\n# timestamp filename\n", depth = "# depth\n", gt = "# timestamp tx ty tz qx qy qz qw\n";
  const double ts[4] = {100.0, 100.5, 101.0, 101.5};
  for (int i = 0; i < 4; ++i) {
    char n[64];
    std::snprintf(n, sizeof(n), "rgb/%.6f.png", ts[i]);
    write_flat(root / n, 640, 480, 10 * i);
    rgb += std::to_string(ts[i]) + " " + n + "\n";
    // Depth 10 ms after each frame, but 50 ms for frame 2 (beyond 0.02 s).
    const double td = ts[i] + (i == 2 ? 0.05 : 0.01);
    std::snprintf(n, sizeof(n), "depth/%.6f.png", td);
    write_depth16(root / n, 640, 480, 5000);
    depth += std::to_string(td) + " " + n + "\n";
  }
  // GT at 100 Hz from 100.2 s: frame 0 (100.0) has none within 20 ms.
  for (int k = 0; k < 200; ++k) {
    const double tt = 100.2 + 0.01 * k;
    gt += std::to_string(tt) + " " + std::to_string(tt) + " 2 3 0 0 0.7071067811865476 0.7071067811865476\n";
  }
  write_text(root / "rgb.txt", rgb);
  write_text(root / "depth.txt", depth);
  write_text(root / "groundtruth.txt", gt);
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::TUM);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 4u);
  EXPECT_DOUBLE_EQ(s.K(0, 0), 535.4);  // fr3 from the path: no camera.txt
  EXPECT_FALSE(s.undistort);           // fr3 is undistorted already
  EXPECT_TRUE(s.has_depth(0));
  EXPECT_FALSE(s.has_depth(2));
  EXPECT_FLOAT_EQ(s.load_depth(1).at<float>(3, 3), 1.0f);  // 5000 / 5000
  EXPECT_FALSE(s.frames[0].has_pose);
  ASSERT_TRUE(s.frames[1].has_pose);
  EXPECT_NEAR(s.frames[1].cam_to_world(0, 3), 100.5, 1e-9);
  // q = (0, 0, sin 45, cos 45): 90 degrees about z.
  EXPECT_NEAR(s.frames[1].cam_to_world(0, 1), -1.0, 1e-9);
  EXPECT_NEAR(s.frames[1].cam_to_world(1, 0), 1.0, 1e-9);
  ReaderOptions wide;
  wide.max_time_diff = 0.25;
  EXPECT_EQ(open_dataset(root.string(), wide).at(0).count_poses(), 4u);
  // camera.txt (W H fx fy cx cy) wins over the path.
  write_text(root / "camera.txt", "# w h fx fy cx cy\n640 480 520 521 316 242\n");
  EXPECT_DOUBLE_EQ(open_dataset(root.string()).at(0).K(1, 1), 521);
  // NaN sorts and associates arbitrarily: refused with the file and line.
  write_text(root / "rgb.txt", rgb + "nan rgb/100.000000.png\n");
  expect_error([&] { open_dataset(root.string()); }, {"rgb.txt", "line 7", "timestamp is not a finite number"});
  write_text(root / "rgb.txt", rgb);
  write_text(root / "groundtruth.txt", gt + "100.3 1 2 nan 0 0 0 1\n");
  expect_error([&] { open_dataset(root.string()); }, {"groundtruth.txt", "line 202", "pose value 3 is not a finite number"});
  write_text(root / "groundtruth.txt", gt + "-inf 1 2 3 0 0 0 1\n");
  expect_error([&] { open_dataset(root.string()); }, {"groundtruth.txt", "line 202", "timestamp is not a finite number"});
}

TEST(Readers, TUMIntrinsicsFromThePathOrAnError) {
  TempDir t("tum_fr");
  for (const char* name : {"rgbd_dataset_freiburg1_xyz", "some_tum_sequence"}) {
    const fs::path root = t / name;
    write_image(root / "rgb" / "1.0.png", 64, 48, 1);
    write_text(root / "rgb.txt", "1.0 rgb/1.0.png\n");
  }
  // fr1 has radial distortion: the reader undistorts with the published values.
  // The fixture's 64x48 images are too small for fr1's cx = 318.6.
  expect_error([&] { open_dataset((t / "rgbd_dataset_freiburg1_xyz").string()); }, {"intrinsics", "64x48"});
  expect_error([&] { open_dataset((t / "some_tum_sequence").string()); }, {"camera.txt", "freiburg1/2/3"});
  write_text(t / "some_tum_sequence" / "rgb.txt", "1.0\n");
  expect_error([&] { open_dataset((t / "some_tum_sequence").string()); }, {"rgb.txt", "line 1", "timestamp filename"});
}

TEST(Readers, TUMFreiburg1IsUndistorted) {
  TempDir t("tum_fr1");
  const fs::path root = t / "rgbd_dataset_freiburg1_desk";
  write_image(root / "rgb" / "1.0.png", 640, 480, 3);
  write_text(root / "rgb.txt", "1.0 rgb/1.0.png\n");
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_TRUE(s.undistort);
  EXPECT_DOUBLE_EQ(s.K(0, 2), 318.6);
  cv::Mat K = (cv::Mat_<double>(3, 3) << 517.3, 0, 318.6, 0, 516.5, 255.3, 0, 0, 1);
  cv::Mat D = (cv::Mat_<double>(1, 5) << 0.2624, -0.9531, -0.0054, 0.0026, 1.1633);
  cv::Mat ref, bgr = cv::imread((root / "rgb" / "1.0.png").string());
  cv::undistort(bgr, ref, K, D);
  cv::cvtColor(ref, ref, cv::COLOR_BGR2RGB);
  cv::Mat got = s.load_image(0);
  // Same maps up to interpolation details: compare the central region.
  cv::Rect c(100, 100, 440, 280);
  cv::Mat diff;
  cv::absdiff(got(c), ref(c), diff);
  EXPECT_LT(cv::mean(diff)[0], 2.0);
  EXPECT_GT(cv::norm(got(c), cv::imread((root / "rgb" / "1.0.png").string())(c), cv::NORM_L1), 0.0);
}

TEST(Readers, SevenScenesSequencesSplitsAndInvalidDepth) {
  TempDir t("7scenes");
  const fs::path root = t / "chess";
  for (int q = 1; q <= 2; ++q)
    for (int i = 0; i < 3; ++i) {
      char stem[64];
      std::snprintf(stem, sizeof(stem), "seq-%02d/frame-%06d", q, i);
      write_flat(root / (std::string(stem) + ".color.png"), 640, 480, q * 10 + i);
      cv::Mat d(480, 640, CV_16U, cv::Scalar(1200));
      d.at<uint16_t>(0, 0) = 65535;
      fs::create_directories((root / stem).parent_path());
      cv::imwrite((root / (std::string(stem) + ".depth.png")).string(), d);
      write_text(root / (std::string(stem) + ".pose.txt"), "1 0 0 " + std::to_string(q + 0.1 * i) + "\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
    }
  write_text(root / "TrainSplit.txt", "sequence1\n");
  write_text(root / "TestSplit.txt", "sequence2\n");
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::SevenScenes);
  auto all = open_dataset(root.string());
  ASSERT_EQ(all.size(), 2u);
  EXPECT_EQ(all[1].name, "chess/seq-02");
  EXPECT_EQ(all[0].size(), 3u);
  EXPECT_DOUBLE_EQ(all[0].K(0, 0), 585.0);
  EXPECT_FALSE(all[0].depth_registered);
  cv::Mat d = all[0].load_depth(1);
  EXPECT_FLOAT_EQ(d.at<float>(0, 0), 0.0f);  // 65535 = invalid
  EXPECT_FLOAT_EQ(d.at<float>(1, 1), 1.2f);
  EXPECT_NEAR(all[1].frames[2].cam_to_world(0, 3), 2.2, 1e-12);
  ReaderOptions test;
  test.split = "test";
  auto ts = open_dataset(root.string(), test);
  ASSERT_EQ(ts.size(), 1u);
  EXPECT_EQ(ts[0].name, "chess/seq-02");
  fs::remove(root / "seq-01" / "frame-000001.pose.txt");
  expect_error([&] { open_dataset(root.string()); }, {"frame-000001.pose.txt"});

  // TSDF fusion's copy: the frames in the scene folder itself, JPEG colour,
  // and a camera-intrinsics.txt (3x3) that replaces the published values.
  const fs::path flat = t / "tsdf";
  for (int i = 0; i < 3; ++i) {
    char stem[64];
    std::snprintf(stem, sizeof(stem), "frame-%06d", i);
    write_flat(flat / (std::string(stem) + ".color.jpg"), 640, 480, 10 + i);
    cv::imwrite((flat / (std::string(stem) + ".depth.png")).string(), cv::Mat(480, 640, CV_16U, cv::Scalar(900)));
    write_text(flat / (std::string(stem) + ".pose.txt"), "1 0 0 " + std::to_string(0.5 * i) + "\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
  }
  write_text(flat / "camera-intrinsics.txt", "5.8e+02 0 3.2e+02\n0 5.81e+02 2.4e+02\n0 0 1\n");
  EXPECT_EQ(detect_format(flat.string()), DatasetFormat::SevenScenes);
  auto one = open_dataset(flat.string());
  ASSERT_EQ(one.size(), 1u);
  ASSERT_EQ(one[0].size(), 3u);
  EXPECT_EQ(one[0].frames[2].name, "frame-000002");
  EXPECT_DOUBLE_EQ(one[0].K(1, 1), 581.0);
  EXPECT_NEAR(one[0].frames[2].cam_to_world(0, 3), 1.0, 1e-12);
  EXPECT_FLOAT_EQ(one[0].load_depth(0).at<float>(5, 5), 0.9f);
  EXPECT_EQ(one[0].load_image(1).cols, 640);
}

TEST(Readers, ScanNetDepthResampledIntoTheColourCamera) {
  TempDir t("scannet");
  const fs::path root = t / "scene0000_00";
  for (int i = 0; i < 3; ++i) {
    write_image(root / "color" / (std::to_string(i) + ".jpg"), 64, 48, i);
    cv::Mat d(24, 32, CV_16U);
    for (int r = 0; r < 24; ++r)
      for (int c = 0; c < 32; ++c) d.at<uint16_t>(r, c) = static_cast<uint16_t>(1000 + 10 * c + r);
    fs::create_directories(root / "depth");
    cv::imwrite((root / "depth" / (std::to_string(i) + ".png")).string(), d);
    write_text(root / "pose" / (std::to_string(i) + ".txt"),
               i == 1 ? "-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n"
                      : "1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
  }
  write_text(root / "intrinsic" / "intrinsic_color.txt", "50 0 32 0\n0 50 24 0\n0 0 1 0\n0 0 0 1\n");
  write_text(root / "intrinsic" / "intrinsic_depth.txt", "25 0 16 0\n0 25 12 0\n0 0 1 0\n0 0 0 1\n");
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::ScanNet);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 3u);
  EXPECT_EQ(s.width, 64);
  EXPECT_EQ(s.depth_width, 32);
  EXPECT_FALSE(s.frames[1].has_pose);  // -inf: tracking lost
  EXPECT_TRUE(s.frames[2].has_pose);
  cv::Mat d = s.load_depth(0);
  ASSERT_EQ(d.size(), cv::Size(64, 48));
  // Colour pixel (u, v) sees depth pixel (round((u - 32) / 2 + 16), round((v - 24) / 2 + 12)).
  for (int v : {0, 17, 47})
    for (int u : {1, 30, 63}) {
      const int c = static_cast<int>(std::lround((u - 32) / 2.0 + 16)), r = static_cast<int>(std::lround((v - 24) / 2.0 + 12));
      if (c > 31 || r > 23) continue;
      EXPECT_NEAR(d.at<float>(v, u), (1000 + 10 * c + r) / 1000.0, 1e-6) << u << "," << v;
    }
  fs::remove(root / "pose" / "2.txt");
  expect_error([&] { open_dataset(root.string()); }, {"2.txt", "pose"});
}

TEST(Readers, EuRoCUndistortsAndComposesTheBodyToCameraPose) {
  TempDir t("euroc");
  const fs::path root = t / "V1_01_easy";
  const fs::path cam = root / "mav0" / "cam0";
  std::string csv = "#timestamp [ns],filename\n";
  for (int i = 0; i < 3; ++i) {
    const long long ns = 1403715273262142976LL + 50000000LL * i;
    fs::create_directories(cam / "data");
    cv::Mat g(120, 160, CV_8U);
    cv::randu(g, 0, 256);
    cv::imwrite((cam / "data" / (std::to_string(ns) + ".png")).string(), g);
    csv += std::to_string(ns) + "," + std::to_string(ns) + ".png\n";
  }
  write_text(cam / "data.csv", csv);
  write_text(cam / "sensor.yaml",
             "sensor_type: camera\ncomment: VI-Sensor cam0 (MT9M034)\nT_BS:\n  cols: 4\n  rows: 4\n"
             "  data: [0.0, -1.0, 0.0, 0.1,\n         1.0, 0.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]\n"
             "rate_hz: 20\nresolution: [160, 120]\ncamera_model: pinhole\nintrinsics: [100.0, 101.0, 80.0, 60.0] #fu, fv, cu, cv\n"
             "distortion_model: radial-tangential\ndistortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]\n");
  write_text(root / "mav0" / "state_groundtruth_estimate0" / "data.csv",
             "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []\n"
             "1403715273262142976,1.0,2.0,3.0,1.0,0.0,0.0,0.0\n1403715273312142976,1.5,2.0,3.0,1.0,0.0,0.0,0.0\n");
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::EuRoC);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 3u);
  EXPECT_DOUBLE_EQ(s.K(1, 1), 101.0);
  ASSERT_TRUE(s.undistort);
  cv::Mat img = s.load_image(0);
  ASSERT_EQ(img.type(), CV_8UC3);
  EXPECT_EQ(img.at<cv::Vec3b>(60, 80)[0], img.at<cv::Vec3b>(60, 80)[2]);  // grey replicated
  cv::Mat K = (cv::Mat_<double>(3, 3) << 100, 0, 80, 0, 101, 60, 0, 0, 1);
  cv::Mat D = (cv::Mat_<double>(1, 4) << -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05);
  cv::Mat ref, raw = cv::imread(s.frames[0].image_path, cv::IMREAD_GRAYSCALE);
  cv::undistort(raw, ref, K, D);
  cv::Mat ch;
  cv::extractChannel(img, ch, 0);
  cv::Mat diff;
  cv::absdiff(ch(cv::Rect(40, 30, 80, 60)), ref(cv::Rect(40, 30, 80, 60)), diff);
  EXPECT_LT(cv::mean(diff)[0], 2.0);
  // Camera pose = T_WB * T_BS.
  ASSERT_TRUE(s.frames[1].has_pose);
  EXPECT_FALSE(s.frames[2].has_pose);  // 50 ms after the last GT sample
  EXPECT_NEAR(s.frames[1].cam_to_world(0, 3), 1.5 + 0.1, 1e-9);
  EXPECT_NEAR(s.frames[1].cam_to_world(0, 1), -1.0, 1e-9);
  // Ground truth out of time order pairs as sorted would.
  const fs::path gt = root / "mav0" / "state_groundtruth_estimate0" / "data.csv";
  write_text(gt, "#timestamp, p, q\n1403715273312142976,1.5,2.0,3.0,1.0,0.0,0.0,0.0\n"
                 "1403715273262142976,1.0,2.0,3.0,1.0,0.0,0.0,0.0\n");
  Sequence unsorted = open_dataset(root.string()).at(0);
  ASSERT_TRUE(unsorted.frames[0].has_pose && unsorted.frames[1].has_pose);
  EXPECT_NEAR(unsorted.frames[0].cam_to_world(0, 3), 1.0 + 0.1, 1e-9);
  EXPECT_NEAR(unsorted.frames[1].cam_to_world(0, 3), 1.5 + 0.1, 1e-9);
  // A timestamp or pose value that is not finite is refused, naming the line.
  write_text(gt, "#timestamp, p, q\nnan,1.0,2.0,3.0,1.0,0.0,0.0,0.0\n");
  expect_error([&] { open_dataset(root.string()); }, {"data.csv", "line 2", "timestamp is not a finite number"});
  write_text(gt, "#timestamp, p, q\n1403715273262142976,1.0,nan,3.0,1.0,0.0,0.0,0.0\n");
  expect_error([&] { open_dataset(root.string()); }, {"data.csv", "line 2", "pose value 2 is not a finite number"});
  fs::remove(gt);
  write_text(cam / "data.csv", csv + "inf,1403715273262142976.png\n");
  expect_error([&] { open_dataset(root.string()); }, {"cam0/data.csv", "line 5", "timestamp is not a finite number"});
  write_text(cam / "data.csv", csv);
  std::string y = "intrinsics: [100.0, 101.0, 80.0, 60.0]\ndistortion_model: equidistant\ndistortion_coefficients: [0.1, 0, 0, 0]\n";
  write_text(cam / "sensor.yaml", y);
  expect_error([&] { open_dataset(root.string()); }, {"sensor.yaml", "equidistant"});
}

TEST(Readers, NYURawToolboxLayoutAndExportedFolders) {
  TempDir t("nyu");
  const fs::path root = t / "bedroom_0001";
  // Written out of order: the reader sorts by the timestamp in the name.
  const char* names[3] = {"r-1294439283.577657-2863205318.ppm", "r-1294439283.377657-2863205317.ppm",
                          "r-1294439283.477657-2863205316.ppm"};
  std::string index;
  for (int i = 0; i < 3; ++i) {
    write_image(root / names[i], 640, 480, i);
    index += std::string(names[i]) + "\n";
    cv::imwrite((root / ("d-129443928" + std::to_string(i) + ".0-1.pgm")).string(), cv::Mat(480, 640, CV_16U, cv::Scalar(700)));
  }
  write_text(root / "INDEX.txt", index);
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::NYURaw);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 3u);
  EXPECT_EQ(s.frames[0].name, names[1]);
  EXPECT_EQ(s.frames[2].name, names[0]);
  EXPECT_NEAR(s.K(0, 0), 518.857901, 1e-6);
  EXPECT_TRUE(s.undistort);
  EXPECT_FALSE(s.has_depth(0));  // raw Kinect disparity is not registered
  ReaderOptions crop;
  crop.crop_border = 16;
  Sequence c = open_dataset(root.string(), crop).at(0);
  EXPECT_EQ(c.width, 608);
  EXPECT_EQ(c.height, 448);
  EXPECT_NEAR(c.K(0, 2), 325.582449 - 16, 1e-6);  // IndoorDepth subtracts the crop
  EXPECT_EQ(c.load_image(0).size(), cv::Size(608, 448));
  // An exported video folder (no r-*.ppm) needs --format nyu_raw.
  const fs::path exp = t / "exported";
  for (int i = 0; i < 3; ++i) write_image(exp / ("rgb_" + std::to_string(i) + ".png"), 640, 480, i);
  expect_error([&] { open_dataset(exp.string()); }, {"intrinsics", "nyu_raw"});
  ReaderOptions fmt;
  fmt.format = DatasetFormat::NYURaw;
  Sequence e = open_dataset(exp.string(), fmt).at(0);
  EXPECT_EQ(e.size(), 3u);
  EXPECT_FALSE(e.undistort);
  EXPECT_NEAR(e.K(1, 2), 253.736166, 1e-6);
  write_text(root / "INDEX.txt", index + "r-1294439284.0-1.ppm\n");
  expect_error([&] { open_dataset(root.string()); }, {"r-1294439284.0-1.ppm", "INDEX.txt"});
}

TEST(Readers, NYULabelledTestSetPngAndNpyDepth) {
  TempDir t("nyu_lab");
  const fs::path root = t / "nyu_test";
  for (int i = 0; i < 3; ++i) {
    char n[32];
    std::snprintf(n, sizeof(n), "%05d", i);
    write_image(root / "rgb" / (std::string(n) + ".png"), 64, 48, i);
    write_depth16(root / "depth" / (std::string(n) + ".png"), 64, 48, static_cast<uint16_t>(2000 + i));
  }
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::NYULabelled);
  // NYU's intrinsics are for 640x480: a fixture of another size needs its own.
  write_text(root / "intrinsics.txt", "50 50 32 24\n");
  Sequence s = open_dataset(root.string()).at(0);
  EXPECT_FALSE(s.temporal);
  EXPECT_FLOAT_EQ(s.load_depth(2).at<float>(1, 1), 2.002f);
  // Float depth in .npy (metres).
  fs::remove_all(root / "depth");
  fs::create_directories(root / "depth");
  for (int i = 0; i < 3; ++i) {
    std::vector<float> d(48 * 64, 1.25f + i);
    char n[32];
    std::snprintf(n, sizeof(n), "%05d.npy", i);
    save_npy((root / "depth" / n).string(), d, {48, 64});
  }
  s = open_dataset(root.string()).at(0);
  EXPECT_FLOAT_EQ(s.load_depth(1).at<float>(10, 10), 2.25f);
  // Triplets need a temporal sequence; target-only samples work.
  SampleOptions so;
  so.height = 32;
  so.width = 64;
  expect_error([&] { TripletDataset ds({s}, so); }, {"nyu_test", "temporal"});
  so.frame_ids = {0};
  so.load_depth = true;
  TripletDataset ds({s}, so);
  EXPECT_EQ(ds.size(), 3u);
  EXPECT_FALSE(ds.get(0, 1).depth_gt.data.empty());
  fs::remove(root / "depth" / "00002.npy");
  expect_error([&] { open_dataset(root.string()); }, {"3 images", "2 depth maps"});
}

TEST(Readers, FolderWithIntrinsicsFile) {
  TempDir t("folder");
  const fs::path root = t / "frames";
  for (int i = 0; i < 12; ++i) write_image(root / ("img" + std::to_string(i) + ".jpg"), 48, 32, i);
  expect_error([&] { open_dataset(root.string()); }, {"12 images", "intrinsics"});
  write_text(root / "intrinsics.txt", "40 41 24 16\n");
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::Folder);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 12u);
  EXPECT_EQ(s.frames[2].name, "img2.jpg");  // natural order: img2 before img10
  EXPECT_EQ(s.frames[10].name, "img10.jpg");
  EXPECT_DOUBLE_EQ(s.K(1, 1), 41);
  write_text(root / "intrinsics.txt", "40 0 24\n0 41 16\n0 0 1\n");
  EXPECT_DOUBLE_EQ(open_dataset(root.string()).at(0).K(0, 2), 24);
  write_text(root / "intrinsics.txt", "640 480 40 41 24 16\n");
  expect_error([&] { open_dataset(root.string()); }, {"intrinsics.txt", "640x480", "48x32"});
  write_text(root / "intrinsics.txt", "40 41 24\n");
  expect_error([&] { open_dataset(root.string()); }, {"intrinsics.txt", "3 numbers"});
  write_text(root / "intrinsics.txt", "400 410 240 160\n");
  expect_error([&] { open_dataset(root.string()); }, {"another resolution"});
}

TEST(Readers, VideoFile) {
  TempDir t("video");
  const fs::path v = t / "walk.avi";
  cv::VideoWriter w(v.string(), cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 10.0, cv::Size(64, 48));
  if (!w.isOpened()) GTEST_SKIP() << "OpenCV has no MJPEG writer here; the video reader is untested";
  for (int i = 0; i < 10; ++i) w.write(random_bgr(64, 48, i));
  w.release();
  expect_error([&] { open_dataset(v.string()); }, {"walk.avi", "intrinsics"});
  write_text(t / "walk.txt", "50 50 32 24\n");
  EXPECT_EQ(detect_format(v.string()), DatasetFormat::Video);
  Sequence s = open_dataset(v.string()).at(0);
  EXPECT_EQ(s.size(), 10u);
  EXPECT_EQ(s.width, 64);
  EXPECT_EQ(s.load_image(3).size(), cv::Size(64, 48));
  ReaderOptions o;
  o.video_step = 2;
  EXPECT_EQ(open_dataset(v.string(), o).at(0).size(), 5u);
  write_text(t / "notes.txt.bin", "x");
  expect_error([&] { open_dataset((t / "notes.txt.bin").string()); }, {"notes.txt.bin", "not a video"});
  write_text(t / "broken.mp4", "not a video");
  expect_error([&] { open_dataset((t / "broken.mp4").string()); }, {"broken.mp4"});
}

TEST(Readers, CommonErrorsNameThePath) {
  TempDir t("errors");
  expect_error([&] { open_dataset((t / "nope").string()); }, {"nope", "does not exist"});
  fs::create_directories(t / "empty");
  expect_error([&] { open_dataset((t / "empty").string()); }, {"empty"});
  write_text(t / "junk" / "readme.md", "hello");
  expect_error([&] { open_dataset((t / "junk").string()); }, {"junk", "no known dataset layout"});
  // A corrupt PNG (not even a header).
  const fs::path root = make_dvmvs(t);
  write_text(root / "images" / "00002.png", "garbage bytes");
  expect_error([&] { open_dataset(root.string()); }, {"00002.png", "corrupt"});
  // An empty file.
  write_text(root / "images" / "00002.png", "");
  expect_error([&] { open_dataset(root.string()); }, {"00002.png", "empty"});
  // Mixed sizes.
  write_image(root / "images" / "00002.png", 48, 32, 2);
  expect_error([&] { open_dataset(root.string()); }, {"mixed image sizes", "00002.png", "48x32", "40x32"});
  expect_error([&] { parse_format("kinect"); }, {"kinect", "tum"});
  EXPECT_EQ(parse_format("7scenes"), DatasetFormat::SevenScenes);
}

TEST(Readers, CollectionOfSequences) {
  TempDir t("collection");
  make_dvmvs(t, 4);
  const fs::path second = t / "scene_b";
  for (int i = 0; i < 3; ++i) write_image(second / ("f" + std::to_string(i) + ".png"), 40, 32, i);
  write_text(second / "K.txt", "30 31 20 16\n");
  auto seqs = open_dataset(t.path.string());
  ASSERT_EQ(seqs.size(), 2u);
  EXPECT_EQ(seqs[0].format, DatasetFormat::DeepVideoMVS);
  EXPECT_EQ(seqs[1].format, DatasetFormat::Folder);
}

TEST(Readers, ProbeImageSize) {
  TempDir t("probe");
  write_image(t / "a.png", 37, 19, 1);
  write_image(t / "b.jpg", 41, 23, 1);
  write_image(t / "c.ppm", 13, 7, 1);
  EXPECT_EQ(probe_image_size((t / "a.png").string()), cv::Size(37, 19));
  EXPECT_EQ(probe_image_size((t / "b.jpg").string()), cv::Size(41, 23));
  EXPECT_EQ(probe_image_size((t / "c.ppm").string()), cv::Size(13, 7));
  // Formats whose headers the probe does not parse are decoded, but only
  // those of the well-kept decoders: a BMP and a TIFF are, a DICOM-like file
  // (which makes GDCM abort the process) named .tif is refused by name.
  ASSERT_TRUE(cv::imwrite((t / "d.bmp").string(), random_bgr(11, 5, 2)));
  ASSERT_TRUE(cv::imwrite((t / "e.tif").string(), random_bgr(9, 4, 3)));
  EXPECT_EQ(probe_image_size((t / "d.bmp").string()), cv::Size(11, 5));
  EXPECT_EQ(probe_image_size((t / "e.tif").string()), cv::Size(9, 4));
  write_text(t / "f.tif", std::string(128, '\0') + "DICM" + std::string(64, '\x95'));
  expect_error([&] { probe_image_size((t / "f.tif").string()); },
               {"f.tif", "not a PNG, JPEG, PPM/PGM, BMP, TIFF or WebP file"});
  // A PGM header, which the probe parses, with DICOM's marker at byte 128:
  // OpenCV would still hand it to GDCM, so decoding it is refused.
  std::string pgm = "P5\n4 3\n255\n";
  pgm += std::string(128 - pgm.size(), '\x20') + "DICM";
  write_text(t / "g.pgm", pgm);
  EXPECT_EQ(probe_image_size((t / "g.pgm").string()), cv::Size(4, 3));
  Sequence dicom;
  dicom.width = 4, dicom.height = 3;
  dicom.frames.resize(1);
  dicom.frames[0].image_path = (t / "g.pgm").string();
  expect_error([&] { dicom.load_image(0); }, {"g.pgm", "not a PNG, JPEG, PPM/PGM, BMP, TIFF or WebP file"});
  EXPECT_TRUE(natural_less("frame-2.png", "frame-10.png"));
  EXPECT_FALSE(natural_less("frame-10.png", "frame-2.png"));
  EXPECT_TRUE(natural_less("a", "b"));
}

// ------------------------------------------------------------ real data

TEST(RealData, HololensDeepVideoMVS) {
  const fs::path root = shared_data_dir() / "hololens_dvmvs_000";
  if (!fs::is_directory(root)) GTEST_SKIP() << "shared data not found at " << root << " (set CLGRAPH_SHARED_DIR)";
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::DeepVideoMVS);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 40u);
  EXPECT_EQ(s.width, 540);
  EXPECT_EQ(s.height, 360);
  EXPECT_NEAR(s.K(0, 0), 495.5678, 1e-3);
  EXPECT_NEAR(s.K(1, 2), 169.1941, 1e-3);
  EXPECT_EQ(s.count_poses(), 40u);
  EXPECT_EQ(s.frames[0].name, "00003.png");
  // README: 55-78 % valid, about 0.3 to 7 m.
  for (size_t i : {0u, 20u, 39u}) {
    cv::Mat d = s.load_depth(i);
    const double valid = cv::countNonZero(d) / static_cast<double>(d.total());
    double mn, mx;
    cv::minMaxLoc(d, &mn, &mx, nullptr, nullptr, d > 0);
    EXPECT_GT(valid, 0.5);
    EXPECT_LT(valid, 0.85);
    EXPECT_GT(mn, 0.2);
    EXPECT_LT(mx, 8.0);
  }
  // README: inter-frame motion averages 9 cm (max 16) and 2.5 degrees (max 5.5).
  double tr = 0, rotsum = 0;
  for (size_t i = 0; i + 1 < s.size(); ++i) {
    const Eigen::Matrix4d rel = s.frames[i].cam_to_world.inverse() * s.frames[i + 1].cam_to_world;
    tr += rel.topRightCorner<3, 1>().norm();
    rotsum += rotation_angle_deg(rel.topLeftCorner<3, 3>());
  }
  EXPECT_NEAR(tr / 39.0, 0.09, 0.02);
  EXPECT_NEAR(rotsum / 39.0, 2.5, 0.5);
  // Training samples at 256x320 from the real frames.
  SampleOptions so;
  TripletDataset ds({s}, so);
  EXPECT_EQ(ds.size(), 38u);
  Sample smp = ds.get(5, 7);
  EXPECT_EQ(smp.color.at(-1)[0].w, 320);
  EXPECT_EQ(smp.color.at(1)[3].h, 32);
  const double cxn = 269.5029 / 540.0;
  EXPECT_NEAR(smp.K[0](0, 2), (smp.flipped ? 1.0 - cxn : cxn) * 320, 1e-3);
}

TEST(RealData, SevenScenesTsdfFusion) {
  const fs::path root = shared_data_dir() / "7scenes_tsdf_fusion";
  if (!fs::is_directory(root)) GTEST_SKIP() << "shared data not found at " << root << " (set CLGRAPH_SHARED_DIR)";
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::SevenScenes);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 800u);
  EXPECT_EQ(s.width, 640);
  EXPECT_EQ(s.height, 480);
  EXPECT_DOUBLE_EQ(s.K(0, 0), 585.0);
  EXPECT_DOUBLE_EQ(s.K(1, 2), 240.0);
  EXPECT_EQ(s.count_poses(), 800u);
  EXPECT_EQ(s.frames[799].name, "frame-000799");
  // README: about 7 mm a frame at 30 fps, at most 3.6 cm.
  double tr = 0, most = 0;
  for (size_t i = 0; i + 1 < s.size(); ++i) {
    const double d = (s.frames[i + 1].cam_to_world.block<3, 1>(0, 3) - s.frames[i].cam_to_world.block<3, 1>(0, 3)).norm();
    tr += d;
    most = std::max(most, d);
  }
  EXPECT_NEAR(tr / 799.0, 0.007, 0.003);
  EXPECT_LT(most, 0.04);
  cv::Mat d = s.load_depth(400);
  double mn, mx;
  cv::minMaxLoc(d, &mn, &mx, nullptr, nullptr, d > 0);
  EXPECT_GT(mn, 0.2);
  EXPECT_LT(mx, 8.0);
  EXPECT_GT(cv::countNonZero(d), static_cast<int>(d.total() / 2));
}

TEST(RealData, TumLongOfficeHousehold) {
  const fs::path root = shared_data_dir() / "tum_fr3_long_office_household";
  if (!fs::is_directory(root)) GTEST_SKIP() << "shared data not found at " << root << " (set CLGRAPH_SHARED_DIR)";
  EXPECT_EQ(detect_format(root.string()), DatasetFormat::TUM);
  Sequence s = open_dataset(root.string()).at(0);
  ASSERT_EQ(s.size(), 17u);
  EXPECT_EQ(s.width, 640);
  EXPECT_DOUBLE_EQ(s.K(1, 1), 539.2);
  // README: the first frame is 67 ms before the first GT pose.
  EXPECT_FALSE(s.frames[0].has_pose);
  EXPECT_EQ(s.count_poses(), 16u);
  ReaderOptions wide;
  wide.max_time_diff = 0.07;
  Sequence w = open_dataset(root.string(), wide).at(0);
  EXPECT_EQ(w.count_poses(), 17u);
  ASSERT_TRUE(s.has_depth(0));
  EXPECT_FALSE(s.has_depth(1));
  cv::Mat d = s.load_depth(0);
  double mn, mx;
  cv::minMaxLoc(d, &mn, &mx, nullptr, nullptr, d > 0);
  EXPECT_GT(mn, 0.3);
  EXPECT_LT(mx, 10.0);
  EXPECT_GT(cv::countNonZero(d), static_cast<int>(d.total() / 2));
  // Pose metrics on the real trajectory: a similarity-transformed copy of the
  // GT aligns back exactly, and the snippet ATE of GT against itself is 0.
  std::vector<Eigen::Matrix4d> gt, pred;
  Eigen::Matrix4d S = Eigen::Matrix4d::Identity();
  S.topLeftCorner<3, 3>() = Eigen::AngleAxisd(0.7, Eigen::Vector3d(0.3, 1, 0.2).normalized()).toRotationMatrix();
  S.topRightCorner<3, 1>() = Eigen::Vector3d(1, -2, 0.5);
  for (const Frame& f : w.frames) {
    gt.push_back(f.cam_to_world);
    Eigen::Matrix4d P = S * f.cam_to_world;
    P.topRightCorner<3, 1>() *= 0.4;
    pred.push_back(P);
  }
  EXPECT_NEAR(ate(pred, gt).rmse, 0.0, 1e-6);
  EXPECT_NEAR(snippet_ate(gt_local_poses(gt), gt).mean, 0.0, 1e-9);
  const RpeResult r = rpe(gt, gt);
  EXPECT_NEAR(r.trans_rmse, 0.0, 1e-9);
}

// ------------------------------------------------------------ augmentation

TEST(Augment, ColorJitterFormulas) {
  cv::Mat px(1, 1, CV_32FC3, cv::Scalar(0.5, 0.2, 0.95));
  adjust_brightness(px, 1.1);
  EXPECT_NEAR(px.at<cv::Vec3f>(0, 0)[0], 0.55, 1e-6);
  EXPECT_NEAR(px.at<cv::Vec3f>(0, 0)[2], 1.0, 1e-6);  // clamped
  // Contrast blends with the mean grey level of the whole image.
  cv::Mat two(1, 2, CV_32FC3);
  two.at<cv::Vec3f>(0, 0) = {1, 1, 1};
  two.at<cv::Vec3f>(0, 1) = {0, 0, 0};
  adjust_contrast(two, 0.5);  // mean grey = 0.5 * (0.2989 + 0.587 + 0.114)
  const float mean = 0.5f * (0.2989f + 0.587f + 0.114f);
  EXPECT_NEAR(two.at<cv::Vec3f>(0, 0)[0], 0.5 + 0.5 * mean, 1e-6);
  EXPECT_NEAR(two.at<cv::Vec3f>(0, 1)[1], 0.5 * mean, 1e-6);
  cv::Mat sat(1, 1, CV_32FC3, cv::Scalar(1, 0, 0));
  adjust_saturation(sat, 0.0);  // fully grey: 0.2989
  EXPECT_NEAR(sat.at<cv::Vec3f>(0, 0)[1], 0.2989, 1e-6);
  cv::Mat hue(1, 2, CV_32FC3);
  hue.at<cv::Vec3f>(0, 0) = {1, 0, 0};
  hue.at<cv::Vec3f>(0, 1) = {0.25, 0.25, 0.25};
  cv::Mat h1 = hue.clone();
  adjust_hue(h1, 1.0 / 3.0);  // red -> green; grey unchanged
  EXPECT_NEAR(h1.at<cv::Vec3f>(0, 0)[1], 1.0, 1e-5);
  EXPECT_NEAR(h1.at<cv::Vec3f>(0, 0)[0], 0.0, 1e-5);
  EXPECT_NEAR(h1.at<cv::Vec3f>(0, 1)[2], 0.25, 1e-6);
  cv::Mat h2 = hue.clone();
  adjust_hue(h2, -0.1);  // h = 0.9: sector 5, f = 0.4 -> (v, p, q) = (1, 0, 0.6)
  EXPECT_NEAR(h2.at<cv::Vec3f>(0, 0)[0], 1.0, 1e-5);
  EXPECT_NEAR(h2.at<cv::Vec3f>(0, 0)[1], 0.0, 1e-5);
  EXPECT_NEAR(h2.at<cv::Vec3f>(0, 0)[2], 0.6, 1e-5);
}

TEST(Augment, DrawsAreSeededAndInRange) {
  ColorJitterRanges r;
  int enabled = 0;
  for (uint64_t s = 0; s < 400; ++s) {
    Rng rng(s);
    ColorJitterParams p = draw_color_jitter(rng, r, 0.5);
    enabled += p.enabled;
    EXPECT_GE(p.brightness, 0.8);
    EXPECT_LT(p.brightness, 1.2);
    EXPECT_GE(p.hue, -0.1);
    EXPECT_LT(p.hue, 0.1);
    std::array<int, 4> o = p.order;
    std::sort(o.begin(), o.end());
    EXPECT_EQ(o, (std::array<int, 4>{0, 1, 2, 3}));
    Rng again(s);
    ColorJitterParams q = draw_color_jitter(again, r, 0.5);
    EXPECT_EQ(p.order, q.order);
    EXPECT_EQ(p.contrast, q.contrast);
  }
  EXPECT_GT(enabled, 150);
  EXPECT_LT(enabled, 250);
}

TEST(Augment, LanczosMatchesPilOnSimpleSignals) {
  cv::Mat c(30, 40, CV_32FC3, cv::Scalar(0.3, 0.6, 0.9));
  cv::Mat r = resize_image(c, cv::Size(20, 15), ResizeMethod::Lanczos);
  EXPECT_NEAR(r.at<cv::Vec3f>(7, 9)[1], 0.6, 1e-6);  // weights sum to 1
  // A 2x downscale of a step: PIL's antialiased filter spreads it over the
  // support (6 input pixels each side), symmetric about the edge.
  cv::Mat step(1, 40, CV_32FC1);
  for (int x = 0; x < 40; ++x) step.at<float>(0, x) = x < 20 ? 0.0f : 1.0f;
  cv::Mat s2 = resize_image(step, cv::Size(20, 1), ResizeMethod::Lanczos);
  EXPECT_NEAR(s2.at<float>(0, 9) + s2.at<float>(0, 10), 1.0, 1e-5);
  EXPECT_LT(s2.at<float>(0, 9), 0.5);
  EXPECT_NEAR(s2.at<float>(0, 0), 0.0, 1e-6);
  EXPECT_NEAR(s2.at<float>(0, 19), 1.0, 1e-6);
  EXPECT_EQ(parse_resize_method("area"), ResizeMethod::Area);
  EXPECT_THROW(parse_resize_method("bicubic"), std::invalid_argument);
}

TEST(Samples, PyramidIntrinsicsAndSharedJitter) {
  Sequence s = small_synthetic();
  SampleOptions so;
  so.height = 64;
  so.width = 96;
  so.color_aug_prob = 1.0;
  so.flip_prob = 0.0;
  TripletDataset ds({s}, so);
  EXPECT_EQ(ds.size(), 6u);  // frames 1..6 have both neighbours
  Sample a = ds.get(2, 11);
  ASSERT_TRUE(a.jitter.enabled);
  EXPECT_EQ(a.frame, 3u);
  for (int fid : {0, -1, 1})
    for (int sc = 0; sc < 4; ++sc) {
      const Image& col = a.color.at(fid)[static_cast<size_t>(sc)];
      EXPECT_EQ(col.h, 64 >> sc);
      EXPECT_EQ(col.w, 96 >> sc);
      // color_aug is color after THE sample's one draw, at every frame and scale.
      cv::Mat m = chw_to_mat(col);
      apply_color_jitter(m, a.jitter);
      Image expect;
      expect.c = 3, expect.h = col.h, expect.w = col.w;
      expect.data.assign(col.data.size(), 0);
      for (int y = 0; y < col.h; ++y)
        for (int x = 0; x < col.w; ++x)
          for (int c = 0; c < 3; ++c) expect.data[static_cast<size_t>((c * col.h + y) * col.w + x)] = m.at<cv::Vec3f>(y, x)[c];
      EXPECT_LT(max_diff(a.color_aug.at(fid)[static_cast<size_t>(sc)], expect), 1e-6) << fid << " " << sc;
      EXPECT_GT(max_diff(a.color_aug.at(fid)[static_cast<size_t>(sc)], col), 1e-3);
    }
  // Cascade: scale 1 is the area resize of scale 0.
  cv::Mat s1 = resize_image(chw_to_mat(a.color.at(0)[0]), cv::Size(48, 32), ResizeMethod::Area);
  EXPECT_NEAR(s1.at<cv::Vec3f>(5, 7)[1], a.color.at(0)[1].at(1, 5, 7), 1e-6);
  // Frame -1 is the previous frame of the sequence.
  cv::Mat prev;
  s.load_image(2).convertTo(prev, CV_32FC3, 1.0 / 255);
  cv::Mat p0 = resize_image(prev, cv::Size(96, 64), ResizeMethod::Area);
  EXPECT_NEAR(p0.at<cv::Vec3f>(10, 20)[2], a.color.at(-1)[0].at(2, 10, 20), 1e-6);
  // K_s from the normalised K (spec 1.1); inv_K its inverse.
  const double fxn = s.K(0, 0) / s.width, cyn = s.K(1, 2) / s.height;
  for (int sc = 0; sc < 4; ++sc) {
    EXPECT_NEAR(a.K[static_cast<size_t>(sc)](0, 0), fxn * (96 >> sc), 1e-4);
    EXPECT_NEAR(a.K[static_cast<size_t>(sc)](1, 2), cyn * (64 >> sc), 1e-4);
    EXPECT_TRUE((a.K[static_cast<size_t>(sc)] * a.inv_K[static_cast<size_t>(sc)]).isApprox(Eigen::Matrix4f::Identity(), 1e-5));
  }
  // Different samples get different draws.
  Sample b = ds.get(2, 12);
  EXPECT_TRUE(b.jitter.brightness != a.jitter.brightness || b.jitter.hue != a.jitter.hue);
}

TEST(Samples, FlipMirrorsEveryFrameAndFixesCx) {
  Sequence s = small_synthetic();
  s.K(0, 2) = 41.0;  // off-centre principal point (cx_norm 0.41)
  SampleOptions so;
  so.height = 64;
  so.width = 96;
  so.color_aug_prob = 0.0;
  so.flip_prob = 1.0;
  TripletDataset flip({s}, so);
  so.flip_prob = 0.0;
  TripletDataset keep({s}, so);
  Sample f = flip.get(1, 5), k = keep.get(1, 5);
  ASSERT_TRUE(f.flipped);
  ASSERT_FALSE(k.flipped);
  for (int fid : {0, -1, 1}) {
    const Image &a = f.color.at(fid)[0], &b = k.color.at(fid)[0];
    for (int y = 0; y < a.h; y += 7)
      for (int x = 0; x < a.w; x += 5) EXPECT_NEAR(a.at(0, y, x), b.at(0, y, a.w - 1 - x), 1e-5);
  }
  EXPECT_NEAR(f.K[0](0, 2), (1.0 - 0.41) * 96, 1e-4);
  EXPECT_NEAR(k.K[0](0, 2), 0.41 * 96, 1e-4);
  EXPECT_NEAR(f.K[2](0, 2), (1.0 - 0.41) * 24, 1e-4);
  // The poses of the mirrored images: F T F.
  ASSERT_TRUE(f.has_pose);
  EXPECT_NEAR(f.cam_to_world.at(0)(0, 3), -k.cam_to_world.at(0)(0, 3), 1e-12);
  EXPECT_NEAR(f.cam_to_world.at(0)(1, 3), k.cam_to_world.at(0)(1, 3), 1e-12);
  // [DECISION] alternative: the exact mirror of pixel coordinates.
  so.flip_prob = 1.0;
  so.flip_cx = FlipCx::PixelExact;
  TripletDataset exact({s}, so);
  EXPECT_NEAR(exact.get(1, 5).K[0](0, 2), 95 - 0.41 * 96, 1e-4);
}

TEST(Samples, DeterministicBySeedAndConfigErrors) {
  Sequence s = small_synthetic();
  SampleOptions so;
  so.height = 64;
  so.width = 96;
  so.stride = 2;
  TripletDataset ds({s}, so);
  EXPECT_EQ(ds.size(), 4u);  // frames 2..5
  Sample a = ds.get(3, 99), b = ds.get(3, 99);
  EXPECT_EQ(a.flipped, b.flipped);
  EXPECT_EQ(max_diff(a.color_aug.at(1)[2], b.color_aug.at(1)[2]), 0.0);
  EXPECT_EQ(a.frame, 5u);
  int flips = 0;
  for (uint64_t seed = 0; seed < 40; ++seed) flips += ds.get(0, seed).flipped;
  EXPECT_GT(flips, 8);
  EXPECT_LT(flips, 32);
  so.height = 60;
  expect_error([&] { TripletDataset bad({s}, so); }, {"60x96", "multiples of 32"});
  so.height = 64;
  // Frames -1, 0, +1 at stride 5 span 11 frames; the 8 there fit stride 3.
  so.stride = 5;
  expect_error([&] { TripletDataset bad({s}, so); },
               {"no training samples", "needs 11 frames at frame stride 5", "has 8 frames", "at most 3"});
  so.stride = 3;
  EXPECT_EQ(TripletDataset({s}, so).size(), 2u);  // frames 3 and 4
  so.stride = 4;
  expect_error([&] { TripletDataset bad({s}, so); }, {"needs 9 frames at frame stride 4", "at most 3"});
}

// One stride per sequence: each sequence's samples reach its own neighbours,
// the poses with them; a count of strides that fits neither one for all
// nor one per sequence names the sequences.
TEST(Samples, EachSequenceTakesItsOwnFrameStride) {
  Sequence a = small_synthetic(), b = small_synthetic(12);
  b.name = "second";
  SampleOptions so;
  so.height = 64;
  so.width = 96;
  so.augment = false;  // no mirrored poses
  so.stride = FrameStrides({3, 1});
  TripletDataset ds({a, b}, so);
  EXPECT_EQ(ds.size(), 2u + 10u);  // a: frames 3 and 4 of 8; b: frames 1..10 of 12
  Sample first = ds.get(0, 1), last = ds.get(ds.size() - 1, 1);
  EXPECT_EQ(first.sequence, 0u);
  EXPECT_EQ(first.frame, 3u);
  EXPECT_EQ(last.sequence, 1u);
  EXPECT_EQ(last.frame, 10u);
  ASSERT_TRUE(first.has_pose && last.has_pose);
  auto expect_pose = [](const Sample& x, const Sequence& q, int fid, size_t frame) {
    EXPECT_LE((x.cam_to_world.at(fid) - q.frames[frame].cam_to_world).cwiseAbs().maxCoeff(), 1e-12)
        << "frame " << fid;
  };
  expect_pose(first, a, -1, 0);
  expect_pose(first, a, 1, 6);
  expect_pose(last, b, -1, 9);
  expect_pose(last, b, 1, 11);
  so.stride = FrameStrides({3, 1, 2});
  expect_error([&] { TripletDataset bad({a, b}, so); },
               {"--frame-stride 3,1,2", "3 strides for 2 sequences", "second", "one per sequence"});
  EXPECT_EQ(FrameStrides::parse("5,1", "--frame-stride").values, (std::vector<int>{5, 1}));
  EXPECT_EQ(FrameStrides::parse("4", "--frame-stride").str(), "4");
  for (const char* bad : {"", "0", "5,", "a", "101", "2,,3"})
    expect_error([&] { FrameStrides::parse(bad, "--frame-stride"); },
                 {"--frame-stride", "one per sequence", std::string("got '") + bad + "'"});
  nlohmann::json one = FrameStrides(2), two = FrameStrides({5, 1});
  EXPECT_EQ(one.dump(), "2");
  EXPECT_EQ(two.dump(), "[5,1]");
  EXPECT_EQ(two.get<FrameStrides>().values, (std::vector<int>{5, 1}));
  EXPECT_EQ(one.get<FrameStrides>().values, (std::vector<int>{2}));
}

// ------------------------------------------------------------ loader

TEST(Loader, OrderAndDataIndependentOfThreads) {
  auto ds = std::make_shared<TripletDataset>(std::vector<Sequence>{small_synthetic(16)}, [] {
    SampleOptions so;
    so.height = 32;
    so.width = 64;
    return so;
  }());
  LoaderOptions lo;
  lo.batch_size = 4;
  lo.seed = 42;
  lo.workers = 0;
  DataLoader serial(ds, lo);
  lo.workers = 3;
  lo.prefetch = 2;
  DataLoader threaded(ds, lo);
  EXPECT_EQ(serial.batches_per_epoch(), 3u);  // 14 samples, drop_last
  EXPECT_NE(serial.epoch_order(0), serial.epoch_order(1));
  for (int epoch = 0; epoch < 2; ++epoch) {
    serial.start_epoch(epoch);
    threaded.start_epoch(epoch);
    int n = 0;
    while (auto a = serial.next()) {
      auto b = threaded.next();
      ASSERT_TRUE(b.has_value());
      EXPECT_EQ(a->indices, b->indices);
      EXPECT_EQ(a->flipped, b->flipped);
      EXPECT_EQ(a->color_aug.at({-1, 1}), b->color_aug.at({-1, 1}));
      EXPECT_EQ(a->K[0], b->K[0]);
      EXPECT_EQ(a->n, 4);
      EXPECT_EQ(a->color.at({0, 0}).size(), 4u * 3 * 32 * 64);
      EXPECT_EQ(a->K[3].size(), 4u * 16);
      ++n;
    }
    EXPECT_FALSE(threaded.next().has_value());
    EXPECT_EQ(n, 3);
  }
}

TEST(Loader, CorruptFrameIsReportedAndSkipped) {
  TempDir t("loader_corrupt");
  const fs::path root = t / "frames";
  for (int i = 0; i < 10; ++i) write_image(root / ("f" + std::to_string(i) + ".png"), 64, 32, i);
  write_text(root / "K.txt", "50 50 32 16\n");
  // Truncate one PNG after its header: the size check at open passes, decoding fails.
  {
    const fs::path bad = root / "f4.png";
    std::string bytes;
    {
      std::ifstream in(bad, std::ios::binary);
      bytes.assign(std::istreambuf_iterator<char>(in), {});
    }
    std::ofstream(bad, std::ios::binary | std::ios::trunc).write(bytes.data(), 60);
  }
  Sequence s = open_dataset(root.string()).at(0);
  EXPECT_THROW(s.load_image(4), FrameError);
  try {
    s.load_image(4);
  } catch (const FrameError& e) {
    EXPECT_NE(std::string(e.what()).find("f4.png"), std::string::npos);
    EXPECT_EQ(e.path(), (root / "f4.png").string());
  }
  SampleOptions so;
  so.height = 32;
  so.width = 64;
  auto ds = std::make_shared<TripletDataset>(std::vector<Sequence>{s}, so);
  std::vector<std::string> reports;
  std::mutex mu;
  LoaderOptions lo;
  lo.batch_size = 2;
  lo.workers = 2;
  lo.on_skip = [&](const std::string& m) {
    std::lock_guard<std::mutex> lk(mu);
    reports.push_back(m);
  };
  DataLoader loader(ds, lo);
  loader.start_epoch(0);
  size_t batches = 0;
  while (auto b = loader.next()) {
    ++batches;
    for (size_t idx : b->indices) {
      // Samples 2, 3, 4 (frames 3, 4, 5 as target) need f4.png.
      EXPECT_TRUE(idx < 2 || idx > 4) << idx;
    }
  }
  EXPECT_EQ(batches, loader.batches_per_epoch());
  ASSERT_EQ(reports.size(), 1u);
  EXPECT_NE(reports[0].find("f4.png"), std::string::npos);
  EXPECT_EQ(loader.skipped_files().size(), 1u);
}

TEST(Loader, KeepsAheadOfTheConsumer) {
  // Measurement at the training size on the embedded scene: the time the
  // consumer waits per batch once the queue is primed.
  SyntheticOptions o;
  o.frames = 30;
  auto ds = std::make_shared<TripletDataset>(std::vector<Sequence>{make_synthetic_sequence(o)}, SampleOptions{});
  LoaderOptions lo;
  lo.batch_size = 12;
  lo.workers = 2;
  DataLoader loader(ds, lo);
  loader.start_epoch(0);
  const auto t0 = std::chrono::steady_clock::now();
  size_t n = 0;
  while (auto b = loader.next()) {
    EXPECT_EQ(b->color_aug.at({1, 0}).size(), 12u * 3 * 256 * 320);
    ++n;
  }
  const double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("[loader] %zu batches of 12 at 256x320 (3 frames x 4 scales, color + color_aug): %.3f s per batch, "
              "%.1f samples/s with 2 workers\n",
              n, sec / n, 12.0 * n / sec);
  EXPECT_EQ(n, 2u);
}
