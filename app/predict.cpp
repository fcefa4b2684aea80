// `clgraph eval`, `clgraph infer` and `clgraph export`: trained weights in
// use. Each reads only the tensors it needs, from a training checkpoint, a
// weights-only file or converted Monodepth2 weights, at the resolution the
// weights were trained at or another one.
#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include "app/commands.h"
#include "graph/safetensors.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "train/eval_io.h"
#include "train/evaluate.h"
#include "train/predictor.h"
#include "train/synthetic_scene.h"
#include "train/trainer.h"
#include "train/weights_file.h"

namespace clg::app {

using cli::Args;
using nlohmann::json;
namespace fs = std::filesystem;

namespace {

// The model of a weights file: the configuration it stores, else the
// architecture --model names, else what its tensors show; then the input
// size of --height/--width.
models::MonoIndoorConfig model_config(const SafeTensors& file, const std::string& path, const Args& a) {
  models::MonoIndoorConfig c;
  if (auto stored = stored_config(file, path)) {
    c = *stored;
  } else if (a.str("model") == "monodepth2") {
    c = models::MonoIndoorConfig::monodepth2();
  } else if (a.str("model").empty()) {
    c = config_from_tensors(file);
  }
  if (a.given("height")) c.height = a.integer("height");
  if (a.given("width")) c.width = a.integer("width");
  c.validate();
  return c;
}

void print_notes(const std::vector<std::string>& resampled, const models::MonoIndoorConfig& cfg) {
  for (const auto& r : resampled)
    std::fprintf(stderr, "note: the weights were trained at another resolution: %s resampled for %lldx%lld\n",
                 r.c_str(), static_cast<long long>(cfg.height), static_cast<long long>(cfg.width));
}

// The frames to score: all of them, or the held-out part that train's
// --val-split of the same value leaves out (the embedded room: "auto" is
// its second walk, as train holds out by default).
std::vector<data::Sequence> eval_data(const Args& a, const models::MonoIndoorConfig& cfg) {
  const std::string split = a.str("val-split");
  if (a.str("data") == "synthetic") {
    data::SyntheticOptions so;
    so.height = static_cast<int>(cfg.height), so.width = static_cast<int>(cfg.width);
    if (split == "auto") {
      so.walk = 1;
      so.frames = static_cast<int>(a.integer("val-frames"));
      return {data::make_synthetic_sequence(so)};
    }
    std::vector<data::Sequence> val;
    auto all = std::vector<data::Sequence>{data::make_synthetic_sequence(so)};
    if (split == "none") return all;
    split_validation(std::move(all), split, &val);
    return val;
  }
  data::ReaderOptions r;
  r.format = data::parse_format(a.str("format"));
  auto all = data::open_dataset(a.str("data"), r);
  if (split == "none") return all;
  if (split == "auto") throw Error("eval: --val-split auto holds out frames of the embedded room only; for " +
                                   a.str("data") + " give last:N or a fraction");
  std::vector<data::Sequence> val;
  split_validation(std::move(all), split, &val);
  return val;
}

bool any_poses(const std::vector<data::Sequence>& seqs) {
  return std::any_of(seqs.begin(), seqs.end(), [](const auto& s) { return s.temporal && s.count_poses() >= 3; });
}

}  // namespace

int cmd_eval(int argc, char** argv) {
  Args a = eval_args();
  if (!a.parse(argc, argv)) return 0;
  const std::string weights = a.str("weights");
  if ((weights.empty() && !a.flag("baseline")) || a.str("data").empty())
    throw Error("eval: --weights (or --baseline) and --data are required");
  SafeTensors file;
  models::MonoIndoorConfig cfg;
  if (!weights.empty()) {
    file = read_safetensors(weights);
    cfg = model_config(file, weights, a);
  } else {
    if (a.given("height")) cfg.height = a.integer("height");
    if (a.given("width")) cfg.width = a.integer("width");
  }
  auto seqs = eval_data(a, cfg);
  Runtime rt(runtime_options(a.str("device")));
  StateStore store(rt);
  Predictor model(rt, store, cfg);
  EvalOptions eo;
  eo.protocol = a.str("protocol");
  eo.cap = a.number("cap");
  eo.max_frames = static_cast<int>(a.integer("max-frames"));
  eo.save_pred_dir = a.str("save-pred");
  eo.constant_baseline = a.flag("baseline");
  if (!weights.empty()) {
    std::vector<std::string> resampled;
    bool want_pose = any_poses(seqs);
    bool pose = model.load(file, weights, want_pose, &resampled);
    print_notes(resampled, cfg);
    if (want_pose && !pose)
      std::fprintf(stderr, "note: %s holds no pose network: depth metrics only\n", weights.c_str());
    eo.pose = pose;
  }
  file = {};  // the device holds the weights now
  auto rep = evaluate(model, seqs, eo);
  if (a.flag("json"))
    std::cout << rep.to_json().dump(2) << "\n";
  else
    std::cout << rep.to_text();
  return 0;
}

namespace {

// OpenCV's own errors (a size over its limits, a decoder's assertion) are
// exceptions; each becomes an error naming the file.
cv::Mat decode(const std::string& p) {
  try {
    return cv::imread(p, cv::IMREAD_COLOR);
  } catch (const cv::Exception& e) {
    throw Error(p + ": cannot decode the image: " + e.what());
  }
}

cv::Mat read_rgb(const std::string& p) {
  cv::Mat bgr = decode(p);
  if (bgr.empty()) throw Error(p + ": cannot decode the image");
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return rgb;
}

// The images of --input (one, or a folder's); empty for a video.
std::vector<std::string> input_images(const std::string& input) {
  if (!fs::exists(input)) throw Error("infer: " + input + " does not exist");
  std::vector<std::string> images;
  if (fs::is_directory(input)) {
    for (const auto& e : fs::directory_iterator(input)) {
      std::string ext = e.path().extension().string();
      for (auto& ch : ext) ch = static_cast<char>(std::tolower(static_cast<unsigned char>(ch)));
      if (ext == ".png" || ext == ".jpg" || ext == ".jpeg" || ext == ".bmp" || ext == ".ppm")
        images.push_back(e.path().string());
    }
    std::sort(images.begin(), images.end());
    if (images.empty()) throw Error("infer: " + input + " holds no images (.png, .jpg, .jpeg, .bmp, .ppm)");
  } else if (!decode(input).empty()) {
    images.push_back(input);
  }
  return images;
}

struct InferOutput {
  std::string dir;
  bool raw = false, ply = false, quiet = false;
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  json written = json::array();
};

// One frame's depth maps at the input's own size.
void write_prediction(Predictor& model, const std::string& name, const cv::Mat& rgb, InferOutput& o) {
  auto pred = model.depth(rgb);
  cv::Mat disp, inv_full;
  cv::resize(pred.disp, disp, rgb.size(), 0, 0, cv::INTER_LINEAR);
  cv::Mat inv = 1.0 / pred.depth;
  cv::resize(inv, inv_full, rgb.size(), 0, 0, cv::INTER_LINEAR);
  cv::Mat depth = 1.0 / inv_full;
  std::string base = o.dir + "/" + name;
  data::save_depth_png16(base + "_depth.png", depth);
  data::save_colormapped_disparity(base + "_disp.png", disp);
  json files = {base + "_depth.png", base + "_disp.png"};
  if (o.raw) {
    data::save_npy(base + "_disp.npy", pred.disp.ptr<float>(), {pred.disp.rows, pred.disp.cols});
    data::save_npy(base + "_depth.npy", pred.depth.ptr<float>(), {pred.depth.rows, pred.depth.cols});
    files.push_back(base + "_disp.npy");
    files.push_back(base + "_depth.npy");
  }
  if (o.ply) {
    data::save_ply(base + ".ply", depth, o.K, &rgb);
    files.push_back(base + ".ply");
  }
  o.written.push_back({{"input", name}, {"files", files}});
  if (!o.quiet) std::cout << name << " -> " << base << "_depth.png, " << base << "_disp.png\n";
}

void infer_video(Predictor& model, const std::string& input, InferOutput& o) {
  cv::VideoCapture cap(input);
  if (!cap.isOpened()) throw Error("infer: " + input + " is neither an image, a folder of images nor a readable video");
  cv::Mat bgr;
  for (int i = 0; cap.read(bgr); ++i) {
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    char name[32];
    std::snprintf(name, sizeof name, "frame_%06d", i);
    write_prediction(model, name, rgb, o);
  }
  if (o.written.empty()) throw Error("infer: " + input + " has no decodable frames");
}

}  // namespace

int cmd_infer(int argc, char** argv) {
  Args a = infer_args();
  if (!a.parse(argc, argv)) return 0;
  const std::string weights = a.str("weights"), input = a.str("input");
  if (weights.empty() || input.empty()) throw Error("infer: --weights and --input are required");
  if (a.flag("ply") && a.str("intrinsics").empty()) throw Error("infer: --ply needs --intrinsics");
  InferOutput o;
  o.dir = a.str("out"), o.raw = a.flag("save-raw"), o.ply = a.flag("ply"), o.quiet = a.flag("json");
  if (!a.str("intrinsics").empty()) o.K = data::read_intrinsics_file(a.str("intrinsics"));
  auto images = input_images(input);
  SafeTensors file = read_safetensors(weights);
  auto cfg = model_config(file, weights, a);
  Runtime rt(runtime_options(a.str("device")));
  StateStore store(rt);
  Predictor model(rt, store, cfg);
  std::vector<std::string> resampled;
  model.load(file, weights, /*pose=*/false, &resampled);
  print_notes(resampled, cfg);
  file = {};
  fs::create_directories(o.dir);
  if (images.empty()) infer_video(model, input, o);
  for (const auto& p : images) write_prediction(model, fs::path(p).stem().string(), read_rgb(p), o);
  if (a.flag("json")) std::cout << o.written.dump(2) << "\n";
  return 0;
}

int cmd_export(int argc, char** argv) {
  Args a = export_args();
  if (!a.parse(argc, argv)) return 0;
  if (a.str("weights").empty() || a.str("out").empty()) throw Error("export: --weights and --out are required");
  export_inference_weights(a.str("weights"), a.str("out"));
  std::cout << "wrote the inference weights of " << a.str("weights") << " to " << a.str("out") << " ("
            << fs::file_size(a.str("out")) / (1 << 20) << " MiB)\n";
  return 0;
}

}  // namespace clg::app
