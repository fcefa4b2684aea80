#pragma once
// Writers for evaluation outputs: float32 .npy arrays, 16-bit depth PNGs,
// colour-mapped disparity PNGs (Monodepth2's visualisation) and PLY point clouds.
#include <Eigen/Core>
#include <cstdint>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace clg::data {

// An image in the format its extension names (.png, .jpg), written
// atomically (runtime/atomic_file.h): a kill mid-write leaves the previous
// picture. Throws naming the file.
void write_image(const std::string& path, const cv::Mat& m);

// NumPy format v1.0: '<f4', C order. Throws std::runtime_error naming the file.
void save_npy(const std::string& path, const float* data, const std::vector<int64_t>& shape);
inline void save_npy(const std::string& path, const std::vector<float>& data, const std::vector<int64_t>& shape) {
  save_npy(path, data.data(), shape);
}

struct NpyArray {
  std::vector<int64_t> shape;
  std::vector<float> data;  // converted to float from '<f4' or '<f8'
  std::string descr;        // as stored, e.g. "<f4"
};
// Reads v1/v2/v3 files holding little-endian f4 or f8 in C order.
NpyArray load_npy(const std::string& path);
// The header dictionary text of a .npy file (for checks).
std::string read_npy_header(const std::string& path);

// Depth in metres -> uint16 PNG of round(depth * scale) (default mm). Invalid
// (<= 0 or non-finite) -> 0; values above 65535/scale are clamped.
void save_depth_png16(const std::string& path, const cv::Mat& depth_m, double scale = 1000.0);

// numpy.percentile with linear interpolation (q in [0, 100]) over finite values.
double percentile(std::vector<float> values, double q);
// Magma colormap (matplotlib) from a 33-entry table, x in [0, 1] (clamped) -> RGB in [0, 1].
cv::Vec3f magma(double x);
// Monodepth2's visualisation: vmin = min(disp), vmax = 95th percentile, magma.
// Returns CV_8UC3 in RGB order.
cv::Mat colormap_disparity(const cv::Mat& disp, double vmax_percentile = 95.0);
void save_colormapped_disparity(const std::string& path, const cv::Mat& disp, double vmax_percentile = 95.0);

// Binary little-endian PLY of the back-projected valid pixels (0 < z <= max_depth):
// x y z float (camera frame, or world when cam_to_world is given) and, when rgb
// (CV_8UC3 RGB, same size) is given, red green blue uchar. Returns the point count.
size_t save_ply(const std::string& path, const cv::Mat& depth_m, const Eigen::Matrix3d& K, const cv::Mat* rgb = nullptr,
                const Eigen::Matrix4d* cam_to_world = nullptr, double max_depth = 1e9);

}  // namespace clg::data
