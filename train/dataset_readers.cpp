// One reader per dataset layout; each fills a Sequence and leaves the size and
// header checks to validate_sizes(). Layout details: docs/datasets.md.
#include <Eigen/Geometry>
#include <algorithm>
#include <cmath>
#include <map>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include <set>
#include <sstream>

#include "train/dataset_internal.h"

namespace clg::data::detail {

namespace {

Sequence make_seq(const fs::path& root, DatasetFormat f) {
  Sequence s;
  s.root = root.string();
  s.name = root.filename().empty() ? root.parent_path().filename().string() : root.filename().string();
  s.format = f;
  return s;
}

void finish(Sequence& s, const ReaderOptions& o, const std::vector<double>& dist, bool undistort) {
  limit_frames(s, o.max_frames);
  validate_sizes(s);
  setup_undistortion(s, dist, undistort);
  apply_crop(s, o.crop_border);
}

std::vector<std::string> tokens(const std::string& line) {
  std::istringstream in(line);
  std::vector<std::string> t;
  std::string x;
  while (in >> x) t.push_back(x);
  return t;
}

double to_double(const std::string& s, const fs::path& file, size_t line_no) {
  char* end = nullptr;
  double v = std::strtod(s.c_str(), &end);
  if (end == s.c_str() || *end != '\0')
    fail("'" + file.string() + "' line " + std::to_string(line_no) + ": expected a number, found '" + s + "'");
  return v;
}

// A timestamp that is not finite would sort and associate arbitrarily
// (NaN compares false with everything), pairing poses and depth maps wrongly
// without a word; so it is refused, naming the line.
double checked_timestamp(double t, const fs::path& file, size_t line_no) {
  if (!std::isfinite(t))
    fail("'" + file.string() + "' line " + std::to_string(line_no) + ": the timestamp is not a finite number");
  return t;
}

// Ground-truth pose numbers (translation, quaternion) must be finite: a NaN
// would reach every pose metric of the frames it is paired with.
void check_finite_pose(const std::vector<double>& v, const fs::path& file, size_t line_no) {
  for (size_t i = 1; i < v.size(); ++i)
    if (!std::isfinite(v[i]))
      fail("'" + file.string() + "' line " + std::to_string(line_no) + ": pose value " + std::to_string(i) +
           " is not a finite number");
}

// A 4x4 camera-to-world pose, one file per frame (7-Scenes, ScanNet): its
// numbers over however many lines.
Eigen::Matrix4d read_pose_file(const fs::path& p) {
  std::vector<double> v;
  for (const auto& [ln, line] : data_lines(p)) {
    auto x = parse_numbers(line, p, ln);
    v.insert(v.end(), x.begin(), x.end());
  }
  return pose_from_numbers(v, p, 0);
}

std::string stem_of(const fs::path& p) { return p.stem().string(); }

// A path from an index file: one the system refuses (a name too long, a
// NUL) does not exist, so that the error names the index file.
bool listed_file_exists(const std::string& path) {
  std::error_code ec;
  return fs::is_regular_file(path, ec);
}

// Last run of digits in a name ("rgb_00012" -> "12"), empty when there is none.
std::string last_number(const std::string& name) {
  size_t e = name.find_last_of("0123456789");
  if (e == std::string::npos) return {};
  size_t b = e;
  while (b > 0 && std::isdigit(static_cast<unsigned char>(name[b - 1]))) --b;
  std::string n = name.substr(b, e - b + 1);
  n.erase(0, std::min(n.find_first_not_of('0'), n.size() - 1));
  return n;
}

std::string find_intrinsics(const fs::path& dir, const ReaderOptions& o) {
  if (!o.intrinsics_path.empty()) {
    if (!fs::is_regular_file(o.intrinsics_path)) fail("intrinsics file '" + o.intrinsics_path + "' does not exist");
    return o.intrinsics_path;
  }
  for (const char* n : {"intrinsics.txt", "K.txt", "camera.txt", "calib.txt", "intrinsic.txt"})
    if (fs::is_regular_file(dir / n)) return (dir / n).string();
  return {};
}

Eigen::Matrix3d pinhole(double fx, double fy, double cx, double cy) {
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  K(0, 0) = fx;
  K(1, 1) = fy;
  K(0, 2) = cx;
  K(1, 2) = cy;
  return K;
}

// NYUv2 Kinect colour camera (the toolbox's camera_params.m); spec section 3.
const Eigen::Matrix3d kNyuK = pinhole(518.857901, 519.469611, 325.582449, 253.736166);
const std::vector<double> kNyuDist = {0.20796615, -0.58613826, 7.2231166e-4, 1.0479624e-3, 0.49856988};

void check_images_dir(const fs::path& dir, const std::vector<fs::path>& imgs) {
  if (!fs::is_directory(dir)) fail("missing directory '" + dir.string() + "'");
  if (imgs.empty()) fail("'" + dir.string() + "' holds no images (.png, .jpg, .ppm, ...)");
}

}  // namespace

// ---- DeepVideoMVS: images/, depth/ (uint16 mm), poses.txt (4x4 cam-to-world per line), K.txt ----
std::vector<Sequence> read_deepvideomvs(const fs::path& root, const ReaderOptions& o) {
  Sequence s = make_seq(root, DatasetFormat::DeepVideoMVS);
  auto imgs = list_images(root / "images");
  check_images_dir(root / "images", imgs);
  s.K = read_intrinsics_file((root / "K.txt").string());
  const fs::path pose_file = root / "poses.txt";
  if (!fs::is_regular_file(pose_file)) fail("missing '" + pose_file.string() + "' (one 4x4 camera-to-world pose per line)");
  auto lines = data_lines(pose_file);
  if (lines.size() != imgs.size())
    fail("'" + pose_file.string() + "' has " + std::to_string(lines.size()) + " poses but '" + (root / "images").string() +
         "' has " + std::to_string(imgs.size()) + " images; expected one pose line per image");
  const fs::path ddir = root / "depth";
  const bool have_depth = fs::is_directory(ddir) && !fs::is_empty(ddir);
  for (size_t i = 0; i < imgs.size(); ++i) {
    Frame f;
    f.name = imgs[i].filename().string();
    f.image_path = imgs[i].string();
    f.cam_to_world = pose_from_numbers(parse_numbers(lines[i].second, pose_file, lines[i].first), pose_file, lines[i].first);
    f.has_pose = true;
    if (have_depth) {
      fs::path d = ddir / imgs[i].filename();
      if (!fs::is_regular_file(d)) fail("missing depth map '" + d.string() + "' for image '" + f.image_path + "'");
      f.depth_path = d.string();
    }
    f.timestamp = static_cast<double>(i);
    s.frames.push_back(std::move(f));
  }
  s.depth_scale = 1000.0;
  finish(s, o, {}, false);
  return {std::move(s)};
}

namespace {

// Ground-truth poses by time, sorted for the nearest-timestamp search.
struct TimedPoses {
  std::vector<std::pair<double, Eigen::Matrix4d>> rows;
  std::vector<double> times;

