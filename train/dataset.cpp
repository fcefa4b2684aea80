// Sequence loading, layout detection and the helpers every reader shares.
#include "train/dataset.h"

#include <Eigen/Geometry>
#include <algorithm>
#include <cctype>
#include <functional>
#include <cmath>
#include <cstring>
#include <fstream>
#include <opencv2/calib3d.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "train/dataset_internal.h"
#include "train/eval_io.h"
#include "train/synthetic_scene.h"

namespace clg::data {

using namespace detail;

namespace detail {

void fail(const std::string& msg) { throw DatasetError(msg); }

std::string read_text(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  if (!f) fail("cannot open '" + p.string() + "'");
  std::stringstream ss;
  ss << f.rdbuf();
  return ss.str();
}

std::vector<double> parse_numbers(const std::string& line, const fs::path& file, size_t line_no) {
  std::vector<double> out;
  std::string tok;
  auto flush = [&]() {
    if (tok.empty()) return;
    char* end = nullptr;
    double v = std::strtod(tok.c_str(), &end);
    if (end == tok.c_str() || *end != '\0')
      fail("'" + file.string() + "' line " + std::to_string(line_no) + ": expected a number, found '" + tok + "'");
    out.push_back(v);
    tok.clear();
  };
  for (char c : line) {
    if (std::isspace(static_cast<unsigned char>(c)) || c == ',' || c == '[' || c == ']' || c == ';')
      flush();
    else
      tok.push_back(c);
  }
  flush();
  return out;
}

std::vector<std::pair<size_t, std::string>> data_lines(const fs::path& file) {
  std::istringstream in(read_text(file));
  std::vector<std::pair<size_t, std::string>> out;
  std::string line;
  size_t n = 0;
  while (std::getline(in, line)) {
    ++n;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    size_t first = line.find_first_not_of(" \t");
    if (first == std::string::npos || line[first] == '#' || line[first] == '%') continue;
    out.emplace_back(n, line);
  }
  return out;
}

static std::string lower_ext(const fs::path& p) {
  std::string e = p.extension().string();
  std::transform(e.begin(), e.end(), e.begin(), [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return e;
}

bool is_image_ext(const fs::path& p) {
  static const char* exts[] = {".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp"};
  std::string e = lower_ext(p);
  return std::any_of(std::begin(exts), std::end(exts), [&](const char* x) { return e == x; });
}

bool is_video_ext(const fs::path& p) {
  static const char* exts[] = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv"};
  std::string e = lower_ext(p);
  return std::any_of(std::begin(exts), std::end(exts), [&](const char* x) { return e == x; });
}

std::vector<fs::path> list_images(const fs::path& dir) {
  std::vector<fs::path> out;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir, ec))
    if (e.is_regular_file() && is_image_ext(e.path())) out.push_back(e.path());
  if (ec) fail("cannot list '" + dir.string() + "': " + ec.message());
  std::sort(out.begin(), out.end(),
            [](const fs::path& a, const fs::path& b) { return natural_less(a.filename().string(), b.filename().string()); });
  return out;
}

Eigen::Matrix4d pose_from_numbers(const std::vector<double>& v, const fs::path& file, size_t line_no) {
  if (v.size() != 16 && v.size() != 12)
    fail("'" + file.string() + "'" + (line_no ? " line " + std::to_string(line_no) : std::string()) +
         ": expected a 4x4 (16 numbers) or 3x4 (12 numbers) pose, found " + std::to_string(v.size()) + " numbers");
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  for (int r = 0; r < (v.size() == 16 ? 4 : 3); ++r)
    for (int c = 0; c < 4; ++c) m(r, c) = v[static_cast<size_t>(r * 4 + c)];
  return m;
}

Eigen::Matrix4d pose_from_tq(double tx, double ty, double tz, double qx, double qy, double qz, double qw) {
  Eigen::Quaterniond q(qw, qx, qy, qz);
  q.normalize();
  Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
  m.topLeftCorner<3, 3>() = q.toRotationMatrix();
  m(0, 3) = tx;
  m(1, 3) = ty;
  m(2, 3) = tz;
  return m;
}

std::string seven_scenes_stem(const std::string& file_name) {
  for (const std::string ext : {".color.png", ".color.jpg"})
    if (file_name.size() > ext.size() && file_name.compare(file_name.size() - ext.size(), ext.size(), ext) == 0)
      return file_name.substr(0, file_name.size() - ext.size());
  return "";
}

long nearest_index(const std::vector<double>& sorted, double t, double tol) {
  if (sorted.empty()) return -1;
  auto it = std::lower_bound(sorted.begin(), sorted.end(), t);
  long best = -1;
  double bd = tol;
  for (auto c : {it, it == sorted.begin() ? it : it - 1}) {
    if (c == sorted.end()) continue;
    double d = std::abs(*c - t);
    if (d <= bd) {
      bd = d;
      best = static_cast<long>(c - sorted.begin());
    }
  }
  return best;
}

static std::string size_str(cv::Size s) { return std::to_string(s.width) + "x" + std::to_string(s.height); }

void validate_sizes(Sequence& s) {
  if (s.frames.empty()) fail("dataset '" + s.root + "' has no frames");
  cv::Size expect;
  std::string first;
  for (const auto& f : s.frames) {
    cv::Size sz = f.image_path.empty() ? f.image.size() : probe_image_size(f.image_path);
    if (first.empty()) {
      expect = sz;
      first = f.image_path.empty() ? f.name : f.image_path;
    } else if (sz != expect) {
      fail("mixed image sizes in '" + s.root + "': '" + (f.image_path.empty() ? f.name : f.image_path) + "' is " +
           size_str(sz) + " but '" + first + "' is " + size_str(expect));
    }
  }
  s.width = expect.width;
  s.height = expect.height;
  cv::Size dexp = s.depth_other_camera ? cv::Size(s.depth_width, s.depth_height) : expect;
  for (const auto& f : s.frames) {
    if (f.depth_path.empty()) continue;
    std::string e = fs::path(f.depth_path).extension().string();
    if (e == ".npy") continue;  // checked when loaded
    cv::Size dz = probe_image_size(f.depth_path);
    if (s.depth_other_camera && s.depth_width == 0) {
      s.depth_width = dz.width;
      s.depth_height = dz.height;
      dexp = dz;
    }
    if (dz != dexp)
      fail("depth map '" + f.depth_path + "' is " + size_str(dz) + ", expected " + size_str(dexp) +
           (s.depth_other_camera ? " (the depth camera's size)" : " (the size of the images)"));
  }
  const double cx = s.K(0, 2), cy = s.K(1, 2);
  if (!(s.K(0, 0) > 0 && s.K(1, 1) > 0) || cx < 0 || cy < 0 || cx > s.width || cy > s.height) {
    std::ostringstream m;
    m << "intrinsics of '" << s.root << "' (fx=" << s.K(0, 0) << " fy=" << s.K(1, 1) << " cx=" << cx << " cy=" << cy
      << ") do not fit its " << s.width << "x" << s.height << " images; are they for another resolution?";
    fail(m.str());
  }
}

void setup_undistortion(Sequence& s, const std::vector<double>& dist, bool enable) {
  bool any = std::any_of(dist.begin(), dist.end(), [](double d) { return d != 0.0; });
  if (!enable || !any) return;
  cv::Mat K(3, 3, CV_64F);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) K.at<double>(r, c) = s.K(r, c);
  cv::Mat D(1, static_cast<int>(dist.size()), CV_64F);
  for (size_t i = 0; i < dist.size(); ++i) D.at<double>(0, static_cast<int>(i)) = dist[i];
  auto u = std::make_shared<Undistortion>();
  // The undistorted image keeps K: the evaluation protocols (EuRoC, NYUv2)
  // state their intrinsics for the undistorted pinhole camera.
  cv::initUndistortRectifyMap(K, D, cv::Mat(), K, cv::Size(s.width, s.height), CV_32FC1, u->map1, u->map2);
  s.undistort = u;
}

void apply_crop(Sequence& s, int border) {
  if (border <= 0) return;
  if (2 * border >= s.width || 2 * border >= s.height)
    fail("crop border " + std::to_string(border) + " is too large for the " + std::to_string(s.width) + "x" +
         std::to_string(s.height) + " images of '" + s.root + "'");
  s.crop = border;
  s.width -= 2 * border;
  s.height -= 2 * border;
  s.K(0, 2) -= border;
  s.K(1, 2) -= border;
}

void limit_frames(Sequence& s, int max_frames) {
  if (max_frames > 0 && s.frames.size() > static_cast<size_t>(max_frames)) s.frames.resize(static_cast<size_t>(max_frames));
}

}  // namespace detail

