// build/clgraph: one program, one subcommand per job.
#include <csignal>
#include <cstdio>
#include <cstdlib>
#include <thread>
#include <cstring>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <string>

#include "app/cli.h"
#include "app/commands.h"
#include "bench/bench.h"
#include "bench/bench_conv.h"
#include "bench/bench_losses.h"
#include "bench/bench_tune.h"
#include "graph/autodiff.h"
#include "graph/dump.h"
#include "graph/plan.h"
#include "models/demo.h"
#include "models/monoindoor.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"
#include "train/demo.h"
#include "train/distributed.h"
#include "train/memory_report.h"
#include "train/optimizer.h"
#include "train/trainer.h"

namespace {

using clg::app::runtime_options;
using clg::cli::Args;
using nlohmann::json;

const char* kUsage =
    "usage: clgraph <command> [options]\n\n"
    "commands:\n"
    "  devices   list OpenCL devices and their limits\n"
    "  train     train MonoIndoor++ (default: on the embedded synthetic room), or the engine demo\n"
    "  eval      depth and pose metrics of trained weights against ground truth\n"
    "  infer     depth maps (16-bit PNG, colour PNG, .npy, PLY) from images, folders or videos\n"
    "  export    the inference weights of a checkpoint (no optimizer state): for eval and infer\n"
    "  dump      write a graph as DOT (for dot -Tsvg) or JSON\n"
    "  bench     benchmarks (gemm, conv, losses, peak, infer) and the tuner (tune)\n"
    "  options   every command's options with their types and accepted ranges\n\n"
    "Run 'clgraph <command> --help' for the options of a command.\n"
    "Environment: CLGRAPH_DEVICE, CLGRAPH_CACHE_DIR and the runtime's other switches; 'clgraph devices\n"
    "  --settings' lists every setting with its type, default and current value.\n";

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
  auto st = rt.cold_start().staging_report();
  if (st.staged) {
    char when[160];
    if (st.ready)
      std::snprintf(when, sizeof when, "; staged builds: specialised kernels swapped in %.1f s after start",
                    st.ready_seconds);
    else
      std::snprintf(when, sizeof when, "; staged builds: generic kernels to the end (specialised ones not compiled yet)");
    line += when;
  }
  auto h = rt.cold_start().helper_report();
  if (h.started) {
    line += "; build helper process: " + std::to_string(h.programs) + " programs, " + std::to_string(h.kernels) +
            " kernel launches";
    if (h.errors) line += ", " + std::to_string(h.errors) + " errors (first: " + h.first_error + ")";
  }
  return line;
}

// What the build helper did, for --json (null when none ran).
json helper_json(clg::Runtime& rt) {
  auto h = rt.cold_start().helper_report();
  if (!h.started) return nullptr;
  return json{{"programs", h.programs},
              {"program_builds", h.builds},
              {"kernel_launches", h.kernels},
              {"errors", h.errors},
              {"first_error", h.first_error}};
}

// Staged builds, for --json (null when the run did not stage).
json staging_json(clg::Runtime& rt) {
  auto st = rt.cold_start().staging_report();
  if (!st.staged) return nullptr;
  return json{{"specialised_ready", st.ready}, {"ready_seconds", st.ready ? json(st.ready_seconds) : json(nullptr)}};
}

int list_settings(bool as_json) {
  auto table = clg::setting_table();
  if (as_json) {
    json out = json::array();
    for (const auto& s : table)
      out.push_back({{"name", s.name},
                     {"type", s.type},
                     {"default", s.default_value},
                     {"value", s.value},
                     {"source", s.source},
                     {"help", s.help}});
    std::cout << out.dump(2) << "\n";
    return 0;
  }
  for (const auto& s : table) {
    const std::string default_text = s.default_value.empty() ? "unset" : s.default_value;
    std::printf("%s=%s  (%s, default %s; from the %s)\n", s.name.c_str(), s.value.c_str(), s.type.c_str(),
                default_text.c_str(), s.source == "scoped" ? "program" : s.source.c_str());
    std::printf("    %s\n", s.help.c_str());
  }
  return 0;
}

