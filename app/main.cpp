// build/clgraph: one program, one subcommand per job.
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <string>

#include "app/cli.h"
#include "bench/bench.h"
#include "bench/bench_losses.h"
#include "bench/bench_conv.h"
#include "train/synthetic_scene.h"
#include "graph/autodiff.h"
#include "graph/dump.h"
#include "graph/plan.h"
#include "models/demo.h"
#include "models/monoindoor.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "train/demo.h"
#include "train/evaluate.h"
#include "train/eval_io.h"
#include "train/predictor.h"
#include "train/trainer.h"
#include "graph/safetensors.h"
#include <csignal>
#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>
#include "train/optimizer.h"

namespace {

using clg::cli::Args;
using nlohmann::json;

const char* kUsage =
    "usage: clgraph <command> [options]\n\n"
    "commands:\n"
    "  devices   list OpenCL devices and their limits\n"
    "  train     train MonoIndoor++ (default: on the embedded synthetic room), or the engine demo\n"
    "  eval      depth and pose metrics of trained weights against ground truth\n"
    "  infer     depth maps (16-bit PNG, colour PNG, .npy, PLY) from images, folders or videos\n"
    "  dump      write a graph as DOT (for dot -Tsvg) or JSON\n"
    "  bench     kernel benchmarks (gemm, conv, losses, peak)\n\n"
    "Run 'clgraph <command> --help' for the options of a command.\n"
    "Environment: CLGRAPH_DEVICE (device index or name), CLGRAPH_CACHE_DIR (kernel binary cache),\n"
    "  CLGRAPH_DISK_CACHE=0/1 (binary cache off/on; by default off on PoCL, which keeps its own),\n"
    "  CLGRAPH_BUILD_HELPER=0/1 (a second process compiling kernels in a cold start; by default on PoCL\n"
    "  with two or more cores), CLGRAPH_STAGED_BUILDS=0/1 (a cold start's first steps run generic\n"
    "  convolution kernels while the helper compiles the specialised ones; by default where the helper runs),\n"
    "  CLGRAPH_HUGE_PAGES=0 (a CPU device's large buffers in the driver's memory instead of huge pages).\n";

// A cold start builds kernels in a helper process too: this executable,
// rerun with kBuildHelperFlag (runtime/build_helper.h).
clg::RuntimeOptions runtime_options(const std::string& device) {
  clg::RuntimeOptions ro;
  ro.device = device;
  ro.build_helper = clg::this_executable();
  // Benchmarks keep Staging::Off: they time the specialised kernels.
  ro.staging = clg::Staging::Auto;
  return ro;
}

std::string program_stats_line(clg::Runtime& rt) {
  auto cs = rt.cache_stats();
  char buf[256];
  if (rt.disk_cache_enabled())
    std::snprintf(buf, sizeof buf, "kernel programs: %ld from the disk cache, %ld built from source, %.2f s in program builds",
                  cs.disk_hits, cs.source_builds, cs.build_seconds);
  else
    std::snprintf(buf, sizeof buf,
                  "kernel programs: %ld built, %.2f s in program builds (binary cache off: the driver keeps its own)",
                  cs.source_builds, cs.build_seconds);
  std::string line = buf;
  if (cs.bundles)
    line += "; " + std::to_string(cs.bundled_variants) + " kernel variants in " + std::to_string(cs.bundles) +
            (cs.bundles == 1 ? " bundle" : " bundles");
  if (cs.merged)
    line += "; " + std::to_string(cs.merged_families) + " kernel families in " + std::to_string(cs.merged) +
            (cs.merged == 1 ? " merged program" : " merged programs");
  auto st = rt.staging_report();
  if (st.staged) {
    char when[160];
    if (st.ready)
      std::snprintf(when, sizeof when, "; staged builds: specialised kernels swapped in %.1f s after start",
                    st.ready_seconds);
    else
      std::snprintf(when, sizeof when, "; staged builds: generic kernels to the end (specialised ones not compiled yet)");
    line += when;
  }
  auto h = rt.helper_report();
  if (h.started) {
    line += "; build helper process: " + std::to_string(h.programs) + " programs, " + std::to_string(h.kernels) +
            " kernel launches";
    if (h.errors) line += ", " + std::to_string(h.errors) + " errors (first: " + h.first_error + ")";
  }
  return line;
}

// What the build helper did, for --json (null when none ran).
json helper_json(clg::Runtime& rt) {
  auto h = rt.helper_report();
  if (!h.started) return nullptr;
  return json{{"programs", h.programs},
              {"program_builds", h.builds},
              {"kernel_launches", h.kernels},
              {"errors", h.errors},
              {"first_error", h.first_error}};
}

// Staged builds, for --json (null when the run did not stage).
json staging_json(clg::Runtime& rt) {
  auto st = rt.staging_report();
  if (!st.staged) return nullptr;
  return json{{"specialised_ready", st.ready}, {"ready_seconds", st.ready ? json(st.ready_seconds) : json(nullptr)}};
}

int cmd_devices(int argc, char** argv) {
  Args a("devices", "Lists every OpenCL device of every platform with its key limits.",
         {{"json", "", "machine-readable output", ""}});
  if (!a.parse(argc, argv)) return 0;
  auto devs = clg::list_devices();
  std::string chosen;
  try {
    chosen = clg::select_device().name;
  } catch (const std::exception&) {
  }
  if (a.flag("json")) {
    json out = json::array();
    for (const auto& d : devs)
      out.push_back({{"index", d.index},
                     {"name", d.name},
                     {"platform", d.platform_name},
                     {"vendor", d.vendor},
                     {"type", d.type_name()},
                     {"driver_version", d.driver_version},
                     {"device_version", d.device_version},
                     {"compute_units", d.compute_units},
                     {"clock_mhz", d.clock_mhz},
                     {"global_mem_bytes", d.global_mem_bytes},
                     {"local_mem_bytes", d.local_mem_bytes},
                     {"max_alloc_bytes", d.max_alloc_bytes},
                     {"max_work_group_size", d.max_work_group_size},
                     {"fp64", d.has_fp64},
                     {"default", d.name == chosen}});
    std::cout << out.dump(2) << "\n";
    return 0;
  }
  if (devs.empty()) {
    std::cout << "no OpenCL devices found (is an ICD such as pocl-opencl-icd installed?)\n";
    return 1;
  }
  for (const auto& d : devs) {
    std::printf("[%d] %s%s\n", d.index, d.name.c_str(), d.name == chosen ? "  (default)" : "");
    std::printf("    platform: %s, driver %s, %s\n", d.platform_name.c_str(), d.driver_version.c_str(),
                d.device_version.c_str());
    std::printf("    type %s, %u compute units at %u MHz, fp64 %s\n", d.type_name().c_str(), d.compute_units,
                d.clock_mhz, d.has_fp64 ? "yes" : "no");
    std::printf("    global memory %.1f GiB (max allocation %.1f GiB), local memory %llu KiB, max work-group %zu\n",
                static_cast<double>(d.global_mem_bytes) / (1 << 30), static_cast<double>(d.max_alloc_bytes) / (1 << 30),
                static_cast<unsigned long long>(d.local_mem_bytes / 1024), d.max_work_group_size);
  }
  return 0;
}

int cmd_train_demo(int argc, char** argv) {
  Args a("train --demo",
         "Trains the engine demo: an MLP (2-64-64-1, tanh) regressing sin(1.5x)cos(1.5y) with Adam on the device.",
         {{"device", "SEL", "device index or name substring", ""},
          {"steps", "N", "training steps", "300"},
          {"batch", "N", "batch size", "256"},
          {"hidden", "N", "hidden width", "64"},
          {"lr", "X", "Adam learning rate", "0.01"},
          {"seed", "N", "seed of weights and data", "1"},
          {"profile", "", "print a per-kernel time table at the end", ""},
          {"json", "", "print the result as JSON", ""},
          {"demo", "", "(selects this demo)", ""}});
  if (!a.parse(argc, argv)) return 0;
  clg::RuntimeOptions ro = runtime_options(a.str("device"));
  ro.profile = a.flag("profile");
  // A profile times the kernels a long run runs: the specialised ones.
  if (ro.profile) ro.staging = clg::Staging::Off;
  clg::Runtime rt(ro);
  clg::DemoOptions o;
  o.steps = static_cast<int>(a.integer("steps"));
  o.batch = a.integer("batch");
  o.hidden = a.integer("hidden");
  o.lr = a.number("lr");
  o.seed = static_cast<uint64_t>(a.integer("seed"));
  if (o.steps < 1 || o.batch < 1 || o.hidden < 1) throw clg::Error("train: --steps, --batch and --hidden must be positive");
  bool js = a.flag("json");
  if (!js) std::printf("device: %s\n", rt.device().name.c_str());
  auto r = clg::run_demo(rt, o, js ? nullptr : &std::cout);
  if (js) {
    std::cout << json{{"device", rt.device().name},
                      {"steps", o.steps},
                      {"first_loss", r.first_loss},
                      {"final_loss", r.final_loss},
                      {"loss_ratio", r.first_loss / r.final_loss},
                      {"seconds", r.seconds},
                      {"compile_seconds", r.compile_seconds},
                      {"build_helper", helper_json(rt)},
                      {"staged_builds", staging_json(rt)},
                      {"losses", r.losses}}
                     .dump(2)
              << "\n";
  } else {
    std::printf("loss %.6f -> %.6f (%.1fx lower) in %d steps, %.2f s (%.1f steps/s), graph compiled in %.3f s\n%s\n",
                r.first_loss, r.final_loss, r.first_loss / r.final_loss, o.steps, r.seconds, o.steps / r.seconds,
                r.compile_seconds, program_stats_line(rt).c_str());
  }
  if (ro.profile) std::fputs(rt.profiler().table().c_str(), stdout);
  return 0;
}


void on_sigint(int) { clg::g_stop_training = true; }

std::vector<clg::cli::Option> model_switches() {
  return {{"monodepth2", "", "every MonoIndoor++ switch off: exactly Monodepth2", ""},
          {"residual-pose", "on|off", "residual pose module", "on"},
          {"residual-iterations", "K", "residual pose iterations", "1"},
          {"depth-factorization", "on|off", "scale network and depth factorisation", "on"},
          {"attention", "on|off", "self-attention in the scale network", "on"},
          {"probabilistic-scale", "on|off", "probabilistic (soft-argmin) scale head", "on"},
          {"coords", "on|off", "coordinate channels in the pose encoder", "on"},
          {"depth-consistency", "on|off", "depth consistency loss", "on"},
          {"gamma", "X", "depth consistency weight", "0.035"},
          {"height", "H", "training height (multiple of 32)", "256"},
          {"width", "W", "training width (multiple of 32)", "320"},
          {"batch", "N", "batch size", "12"}};
}

bool on_off(const Args& a, const std::string& name) {
  std::string v = a.str(name);
  if (v == "on" || v == "1" || v == "true") return true;
  if (v == "off" || v == "0" || v == "false") return false;
  throw clg::Error("--" + name + " expects on or off, got '" + v + "'");
}

clg::models::MonoIndoorConfig apply_model_switches(const Args& a, clg::models::MonoIndoorConfig c) {
  if (a.flag("monodepth2")) {
    auto m = clg::models::MonoIndoorConfig::monodepth2();
    m.height = c.height, m.width = c.width, m.batch = c.batch, m.seed = c.seed;
    c = m;
  }
  if (a.given("residual-pose")) c.residual_pose = on_off(a, "residual-pose");
  if (a.given("residual-iterations")) c.residual_iterations = static_cast<int>(a.integer("residual-iterations"));
  if (a.given("depth-factorization")) c.depth_factorization = on_off(a, "depth-factorization");
  if (a.given("attention")) c.scale.attention = on_off(a, "attention");
  if (a.given("probabilistic-scale")) c.scale.probabilistic = on_off(a, "probabilistic-scale");
  if (a.given("coords")) c.coord_encoding = on_off(a, "coords");
  if (a.given("depth-consistency")) c.depth_consistency = on_off(a, "depth-consistency");
  if (a.given("gamma")) c.consistency_weight = a.number("gamma");
  if (a.given("height")) c.height = a.integer("height");
  if (a.given("width")) c.width = a.integer("width");
  if (a.given("batch")) c.batch = a.integer("batch");
  c.validate();
  return c;
}

int cmd_train(int argc, char** argv) {
  for (int i = 0; i < argc; ++i)
    if (std::string(argv[i]) == "--demo") return cmd_train_demo(argc, argv);
  std::vector<clg::cli::Option> opts = {
      {"demo", "", "train the engine demo MLP instead (see train --demo --help)", ""},
      {"config", "FILE", "JSON file of training settings (the command line overrides it)", ""},
      {"data", "PATH", "dataset folder or video, or 'synthetic' for the embedded room", "synthetic"},
      {"format", "NAME", "dataset layout (auto, dvmvs, tum, 7scenes, scannet, euroc, nyu_raw, nyu_labelled, folder, video)", "auto"},
      {"frame-stride", "N", "distance of the source frames from the target", "1"},
      {"synthetic-frames", "N", "frames of the embedded room's training walk", "90"},
      {"val-split", "SPEC", "held-out frames, never trained on: auto (the embedded room: a second walk; "
                            "a dataset: none), none, last:N, or a fraction of each sequence from its end", "auto"},
      {"val-frames", "N", "frames of the embedded room's held-out walk", "24"},
      {"val-every", "N", "score the held-out frames every N steps into log.jsonl and loss.png (0: before and after)", "0"},
      {"warmup-steps", "N", "raise the learning rate linearly over the first N steps", "0"},
      {"init", "FILE", "start from these weights (converted or trained); unlike --resume, a fresh run", ""},
      {"steps", "N", "stop after N steps (0: run the epochs)", "0"},
      {"epochs", "N", "epochs", "40"},
      {"lr", "X", "Adam learning rate", "1e-4"},
      {"lr-drop-epoch", "N", "epoch from which the learning rate is multiplied by 0.1", "20"},
      {"checkpoint-every", "N", "write a checkpoint every N steps (always at the end)", "0"},
      {"out", "DIR", "output folder: checkpoint, log.jsonl, loss.png, depth.png", "runs/latest"},
      {"resume", "FILE", "continue from a checkpoint", ""},
      {"no-eval", "", "skip the metrics before and after training", ""},
      {"workers", "N", "data loader threads", "2"},
      {"low-memory", "", "keep no forward intermediates for the gradients: about a quarter less activation memory, "
                         "slower steps", ""},
      {"seed", "N", "seed of weights, data order and augmentation", "0"},
      {"device", "SEL", "device index or name substring", ""},
      {"profile", "", "print a per-kernel time table at the end", ""},
      {"profile-top", "N", "with --profile, also the N launches (node:kernel) that took longest", "0"},
      {"json", "", "print the result as JSON at the end", ""}};
  for (auto& o : model_switches()) opts.push_back(o);
  Args a("train", "Trains MonoIndoor++ (spec sections 1-2) self-supervised on a video; prints metrics before and after.",
         opts);
  if (!a.parse(argc, argv)) return 0;
  clg::TrainOptions t;
  if (a.given("config")) {
    std::ifstream f(a.str("config"));
    if (!f) throw clg::Error("cannot read --config " + a.str("config"));
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(f);
    } catch (const std::exception& e) {
      throw clg::Error(a.str("config") + ": not valid JSON: " + e.what());
    }
    t = clg::TrainOptions::from_json(j, t);
  }
  if (a.given("data")) t.data = a.str("data");
  if (a.given("format")) t.format = a.str("format");
  if (a.given("frame-stride")) t.frame_stride = static_cast<int>(a.integer("frame-stride"));
  if (a.given("synthetic-frames")) t.synthetic_frames = static_cast<int>(a.integer("synthetic-frames"));
  if (a.given("val-split")) t.val_split = a.str("val-split");
  if (a.given("val-frames")) t.synthetic_val_frames = static_cast<int>(a.integer("val-frames"));
  if (a.given("val-every")) t.val_every = static_cast<int>(a.integer("val-every"));
  if (a.given("warmup-steps")) t.warmup_steps = static_cast<int>(a.integer("warmup-steps"));
  if (a.given("init")) t.init = a.str("init");
  if (a.given("steps")) t.steps = a.integer("steps");
  if (a.given("epochs")) t.epochs = static_cast<int>(a.integer("epochs"));
  if (a.given("lr")) t.lr = a.number("lr");
  if (a.given("lr-drop-epoch")) t.lr_drop_epoch = static_cast<int>(a.integer("lr-drop-epoch"));
  if (a.given("checkpoint-every")) t.checkpoint_every = static_cast<int>(a.integer("checkpoint-every"));
  if (a.given("out")) t.out_dir = a.str("out");
  if (a.given("resume")) t.resume = a.str("resume");
  if (a.flag("no-eval")) t.evaluate = false;
  if (a.given("workers")) t.loader_workers = static_cast<int>(a.integer("workers"));
  if (a.flag("low-memory")) t.keep_intermediates = false;
  if (a.given("seed")) t.seed = static_cast<uint64_t>(a.integer("seed"));
  t.model.seed = t.seed;
  t.model = apply_model_switches(a, t.model);
  if (t.steps < 0 || t.epochs < 1 || t.lr <= 0) throw clg::Error("train: --steps >= 0, --epochs >= 1 and --lr > 0 are required");
  clg::RuntimeOptions ro = runtime_options(a.str("device"));
  ro.profile = a.flag("profile");
  // A profile times the kernels a long run runs: the specialised ones.
  if (ro.profile) ro.staging = clg::Staging::Off;
  const int64_t profile_top = a.integer("profile-top");
  if (profile_top < 0) throw clg::Error("train: --profile-top must be >= 0, got " + std::to_string(profile_top));
  if (profile_top > 0 && !ro.profile) throw clg::Error("train: --profile-top needs --profile");
  clg::Runtime rt(ro);
  std::cout << "device: " << rt.device().name << "\nconfiguration: " << t.to_json().dump() << "\n";
  std::signal(SIGINT, on_sigint);
  auto r = clg::train(rt, t, std::cout);
  std::printf("%s\n", program_stats_line(rt).c_str());
  if (ro.profile) std::fputs(rt.profiler().table().c_str(), stdout);
  if (profile_top > 0) std::fputs(rt.profiler().launch_table(static_cast<size_t>(profile_top)).c_str(), stdout);
  if (a.flag("json"))
    std::cout << json{{"steps", r.steps}, {"seconds", r.seconds}, {"compile_seconds", r.compile_seconds},
                      {"build_helper", helper_json(rt)},
                      {"staged_builds", staging_json(rt)},
                      {"losses", r.losses}, {"interrupted", r.interrupted}, {"checkpoint", r.checkpoint},
                      {"eval_frames", r.eval_frames}, {"baseline", r.baseline},
                      {"before", r.before}, {"after", r.after}, {"warnings", r.warnings}}
                     .dump(2)
              << "\n";
  return r.interrupted ? 130 : 0;
}