bool natural_less(const std::string& a, const std::string& b) {
  size_t i = 0, j = 0;
  while (i < a.size() && j < b.size()) {
    if (std::isdigit(static_cast<unsigned char>(a[i])) && std::isdigit(static_cast<unsigned char>(b[j]))) {
      size_t i2 = i, j2 = j;
      while (i2 < a.size() && std::isdigit(static_cast<unsigned char>(a[i2]))) ++i2;
      while (j2 < b.size() && std::isdigit(static_cast<unsigned char>(b[j2]))) ++j2;
      std::string na = a.substr(i, i2 - i), nb = b.substr(j, j2 - j);
      na.erase(0, std::min(na.find_first_not_of('0'), na.size()));
      nb.erase(0, std::min(nb.find_first_not_of('0'), nb.size()));
      if (na.size() != nb.size()) return na.size() < nb.size();
      if (na != nb) return na < nb;
      i = i2;
      j = j2;
    } else {
      if (a[i] != b[j]) return a[i] < b[j];
      ++i;
      ++j;
    }
  }
  return a.size() - i < b.size() - j;
}

std::string format_name(DatasetFormat f) {
  switch (f) {
    case DatasetFormat::Auto: return "auto";
    case DatasetFormat::DeepVideoMVS: return "dvmvs";
    case DatasetFormat::TUM: return "tum";
    case DatasetFormat::SevenScenes: return "7scenes";
    case DatasetFormat::ScanNet: return "scannet";
    case DatasetFormat::EuRoC: return "euroc";
    case DatasetFormat::NYURaw: return "nyu_raw";
    case DatasetFormat::NYULabelled: return "nyu_labelled";
    case DatasetFormat::Folder: return "folder";
    case DatasetFormat::Video: return "video";
    case DatasetFormat::Synthetic: return "synthetic";
  }
  return "?";
}

