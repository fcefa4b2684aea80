#include "train/eval_io.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>
#include <stdexcept>

#include "runtime/atomic_file.h"

namespace clg::data {

namespace {

[[noreturn]] void io_fail(const std::string& msg) { throw std::runtime_error(msg); }

}  // namespace

void write_image(const std::string& path, const cv::Mat& m) {
  const std::string ext = std::filesystem::path(path).extension().string();
  std::vector<unsigned char> bytes;
  bool ok = false;
  try {
    ok = !ext.empty() && cv::imencode(ext, m, bytes);
  } catch (const cv::Exception& e) {
    io_fail("cannot write '" + path + "': " + e.what());
  }
  if (!ok) io_fail("cannot write '" + path + "' (unsupported extension '" + ext + "'?)");
  write_file_atomically(path, std::string_view(reinterpret_cast<const char*>(bytes.data()), bytes.size()));
}

void save_npy(const std::string& path, const float* data, const std::vector<int64_t>& shape) {
  int64_t n = 1;
  std::string s = "(";
  for (size_t i = 0; i < shape.size(); ++i) {
    if (shape[i] < 0) io_fail("save_npy '" + path + "': negative dimension in the shape");
    n *= shape[i];
    s += std::to_string(shape[i]);
    if (shape.size() == 1 || i + 1 < shape.size()) s += ",";
    if (i + 1 < shape.size()) s += " ";
  }
  s += ")";
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': " + s + ", }";
  // The data must start on a 64-byte boundary (NEP 1 / numpy >= 1.9 writes 64).
  const size_t preamble = 10;
  size_t total = preamble + header.size() + 1;
  header.append((64 - total % 64) % 64, ' ');
  header.push_back('\n');
  if (header.size() > 65535) io_fail("save_npy '" + path + "': shape too long for a v1.0 header");
  std::ofstream f(path, std::ios::binary);
  if (!f) io_fail("cannot write '" + path + "'");
  const unsigned char magic[8] = {0x93, 'N', 'U', 'M', 'P', 'Y', 1, 0};
  f.write(reinterpret_cast<const char*>(magic), 8);
  const uint16_t hl = static_cast<uint16_t>(header.size());
  const unsigned char len[2] = {static_cast<unsigned char>(hl & 0xFF), static_cast<unsigned char>(hl >> 8)};
  f.write(reinterpret_cast<const char*>(len), 2);
  f.write(header.data(), static_cast<std::streamsize>(header.size()));
  // x86/ARM hosts are little-endian, which '<f4' asks for.
  f.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(n * 4));
  if (!f) io_fail("error writing '" + path + "'");
}

// Bytes from the read position to the end of the file.
static uint64_t bytes_left(std::ifstream& f) {
  const std::streampos at = f.tellg();
  f.seekg(0, std::ios::end);
  const std::streampos end = f.tellg();
  f.seekg(at);
  return at < 0 || end < at ? 0 : static_cast<uint64_t>(end - at);
}

static std::string npy_header(std::ifstream& f, const std::string& path) {
  unsigned char pre[8];
  if (!f.read(reinterpret_cast<char*>(pre), 8) || pre[0] != 0x93 || std::memcmp(pre + 1, "NUMPY", 5) != 0)
    io_fail("'" + path + "' is not a .npy file (bad magic)");
  uint32_t hl = 0;
  if (pre[6] == 1) {
    unsigned char b[2];
    if (!f.read(reinterpret_cast<char*>(b), 2)) io_fail("'" + path + "': truncated .npy header");
    hl = b[0] | (uint32_t(b[1]) << 8);
  } else if (pre[6] == 2 || pre[6] == 3) {
    unsigned char b[4];
    if (!f.read(reinterpret_cast<char*>(b), 4)) io_fail("'" + path + "': truncated .npy header");
    hl = b[0] | (uint32_t(b[1]) << 8) | (uint32_t(b[2]) << 16) | (uint32_t(b[3]) << 24);
  } else {
    io_fail("'" + path + "': unsupported .npy version " + std::to_string(pre[6]));
  }
  // The length is checked against the file before anything is allocated:
  // a version 2 header may claim up to 4 GiB.
  if (hl > bytes_left(f)) io_fail("'" + path + "': truncated .npy header (it claims " + std::to_string(hl) + " bytes)");
  std::string h(hl, '\0');
  if (!f.read(h.data(), hl)) io_fail("'" + path + "': truncated .npy header");
  return h;
}

std::string read_npy_header(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) io_fail("cannot open '" + path + "'");
  return npy_header(f, path);
}