// The model configuration a weights file was written with (a checkpoint's
// metadata), else the default of --model.
clg::models::MonoIndoorConfig config_of(const std::string& weights, const Args& a) {
  clg::models::MonoIndoorConfig c;
  auto st = clg::read_safetensors(weights);
  auto it = st.metadata.find("config");
  if (it != st.metadata.end()) {
    auto j = json::parse(it->second);
    c = clg::models::MonoIndoorConfig::from_json(j.contains("model") ? j["model"] : j);
  } else if (a.str("model") == "monodepth2") {
    c = clg::models::MonoIndoorConfig::monodepth2();
  }
  if (a.given("height")) c.height = a.integer("height");
  if (a.given("width")) c.width = a.integer("width");
  c.validate();
  return c;
}

void load_weights(const std::string& path, clg::StateStore& store) {
  auto rep = clg::load_state(path, store, false);
  if (!rep.missing.empty())
    throw clg::Error(path + ": lacks " + std::to_string(rep.missing.size()) + " tensors the model needs, e.g. '" +
                     rep.missing.front() + "'");
}

int cmd_eval(int argc, char** argv) {
  Args a("eval", "Depth (abs_rel, sq_rel, rmse, rmse_log, log10, delta1-3, median scaling) and pose (ATE, snippet ATE, RPE) metrics.",
         {{"weights", "FILE", "checkpoint or converted weights (.safetensors)", ""},
          {"data", "PATH", "dataset with ground truth, or 'synthetic'", ""},
          {"format", "NAME", "dataset layout", "auto"},
          {"protocol", "NAME", "nyu | euroc | scannet | 7scenes | generic", "generic"},
          {"cap", "M", "depth cap in metres (0: the protocol's)", "0"},
          {"max-frames", "N", "frames per sequence, evenly spaced (0: all)", "0"},
          {"save-pred", "DIR", "write every prediction as float32 .npy named after its frame", ""},
          {"baseline", "", "score a constant depth and zero motion instead of the weights", ""},
          {"model", "NAME", "monoindoor | monodepth2, for weights without a stored configuration", "monoindoor"},
          {"height", "H", "network input height", ""},
          {"width", "W", "network input width", ""},
          {"device", "SEL", "device index or name substring", ""},
          {"json", "", "machine-readable output", ""}});
  if (!a.parse(argc, argv)) return 0;
  if ((a.str("weights").empty() && !a.flag("baseline")) || a.str("data").empty())
    throw clg::Error("eval: --weights (or --baseline) and --data are required");
  clg::models::MonoIndoorConfig cfg;
  if (!a.str("weights").empty()) {
    cfg = config_of(a.str("weights"), a);
  } else {
    if (a.given("height")) cfg.height = a.integer("height");
    if (a.given("width")) cfg.width = a.integer("width");
  }
  clg::RuntimeOptions ro = runtime_options(a.str("device"));
  clg::Runtime rt(ro);
  clg::StateStore store(rt);
  clg::Predictor model(rt, store, cfg);
  if (!a.str("weights").empty()) load_weights(a.str("weights"), store);
  std::vector<clg::data::Sequence> seqs;
  if (a.str("data") == "synthetic") {
    clg::data::SyntheticOptions so;
    so.height = static_cast<int>(cfg.height), so.width = static_cast<int>(cfg.width);
    seqs = {clg::data::make_synthetic_sequence(so)};
  } else {
    clg::data::ReaderOptions r;
    r.format = clg::data::parse_format(a.str("format"));
    seqs = clg::data::open_dataset(a.str("data"), r);
  }
  clg::EvalOptions eo;
  eo.protocol = a.str("protocol");
  eo.cap = a.number("cap");
  eo.max_frames = static_cast<int>(a.integer("max-frames"));
  eo.save_pred_dir = a.str("save-pred");
  eo.constant_baseline = a.flag("baseline");
  auto rep = clg::evaluate(model, seqs, eo);
  if (a.flag("json"))
    std::cout << rep.to_json().dump(2) << "\n";
  else
    std::cout << rep.to_text();
  return 0;
}