DatasetFormat parse_format(const std::string& name) {
  for (auto f : {DatasetFormat::Auto, DatasetFormat::DeepVideoMVS, DatasetFormat::TUM, DatasetFormat::SevenScenes,
                 DatasetFormat::ScanNet, DatasetFormat::EuRoC, DatasetFormat::NYURaw, DatasetFormat::NYULabelled,
                 DatasetFormat::Folder, DatasetFormat::Video, DatasetFormat::Synthetic})
    if (format_name(f) == name) return f;
  fail("unknown dataset format '" + name +
       "' (valid: auto, dvmvs, tum, 7scenes, scannet, euroc, nyu_raw, nyu_labelled, folder, video, synthetic)");
}

// ---- image headers ----

namespace {

// Whether the file starts like one of the formats OpenCV is let decode.
// cv::imread picks its decoder by the content, and Debian's GDCM (DICOM)
// decoder aborts the process on a corrupt file instead of failing, so only
// the well-kept decoders get a file: one that also carries DICOM's marker
// ("DICM" after a 128-byte preamble) is refused, as OpenCV would ask GDCM
// first whatever its first bytes say.
bool has_image_signature(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  unsigned char h[132] = {0};
  f.read(reinterpret_cast<char*>(h), sizeof(h));
  const std::streamsize n = f.gcount();
  auto starts = [&](const char* sig, size_t len, size_t at = 0) {
    return static_cast<size_t>(n) >= at + len && std::memcmp(h + at, sig, len) == 0;
  };
  if (starts("DICM", 4, 128)) return false;
  return starts("\x89PNG\r\n\x1a\n", 8) || starts("\xff\xd8\xff", 3) || starts("BM", 2) ||
         (n >= 2 && h[0] == 'P' && h[1] >= '1' && h[1] <= '7') || starts("II*\0", 4) || starts("MM\0*", 4) ||
         (starts("RIFF", 4) && starts("WEBP", 4, 8));
}

}  // namespace

