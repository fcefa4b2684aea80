// Every command's options with their types and accepted ranges. The ranges
// are what the program can run, with room: sizes the device can hold,
// counts a run can reach, and weights and rates that give a trainable loss.
#include <cstdint>
#include <limits>

#include "app/commands.h"
#include "bench/bench.h"
#include "bench/bench_conv.h"
#include "bench/bench_losses.h"
#include "bench/bench_tune.h"
#include "runtime/build_helper.h"
#include "runtime/cl_error.h"

namespace clg::app {

using cli::Args;
using cli::Bounds;
using cli::Option;

namespace {

constexpr int64_t kMaxSeed = std::numeric_limits<int64_t>::max();
constexpr int64_t kMaxSteps = 1000000000;
constexpr int64_t kMaxSide = 4096;  // pixels of the network input, either side

Option side(const std::string& name, const std::string& help, const std::string& dflt) {
  return cli::integer(name, name == "height" ? "H" : "W", help, dflt, 32, kMaxSide, 32);
}

const std::vector<std::string> kFormats = {"auto",    "dvmvs",        "tum",    "7scenes", "scannet", "euroc",
                                           "nyu_raw", "nyu_labelled", "folder", "video",   "synthetic"};

std::vector<Option> model_switches() {
  return {cli::flag("monodepth2", "every MonoIndoor++ switch off: exactly Monodepth2"),
          cli::on_off("residual-pose", "residual pose module", "on"),
          cli::integer("residual-iterations", "K", "residual pose iterations", "1", 1, 8),
          cli::on_off("depth-factorization", "scale network and depth factorisation", "on"),
          cli::on_off("attention", "self-attention in the scale network", "on"),
          cli::on_off("probabilistic-scale", "probabilistic (soft-argmin) scale head", "on"),
          cli::on_off("coords", "coordinate channels in the pose encoder", "on"),
          cli::on_off("depth-consistency", "depth consistency loss", "on"),
          cli::number("gamma", "X", "depth consistency weight", "0.035", Bounds{0, 10}),
          cli::integer("coarse-photometric", "S", "also a photometric term on images averaged down to 1/2^S, whose "
                       "gradient reaches motions of many pixels (0: off; not in the papers)", "0", 0, 5),
          side("height", "training height", "256"),
          side("width", "training width", "320"),
          cli::integer("batch", "N", "batch size", "12", 1, 1024)};
}

// Options of a command that predicts with trained weights.
std::vector<Option> weights_options() {
  return {cli::text("weights", "FILE",
                    "a training checkpoint, a weights-only file (clgraph export) or converted weights (.safetensors)"),
          cli::choice("model", "the architecture, for weights that store no configuration (default: what their "
                               "tensors show)", "", {"monoindoor", "monodepth2"}),
          side("height", "network input height (default: the weights' training height)", ""),
          side("width", "network input width (default: the weights' training width)", ""),
          cli::text("device", "SEL", "device index or name substring")};
}

}  // namespace

Args devices_args() {
  return Args("devices", "Lists every OpenCL device of every platform with its key limits.",
              {cli::flag("json", "machine-readable output"),
               cli::flag("settings", "list the environment settings (CLGRAPH_*) instead: type, default, current "
                                     "value and where it comes from")});
}

Args train_args() {
  std::vector<Option> opts = {
      cli::flag("demo", "train the engine demo MLP instead (see train --demo --help)"),
      cli::text("config", "FILE", "JSON file of training settings (the command line overrides it)"),
      cli::text("data", "PATH", "dataset folder or video, or 'synthetic' for the embedded room", "synthetic"),
      cli::choice("format", "dataset layout", "auto", kFormats),
      cli::text("frame-stride", "N",
                "distance of the source frames from the target, in frames: one for every sequence, or N1,N2,... "
                "one per sequence in the dataset's order (each in [1, 100])",
                "1"),
      cli::integer("synthetic-frames", "N", "frames of the embedded room's training walk", "90", 3, 100000),
      cli::text("val-split", "SPEC",
                "held-out frames, never trained on: auto (the embedded room: a second walk through it; a dataset: "
                "none), none, last:N, last:N1,N2,... (one count per sequence, in the dataset's order), or a fraction in (0, 1) "
                "of each sequence from its end",
                "auto"),
      cli::integer("val-frames", "N", "frames of the embedded room's held-out walk", "24", 3, 100000),
      cli::integer("val-images", "N", "images of each held-out sequence that the scores before, during and after "
                   "training use, spread evenly over it (0: every one; the pose metrics use the first N + 1 frames)",
                   "12", 0, 100000),
      cli::integer("val-every", "N", "score the held-out frames every N steps into log.jsonl and loss.png (0: before "
                   "and after only)", "0", 0, kMaxSteps),
      cli::integer("warmup-steps", "N", "raise the learning rate linearly over the first N steps", "0", 0, kMaxSteps),
      cli::integer("pose-only-steps", "N", "train only the pose networks for the first N steps (the depth networks' "
                   "learning rate is 0, then rises over --warmup-steps), so that the pose finds the camera's motion "
                   "before depth follows", "0", 0, kMaxSteps),
      cli::flag("lr-cosine", "after the warm-up, lower the learning rate along a half cosine to 5% of --lr at the "
                             "last step"),
      cli::text("init", "FILE", "start from these weights (converted or trained); unlike --resume, a fresh run"),
      cli::text("dump-steps", "DIR", "write the configuration, the initial weights and every step's inputs there "
                "(tools/side_by_side.py)"),
      cli::integer("steps", "N", "stop after N steps (0: run the epochs)", "0", 0, kMaxSteps),
      cli::integer("epochs", "N", "epochs", "40", 1, 100000),
      cli::number("lr", "X", "Adam learning rate", "1e-4", Bounds{0, 1, true}),
      cli::integer("lr-drop-epoch", "N", "epoch from which the learning rate is multiplied by 0.1", "20", 0, 100000),
      cli::integer("checkpoint-every", "N", "write a checkpoint every N steps (always at the end)", "0", 0, kMaxSteps),
      cli::text("out", "DIR", "output folder: checkpoint, log.jsonl, loss.png, depth.png", "runs/latest"),
      cli::text("resume", "FILE", "continue from a checkpoint"),
      cli::flag("no-eval", "skip the metrics before and after training"),
      cli::integer("workers", "N", "data loader threads (0: load in the training thread)", "2", 0, 64),
      cli::flag("low-memory", "keep no forward intermediates for the gradients: about a quarter less activation "
                              "memory, slower steps"),
      cli::integer("seed", "N", "seed of weights, data order and augmentation", "0", 0, kMaxSeed),
      cli::flag("sync-bn", "under mpirun: batch norm statistics over every rank's batch (SyncBatchNorm) instead of "
                           "each rank's own"),
      cli::flag("check-replicas", "under mpirun: after every step, compare a checksum of every rank's weights and "
                                  "optimizer state with rank 0's (slow; a check of the job)"),
      cli::text("device", "SEL", "device index or name substring (under mpirun: default, one GPU per local rank)"),
      cli::flag("profile", "print a per-kernel time table at the end"),
      cli::integer("profile-top", "N", "with --profile, also the N launches (node:kernel) that took longest", "0", 0,
                   100000),
      cli::flag("json", "print the result as JSON at the end")};
  for (auto& o : model_switches()) opts.push_back(o);
  return Args("train", "Trains MonoIndoor++ (spec sections 1-2) self-supervised on a video; prints metrics before and after.",
              opts);
}

Args train_demo_args() {
  return Args("train --demo",
              "Trains the engine demo: an MLP (2-64-64-1, tanh) regressing sin(1.5x)cos(1.5y) with Adam on the device.",
              {cli::text("device", "SEL", "device index or name substring"),
               cli::integer("steps", "N", "training steps", "300", 1, kMaxSteps),
               cli::integer("batch", "N", "batch size", "256", 1, 1 << 20),
               cli::integer("hidden", "N", "hidden width", "64", 1, 4096),
               cli::number("lr", "X", "Adam learning rate", "0.01", Bounds{0, 1, true}),
               cli::integer("seed", "N", "seed of weights and data", "1", 0, kMaxSeed),
               cli::flag("profile", "print a per-kernel time table at the end"),
               cli::flag("json", "print the result as JSON"),
               cli::flag("demo", "(selects this demo)")});
}

Args eval_args() {
  std::vector<Option> opts = {
      cli::text("data", "PATH", "dataset with ground truth, or 'synthetic'"),
      cli::choice("format", "dataset layout", "auto", kFormats),
      cli::choice("protocol", "depth evaluation protocol", "generic", {"nyu", "euroc", "scannet", "7scenes", "kitti", "generic"}),
      cli::number("cap", "M", "depth cap in metres (0: the protocol's)", "0", Bounds{0, 1000}),
      cli::integer("max-frames", "N", "frames per sequence, evenly spaced (0: all)", "0", 0, kMaxSteps),
      cli::text("save-pred", "DIR", "write every prediction as float32 .npy named after its frame"),
      cli::flag("baseline", "score a constant depth and zero motion instead of the weights"),
      cli::text("val-split", "SPEC",
                "score only the frames that train --val-split SPEC holds out: none (all frames), auto (the embedded "
                "room's second walk), last:N, last:N1,N2,..., or a fraction in (0, 1) of each sequence from its end",
                "none"),
      cli::integer("val-frames", "N", "frames of the embedded room's held-out walk (--val-split auto)", "24", 3, 100000),
      cli::flag("json", "machine-readable output")};
  for (auto& o : weights_options()) opts.push_back(o);
  return Args("eval",
              "Depth (abs_rel, sq_rel, rmse, rmse_log, log10, delta1-3, median scaling) and pose (ATE, snippet ATE, "
              "RPE) metrics. Pose metrics need weights with a pose network; depth-only weights give depth metrics.",
              opts);
}

Args infer_args() {
  std::vector<Option> opts = {
      cli::text("input", "PATH", "image, folder of images, or video file"),
      cli::text("out", "DIR", "output folder", "infer_out"),
      cli::flag("save-raw", "also write float32 disparity and depth as .npy"),
      cli::flag("ply", "also write a PLY point cloud (needs --intrinsics)"),
      cli::text("intrinsics", "FILE", "camera intrinsics for the PLY (fx fy cx cy, or 3x3)"),
      cli::choice("pipeline",
                  "read, network and write on three threads: auto (on, unless the device is the CPU, whose cores "
                  "the network already fills), on or off",
                  "auto", {"auto", "on", "off"}),
      cli::integer("batch", "N",
                   "images per run of the network (a folder or a video; the last run takes what is left): "
                   "the same depth maps as one at a time, in fewer, larger launches",
                   "1", 1, 64),
      cli::flag("json", "print the written files as JSON")};
  for (auto& o : weights_options()) opts.push_back(o);
  return Args("infer",
              "Depth maps from an image, a folder of images or a video: 16-bit depth PNG (mm) and colour-mapped "
              "disparity PNG. Needs only the depth network's weights (encoder, decoder and, with depth "
              "factorisation, the scale network).",
              opts);
}

Args export_args() {
  return Args("export",
              "Writes the inference weights of a training checkpoint: parameters and BatchNorm statistics with the "
              "model configuration, without the optimizer's moments (about a third of the checkpoint).",
              {cli::text("weights", "FILE", "training checkpoint (.safetensors)"),
               cli::text("out", "FILE", "weights-only file to write (.safetensors)")});
}

Args dump_args() {
  return Args("dump", "Writes a model's graph as DOT (render with dot -Tsvg) or JSON, or prints its parameter summary.",
              {cli::choice("model", "graph to dump", "demo", {"demo", "monoindoor", "monodepth2"}),
               cli::flag("backward", "include the backward pass and optimizer"),
               cli::choice("format", "output format", "dot", {"dot", "json"}),
               cli::flag("json", "same as --format json"),
               cli::flag("summary", "print parameters per module and totals instead of the graph"),
               cli::text("out", "FILE", "write to FILE instead of standard output"),
               cli::integer("batch", "N", "batch size (default: 256 for demo, 1 for the depth models)", "", 1, 1024),
               side("height", "input height (monoindoor)", "256"),
               side("width", "input width (monoindoor)", "320"),
               cli::flag("low-memory", "plan the backward pass without kept intermediates (as train --low-memory)")});
}

Args bench_infer_args() {
  return Args("bench infer",
              "Depth inference over a folder of images as `infer` runs it (decoding, network, resizing, PNG "
              "writing), pipelined and one image at a time, in one run: images/s and the share of the time in "
              "the network. Without --weights the network has its seeded initial weights. With --serve it times "
              "only the network instead: it prints one JSON line when ready, then reads lines 'R' from stdin and "
              "answers each with a JSON line {\"seconds\": [...]}, R runs of the network on --batch images "
              "(bench/infer_vs_torch.py pairs them with PyTorch's); it ends at the end of its input.",
              {cli::text("weights", "FILE", "weights or checkpoint (default: seeded initial weights)"),
               cli::choice("model", "architecture without --weights", "monoindoor", {"monoindoor", "monodepth2"}),
               cli::integer("height", "H", "network input height", "256", 32, 4096, 32),
               cli::integer("width", "W", "network input width", "320", 32, 4096, 32),
               cli::integer("batch", "N", "images per run of the network (as infer --batch)", "1", 1, 64),
               cli::integer("images", "N", "images in the folder", "20", 1, 100000),
               cli::integer("image-height", "H", "the images' height", "480", 8, 8192),
               cli::integer("image-width", "W", "the images' width", "640", 8, 8192),
               cli::flag("profile", "also a per-kernel time table of the one-at-a-time pass's network runs"),
               cli::integer("profile-top", "N", "with --profile, also the N launches (node:kernel) that took longest",
                            "0", 0, 100000),
               cli::flag("serve", "time the network's runs on request from stdin (see above)"),
               cli::text("device", "SEL", "device index or name substring"),
               cli::flag("json", "machine-readable output")});
}

Args bench_peak_args() {
  return Args("bench peak",
              "Measures the machine's fp32 FMA peak: one thread per core, each running 12 independent "
              "register-resident FMA chains.",
              {cli::integer("threads", "N", "threads (0: one per hardware thread)", "0", 0, 1024),
               cli::flag("json", "machine-readable output")});
}

Args options_args() {
  return Args("options",
              "Lists every command's options with their types and accepted ranges, or checks command lines "
              "against them without running anything.",
              {cli::flag("json", "machine-readable output"),
               cli::text("check", "FILE",
                         "check each line of FILE, a JSON array of arguments such as [\"train\", \"--lr\", \"0.1\"]; "
                         "print each line's exit status and error as JSON")});
}

// A cold start builds kernels in a helper process too: this executable,
// rerun with kBuildHelperFlag (runtime/build_helper.h).
RuntimeOptions runtime_options(const std::string& device) {
  RuntimeOptions ro;
  ro.device = device;
  ro.build_helper = this_executable();
  // Benchmarks keep Staging::Off: they time the specialised kernels.
  ro.staging = Staging::Auto;
  return ro;
}

std::vector<Args> all_commands() {
  return {devices_args(), train_args(),      train_demo_args(),          eval_args(),
          infer_args(),   export_args(),     dump_args(),                bench_gemm_args(),
          bench_peak_args(), bench_infer_args(), bench::bench_conv_args(), bench::bench_losses_args(),
          bench::bench_tune_args(), options_args()};
}

models::MonoIndoorConfig apply_model_switches(const Args& a, models::MonoIndoorConfig c) {
  if (a.flag("monodepth2")) {
    // Only the architecture switches: the other model settings of a --config
    // file (dropout, automask noise, loss weights) still apply.
    const auto md2 = models::MonoIndoorConfig::monodepth2();
    c.residual_pose = md2.residual_pose;
    c.depth_factorization = md2.depth_factorization;
    c.coord_encoding = md2.coord_encoding;
    c.depth_consistency = md2.depth_consistency;
    c.scale.attention = md2.scale.attention;
    c.scale.probabilistic = md2.scale.probabilistic;
  }
  if (a.given("residual-pose")) c.residual_pose = a.on("residual-pose");
  if (a.given("residual-iterations")) c.residual_iterations = static_cast<int>(a.integer("residual-iterations"));
  if (a.given("depth-factorization")) c.depth_factorization = a.on("depth-factorization");
  if (a.given("attention")) c.scale.attention = a.on("attention");
  if (a.given("probabilistic-scale")) c.scale.probabilistic = a.on("probabilistic-scale");
  if (a.given("coords")) c.coord_encoding = a.on("coords");
  if (a.given("depth-consistency")) c.depth_consistency = a.on("depth-consistency");
  if (a.given("gamma")) c.consistency_weight = a.number("gamma");
  if (a.given("coarse-photometric")) c.coarse_photometric_scale = static_cast<int>(a.integer("coarse-photometric"));
  if (a.given("height")) c.height = a.integer("height");
  if (a.given("width")) c.width = a.integer("width");
  if (a.given("batch")) c.batch = a.integer("batch");
  c.validate();
  return c;
}

namespace {

// The keys of a training configuration file that a command-line option also
// sets ("model" keys nested), and the option that declares their range.
const std::vector<std::pair<std::string, std::string>> kConfigKeys = {
    {"frame_stride", "frame-stride"},  {"synthetic_frames", "synthetic-frames"}, {"loader_workers", "workers"},
    {"epochs", "epochs"},              {"lr_drop_epoch", "lr-drop-epoch"},       {"lr", "lr"},
    {"steps", "steps"},                {"checkpoint_every", "checkpoint-every"}, {"seed", "seed"},
    {"format", "format"},              {"model.height", "height"},               {"model.width", "width"},
    {"model.batch", "batch"},          {"model.residual_iterations", "residual-iterations"},
    {"model.consistency_weight", "gamma"}, {"model.coarse_photometric_scale", "coarse-photometric"},
    {"synthetic_val_frames", "val-frames"}, {"val_every", "val-every"},
    {"warmup_steps", "warmup-steps"},  {"eval_frames", "val-images"},          {"pose_only_steps", "pose-only-steps"}};

}  // namespace

// Keys without an option of their own. The model's ranges are what
// MonoIndoorConfig::validate() and the networks can take, with room.
const std::vector<std::pair<std::string, Option>>& config_only_keys() {
  auto model_number = [](const std::string& key, const std::string& help, Bounds b) {
    return std::pair<std::string, Option>{"model." + key, cli::number(key, "X", help, "", b)};
  };
  auto model_integer = [](const std::string& key, const std::string& help, int64_t lo, int64_t hi) {
    return std::pair<std::string, Option>{"model." + key, cli::integer(key, "N", help, "", lo, hi)};
  };
  static const std::vector<std::pair<std::string, Option>> keys = {
      {"lr_gamma", cli::number("lr_gamma", "X", "learning-rate factor from lr_drop_epoch on", "", Bounds{0, 1, true})},
      {"cosine_floor", cli::number("cosine_floor", "X", "the cosine decay's last rate as a fraction of lr", "",
                                   Bounds{0, 1, false})},
      model_integer("num_scales", "scales of the loss", 1, 4),
      model_number("scale_d_max", "the scale network's largest depth, metres", Bounds{0, 1000, true}),
      model_integer("scale_bins", "bins of the probabilistic scale head", 2, 1024),
      model_integer("attention_heads", "heads of the scale network's attention (dividing 512)", 1, 512),
      model_integer("attention_key_dim", "the attention's key width (a multiple of the heads)", 1, 4096),
      model_number("scale_dropout", "dropout of the scale network", Bounds{0, 1, false, true}),
      model_number("scale_min_fraction", "the smallest scale as a fraction of scale_d_max", Bounds{0, 1}),
      model_number("ssim_weight", "SSIM's share of the photometric error (alpha)", Bounds{0, 1}),
      model_number("smoothness_weight", "the disparity smoothness weight (tau)", Bounds{0, 10}),
      model_number("min_depth", "the depth range's near end without factorisation, metres", Bounds{0, 1000, true}),
      model_number("max_depth", "the depth range's far end without factorisation, metres", Bounds{0, 1000, true}),
      model_number("relative_min_depth", "r_min of the relative depth", Bounds{0, 1, true, true}),
      model_number("automask_noise_std", "the automask's tie-breaking noise", Bounds{0, 1}),
      model_number("coarse_photometric_weight", "the coarse photometric term's weight", Bounds{0, 100}),
      model_integer("seed", "seed of the weights (train --seed sets it too)", 0, kMaxSeed)};
  return keys;
}

namespace {

const nlohmann::json* lookup(const nlohmann::json& j, const std::string& dotted) {
  const nlohmann::json* at = &j;
  size_t start = 0;
  for (size_t dot; start <= dotted.size(); start = dot + 1) {
    dot = dotted.find('.', start);
    if (dot == std::string::npos) dot = dotted.size();
    std::string key = dotted.substr(start, dot - start);
    if (!at->is_object() || !at->contains(key)) return nullptr;
    at = &(*at)[key];
  }
  return at;
}

std::string as_option_text(const nlohmann::json& v) { return v.is_string() ? v.get<std::string>() : v.dump(); }

}  // namespace

void check_train_config(const nlohmann::json& j, const std::string& path, const Args& a) {
  for (const auto& [key, option] : kConfigKeys)
    if (const auto* v = lookup(j, key)) a.find(option).check(path + ": \"" + key + "\" (as --" + option + ")", as_option_text(*v));
  for (const auto& [key, option] : config_only_keys())
    if (const auto* v = lookup(j, key)) option.check(path + ": \"" + key + "\"", as_option_text(*v));
}

}  // namespace clg::app