int cmd_infer(int argc, char** argv) {
  Args a("infer", "Depth maps from an image, a folder of images or a video: 16-bit depth PNG (mm) and colour-mapped disparity PNG.",
         {{"weights", "FILE", "checkpoint or converted weights (.safetensors)", ""},
          {"input", "PATH", "image, folder of images, or video file", ""},
          {"out", "DIR", "output folder", "infer_out"},
          {"save-raw", "", "also write float32 disparity and depth as .npy", ""},
          {"ply", "", "also write a PLY point cloud (needs --intrinsics)", ""},
          {"intrinsics", "FILE", "camera intrinsics for the PLY (fx fy cx cy, or 3x3)", ""},
          {"model", "NAME", "monoindoor | monodepth2, for weights without a stored configuration", "monoindoor"},
          {"height", "H", "network input height", ""},
          {"width", "W", "network input width", ""},
          {"device", "SEL", "device index or name substring", ""},
          {"json", "", "print the written files as JSON", ""}});
  if (!a.parse(argc, argv)) return 0;
  if (a.str("weights").empty() || a.str("input").empty()) throw clg::Error("infer: --weights and --input are required");
  namespace fs = std::filesystem;
  auto cfg = config_of(a.str("weights"), a);
  clg::RuntimeOptions ro = runtime_options(a.str("device"));
  clg::Runtime rt(ro);
  clg::StateStore store(rt);
  clg::Predictor model(rt, store, cfg);
  load_weights(a.str("weights"), store);
  std::string out = a.str("out");
  fs::create_directories(out);
  std::vector<std::pair<std::string, cv::Mat>> frames;  // name, RGB
  std::string input = a.str("input");
  auto read_rgb = [](const std::string& p) {
    cv::Mat bgr = cv::imread(p, cv::IMREAD_COLOR);
    if (bgr.empty()) throw clg::Error(p + ": cannot decode the image");
    cv::Mat rgb;
    cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
    return rgb;
  };
  if (!fs::exists(input)) throw clg::Error("infer: " + input + " does not exist");
  std::vector<std::string> images;
  if (fs::is_directory(input)) {
    for (const auto& e : fs::directory_iterator(input)) {
      std::string ext = e.path().extension().string();
      for (auto& ch : ext) ch = static_cast<char>(std::tolower(static_cast<unsigned char>(ch)));
      if (ext == ".png" || ext == ".jpg" || ext == ".jpeg" || ext == ".bmp" || ext == ".ppm") images.push_back(e.path().string());
    }
    std::sort(images.begin(), images.end());
    if (images.empty()) throw clg::Error("infer: " + input + " holds no images (.png, .jpg, .jpeg, .bmp, .ppm)");
  } else {
    cv::Mat probe = cv::imread(input, cv::IMREAD_COLOR);
    if (!probe.empty()) images.push_back(input);
  }
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  bool has_K = !a.str("intrinsics").empty();
  if (has_K) K = clg::data::read_intrinsics_file(a.str("intrinsics"));
  if (a.flag("ply") && !has_K) throw clg::Error("infer: --ply needs --intrinsics");
  json written = json::array();
  auto process = [&](const std::string& name, const cv::Mat& rgb) {
    auto pred = model.depth(rgb);
    cv::Mat disp, depth;
    cv::resize(pred.disp, disp, rgb.size(), 0, 0, cv::INTER_LINEAR);
    cv::Mat inv = 1.0 / pred.depth, inv_full;
    cv::resize(inv, inv_full, rgb.size(), 0, 0, cv::INTER_LINEAR);
    depth = 1.0 / inv_full;
    std::string base = out + "/" + name;
    clg::data::save_depth_png16(base + "_depth.png", depth);
    clg::data::save_colormapped_disparity(base + "_disp.png", disp);
    json files = {base + "_depth.png", base + "_disp.png"};
    if (a.flag("save-raw")) {
      clg::data::save_npy(base + "_disp.npy", pred.disp.ptr<float>(), {pred.disp.rows, pred.disp.cols});
      clg::data::save_npy(base + "_depth.npy", pred.depth.ptr<float>(), {pred.depth.rows, pred.depth.cols});
      files.push_back(base + "_disp.npy");
      files.push_back(base + "_depth.npy");
    }
    if (a.flag("ply")) {
      clg::data::save_ply(base + ".ply", depth, K, &rgb);
      files.push_back(base + ".ply");
    }
    written.push_back({{"input", name}, {"files", files}});
    if (!a.flag("json")) std::cout << name << " -> " << base << "_depth.png, " << base << "_disp.png\n";
  };
  if (!images.empty()) {
    for (const auto& p : images) process(fs::path(p).stem().string(), read_rgb(p));
  } else {
    cv::VideoCapture cap(input);
    if (!cap.isOpened()) throw clg::Error("infer: " + input + " is neither an image, a folder of images nor a readable video");
    cv::Mat bgr;
    for (int i = 0; cap.read(bgr); ++i) {
      cv::Mat rgb;
      cv::cvtColor(bgr, rgb, cv::COLOR_BGR2RGB);
      char name[32];
      std::snprintf(name, sizeof name, "frame_%06d", i);
      process(name, rgb);
    }
    if (written.empty()) throw clg::Error("infer: " + input + " has no decodable frames");
  }
  if (a.flag("json")) std::cout << written.dump(2) << "\n";
  return 0;
}