int cmd_devices(int argc, char** argv) {
  Args a = clg::app::devices_args();
  if (!a.parse(argc, argv)) return 0;
  if (a.flag("settings")) return list_settings(a.flag("json"));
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
  Args a = clg::app::train_demo_args();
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


// SIGINT (Ctrl-C) and SIGTERM (kill, a job scheduler's stop) end training
// after the current step with a checkpoint; the exit status is 128 + the
// signal's number, as a shell reports a signalled program.
volatile std::sig_atomic_t g_stop_signal = 0;
void on_stop_signal(int sig) {
  g_stop_signal = sig;
  clg::g_stop_training = true;
}

// Discards what is written to it: the training report of ranks other than 0.
struct NullBuffer : std::streambuf {
  int overflow(int c) override { return c; }
};

// A rank of a data-parallel job takes its device from its rank on the
// host: one GPU each where there are enough, else they share one device
// (a CPU: each rank's driver threads are its share of the cores). --device
// and CLGRAPH_DEVICE still choose.
std::string pick_rank_device(const clg::dist::Job& job, const std::string& given) {
  if (!job.active()) return given;
  // PoCL reads this when it starts (before any OpenCL call).
  if (job.local_size > 1 && !std::getenv("POCL_MAX_PTHREAD_COUNT")) {
    const unsigned cores = std::max(1u, std::thread::hardware_concurrency());
    const std::string share = std::to_string(std::max(1u, cores / static_cast<unsigned>(job.local_size)));
    setenv("POCL_MAX_PTHREAD_COUNT", share.c_str(), 0);
    setenv("POCL_CPU_MAX_CU_COUNT", share.c_str(), 0);
  }
  if (!given.empty() || !clg::settings().device.empty()) return given;
  std::vector<clg::DeviceInfo> gpus;
  for (const auto& d : clg::list_devices())
    if (d.is_gpu) gpus.push_back(d);
  if (gpus.empty()) return given;  // the default device, shared
  return std::to_string(gpus[static_cast<size_t>(job.local_rank) % gpus.size()].index);
}

int cmd_train_job(int argc, char** argv);

// A data-parallel job's ranks start MPI first; an error on one rank ends
// every rank (the others would wait for it) with a message naming it.
int cmd_train(int argc, char** argv) {
  const clg::dist::Job& job = clg::dist::init(&argc, &argv);
  if (!job.active()) {
    const int rc = cmd_train_job(argc, argv);
    clg::dist::finalize();
    return rc;
  }
  int rc = 0;
  try {
    rc = cmd_train_job(argc, argv);
  } catch (const std::exception& e) {
    clg::dist::abort_job(std::string("train: ") + e.what());
  }
  clg::dist::finalize();
  return rc;
}

// The training settings: --config's file, then the command line over it.
clg::TrainOptions train_options_from(const Args& a) {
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
    clg::app::check_train_config(j, a.str("config"), a);
    t = clg::TrainOptions::from_json(j, t);
  }
  auto text = [&](const char* option, std::string& field) {
    if (a.given(option)) field = a.str(option);
  };
  auto whole = [&](const char* option, auto& field) {
    if (a.given(option)) field = static_cast<std::decay_t<decltype(field)>>(a.integer(option));
  };
  text("data", t.data);
  text("format", t.format);
  if (a.given("frame-stride")) t.frame_stride = clg::data::FrameStrides::parse(a.str("frame-stride"), "--frame-stride");
  whole("synthetic-frames", t.synthetic_frames);
  text("val-split", t.val_split);
  whole("val-frames", t.synthetic_val_frames);
  whole("val-every", t.val_every);
  whole("val-images", t.eval_frames);
  whole("warmup-steps", t.warmup_steps);
  whole("pose-only-steps", t.pose_only_steps);
  if (a.flag("lr-cosine")) t.cosine_decay = true;
  text("init", t.init);
  text("dump-steps", t.dump_dir);
  whole("steps", t.steps);
  whole("epochs", t.epochs);
  if (a.given("lr")) t.lr = a.number("lr");
  whole("lr-drop-epoch", t.lr_drop_epoch);
  whole("checkpoint-every", t.checkpoint_every);
  text("out", t.out_dir);
  text("resume", t.resume);
  if (a.flag("no-eval")) t.evaluate = false;
  whole("workers", t.loader_workers);
  if (a.flag("low-memory")) t.keep_intermediates = false;
  whole("seed", t.seed);
  if (a.flag("sync-bn")) t.sync_bn = true;
  if (a.flag("check-replicas")) t.check_replicas = true;
  t.model.seed = t.seed;
  t.model = clg::app::apply_model_switches(a, t.model);
  return t;
}