cv::Mat read_image(const std::string& path, int flags) {
  if (!has_image_signature(path))
    throw FrameError(path, "cannot decode image '" + path +
                               "': it is not a PNG, JPEG, PPM/PGM, BMP, TIFF or WebP file by its first bytes, or it carries a DICOM marker");
  try {
    return cv::imread(path, flags);
  } catch (const cv::Exception& e) {
    throw FrameError(path, "cannot decode image '" + path + "': " + e.what());
  }
}

static uint32_t be32(const unsigned char* p) {
  return (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | uint32_t(p[3]);
}

namespace {

// The size in a PNG's IHDR chunk (h: the file's first 24 bytes or more).
cv::Size png_size(const unsigned char* h, const std::string& path) {
  if (std::string(reinterpret_cast<const char*>(h + 12), 4) != "IHDR") fail("corrupt PNG '" + path + "': no IHDR chunk");
  int w = static_cast<int>(be32(h + 16)), hh = static_cast<int>(be32(h + 20));
  if (w <= 0 || hh <= 0) fail("corrupt PNG '" + path + "': size " + std::to_string(w) + "x" + std::to_string(hh));
  return {w, hh};
}

// Walks the JPEG segments to the first start-of-frame marker.
cv::Size jpeg_size(std::ifstream& f, const std::string& path) {
  f.clear();
  f.seekg(2);
  for (;;) {
    int c = f.get();
    while (c != EOF && c != 0xFF) c = f.get();
    while (c == 0xFF) c = f.get();
    if (c == EOF) break;
    unsigned char lenb[2];
    if (!f.read(reinterpret_cast<char*>(lenb), 2)) break;
    const int len = (lenb[0] << 8) | lenb[1];
    if (c >= 0xC0 && c <= 0xCF && c != 0xC4 && c != 0xC8 && c != 0xCC) {
      unsigned char sof[5];
      if (!f.read(reinterpret_cast<char*>(sof), 5)) break;
      const int w = (sof[3] << 8) | sof[4], hh = (sof[1] << 8) | sof[2];
      if (w <= 0 || hh <= 0) fail("corrupt JPEG '" + path + "': size " + std::to_string(w) + "x" + std::to_string(hh));
      return {w, hh};
    }
    if (len < 2) break;
    f.seekg(len - 2, std::ios::cur);
  }
  fail("corrupt JPEG '" + path + "': no start-of-frame marker");
}

// Width and height from a PNM header, skipping its comment lines.
cv::Size pnm_size(std::ifstream& f, const std::string& path) {
  f.clear();
  f.seekg(2);
  int vals[2];
  for (int& v : vals) {
    f >> std::ws;
    while (f.peek() == '#') {
      std::string skip;
      std::getline(f, skip);
      f >> std::ws;
    }
    if (!(f >> v) || v <= 0) fail("corrupt PNM '" + path + "': bad width/height in the header");
  }
  return {vals[0], vals[1]};
}

}  // namespace

cv::Size probe_image_size(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) fail("cannot open image '" + path + "' (missing or unreadable)");
  unsigned char h[32] = {0};
  f.read(reinterpret_cast<char*>(h), sizeof(h));
  const std::streamsize got = f.gcount();
  std::string ext = fs::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  static const unsigned char png_sig[8] = {0x89, 'P', 'N', 'G', 0x0D, 0x0A, 0x1A, 0x0A};
  if (got >= 24 && std::equal(png_sig, png_sig + 8, h)) return png_size(h, path);
  if (got >= 4 && h[0] == 0xFF && h[1] == 0xD8) return jpeg_size(f, path);
  if (got >= 2 && h[0] == 'P' && h[1] >= '1' && h[1] <= '6') return pnm_size(f, path);
  if (ext == ".png" || ext == ".jpg" || ext == ".jpeg" || ext == ".ppm" || ext == ".pgm")
    fail("corrupt image '" + path + "': the file does not start with a " + ext.substr(1) + " header" +
         (got == 0 ? " (it is empty)" : ""));
  cv::Mat m = read_image(path, cv::IMREAD_UNCHANGED);
  if (m.empty()) fail("cannot decode image '" + path + "'");
  return m.size();
}