// The MonoIndoor++ training graph: forward, loss, backward and Adam.
struct MonoIndoorGraph {
  clg::models::MonoIndoorStep step;
};

MonoIndoorGraph build_monoindoor_graph(clg::Graph& g, const clg::models::MonoIndoorConfig& cfg, bool backward) {
  auto nets = clg::models::make_monoindoor_nets(g, cfg);
  auto inputs = clg::models::make_monoindoor_inputs(g, cfg);
  MonoIndoorGraph m{clg::models::build_monoindoor_step(g, nets, inputs)};
  if (backward) {
    auto grads = clg::backward(m.step.loss);
    clg::Optimizer opt({"adam", 1e-4});
    opt.build(g, grads);
  }
  return m;
}

int cmd_dump(int argc, char** argv) {
  Args a("dump", "Writes a model's graph as DOT (render with dot -Tsvg) or JSON, or prints its parameter summary.",
         {{"model", "NAME", "graph to dump: demo | monoindoor | monodepth2", "demo"},
          {"backward", "", "include the backward pass and optimizer", ""},
          {"format", "dot|json", "output format", "dot"},
          {"json", "", "same as --format json", ""},
          {"summary", "", "print parameters per module and totals instead of the graph", ""},
          {"out", "FILE", "write to FILE instead of standard output", ""},
          {"batch", "N", "batch size", ""},
          {"height", "H", "input height (monoindoor)", "256"},
          {"width", "W", "input width (monoindoor)", "320"},
          {"low-memory", "", "plan the backward pass without kept intermediates (as train --low-memory)", ""}});
  if (!a.parse(argc, argv)) return 0;
  std::string model = a.str("model");
  std::string format = a.flag("json") ? "json" : a.str("format");
  if (format != "dot" && format != "json") throw clg::Error("dump: --format must be dot or json, not '" + format + "'");
  bool bwd = a.flag("backward");
  clg::Graph g;
  g.options().keep_intermediates = !a.flag("low-memory");
  std::vector<int> outputs;
  if (model == "demo") {
    auto net = clg::models::build_demo_net(g, a.given("batch") ? a.integer("batch") : 256, 64, 1);
    if (bwd) {
      auto grads = clg::backward(net.loss);
      clg::Optimizer opt({"adam", 1e-2});
      opt.build(g, grads);
    }
    outputs = {net.loss.id(), net.pred.id()};
  } else if (model == "monoindoor" || model == "monodepth2") {
    auto cfg = model == "monoindoor" ? clg::models::MonoIndoorConfig{} : clg::models::MonoIndoorConfig::monodepth2();
    cfg.batch = a.given("batch") ? a.integer("batch") : 1;
    cfg.height = a.integer("height");
    cfg.width = a.integer("width");
    auto m = build_monoindoor_graph(g, cfg, bwd);
    outputs = {m.step.loss.id()};
  } else {
    throw clg::Error("dump: unknown --model '" + model + "' (available: demo, monoindoor, monodepth2)");
  }
  clg::DumpOptions d;
  d.include_gradients = bwd;
  std::string text;
  auto sched = clg::schedule_nodes(g, outputs);
  auto plan = clg::plan_memory(g, sched, outputs, 256);
  if (a.flag("summary")) {
    auto j = clg::to_json(g, d, &plan);
    json modules = json::object();
    int64_t total = 0;
    for (const auto& [name, count] : clg::models::parameter_counts(g)) {
      modules[name] = count;
      total += count;
    }
    json summary = {{"model", model},
                    {"parameters", modules},
                    {"total_parameters", total},
                    {"flops_per_step", j["totals"]["flops"]},
                    {"planned_peak_bytes", plan.arena_bytes},
                    {"naive_bytes", plan.naive_bytes},
                    {"gradient_bytes", plan.grad_bytes},
                    {"nodes", g.num_nodes()}};
    if (format == "json") {
      text = summary.dump(2) + "\n";
    } else {
      char line[256];
      text = "module                 parameters\n";
      for (const auto& [name, count] : clg::models::parameter_counts(g)) {
        std::snprintf(line, sizeof line, "%-20s %12lld  (%.2f M)\n", name.c_str(), static_cast<long long>(count),
                      static_cast<double>(count) * 1e-6);
        text += line;
      }
      std::snprintf(line, sizeof line,
                    "%-20s %12lld  (%.2f M)\n%.2f GFLOP per %s, planned activation memory %.1f MiB (%.1f MiB without "
                    "reuse), %zu nodes\n",
                    "total", static_cast<long long>(total), static_cast<double>(total) * 1e-6,
                    j["totals"]["flops"].get<double>() * 1e-9, bwd ? "training step" : "forward pass",
                    static_cast<double>(plan.arena_bytes) / (1 << 20), static_cast<double>(plan.naive_bytes) / (1 << 20),
                    g.num_nodes());
      text += line;
    }
  } else if (format == "dot") {
    text = clg::to_dot(g, d);
  } else {
    auto j = clg::to_json(g, d, &plan);
    json modules = json::object();
    for (const auto& [name, count] : clg::models::parameter_counts(g)) modules[name] = count;
    j["totals"]["parameters_per_module"] = modules;
    text = j.dump(1) + "\n";
  }
  std::string out = a.str("out");
  if (out.empty()) {
    std::cout << text;
  } else {
    std::ofstream f(out);
    if (!f) throw clg::Error("dump: cannot write " + out);
    f << text;
    if (!f) throw clg::Error("dump: error writing " + out);
  }
  return 0;
}