NpyArray load_npy(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) io_fail("cannot open '" + path + "'");
  const std::string h = npy_header(f, path);
  auto value_of = [&](const std::string& key) {
    size_t k = h.find("'" + key + "'");
    if (k == std::string::npos) io_fail("'" + path + "': .npy header lacks '" + key + "'");
    size_t c = h.find(':', k);
    return h.substr(c + 1);
  };
  NpyArray a;
  {
    std::string v = value_of("descr");
    size_t q1 = v.find('\''), q2 = v.find('\'', q1 + 1);
    a.descr = v.substr(q1 + 1, q2 - q1 - 1);
  }
  {
    std::string fo = value_of("fortran_order");
    if (fo.substr(0, fo.find(',')).find("True") != std::string::npos)
      io_fail("'" + path + "': Fortran-order arrays are not supported");
  }
  {
    std::string v = value_of("shape");
    size_t b = v.find('('), e = v.find(')');
    std::string inner = v.substr(b + 1, e - b - 1);
    std::replace(inner.begin(), inner.end(), ',', ' ');
    std::istringstream in(inner);
    int64_t d;
    while (in >> d) {
      if (d < 0) io_fail("'" + path + "': negative dimension " + std::to_string(d) + " in the shape");
      a.shape.push_back(d);
    }
  }
  // The values the shape asks for must be in the file, checked before the
  // allocation (a shape of (1000000, 1000000) in a 100-byte file).
  uint64_t n = 1;
  for (int64_t d : a.shape)
    if (__builtin_mul_overflow(n, static_cast<uint64_t>(d), &n)) io_fail("'" + path + "': the shape's size overflows");
  const uint64_t item = a.descr == "<f8" ? 8 : 4, have = bytes_left(f);
  if (n > have / item)
    io_fail("'" + path + "': truncated data (the shape holds " + std::to_string(n) + " values of " +
            std::to_string(item) + " bytes, the file " + std::to_string(have) + " bytes after the header)");
  const size_t count = static_cast<size_t>(n);
  if (a.descr == "<f4") {
    a.data.resize(count);
    f.read(reinterpret_cast<char*>(a.data.data()), static_cast<std::streamsize>(count * 4));
  } else if (a.descr == "<f8") {
    std::vector<double> tmp(count);
    f.read(reinterpret_cast<char*>(tmp.data()), static_cast<std::streamsize>(count * 8));
    a.data.assign(tmp.begin(), tmp.end());
  } else {
    io_fail("'" + path + "': dtype '" + a.descr + "' is not supported (expected '<f4' or '<f8')");
  }
  if (!f) io_fail("'" + path + "': truncated data (expected " + std::to_string(count) + " values)");
  return a;
}

void save_depth_png16(const std::string& path, const cv::Mat& depth_m, double scale) {
  if (depth_m.type() != CV_32F) io_fail("save_depth_png16 '" + path + "': depth must be CV_32F metres");
  cv::Mat out(depth_m.size(), CV_16U);
  for (int r = 0; r < depth_m.rows; ++r) {
    const float* s = depth_m.ptr<float>(r);
    uint16_t* o = out.ptr<uint16_t>(r);
    for (int c = 0; c < depth_m.cols; ++c) {
      const double v = s[c];
      o[c] = (std::isfinite(v) && v > 0) ? static_cast<uint16_t>(std::min(65535.0, std::round(v * scale))) : 0;
    }
  }
  write_image(path, out);
}

double percentile(std::vector<float> values, double q) {
  values.erase(std::remove_if(values.begin(), values.end(), [](float v) { return !std::isfinite(v); }), values.end());
  if (values.empty()) return 0.0;
  const double pos = q / 100.0 * static_cast<double>(values.size() - 1);
  const size_t lo = static_cast<size_t>(std::floor(pos));
  const size_t hi = std::min(lo + 1, values.size() - 1);
  // The lo-th smallest, then the next one up (the least of those above):
  // linear time, where a sort of a 640x480 map took 20-40 ms of every
  // image infer writes.
  std::nth_element(values.begin(), values.begin() + static_cast<std::ptrdiff_t>(lo), values.end());
  const float at_lo = values[lo];
  const float at_hi = hi == lo ? at_lo : *std::min_element(values.begin() + static_cast<std::ptrdiff_t>(hi), values.end());
  return at_lo + (static_cast<double>(at_hi) - at_lo) * (pos - static_cast<double>(lo));
}

// matplotlib's magma (CC0, BIDS/colormap), entries 0, 8, ..., 248 and 255 of its 256.
static const float kMagma[33][3] = {
    {0.001462f, 0.000466f, 0.013866f}, {0.013708f, 0.011771f, 0.068667f}, {0.039608f, 0.031090f, 0.133515f},
    {0.074257f, 0.052017f, 0.202660f}, {0.113094f, 0.065492f, 0.276784f}, {0.159018f, 0.068354f, 0.352688f},
    {0.211718f, 0.061992f, 0.418647f}, {0.265447f, 0.060237f, 0.461840f}, {0.316654f, 0.071690f, 0.485380f},
    {0.366012f, 0.090314f, 0.497960f}, {0.414709f, 0.110431f, 0.504662f}, {0.463508f, 0.129893f, 0.507652f},
    {0.512831f, 0.148179f, 0.507648f}, {0.562866f, 0.165368f, 0.504692f}, {0.613617f, 0.181811f, 0.498536f},
    {0.664915f, 0.198075f, 0.488836f}, {0.716387f, 0.214982f, 0.475290f}, {0.767398f, 0.233705f, 0.457755f},
    {0.816914f, 0.255895f, 0.436461f}, {0.863320f, 0.283729f, 0.412403f}, {0.904281f, 0.319610f, 0.388137f},
    {0.937221f, 0.364929f, 0.368567f}, {0.960949f, 0.418323f, 0.359630f}, {0.976690f, 0.476226f, 0.364466f},
    {0.986700f, 0.535582f, 0.382210f}, {0.992785f, 0.594891f, 0.410283f}, {0.996096f, 0.653659f, 0.446213f},
    {0.997325f, 0.711848f, 0.488154f}, {0.996898f, 0.769591f, 0.534892f}, {0.995131f, 0.827052f, 0.585701f},
    {0.992440f, 0.884330f, 0.640099f}, {0.989434f, 0.941470f, 0.697519f}, {0.987053f, 0.991438f, 0.749504f},
};