Eigen::Matrix3d read_intrinsics_file(const std::string& path, cv::Size* size) {
  std::vector<double> v;
  for (const auto& [n, line] : data_lines(path)) {
    auto nums = parse_numbers(line, path, n);
    v.insert(v.end(), nums.begin(), nums.end());
  }
  for (double x : v)
    if (!std::isfinite(x)) fail("intrinsics file '" + path + "' holds a number that is not finite");
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  auto take3x3 = [&](int stride) {
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) K(r, c) = v[static_cast<size_t>(r * stride + c)];
  };
  switch (v.size()) {
    case 4: K(0, 0) = v[0], K(1, 1) = v[1], K(0, 2) = v[2], K(1, 2) = v[3]; break;
    case 6:
      if (!(v[0] >= 1 && v[0] <= 65535 && v[1] >= 1 && v[1] <= 65535 && v[0] == std::floor(v[0]) &&
            v[1] == std::floor(v[1])))
        fail("intrinsics file '" + path + "': the image size W H must be whole numbers of pixels in [1, 65535]");
      if (size) *size = cv::Size(static_cast<int>(v[0]), static_cast<int>(v[1]));
      K(0, 0) = v[2], K(1, 1) = v[3], K(0, 2) = v[4], K(1, 2) = v[5];
      break;
    case 9: take3x3(3); break;
    case 12:
    case 16: take3x3(4); break;
    default:
      fail("intrinsics file '" + path + "' has " + std::to_string(v.size()) +
           " numbers; expected 4 (fx fy cx cy), 6 (W H fx fy cx cy), 9 (3x3), 12 (3x4) or 16 (4x4)");
  }
  if (!(K(0, 0) > 0 && K(1, 1) > 0) || std::abs(K(2, 2) - 1.0) > 1e-6)
    fail("intrinsics file '" + path + "' does not hold a pinhole matrix (need fx, fy > 0 and K[2][2] = 1)");
  return K;
}

cv::Mat resample_depth(const cv::Mat& depth, const Eigen::Matrix3d& K_from, const Eigen::Matrix3d& K_to,
                       cv::Size to_size) {
  cv::Mat out(to_size, CV_32F, cv::Scalar(0));
  std::vector<int> col(static_cast<size_t>(to_size.width));
  for (int u = 0; u < to_size.width; ++u)
    col[static_cast<size_t>(u)] =
        static_cast<int>(std::lround(K_from(0, 0) * (u - K_to(0, 2)) / K_to(0, 0) + K_from(0, 2)));
  for (int v = 0; v < to_size.height; ++v) {
    const int r = static_cast<int>(std::lround(K_from(1, 1) * (v - K_to(1, 2)) / K_to(1, 1) + K_from(1, 2)));
    if (r < 0 || r >= depth.rows) continue;
    const float* src = depth.ptr<float>(r);
    float* dst = out.ptr<float>(v);
    for (int u = 0; u < to_size.width; ++u) {
      const int c = col[static_cast<size_t>(u)];
      if (c >= 0 && c < depth.cols) dst[u] = src[c];
    }
  }
  return out;
}