int cmd_bench_peak(int argc, char** argv) {
  Args a("bench peak",
         "Measures the machine's fp32 FMA peak: one thread per core, each running 12 independent register-resident "
         "FMA chains.",
         {{"threads", "N", "threads (0: one per hardware thread)", "0"}, {"json", "", "machine-readable output", ""}});
  if (!a.parse(argc, argv)) return 0;
  double peak = clg::measure_fp32_peak_gflops(static_cast<int>(a.integer("threads")));
  if (a.flag("json"))
    std::cout << json{{"fp32_peak_gflops", peak}, {"isa", clg::fp32_peak_isa()}}.dump(2) << "\n";
  else
    std::printf("fp32 FMA peak: %.1f GFLOP/s (%s)\n", peak, clg::fp32_peak_isa());
  return 0;
}

int cmd_bench(int argc, char** argv) {
  const char* usage =
      "usage: clgraph bench <kernel> [options]\n\nkernels:\n"
      "  gemm    matrix product: own tiled kernel and CLBlast, GFLOP/s and share of peak\n"
      "  peak    the machine's measured fp32 FMA peak\n"
      "  conv    conv2d forward / input-grad / weight-grad, GFLOP/s, share of peak\n"
      "  losses  warp, SSIM, photometric, smoothness forward/backward: GB/s vs measured bandwidth\n\n"
      "Run 'clgraph bench <kernel> --help' for its options.\n";
  if (argc < 1 || !std::strcmp(argv[0], "--help") || !std::strcmp(argv[0], "-h")) {
    std::fputs(usage, argc < 1 ? stderr : stdout);
    return argc < 1 ? 2 : 0;
  }
  std::string which = argv[0];
  if (which == "gemm") return clg::bench_gemm_main(argc, argv);
  if (which == "peak") return cmd_bench_peak(argc - 1, argv + 1);
  if (which == "conv") return clg::bench::bench_conv_main(argc, argv);
  if (which == "losses") return clg::bench::bench_losses_main(argc - 1, argv + 1);
  std::fprintf(stderr, "clgraph bench: unknown kernel '%s'\n%s", which.c_str(), usage);
  return 2;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2) {
    std::fputs(kUsage, stderr);
    return 2;
  }
  std::string cmd = argv[1];
  if (cmd == clg::kBuildHelperFlag) return clg::build_helper_main(argc, argv);
  try {
    if (cmd == "--help" || cmd == "-h" || cmd == "help") {
      std::fputs(kUsage, stdout);
      return 0;
    }
    if (cmd == "devices") return cmd_devices(argc - 2, argv + 2);
    if (cmd == "train") return cmd_train(argc - 2, argv + 2);
    if (cmd == "dump") return cmd_dump(argc - 2, argv + 2);
    if (cmd == "eval") return cmd_eval(argc - 2, argv + 2);
    if (cmd == "infer") return cmd_infer(argc - 2, argv + 2);
    if (cmd == "bench") return cmd_bench(argc - 2, argv + 2);
    std::fprintf(stderr, "clgraph: unknown command '%s'\n\n%s", cmd.c_str(), kUsage);
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "clgraph %s: error: %s\n", cmd.c_str(), e.what());
    return 1;
  }
}
