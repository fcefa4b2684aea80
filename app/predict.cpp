// `clgraph eval`, `clgraph infer` and `clgraph export`: trained weights in
// use. Each reads only the tensors it needs, from a training checkpoint, a
// weights-only file or converted Monodepth2 weights, at the resolution the
// weights were trained at or another one.
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstring>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <memory>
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
#include "train/inference_pipeline.h"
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

// The dataset readers' guarded decoder; its errors name the file.
cv::Mat decode(const std::string& p) {
  try {
    return data::read_image(p, cv::IMREAD_COLOR);
  } catch (const data::DatasetError& e) {
    throw Error(e.what());
  }
}

cv::Mat read_rgb(const std::string& p) {
  cv::Mat bgr = decode(p);
  if (bgr.empty()) throw Error(p + ": cannot decode the image");
  cv::Mat rgb;
  cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
  return rgb;
}

bool image_extension(const fs::path& p) {
  std::string ext = p.extension().string();
  for (auto& ch : ext) ch = static_cast<char>(std::tolower(static_cast<unsigned char>(ch)));
  for (const char* e : {".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"})
    if (ext == e) return true;
  return false;
}

// The images of --input (one, or a folder's); empty for a video: a file
// without an image's extension (an image's decoding errors name the file).
std::vector<std::string> input_images(const std::string& input) {
  if (!fs::exists(input)) throw Error("infer: " + input + " does not exist");
  std::vector<std::string> images;
  if (fs::is_directory(input)) {
    for (const auto& e : fs::directory_iterator(input))
      if (image_extension(e.path())) images.push_back(e.path().string());
    std::sort(images.begin(), images.end());
    if (images.empty()) throw Error("infer: " + input + " holds no images (.png, .jpg, .jpeg, .bmp, .ppm, .pgm, .tif, .tiff, .webp)");
  } else if (image_extension(input) && !decode(input).empty()) {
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
// The outputs of one prediction: depth and disparity at the image's size.
void write_prediction(const InferItem& item, InferOutput& o) {
  const auto& pred = item.pred;
  const cv::Mat& rgb = item.rgb;
  cv::Mat disp, inv_full;
  cv::resize(pred.disp, disp, rgb.size(), 0, 0, cv::INTER_LINEAR);
  cv::Mat inv = 1.0 / pred.depth;
  cv::resize(inv, inv_full, rgb.size(), 0, 0, cv::INTER_LINEAR);
  cv::Mat depth = 1.0 / inv_full;
  std::string base = o.dir + "/" + item.name;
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
  o.written.push_back({{"input", item.name}, {"files", files}});
  if (!o.quiet) std::cout << item.name << " -> " << base << "_depth.png, " << base << "_disp.png\n";
}

// Reads the images of a list one after another.
std::function<bool(InferItem&)> image_reader(const std::vector<std::string>& images) {
  auto next = std::make_shared<size_t>(0);
  return [images, next](InferItem& item) {
    if (*next >= images.size()) return false;
    const std::string& p = images[(*next)++];
    item.name = fs::path(p).stem().string();
    item.rgb = read_rgb(p);
    return true;
  };
}

// Reads a video's frames one after another (frame_000000, ...).
std::function<bool(InferItem&)> video_reader(const std::string& input) {
  auto cap = std::make_shared<cv::VideoCapture>(input);
  if (!cap->isOpened()) throw Error("infer: " + input + " is neither an image, a folder of images nor a readable video");
  auto index = std::make_shared<int>(0);
  return [cap, index](InferItem& item) {
    cv::Mat bgr;
    if (!cap->read(bgr)) return false;
    cv::cvtColor(bgr, item.rgb, cv::COLOR_BGR2RGB);
    char name[32];
    std::snprintf(name, sizeof name, "frame_%06d", (*index)++);
    item.name = name;
    return true;
  };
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
  // No larger a batch than the images there are (a video's count is not known).
  const int64_t batch = images.empty() ? a.integer("batch")
                                       : std::min<int64_t>(a.integer("batch"), static_cast<int64_t>(images.size()));
  Predictor model(rt, store, cfg, batch);
  std::vector<std::string> resampled;
  model.load(file, weights, /*pose=*/false, &resampled);
  print_notes(resampled, cfg);
  file = {};
  fs::create_directories(o.dir);
  auto read = images.empty() ? video_reader(input) : image_reader(images);
  // On a CPU device the network's threads already use every core: decoding
  // and encoding beside them slow it as much as they save (bench infer).
  const bool overlap = a.str("pipeline") == "on" || (a.str("pipeline") == "auto" && !rt.device().is_cpu);
  InferStats st = run_depth_pipeline(model, read, [&](InferItem& item) { write_prediction(item, o); }, overlap);
  if (images.empty() && st.images == 0) throw Error("infer: " + input + " has no decodable frames");
  if (a.flag("json")) {
    std::cout << json{{"written", o.written},
                      {"images", st.images},
                      {"seconds", st.seconds},
                      {"images_per_second", st.images_per_second()},
                      {"batch", batch},
                      {"network_seconds", st.network_seconds}}
                     .dump(2)
              << "\n";
  } else {
    std::printf("%zu images in %.2f s (%.2f images/s, %.0f%% of it in the network, %lld a run; %s)\n", st.images,
                st.seconds, st.images_per_second(), 100 * st.network_share(), static_cast<long long>(batch),
                overlap ? "reading and writing on threads of their own" : "one stage at a time");
  }
  return 0;
}

namespace {

// The folder bench infer reads: frames of the embedded room at the images'
// size, as PNG files (decoding is part of what it measures).
std::vector<std::string> write_bench_images(const Args& a, const fs::path& dir) {
  data::SyntheticOptions so;
  so.height = static_cast<int>(a.integer("image-height"));
  so.width = static_cast<int>(a.integer("image-width"));
  so.frames = static_cast<int>(std::min<int64_t>(a.integer("images"), 8));
  so.walk = 1;
  data::Sequence seq = data::make_synthetic_sequence(so);
  std::vector<std::string> images;
  for (int64_t i = 0; i < a.integer("images"); ++i) {
    cv::Mat rgb = seq.load_image(static_cast<size_t>(i) % seq.size()), bgr;
    cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
    char name[32];
    std::snprintf(name, sizeof name, "image_%05lld.png", static_cast<long long>(i));
    images.push_back((dir / name).string());
    if (!cv::imwrite(images.back(), bgr)) throw Error("bench infer: cannot write " + images.back());
  }
  return images;
}

json infer_stats_json(const InferStats& st) {
  return {{"images", st.images},
          {"seconds", st.seconds},
          {"images_per_second", st.images_per_second()},
          {"ms_per_image", st.images ? 1e3 * st.seconds / static_cast<double>(st.images) : 0},
          {"network_seconds", st.network_seconds},
          {"network_share", st.network_share()},
          {"read_seconds", st.read_seconds},
          {"write_seconds", st.write_seconds}};
}

}  // namespace

namespace {

// The network of bench infer: --weights, else seeded initial weights of
// --model; at --height x --width, --batch images a run.
struct BenchModel {
  models::MonoIndoorConfig cfg;
  SafeTensors file;
};

BenchModel bench_model(const Args& a) {
  BenchModel m;
  m.cfg = a.str("model") == "monodepth2" ? models::MonoIndoorConfig::monodepth2() : models::MonoIndoorConfig{};
  if (!a.str("weights").empty()) {
    m.file = read_safetensors(a.str("weights"));
    m.cfg = model_config(m.file, a.str("weights"), a);
  }
  m.cfg.height = a.integer("height"), m.cfg.width = a.integer("width");
  m.cfg.validate();
  return m;
}

// bench infer --serve: answers each line 'R' with R timed runs of the
// network alone, on a frame of the embedded room repeated --batch times.
int serve_network(Predictor& model, const models::MonoIndoorConfig& cfg) {
  data::SyntheticOptions so;
  so.height = static_cast<int>(cfg.height), so.width = static_cast<int>(cfg.width), so.frames = 1;
  const std::vector<float> input = model.input_of(data::make_synthetic_sequence(so).load_image(0));
  const std::vector<const std::vector<float>*> inputs(static_cast<size_t>(model.batch()), &input);
  model.depth_of_inputs(inputs);  // what the first run compiles
  std::printf("%s\n", json{{"ready", true}, {"batch", model.batch()}}.dump().c_str());
  std::fflush(stdout);
  char line[256];
  while (std::fgets(line, sizeof line, stdin)) {
    int runs = 0;
    json answer;
    if (std::sscanf(line, "%d", &runs) != 1 || runs < 1 || runs > 10000) {
      answer["error"] = "expected 'R' (runs, 1-10000), got '" + std::string(line, std::strcspn(line, "\n")) + "'";
    } else {
      std::vector<double> secs;
      for (int r = 0; r < runs; ++r) {
        const auto t = std::chrono::steady_clock::now();
        model.depth_of_inputs(inputs);
        secs.push_back(std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count());
      }
      answer["seconds"] = secs;
    }
    std::printf("%s\n", answer.dump().c_str());
    std::fflush(stdout);
  }
  return 0;
}

void print_bench_infer(const Args& a, const models::MonoIndoorConfig& cfg, const Runtime& rt, size_t images,
                       const InferStats& serial, const InferStats& piped) {
  std::printf("depth inference, network %lldx%lld, %lld images a run, %zu images of %lldx%lld (PNG) on %s\n",
              static_cast<long long>(cfg.height), static_cast<long long>(cfg.width),
              static_cast<long long>(a.integer("batch")), images, static_cast<long long>(a.integer("image-height")),
              static_cast<long long>(a.integer("image-width")), rt.device().name.c_str());
  for (const auto& [what, st] : {std::pair<const char*, const InferStats&>{"one at a time", serial}, {"pipelined", piped}})
    std::printf("  %-14s %6.2f images/s, %7.1f ms an image, network %5.1f ms an image (%.0f%% of the time)\n", what,
                st.images_per_second(), 1e3 * st.seconds / static_cast<double>(st.images),
                1e3 * st.network_seconds / static_cast<double>(st.images), 100 * st.network_share());
  std::printf("  pipelined / one at a time: %.2f of the time\n", piped.seconds / serial.seconds);
}

}  // namespace

int cmd_bench_infer(int argc, char** argv) {
  Args a = bench_infer_args();
  if (!a.parse(argc, argv)) return 0;
  if (a.integer("profile-top") > 0 && !a.flag("profile")) throw Error("bench infer: --profile-top needs --profile");
  BenchModel m = bench_model(a);
  const auto& cfg = m.cfg;
  // The specialised kernels from the first image on, as the other
  // benchmarks time them (infer starts on generic builds while they compile).
  RuntimeOptions ro = runtime_options(a.str("device"));
  ro.staging = Staging::Off;
  ro.profile = a.flag("profile");
  Runtime rt(ro);
  StateStore store(rt);
  Predictor model(rt, store, cfg, a.integer("batch"));
  if (!a.str("weights").empty()) model.load(m.file, a.str("weights"), /*pose=*/false);
  m.file = {};
  if (a.flag("serve")) return serve_network(model, cfg);
  const fs::path dir = fs::temp_directory_path() / ("clgraph-bench-infer-" + std::to_string(::getpid()));
  fs::create_directories(dir / "out");
  struct Cleanup {
    fs::path d;
    ~Cleanup() {
      std::error_code ec;
      fs::remove_all(d, ec);
    }
  } cleanup{dir};
  const auto images = write_bench_images(a, dir);
  InferOutput o;
  o.dir = (dir / "out").string(), o.quiet = true;
  auto write = [&](InferItem& item) { write_prediction(item, o); };
  // A first batch compiles what the first launch compiles; then one stage
  // at a time, then pipelined, in the same process.
  run_depth_pipeline(model, image_reader({images.front()}), write, false);
  rt.profiler().collect();
  rt.profiler().reset();
  InferStats serial = run_depth_pipeline(model, image_reader(images), write, false);
  std::string profile;
  if (ro.profile) {
    rt.profiler().collect();
    profile = rt.profiler().table() + rt.profiler().launch_table(static_cast<size_t>(a.integer("profile-top")));
  }
  InferStats piped = run_depth_pipeline(model, image_reader(images), write, true);
  if (a.flag("json")) {
    std::cout << json{{"network", std::to_string(cfg.height) + "x" + std::to_string(cfg.width)},
                      {"image", std::to_string(a.integer("image-height")) + "x" + std::to_string(a.integer("image-width"))},
                      {"batch", model.batch()},
                      {"one_at_a_time", infer_stats_json(serial)},
                      {"pipelined", infer_stats_json(piped)},
                      {"pipelined_over_one_at_a_time", piped.seconds / serial.seconds}}
                     .dump(2)
              << "\n";
  } else {
    print_bench_infer(a, cfg, rt, images.size(), serial, piped);
  }
  if (ro.profile) std::fputs(profile.c_str(), a.flag("json") ? stderr : stdout);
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