// ---- Sequence ----

cv::Mat Sequence::load_image(size_t i) const {
  const Frame& f = frames.at(i);
  if (!f.image.empty()) return f.image;
  cv::Mat raw = read_image(f.image_path, cv::IMREAD_UNCHANGED);
  if (raw.empty()) throw FrameError(f.image_path, "cannot decode image '" + f.image_path + "' (corrupt or truncated)");
  if (raw.depth() == CV_16U) raw.convertTo(raw, CV_8U, 1.0 / 257.0);
  cv::Mat rgb;
  switch (raw.channels()) {
    case 1: cv::cvtColor(raw, rgb, cv::COLOR_GRAY2RGB); break;
    case 3: cv::cvtColor(raw, rgb, cv::COLOR_BGR2RGB); break;
    case 4: cv::cvtColor(raw, rgb, cv::COLOR_BGRA2RGB); break;
    default: throw FrameError(f.image_path, "image '" + f.image_path + "' has " + std::to_string(raw.channels()) + " channels");
  }
  const cv::Size stored(width + 2 * crop, height + 2 * crop);
  if (rgb.size() != stored)
    throw FrameError(f.image_path, "image '" + f.image_path + "' decoded to " + std::to_string(rgb.cols) + "x" +
                                       std::to_string(rgb.rows) + ", expected " + std::to_string(stored.width) + "x" +
                                       std::to_string(stored.height));
  if (undistort) {
    cv::Mat u;
    cv::remap(rgb, u, undistort->map1, undistort->map2, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
    rgb = u;
  }
  if (crop > 0) rgb = rgb(cv::Rect(crop, crop, width, height)).clone();
  return rgb;
}

bool Sequence::has_depth(size_t i) const { return !frames.at(i).depth_path.empty() || !frames.at(i).depth.empty(); }

size_t Sequence::count_poses() const {
  return static_cast<size_t>(std::count_if(frames.begin(), frames.end(), [](const Frame& f) { return f.has_pose; }));
}

cv::Mat Sequence::load_depth(size_t i) const {
  const Frame& f = frames.at(i);
  if (!f.depth.empty()) return f.depth;
  if (f.depth_path.empty()) return {};
  cv::Mat d;
  if (fs::path(f.depth_path).extension() == ".npy") {
    NpyArray a;
    try {
      a = load_npy(f.depth_path);
    } catch (const std::exception& e) {
      throw FrameError(f.depth_path, e.what());
    }
    if (a.shape.size() < 2) throw FrameError(f.depth_path, "depth '" + f.depth_path + "' is not a 2-D array");
    const int h = static_cast<int>(a.shape[a.shape.size() - 2]), w = static_cast<int>(a.shape.back());
    if (static_cast<int64_t>(h) * w != static_cast<int64_t>(a.data.size()))
      throw FrameError(f.depth_path, "depth '" + f.depth_path + "' must be H x W (or 1 x H x W)");
    d = cv::Mat(h, w, CV_32F, a.data.data()).clone();
  } else {
    cv::Mat raw = read_image(f.depth_path, cv::IMREAD_ANYDEPTH | cv::IMREAD_GRAYSCALE);
    if (raw.empty()) throw FrameError(f.depth_path, "cannot decode depth map '" + f.depth_path + "' (corrupt or truncated)");
    if (raw.depth() == CV_16U) {
      d.create(raw.size(), CV_32F);
      for (int r = 0; r < raw.rows; ++r) {
        const uint16_t* s = raw.ptr<uint16_t>(r);
        float* o = d.ptr<float>(r);
        for (int c = 0; c < raw.cols; ++c)
          o[c] = (s[c] == 0 || (depth_invalid_value != 0 && s[c] == depth_invalid_value))
                     ? 0.0f
                     : static_cast<float>(s[c] / depth_scale);
      }
    } else if (raw.depth() == CV_32F) {
      d = raw;
    } else {
      throw FrameError(f.depth_path, "depth map '" + f.depth_path + "' must be uint16 (scaled) or float32 metres");
    }
  }
  cv::patchNaNs(d, 0.0);
  cv::threshold(d, d, 0.0, 0.0, cv::THRESH_TOZERO);  // negative and -inf become invalid
  const cv::Size stored(width + 2 * crop, height + 2 * crop);
  if (depth_other_camera) {
    if (d.cols != depth_width || d.rows != depth_height)
      throw FrameError(f.depth_path, "depth map '" + f.depth_path + "' has the wrong size");
    Eigen::Matrix3d Kc = K;
    Kc(0, 2) += crop;
    Kc(1, 2) += crop;
    d = resample_depth(d, K_depth, Kc, stored);
  } else {
    if (d.size() != stored)
      throw FrameError(f.depth_path, "depth map '" + f.depth_path + "' is " + std::to_string(d.cols) + "x" +
                                         std::to_string(d.rows) + ", expected " + std::to_string(stored.width) + "x" +
                                         std::to_string(stored.height));
    if (undistort) {
      cv::Mat u;
      // Nearest: interpolating across a depth edge invents surfaces.
      cv::remap(d, u, undistort->map1, undistort->map2, cv::INTER_NEAREST, cv::BORDER_CONSTANT, cv::Scalar(0));
      d = u;
    }
  }
  if (crop > 0) d = d(cv::Rect(crop, crop, width, height)).clone();
  return d;
}

// ---- detection ----

static bool has_file(const fs::path& d, const char* n) { return fs::is_regular_file(d / n); }
static bool has_dir(const fs::path& d, const char* n) { return fs::is_directory(d / n); }

static bool any_entry(const fs::path& d, const std::function<bool(const fs::directory_entry&)>& pred) {
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(d, ec))
    if (pred(e)) return true;
  return false;
}