cv::Vec3f magma(double x) {
  if (!std::isfinite(x)) x = 0.0;
  x = std::clamp(x, 0.0, 1.0);
  const double p = x * 255.0;  // position among the 256 entries of the full map
  int i = std::min(31, static_cast<int>(p / 8.0));
  const double a = 8.0 * i, b = (i == 31) ? 255.0 : 8.0 * (i + 1);
  const double t = std::clamp((p - a) / (b - a), 0.0, 1.0);
  cv::Vec3f out;
  for (int c = 0; c < 3; ++c) out[c] = static_cast<float>(kMagma[i][c] + (kMagma[i + 1][c] - kMagma[i][c]) * t);
  return out;
}

cv::Mat colormap_disparity(const cv::Mat& disp, double vmax_percentile) {
  cv::Mat d;
  disp.convertTo(d, CV_32F);
  std::vector<float> vals(d.begin<float>(), d.end<float>());
  double vmin = 0.0;
  bool any = false;
  for (float v : vals)
    if (std::isfinite(v)) {
      vmin = any ? std::min(vmin, static_cast<double>(v)) : v;
      any = true;
    }
  const double vmax = percentile(vals, vmax_percentile);
  cv::Mat out(d.size(), CV_8UC3);
  for (int r = 0; r < d.rows; ++r) {
    const float* s = d.ptr<float>(r);
    cv::Vec3b* o = out.ptr<cv::Vec3b>(r);
    for (int c = 0; c < d.cols; ++c) {
      const double x = vmax > vmin ? (s[c] - vmin) / (vmax - vmin) : 0.0;
      const cv::Vec3f m = magma(x);
      // Truncation, as (mapper.to_rgba(...) * 255).astype(np.uint8).
      for (int k = 0; k < 3; ++k) o[c][k] = static_cast<uint8_t>(m[k] * 255.0f);
    }
  }
  return out;
}

void save_colormapped_disparity(const std::string& path, const cv::Mat& disp, double vmax_percentile) {
  cv::Mat rgb = colormap_disparity(disp, vmax_percentile), bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  write_image(path, bgr);
}

size_t save_ply(const std::string& path, const cv::Mat& depth_m, const Eigen::Matrix3d& K, const cv::Mat* rgb,
                const Eigen::Matrix4d* cam_to_world, double max_depth) {
  if (depth_m.type() != CV_32F) io_fail("save_ply '" + path + "': depth must be CV_32F metres");
  if (rgb && (rgb->size() != depth_m.size() || rgb->type() != CV_8UC3))
    io_fail("save_ply '" + path + "': colours must be CV_8UC3 of the depth's size");
  struct P {
    float x, y, z;
    uint8_t r, g, b;
  };
  std::vector<P> pts;
  const double fx = K(0, 0), fy = K(1, 1), cx = K(0, 2), cy = K(1, 2);
  for (int v = 0; v < depth_m.rows; ++v)
    for (int u = 0; u < depth_m.cols; ++u) {
      const double z = depth_m.at<float>(v, u);
      if (!(z > 0 && z <= max_depth)) continue;
      Eigen::Vector4d X((u - cx) / fx * z, (v - cy) / fy * z, z, 1.0);
      if (cam_to_world) X = *cam_to_world * X;
      P p{static_cast<float>(X[0]), static_cast<float>(X[1]), static_cast<float>(X[2]), 255, 255, 255};
      if (rgb) {
        const cv::Vec3b c = rgb->at<cv::Vec3b>(v, u);
        p.r = c[0], p.g = c[1], p.b = c[2];
      }
      pts.push_back(p);
    }
  std::ofstream f(path, std::ios::binary);
  if (!f) io_fail("cannot write '" + path + "'");
  f << "ply\nformat binary_little_endian 1.0\nelement vertex " << pts.size()
    << "\nproperty float x\nproperty float y\nproperty float z\n";
  if (rgb) f << "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  f << "end_header\n";
  for (const P& p : pts) {
    f.write(reinterpret_cast<const char*>(&p.x), 12);
    if (rgb) f.write(reinterpret_cast<const char*>(&p.r), 3);
  }
  if (!f) io_fail("error writing '" + path + "'");
  return pts.size();
}

}  // namespace clg::data
