#pragma once
// Dataset readers: every supported layout is read into the same Sequence of
// frames (image, optional metric GT depth, optional camera-to-world pose) with
// the intrinsics at the native resolution. Layouts and their detection are
// described in docs/datasets.md.
#include <Eigen/Core>
#include <cstdint>
#include <memory>
#include <opencv2/core.hpp>
#include <stdexcept>
#include <string>
#include <vector>

namespace clg::data {

// Every reader error: the message names the file and what was expected.
class DatasetError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// A single frame that cannot be decoded while loading. The loader reports it
// and substitutes another sample instead of stopping the run.
class FrameError : public DatasetError {
 public:
  FrameError(const std::string& path, const std::string& what) : DatasetError(what), path_(path) {}
  const std::string& path() const { return path_; }

 private:
  std::string path_;
};

enum class DatasetFormat {
  Auto,
  DeepVideoMVS,
  TUM,
  SevenScenes,
  ScanNet,
  EuRoC,
  NYURaw,       // NYUv2 raw video (toolbox r-*.ppm / d-*.pgm, or an exported image folder)
  NYULabelled,  // NYUv2 labelled test set exported as rgb/ + depth/
  Folder,
  Video,
  Synthetic,
};

std::string format_name(DatasetFormat f);
// Accepts the names printed by format_name (e.g. "tum", "7scenes", "nyu_raw");
// an unknown name throws DatasetError listing the valid ones.
DatasetFormat parse_format(const std::string& name);

struct Frame {
  std::string name;
  std::string image_path;  // empty when the image lives in memory
  cv::Mat image;           // in-memory CV_8UC3 RGB (video, synthetic)
  std::string depth_path;  // empty and depth empty: no GT depth for this frame
  cv::Mat depth;           // in-memory CV_32F metres, 0 = invalid
  bool has_pose = false;
  Eigen::Matrix4d cam_to_world = Eigen::Matrix4d::Identity();
  double timestamp = 0.0;  // seconds, where the layout has one
};

struct SyntheticOptions {
  int frames = 90;
  int height = 256;
  int width = 320;
  uint64_t seed = 1;  // the room
  int walk = 0;       // which walk through it: 0 trains, 1 and up are other walks (held-out frames)
  int supersample = 1;  // rays per pixel per axis; 2 also anti-aliases edges (4x the time). Textures are prefiltered either way
  int threads = 2;
};

struct ReaderOptions {
  DatasetFormat format = DatasetFormat::Auto;
  // Folder / video / NYU exports: an intrinsics file instead of the one found
  // next to the data ("fx fy cx cy", "W H fx fy cx cy", a 3x3 or a 4x4).
  std::string intrinsics_path;
  // Undistort where the layout's camera has distortion (EuRoC cam0, TUM fr1/fr2,
  // NYUv2 raw .ppm). Exported NYU image folders are assumed undistorted unless
  // undistort_exported is set.
  bool undistort = true;
  bool undistort_exported = false;
  // Pixels cut from every side after undistortion (P2Net/IndoorDepth use 16 on
  // NYUv2 to drop the undistortion border); cx and cy are shifted accordingly.
  int crop_border = 0;
  // Timestamp association tolerance (TUM depth and poses, EuRoC poses), seconds.
  double max_time_diff = 0.02;
  // 7-Scenes: "train", "test" (TrainSplit.txt / TestSplit.txt) or "" for all sequences.
  std::string split;
  // Video: keep every video_step-th frame; max_frames > 0 limits any sequence.
  int video_step = 1;
  int max_frames = 0;
  SyntheticOptions synthetic;
};

// Decoded-on-demand undistortion (shared by all frames of a sequence).
struct Undistortion {
  cv::Mat map1, map2;
};

struct Sequence {
  std::string name;
  std::string root;
  DatasetFormat format = DatasetFormat::Auto;
  bool temporal = true;  // false: unordered single images (labelled sets); no triplets
  int width = 0, height = 0;  // size of load_image(), after undistortion and crop
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();  // at width x height
  std::vector<Frame> frames;

  // Depth stored at another resolution/intrinsics (ScanNet's 640x480 depth
  // camera); load_depth() resamples it into the colour camera.
  bool depth_other_camera = false;
  Eigen::Matrix3d K_depth = Eigen::Matrix3d::Identity();
  int depth_width = 0, depth_height = 0;
  double depth_scale = 1000.0;        // uint16 value / depth_scale = metres
  uint16_t depth_invalid_value = 0;   // besides 0 (7-Scenes: 65535)
  bool depth_registered = true;       // false: depth is from another, unregistered camera (7-Scenes)

  std::shared_ptr<Undistortion> undistort;  // null: images used as stored
  int crop = 0;                             // border cut after undistortion

  size_t size() const { return frames.size(); }
  // CV_8UC3 RGB at width x height. Throws FrameError naming the file when it
  // cannot be decoded or has the wrong size.
  cv::Mat load_image(size_t i) const;
  bool has_depth(size_t i) const;
  // CV_32F metres at width x height, 0 where invalid.
  cv::Mat load_depth(size_t i) const;
  size_t count_poses() const;
};

// Figures out the layout of `path`; throws DatasetError saying what was looked for.
DatasetFormat detect_format(const std::string& path);

// Opens a dataset. Most layouts give one sequence; 7-Scenes scenes, and a
// folder whose sub-folders are datasets, give one per sub-sequence. The
// special path "synthetic" gives the embedded procedurally rendered room.
std::vector<Sequence> open_dataset(const std::string& path, const ReaderOptions& opts = {});

// ---- helpers shared by the readers (exposed for tests) ----

// cv::imread of a PNG, JPEG, PPM/PGM, BMP, TIFF or WebP file: any other
// content (a DICOM marker too), and OpenCV's own errors (a size over its limits, a decoder's
// assertion), throw FrameError naming the file; an empty Mat where OpenCV
// cannot decode it.
cv::Mat read_image(const std::string& path, int flags);
// Image size from the file header (PNG, JPEG, PPM/PGM) without decoding; other
// formats are decoded. Throws DatasetError naming the file when it is not a
// readable image.
cv::Size probe_image_size(const std::string& path);
// Intrinsics from a text file: 4 numbers (fx fy cx cy), 6 (W H fx fy cx cy),
// 9 (3x3), 12 (3x4) or 16 (4x4). `size` gets W x H when the file has them.
Eigen::Matrix3d read_intrinsics_file(const std::string& path, cv::Size* size = nullptr);
// Depth resampled (nearest) from one pinhole camera into another with the
// same centre and orientation: the z values are unchanged.
cv::Mat resample_depth(const cv::Mat& depth, const Eigen::Matrix3d& K_from, const Eigen::Matrix3d& K_to,
                       cv::Size to_size);
// Sorts file names with digit runs compared as numbers ("frame-2" < "frame-10").
bool natural_less(const std::string& a, const std::string& b);

}  // namespace clg::data