static bool has_intrinsics_file(const fs::path& d) {
  for (const char* n : {"intrinsics.txt", "K.txt", "camera.txt", "calib.txt", "intrinsic.txt"})
    if (has_file(d, n)) return true;
  return false;
}

namespace {

// The layout of a dataset folder by its marker files; Auto when none matches.
DatasetFormat layout_of_folder(const fs::path& p) {
  if (has_file(p, "rgb.txt")) return DatasetFormat::TUM;
  if (fs::is_directory(p / "mav0" / "cam0") || (has_dir(p, "cam0") && has_file(p / "cam0", "data.csv")) ||
      (has_file(p, "data.csv") && has_file(p, "sensor.yaml") && has_dir(p, "data")))
    return DatasetFormat::EuRoC;
  if (has_dir(p, "images") && has_file(p, "poses.txt") && has_file(p, "K.txt")) return DatasetFormat::DeepVideoMVS;
  if (has_dir(p, "color") && has_dir(p, "intrinsic")) return DatasetFormat::ScanNet;
  if (any_entry(p, [](const fs::directory_entry& e) {
        const std::string n = e.path().filename().string();
        return (e.is_directory() && n.rfind("seq-", 0) == 0) || !seven_scenes_stem(n).empty();
      }))
    return DatasetFormat::SevenScenes;
  if (has_file(p, "INDEX.txt") || any_entry(p, [](const fs::directory_entry& e) {
        const std::string n = e.path().filename().string();
        return n.rfind("r-", 0) == 0 && e.path().extension() == ".ppm";
      }))
    return DatasetFormat::NYURaw;
  if (has_dir(p, "rgb") && has_dir(p, "depth")) return DatasetFormat::NYULabelled;
  return DatasetFormat::Auto;
}

}  // namespace