json train_result_json(clg::Runtime& rt, const clg::TrainResult& r) {
  return json{{"steps", r.steps}, {"seconds", r.seconds}, {"compile_seconds", r.compile_seconds},
              {"build_helper", helper_json(rt)},
              {"staged_builds", staging_json(rt)},
              {"losses", r.losses}, {"interrupted", r.interrupted}, {"checkpoint", r.checkpoint},
              {"ranks", r.ranks}, {"allreduce_seconds", r.allreduce_seconds},
              {"allreduce_hidden_seconds", r.allreduce_hidden_seconds},
              {"eval_frames", r.eval_frames}, {"baseline", r.baseline},
              {"before", r.before}, {"after", r.after}, {"warnings", r.warnings}};
}

int cmd_train_job(int argc, char** argv) {
  for (int i = 0; i < argc; ++i)
    if (std::string(argv[i]) == "--demo") return cmd_train_demo(argc, argv);
  Args a = clg::app::train_args();
  if (!a.parse(argc, argv)) return 0;
  const clg::TrainOptions t = train_options_from(a);
  const clg::dist::Job& job = clg::dist::job();
  clg::RuntimeOptions ro = runtime_options(pick_rank_device(job, a.str("device")));
  ro.profile = a.flag("profile");
  // A profile times the kernels a long run runs: the specialised ones.
  if (ro.profile) ro.staging = clg::Staging::Off;
  const int64_t profile_top = a.integer("profile-top");
  if (profile_top > 0 && !ro.profile) throw clg::Error("train: --profile-top needs --profile");
  clg::Runtime rt(ro);
  NullBuffer null_buffer;
  std::ostream null_stream(&null_buffer);
  std::ostream& out = job.rank == 0 ? std::cout : null_stream;
  out << "device: " << rt.device().name << "\n";
  if (job.active())
    out << "ranks: " << job.size << " (" << job.local_size << " on this host; rank 0 writes the logs and checkpoints)\n";
  out << "configuration: " << t.to_json().dump() << "\n";
  std::signal(SIGINT, on_stop_signal);
  std::signal(SIGTERM, on_stop_signal);
  // Under mpirun a Ctrl-C ends the job (SIGTERM, SIGKILL a second later;
  // the last checkpoint stays whole), while SIGUSR1 to mpirun reaches every
  // rank, which then stop after the same step and checkpoint.
  if (job.active()) std::signal(SIGUSR1, on_stop_signal);
  auto r = clg::train(rt, t, out);
  const int status = r.interrupted ? 128 + (g_stop_signal ? g_stop_signal : SIGINT) : 0;
  if (job.rank != 0) return status;
  std::printf("%s\n", program_stats_line(rt).c_str());
  if (ro.profile) std::fputs(rt.profiler().table().c_str(), stdout);
  if (profile_top > 0) std::fputs(rt.profiler().launch_table(static_cast<size_t>(profile_top)).c_str(), stdout);
  if (a.flag("json")) std::cout << train_result_json(rt, r).dump(2) << "\n";
  return status;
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

// The parameter summary of a dumped graph, as text or JSON.
std::string dump_summary(const clg::Graph& g, const clg::DumpOptions& d, const clg::MemoryPlan& plan,
                         const std::string& model, const std::string& format, bool bwd) {
  auto j = clg::to_json(g, d, &plan);
  json modules = json::object();
  int64_t total = 0;
  for (const auto& [name, count] : clg::models::parameter_counts(g)) {
    modules[name] = count;
    total += count;
  }
  if (format == "json")
    return json{{"model", model},
                {"parameters", modules},
                {"total_parameters", total},
                {"flops_per_step", j["totals"]["flops"]},
                {"planned_peak_bytes", plan.arena_bytes},
                {"naive_bytes", plan.naive_bytes},
                {"peak_live_bytes", plan.peak_live_bytes},
                {"gradient_bytes", plan.grad_bytes},
                {"memory", clg::memory_breakdown(g, plan).to_json()},
                {"nodes", g.num_nodes()}}
               .dump(2) +
           "\n";
  char line[256];
  std::string text = "module                 parameters\n";
  for (const auto& [name, count] : clg::models::parameter_counts(g)) {
    std::snprintf(line, sizeof line, "%-20s %12lld  (%.2f M)\n", name.c_str(), static_cast<long long>(count),
                  static_cast<double>(count) * 1e-6);
    text += line;
  }
  std::snprintf(line, sizeof line,
                "%-20s %12lld  (%.2f M)\n%.2f GFLOP per %s, planned activation memory %.1f MiB (%.1f MiB live at "
                "the peak, %.1f MiB without reuse), %zu nodes\n",
                "total", static_cast<long long>(total), static_cast<double>(total) * 1e-6,
                j["totals"]["flops"].get<double>() * 1e-9, bwd ? "training step" : "forward pass",
                static_cast<double>(plan.arena_bytes) / (1 << 20),
                static_cast<double>(plan.peak_live_bytes) / (1 << 20), static_cast<double>(plan.naive_bytes) / (1 << 20),
                g.num_nodes());
  return text + line + "device memory: " + clg::memory_breakdown(g, plan).to_text() + "\n";
}

// The graph of dump --model: its outputs.
std::vector<int> build_dump_graph(clg::Graph& g, const Args& a, bool bwd) {
  std::string model = a.str("model");
  if (model == "demo") {
    auto net = clg::models::build_demo_net(g, a.given("batch") ? a.integer("batch") : 256, 64, 1);
    if (bwd) {
      auto grads = clg::backward(net.loss);
      clg::Optimizer opt({"adam", 1e-2});
      opt.build(g, grads);
    }
    return {net.loss.id(), net.pred.id()};
  }
  auto cfg = model == "monoindoor" ? clg::models::MonoIndoorConfig{} : clg::models::MonoIndoorConfig::monodepth2();
  cfg.batch = a.given("batch") ? a.integer("batch") : 1;
  cfg.height = a.integer("height");
  cfg.width = a.integer("width");
  return {build_monoindoor_graph(g, cfg, bwd).step.loss.id()};
}

int cmd_dump(int argc, char** argv) {
  Args a = clg::app::dump_args();
  if (!a.parse(argc, argv)) return 0;
  std::string format = a.flag("json") ? "json" : a.str("format");
  bool bwd = a.flag("backward");
  clg::Graph g;
  g.options().keep_intermediates = !a.flag("low-memory");
  std::vector<int> outputs = build_dump_graph(g, a, bwd);
  clg::DumpOptions d;
  d.include_gradients = bwd;
  std::string text;
  auto sched = clg::schedule_nodes(g, outputs);
  auto plan = clg::plan_memory(g, sched, outputs, 256);
  if (a.flag("summary")) {
    text = dump_summary(g, d, plan, a.str("model"), format, bwd);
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
  Args a = clg::app::bench_peak_args();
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
      "  losses  warp, SSIM, photometric, smoothness forward/backward: GB/s vs measured bandwidth\n"
      "  infer   depth inference over a folder of images, pipelined and one at a time: images/s\n"
      "  tune    time the GEMM and conv kernels' candidate parameters on this device and cache the fastest\n\n"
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
  if (which == "infer") return clg::app::cmd_bench_infer(argc - 1, argv + 1);
  if (which == "tune") return clg::bench::bench_tune_main(argc, argv);
  std::fprintf(stderr, "clgraph bench: unknown kernel '%s'\n%s", which.c_str(), usage);
  return 2;
}

int dispatch(const std::string& cmd, int argc, char** argv);

// options --check FILE: each line a JSON array of arguments ("train", "--lr",
// "nan"), run through the command's own option parsing, which stops there
// (cli::set_check_only); the results as one JSON array.
int check_command_lines(const std::string& path) {
  std::ifstream f(path);
  if (!f) throw clg::Error("options: cannot read --check " + path);
  json results = json::array();
  clg::cli::set_check_only(true);
  std::string line;
  for (int n = 1; std::getline(f, line); ++n) {
    if (line.empty()) continue;
    std::vector<std::string> args;
    try {
      args = json::parse(line).get<std::vector<std::string>>();
    } catch (const std::exception& e) {
      throw clg::Error(path + ":" + std::to_string(n) + ": not a JSON array of strings: " + e.what());
    }
    if (args.empty()) throw clg::Error(path + ":" + std::to_string(n) + ": no command");
    std::vector<char*> argv;
    for (auto& s : args) argv.push_back(s.data());
    json r = {{"args", args}, {"code", 0}, {"error", ""}};
    try {
      r["code"] = dispatch(args[0], static_cast<int>(argv.size()) - 1, argv.data() + 1);
    } catch (const std::exception& e) {
      r["code"] = 1;
      r["error"] = e.what();
    }
    results.push_back(r);
  }
  clg::cli::set_check_only(false);
  std::cout << results.dump(1) << "\n";
  return 0;
}

int cmd_options(int argc, char** argv) {
  Args a = clg::app::options_args();
  if (!a.parse(argc, argv)) return 0;
  if (!a.str("check").empty()) return check_command_lines(a.str("check"));
  auto commands = clg::app::all_commands();
  if (a.flag("json")) {
    json out = json::array();
    for (const auto& c : commands) out.push_back(c.to_json());
    std::cout << out.dump(1) << "\n";
    return 0;
  }
  for (const auto& c : commands) {
    std::cout << "clgraph " << c.command() << "\n";
    for (const auto& o : c.options())
      std::cout << "  --" << o.name << ": " << (o.type == clg::cli::Type::Text ? "text" : o.accepts())
                << (o.default_value.empty() ? "" : " (default " + o.default_value + ")") << "\n";
  }
  return 0;
}

// A command and its arguments (after the command's name); errors propagate.
int dispatch(const std::string& cmd, int argc, char** argv) {
  if (cmd == "--help" || cmd == "-h" || cmd == "help") {
    std::fputs(kUsage, stdout);
    return 0;
  }
  if (cmd == "devices") return cmd_devices(argc, argv);
  if (cmd == "train") return cmd_train(argc, argv);
  if (cmd == "dump") return cmd_dump(argc, argv);
  if (cmd == "eval") return clg::app::cmd_eval(argc, argv);
  if (cmd == "infer") return clg::app::cmd_infer(argc, argv);
  if (cmd == "export") return clg::app::cmd_export(argc, argv);
  if (cmd == "options") return cmd_options(argc, argv);
  if (cmd == "bench") return cmd_bench(argc, argv);
  std::fprintf(stderr, "clgraph: unknown command '%s'\n\n%s", cmd.c_str(), kUsage);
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
    clg::check_settings();
    return dispatch(cmd, argc - 2, argv + 2);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "clgraph %s: error: %s\n", cmd.c_str(), e.what());
    return 1;
  }
}