  void sort() {
    std::sort(rows.begin(), rows.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
    times.clear();
    for (const auto& r : rows) times.push_back(r.first);
  }
  // The pose nearest to t within tol, into f; none: f keeps has_pose false.
  void pair(Frame& f, double tol) const {
    const long g = nearest_index(times, f.timestamp, tol);
    if (g < 0) return;
    f.has_pose = true;
    f.cam_to_world = rows[static_cast<size_t>(g)].second;
  }
};

// ---- TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt (timestamp tx ty tz qx qy qz qw) ----

// "timestamp filename" lines, sorted by time.
std::vector<std::pair<double, std::string>> read_tum_list(const fs::path& file) {
  std::vector<std::pair<double, std::string>> out;
  for (const auto& [n, line] : data_lines(file)) {
    auto t = tokens(line);
    if (t.size() < 2)
      fail("'" + file.string() + "' line " + std::to_string(n) + ": expected 'timestamp filename', found '" + line + "'");
    out.emplace_back(checked_timestamp(to_double(t[0], file, n), file, n), t[1]);
  }
  std::sort(out.begin(), out.end());
  return out;
}

// Greedy one-to-one association by smallest time difference, as TUM's
// associate.py: for each rgb entry the index of its depth entry, or -1.
std::vector<long> associate_depth(const std::vector<std::pair<double, std::string>>& rgb,
                                  const std::vector<std::pair<double, std::string>>& depth, double tol) {
  std::vector<long> depth_of(rgb.size(), -1);
  std::vector<std::tuple<double, size_t, size_t>> cand;
  std::vector<double> dts;
  for (const auto& d : depth) dts.push_back(d.first);
  for (size_t i = 0; i < rgb.size(); ++i) {
    auto lo = std::lower_bound(dts.begin(), dts.end(), rgb[i].first - tol);
    for (auto it = lo; it != dts.end() && *it <= rgb[i].first + tol; ++it)
      cand.emplace_back(std::abs(*it - rgb[i].first), i, static_cast<size_t>(it - dts.begin()));
  }
  std::sort(cand.begin(), cand.end());
  std::vector<bool> used(depth.size(), false);
  for (const auto& [dt, i, j] : cand)
    if (depth_of[i] < 0 && !used[j]) {
      depth_of[i] = static_cast<long>(j);
      used[j] = true;
    }
  return depth_of;
}

TimedPoses read_tum_groundtruth(const fs::path& gt_file) {
  TimedPoses gt;
  if (!fs::is_regular_file(gt_file)) return gt;
  for (const auto& [n, line] : data_lines(gt_file)) {
    auto v = parse_numbers(line, gt_file, n);
    if (v.size() != 8)
      fail("'" + gt_file.string() + "' line " + std::to_string(n) + ": expected 'timestamp tx ty tz qx qy qz qw', found " +
           std::to_string(v.size()) + " numbers");
    check_finite_pose(v, gt_file, n);
    gt.rows.emplace_back(checked_timestamp(v[0], gt_file, n), pose_from_tq(v[1], v[2], v[3], v[4], v[5], v[6], v[7]));
  }
  gt.sort();
  return gt;
}

// camera.txt where there is one, else the published calibration of the
// Freiburg camera the path names (TUM "file formats" page); `dist` gets the
// distortion of fr1 and fr2.
Eigen::Matrix3d tum_intrinsics(const fs::path& root, std::vector<double>* dist) {
  if (fs::is_regular_file(root / "camera.txt")) {
    cv::Size sz;
    return read_intrinsics_file((root / "camera.txt").string(), &sz);
  }
  const std::string p = fs::absolute(root).string();
  auto names = [&](const char* a, const char* b) { return p.find(a) != std::string::npos || p.find(b) != std::string::npos; };
  if (names("freiburg1", "fr1")) {
    *dist = {0.2624, -0.9531, -0.0054, 0.0026, 1.1633};
    return pinhole(517.3, 516.5, 318.6, 255.3);
  }
  if (names("freiburg2", "fr2")) {
    *dist = {0.2312, -0.7849, -0.0033, -0.0001, 0.9172};
    return pinhole(520.9, 521.0, 325.1, 249.7);
  }
  if (names("freiburg3", "fr3")) return pinhole(535.4, 539.2, 320.1, 247.6);
  fail("TUM sequence '" + root.string() +
       "' has no camera.txt and its path names none of freiburg1/2/3, so its intrinsics are unknown");
}

}  // namespace

std::vector<Sequence> read_tum(const fs::path& root, const ReaderOptions& o) {
  Sequence s = make_seq(root, DatasetFormat::TUM);
  const auto rgb = read_tum_list(root / "rgb.txt");
  if (rgb.empty()) fail("'" + (root / "rgb.txt").string() + "' lists no images");
  std::vector<std::pair<double, std::string>> depth;
  if (fs::is_regular_file(root / "depth.txt")) depth = read_tum_list(root / "depth.txt");
  const std::vector<long> depth_of = associate_depth(rgb, depth, o.max_time_diff);
  const TimedPoses gt = read_tum_groundtruth(root / "groundtruth.txt");

  for (size_t i = 0; i < rgb.size(); ++i) {
    Frame f;
    f.name = fs::path(rgb[i].second).filename().string();
    f.image_path = (root / rgb[i].second).string();
    if (!listed_file_exists(f.image_path))
      fail("image '" + f.image_path + "' listed in '" + (root / "rgb.txt").string() + "' does not exist");
    f.timestamp = rgb[i].first;
    if (depth_of[i] >= 0) {
      f.depth_path = (root / depth[static_cast<size_t>(depth_of[i])].second).string();
      if (!listed_file_exists(f.depth_path))
        fail("depth map '" + f.depth_path + "' listed in '" + (root / "depth.txt").string() + "' does not exist");
    }
    gt.pair(f, o.max_time_diff);
    s.frames.push_back(std::move(f));
  }
  std::vector<double> dist;
  s.K = tum_intrinsics(root, &dist);
  s.depth_scale = 5000.0;
  finish(s, o, dist, o.undistort);
  return {std::move(s)};
}

// ---- 7-Scenes: seq-XX/frame-NNNNNN.{color.png,depth.png,pose.txt} ----
// The frames may also lie in the scene folder itself, and the colour images
// may be JPEG (frame-NNNNNN.color.jpg), as in TSDF-fusion's copy.
namespace {

// The seq-XX folders (those of the split's file where a split is asked for),
// or the scene folder itself where its frames lie there.
std::vector<fs::path> seven_scenes_sequence_dirs(const fs::path& root, const ReaderOptions& o) {
  std::vector<fs::path> seq_dirs;
  for (const auto& e : fs::directory_iterator(root))
    if (e.is_directory() && e.path().filename().string().rfind("seq-", 0) == 0) seq_dirs.push_back(e.path());
  std::sort(seq_dirs.begin(), seq_dirs.end());
  if (!o.split.empty()) {
    if (o.split != "train" && o.split != "test") fail("7-Scenes split must be 'train' or 'test', not '" + o.split + "'");
    const fs::path sf = root / (o.split == "train" ? "TrainSplit.txt" : "TestSplit.txt");
    if (!fs::is_regular_file(sf)) fail("7-Scenes split file '" + sf.string() + "' does not exist");
    std::set<std::string> keep;
    for (const auto& [n, line] : data_lines(sf)) {
      std::string num = last_number(line);
      if (num.empty()) fail("'" + sf.string() + "' line " + std::to_string(n) + ": expected 'sequenceN', found '" + line + "'");
      keep.insert(num);
    }
    std::vector<fs::path> kept;
    for (const auto& d : seq_dirs)
      if (keep.count(last_number(d.filename().string()))) kept.push_back(d);
    seq_dirs = kept;
    if (seq_dirs.empty()) fail("no sequence of '" + sf.string() + "' exists under '" + root.string() + "'");
  }
  if (seq_dirs.empty()) seq_dirs.push_back(root);
  return seq_dirs;
}

Frame read_7scenes_frame(const fs::path& dir, const fs::path& color, double timestamp) {
  const std::string stem = seven_scenes_stem(color.filename().string());
  Frame f;
  f.name = stem;
  f.image_path = color.string();
  const fs::path d = dir / (stem + ".depth.png"), p = dir / (stem + ".pose.txt");
  if (!fs::is_regular_file(d)) fail("missing depth map '" + d.string() + "' for '" + color.string() + "'");
  if (!fs::is_regular_file(p)) fail("missing pose '" + p.string() + "' for '" + color.string() + "'");
  f.depth_path = d.string();
  f.cam_to_world = read_pose_file(p);
  f.has_pose = f.cam_to_world.allFinite();
  f.timestamp = timestamp;
  return f;
}

}  // namespace

std::vector<Sequence> read_7scenes(const fs::path& root, const ReaderOptions& o) {
  std::vector<Sequence> out;
  for (const auto& dir : seven_scenes_sequence_dirs(root, o)) {
    Sequence s = make_seq(dir, DatasetFormat::SevenScenes);
    if (dir != root) s.name = root.filename().string() + "/" + dir.filename().string();
    std::vector<fs::path> colors;
    for (const auto& e : fs::directory_iterator(dir))
      if (!seven_scenes_stem(e.path().filename().string()).empty()) colors.push_back(e.path());
    std::sort(colors.begin(), colors.end(), [](const fs::path& a, const fs::path& b) {
      return natural_less(a.filename().string(), b.filename().string());
    });
    if (colors.empty()) fail("7-Scenes sequence '" + dir.string() + "' holds no frame-*.color.png (or .color.jpg) files");
    for (const auto& c : colors) s.frames.push_back(read_7scenes_frame(dir, c, static_cast<double>(s.frames.size()) / 30.0));
    // camera-intrinsics.txt (a 3x3, as copies of 7-Scenes for TSDF fusion
    // ship) in the sequence or the scene folder; else the published values.
    // The depth comes from the Kinect's IR camera and is not registered to
    // the colour image.
    s.K = pinhole(585.0, 585.0, 320.0, 240.0);
    for (const fs::path& k : {dir / "camera-intrinsics.txt", root / "camera-intrinsics.txt"})
      if (fs::is_regular_file(k)) {
        s.K = read_intrinsics_file(k.string());
        break;
      }
    s.depth_scale = 1000.0;
    s.depth_invalid_value = 65535;
    s.depth_registered = false;
    finish(s, o, {}, false);
    out.push_back(std::move(s));
  }
  return out;
}

// ---- ScanNet export (SensReader): color/N.jpg, depth/N.png (mm), pose/N.txt, intrinsic/*.txt ----
std::vector<Sequence> read_scannet(const fs::path& root, const ReaderOptions& o) {
  Sequence s = make_seq(root, DatasetFormat::ScanNet);
  auto imgs = list_images(root / "color");
  check_images_dir(root / "color", imgs);
  const fs::path kc = root / "intrinsic" / "intrinsic_color.txt", kd = root / "intrinsic" / "intrinsic_depth.txt";
  if (!fs::is_regular_file(kc)) fail("missing '" + kc.string() + "' (4x4 colour intrinsics)");
  s.K = read_intrinsics_file(kc.string());
  const bool have_depth = fs::is_directory(root / "depth");
  const bool have_pose = fs::is_directory(root / "pose");
  if (have_depth) {
    if (!fs::is_regular_file(kd)) fail("missing '" + kd.string() + "' (4x4 depth intrinsics) for '" + (root / "depth").string() + "'");
    s.K_depth = read_intrinsics_file(kd.string());
    s.depth_other_camera = true;
  }
  for (const auto& img : imgs) {
    Frame f;
    f.name = img.filename().string();
    f.image_path = img.string();
    const std::string stem = stem_of(img);
    if (have_depth) {
      fs::path d = root / "depth" / (stem + ".png");
      if (!fs::is_regular_file(d)) fail("missing depth map '" + d.string() + "' for '" + img.string() + "'");
      f.depth_path = d.string();
    }
    if (have_pose) {
      fs::path p = root / "pose" / (stem + ".txt");
      if (!fs::is_regular_file(p)) fail("missing pose '" + p.string() + "' for '" + img.string() + "'");
      f.cam_to_world = read_pose_file(p);
      // ScanNet marks frames where tracking failed with -inf poses.
      f.has_pose = f.cam_to_world.allFinite();
    }
    f.timestamp = static_cast<double>(s.frames.size()) / 30.0;
    s.frames.push_back(std::move(f));
  }
  s.depth_scale = 1000.0;
  finish(s, o, {}, false);
  return {std::move(s)};
}

// ---- EuRoC MAV (ASL): mav0/cam0/{data.csv,sensor.yaml,data/*.png}, state_groundtruth_estimate0 ----
namespace {

std::vector<double> yaml_list(const std::string& text, const std::string& key, size_t from, const fs::path& file) {
  size_t k = text.find(key + ":", from);
  if (k == std::string::npos) fail("'" + file.string() + "' has no '" + key + "' entry");
  size_t b = text.find('[', k), e = text.find(']', b);
  if (b == std::string::npos || e == std::string::npos) fail("'" + file.string() + "': '" + key + "' is not a [list]");
  return parse_numbers(text.substr(b + 1, e - b - 1), file, 0);
}

}  // namespace

std::vector<Sequence> read_euroc(const fs::path& root, const ReaderOptions& o) {
  fs::path cam;
  if (fs::is_directory(root / "mav0" / "cam0"))
    cam = root / "mav0" / "cam0";
  else if (fs::is_directory(root / "cam0"))
    cam = root / "cam0";
  else
    cam = root;
  Sequence s = make_seq(cam.parent_path().filename() == "mav0" ? cam.parent_path().parent_path() : root, DatasetFormat::EuRoC);
  const fs::path csv = cam / "data.csv", yaml = cam / "sensor.yaml";
  if (!fs::is_regular_file(csv)) fail("missing EuRoC image list '" + csv.string() + "'");
  if (!fs::is_regular_file(yaml)) fail("missing EuRoC calibration '" + yaml.string() + "'");
  const std::string y = read_text(yaml);
  auto intr = yaml_list(y, "intrinsics", 0, yaml);
  if (intr.size() != 4) fail("'" + yaml.string() + "': intrinsics must be [fu, fv, cu, cv]");
  s.K = pinhole(intr[0], intr[1], intr[2], intr[3]);
  size_t dm = y.find("distortion_model:");
  if (dm != std::string::npos) {
    const auto t = tokens(y.substr(dm + 17, y.find('\n', dm) - dm - 17));
    const std::string model = t.empty() ? "" : t[0];
    if (model != "radial-tangential" && model != "radtan")
      fail("'" + yaml.string() + "': distortion model '" + model + "' is not supported (expected radial-tangential)");
  }
  auto dist = yaml_list(y, "distortion_coefficients", 0, yaml);
  if (dist.size() != 4 && dist.size() != 5) fail("'" + yaml.string() + "': distortion_coefficients must be [k1, k2, p1, p2]");
  Eigen::Matrix4d T_BS = Eigen::Matrix4d::Identity();
  size_t tbs = y.find("T_BS:");
  if (tbs != std::string::npos) T_BS = pose_from_numbers(yaml_list(y, "data", tbs, yaml), yaml, 0);

  TimedPoses poses;
  const fs::path gt = cam.parent_path() / "state_groundtruth_estimate0" / "data.csv";
  if (fs::is_regular_file(gt)) {
    for (const auto& [n, line] : data_lines(gt)) {
      auto v = parse_numbers(line, gt, n);
      if (v.size() < 8) fail("'" + gt.string() + "' line " + std::to_string(n) + ": expected timestamp, p xyz, q wxyz");
      v.resize(8);  // the velocity and bias columns that follow are not used
      check_finite_pose(v, gt, n);
      poses.rows.emplace_back(checked_timestamp(v[0], gt, n) * 1e-9,
                              pose_from_tq(v[1], v[2], v[3], v[5], v[6], v[7], v[4]) * T_BS);
    }
    poses.sort();
  }
  for (const auto& [n, line] : data_lines(csv)) {
    std::string l = line;
    std::replace(l.begin(), l.end(), ',', ' ');
    auto t = tokens(l);
    if (t.size() < 2) fail("'" + csv.string() + "' line " + std::to_string(n) + ": expected 'timestamp [ns],filename'");
    Frame f;
    f.name = t[1];
    f.image_path = (cam / "data" / t[1]).string();
    if (!listed_file_exists(f.image_path))
      fail("image '" + f.image_path + "' listed in '" + csv.string() + "' does not exist");
    f.timestamp = checked_timestamp(to_double(t[0], csv, n), csv, n) * 1e-9;
    poses.pair(f, o.max_time_diff);
    s.frames.push_back(std::move(f));
  }
  if (s.frames.empty()) fail("'" + csv.string() + "' lists no images");
  finish(s, o, dist, o.undistort);
  return {std::move(s)};
}

// ---- NYUv2 raw video: toolbox r-<t>-<n>.ppm (+ d-*.pgm, INDEX.txt), or an exported image folder ----
std::vector<Sequence> read_nyu_raw(const fs::path& root, const ReaderOptions& o) {
  Sequence s = make_seq(root, DatasetFormat::NYURaw);
  std::vector<std::string> names;
  if (fs::is_regular_file(root / "INDEX.txt")) {
    for (const auto& [n, line] : data_lines(root / "INDEX.txt")) {
      auto t = tokens(line);
      if (!t.empty()) names.push_back(t[0]);
    }
  } else {
    for (const auto& e : fs::directory_iterator(root)) names.push_back(e.path().filename().string());
  }
  std::vector<std::pair<double, std::string>> rgb;
  for (const auto& n : names) {
    if (n.rfind("r-", 0) != 0 || fs::path(n).extension() != ".ppm") continue;
    // r-<unix time>-<frame counter>.ppm
    size_t dash = n.find('-', 2);
    double t = std::strtod(n.substr(2, dash - 2).c_str(), nullptr);
    rgb.emplace_back(t, n);
  }
  bool raw = !rgb.empty();
  if (raw) {
    std::sort(rgb.begin(), rgb.end());
    for (const auto& [t, n] : rgb) {
      Frame f;
      f.name = n;
      f.image_path = (root / n).string();
      if (!listed_file_exists(f.image_path))
        fail("image '" + f.image_path + "' listed in '" + (root / "INDEX.txt").string() + "' does not exist");
      f.timestamp = t;
      s.frames.push_back(std::move(f));
    }
  } else {
    auto imgs = list_images(root);
    if (imgs.empty()) fail("NYUv2 folder '" + root.string() + "' holds neither r-*.ppm frames nor exported images");
    for (const auto& img : imgs) {
      Frame f;
      f.name = img.filename().string();
      f.image_path = img.string();
      f.timestamp = static_cast<double>(s.frames.size()) / 30.0;
      s.frames.push_back(std::move(f));
    }
  }
  // Raw d-*.pgm files are Kinect disparity in the IR camera; registering them to
  // the colour frame is not done here, so raw sequences carry no GT depth.
  std::string kf = find_intrinsics(root, o);
  s.K = kf.empty() ? kNyuK : read_intrinsics_file(kf);
  finish(s, o, kNyuDist, raw ? o.undistort : o.undistort_exported);
  return {std::move(s)};
}

// ---- NYUv2 labelled test set exported as rgb/ + depth/ (uint16 mm PNG, float TIFF or .npy metres) ----
std::vector<Sequence> read_nyu_labelled(const fs::path& root, const ReaderOptions& o) {
  Sequence s = make_seq(root, DatasetFormat::NYULabelled);
  s.temporal = false;
  auto imgs = list_images(root / "rgb");
  check_images_dir(root / "rgb", imgs);
  std::vector<fs::path> depths;
  for (const auto& e : fs::directory_iterator(root / "depth")) {
    std::string ext = e.path().extension().string();
    if (e.is_regular_file() && (ext == ".png" || ext == ".npy" || ext == ".tif" || ext == ".tiff" || ext == ".exr"))
      depths.push_back(e.path());
  }
  std::sort(depths.begin(), depths.end(), [](const fs::path& a, const fs::path& b) {
    return natural_less(a.filename().string(), b.filename().string());
  });
  if (depths.size() != imgs.size())
    fail("'" + (root / "rgb").string() + "' has " + std::to_string(imgs.size()) + " images but '" +
         (root / "depth").string() + "' has " + std::to_string(depths.size()) + " depth maps; expected one per image");
  for (size_t i = 0; i < imgs.size(); ++i) {
    const std::string a = last_number(stem_of(imgs[i])), b = last_number(stem_of(depths[i]));
    if (a != b)
      fail("image '" + imgs[i].string() + "' pairs with depth '" + depths[i].string() + "' but their numbers differ");
    Frame f;
    f.name = imgs[i].filename().string();
    f.image_path = imgs[i].string();
    f.depth_path = depths[i].string();
    f.timestamp = static_cast<double>(i);
    s.frames.push_back(std::move(f));
  }
  std::string kf = find_intrinsics(root, o);
  s.K = kf.empty() ? kNyuK : read_intrinsics_file(kf);
  s.depth_scale = 1000.0;
  finish(s, o, {}, false);
  return {std::move(s)};
}

// ---- a folder of frames plus an intrinsics file ----
std::vector<Sequence> read_folder(const fs::path& root, const ReaderOptions& o) {
  Sequence s = make_seq(root, DatasetFormat::Folder);
  auto imgs = list_images(root);
  check_images_dir(root, imgs);
  std::string kf = find_intrinsics(root, o);
  if (kf.empty())
    fail("image folder '" + root.string() + "' has no intrinsics file (intrinsics.txt, K.txt, camera.txt or calib.txt)");
  cv::Size ksz;
  s.K = read_intrinsics_file(kf, &ksz);
  for (const auto& img : imgs) {
    Frame f;
    f.name = img.filename().string();
    f.image_path = img.string();
    f.timestamp = static_cast<double>(s.frames.size());
    s.frames.push_back(std::move(f));
  }
  finish(s, o, {}, false);
  if (ksz.width > 0 && (ksz.width != s.width + 2 * s.crop || ksz.height != s.height + 2 * s.crop))
    fail("intrinsics file '" + kf + "' is for " + std::to_string(ksz.width) + "x" + std::to_string(ksz.height) +
         " images but the frames in '" + root.string() + "' are " + std::to_string(s.width + 2 * s.crop) + "x" +
         std::to_string(s.height + 2 * s.crop));
  return {std::move(s)};
}

// ---- a video file (cv::VideoCapture) plus intrinsics ----
std::vector<Sequence> read_video(const fs::path& file, const ReaderOptions& o) {
  Sequence s = make_seq(file, DatasetFormat::Video);
  s.name = file.stem().string();
  std::string kf = o.intrinsics_path;
  if (kf.empty()) {
    fs::path side = file;
    side.replace_extension(".txt");
    if (fs::is_regular_file(side)) kf = side.string();
    else kf = find_intrinsics(file.parent_path(), o);
  }
  if (kf.empty())
    fail("video '" + file.string() + "' needs intrinsics: put '" + file.stem().string() +
         ".txt' or intrinsics.txt next to it, or pass an intrinsics file");
  s.K = read_intrinsics_file(kf);
  cv::VideoCapture cap(file.string());
  if (!cap.isOpened()) fail("cannot open video '" + file.string() + "' (unsupported container or codec?)");
  const int step = std::max(1, o.video_step);
  cv::Mat bgr;
  size_t bytes = 0;
  for (long idx = 0; cap.read(bgr); ++idx) {
    if (idx % step != 0) continue;
    Frame f;
    f.name = file.filename().string() + "#" + std::to_string(idx);
    cv::cvtColor(bgr, f.image, bgr.channels() == 1 ? cv::COLOR_GRAY2RGB : cv::COLOR_BGR2RGB);
    f.timestamp = cap.get(cv::CAP_PROP_POS_MSEC) * 1e-3;
    bytes += f.image.total() * 3;
    if (bytes > (size_t(8) << 30))
      fail("video '" + file.string() + "' needs more than 8 GiB decoded; use a larger video step or max_frames");
    s.frames.push_back(std::move(f));
    if (o.max_frames > 0 && s.frames.size() >= static_cast<size_t>(o.max_frames)) break;
  }
  if (s.frames.empty()) fail("video '" + file.string() + "' has no decodable frames");
  validate_sizes(s);
  if (o.crop_border > 0) {
    // In-memory frames are returned as stored, so crop them once here.
    apply_crop(s, o.crop_border);
    for (auto& f : s.frames) f.image = f.image(cv::Rect(s.crop, s.crop, s.width, s.height)).clone();
    s.crop = 0;
  }
  return {std::move(s)};
}

}  // namespace clg::data::detail