DatasetFormat detect_format(const std::string& path) {
  if (path == "synthetic") return DatasetFormat::Synthetic;
  fs::path p(path);
  std::error_code ec;
  if (!fs::exists(p, ec)) fail("dataset path '" + path + "' does not exist");
  if (fs::is_regular_file(p)) {
    if (is_video_ext(p)) return DatasetFormat::Video;
    fail("dataset path '" + path + "' is a file but not a video (.mp4, .avi, .mov, .mkv, .webm, ...)");
  }
  if (!fs::is_directory(p)) fail("dataset path '" + path + "' is neither a directory nor a video file");
  if (fs::is_empty(p)) fail("dataset directory '" + path + "' is empty");
  const DatasetFormat layout = layout_of_folder(p);
  if (layout != DatasetFormat::Auto) return layout;
  const size_t n_images = list_images(p).size();
  if (n_images > 0) {
    if (has_intrinsics_file(p)) return DatasetFormat::Folder;
    fail("'" + path + "' holds " + std::to_string(n_images) +
         " images but no intrinsics file (intrinsics.txt, K.txt, camera.txt, calib.txt with fx fy cx cy or a 3x3); "
         "add one, pass an intrinsics file, or use --format nyu_raw for an exported NYUv2 video");
  }
  fail("'" + path +
       "' matches no known dataset layout (looked for rgb.txt [TUM], mav0/cam0 [EuRoC], images/+poses.txt+K.txt "
       "[DeepVideoMVS], color/+intrinsic/ [ScanNet], seq-XX/ or frame-*.color.png|jpg [7-Scenes], INDEX.txt or r-*.ppm [NYUv2 raw], "
       "rgb/+depth/ [NYUv2 labelled], images + intrinsics file [folder])");
}

static std::vector<Sequence> open_one(const fs::path& p, DatasetFormat f, const ReaderOptions& o) {
  switch (f) {
    case DatasetFormat::DeepVideoMVS: return read_deepvideomvs(p, o);
    case DatasetFormat::TUM: return read_tum(p, o);
    case DatasetFormat::SevenScenes: return read_7scenes(p, o);
    case DatasetFormat::ScanNet: return read_scannet(p, o);
    case DatasetFormat::EuRoC: return read_euroc(p, o);
    case DatasetFormat::NYURaw: return read_nyu_raw(p, o);
    case DatasetFormat::NYULabelled: return read_nyu_labelled(p, o);
    case DatasetFormat::Folder: return read_folder(p, o);
    case DatasetFormat::Video: return read_video(p, o);
    case DatasetFormat::Synthetic: return {make_synthetic_sequence(o.synthetic)};
    case DatasetFormat::Auto: break;
  }
  fail("internal: no reader for format " + format_name(f));
}

std::vector<Sequence> open_dataset(const std::string& path, const ReaderOptions& opts) {
  if (opts.format == DatasetFormat::Synthetic || (opts.format == DatasetFormat::Auto && path == "synthetic"))
    return {make_synthetic_sequence(opts.synthetic)};
  fs::path p(path);
  if (opts.format != DatasetFormat::Auto) {
    if (!fs::exists(p)) fail("dataset path '" + path + "' does not exist");
    return open_one(p, opts.format, opts);
  }
  DatasetFormat f;
  try {
    f = detect_format(path);
  } catch (const DatasetError&) {
    // A root holding several datasets (ScanNet scans/, NYUv2 raw scenes, EuRoC
    // sequences): open every sub-folder that is one.
    if (!fs::is_directory(p)) throw;
    std::vector<fs::path> subs;
    for (const auto& e : fs::directory_iterator(p))
      if (e.is_directory()) subs.push_back(e.path());
    std::sort(subs.begin(), subs.end(),
              [](const fs::path& a, const fs::path& b) { return natural_less(a.string(), b.string()); });
    std::vector<Sequence> all;
    for (const auto& s : subs) {
      DatasetFormat sf;
      try {
        sf = detect_format(s.string());
      } catch (const DatasetError&) {
        continue;
      }
      auto seqs = open_one(s, sf, opts);
      for (auto& q : seqs) all.push_back(std::move(q));
    }
    if (all.empty()) throw;
    return all;
  }
  return open_one(p, f, opts);
}

}  // namespace clg::data
