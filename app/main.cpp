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
#include "graph/autodiff.h"
#include "graph/dump.h"
#include "graph/plan.h"
#include "models/demo.h"
#include "models/monoindoor.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "train/demo.h"
#include "train/optimizer.h"

namespace {

using clg::cli::Args;
using nlohmann::json;

const char* kUsage =
    "usage: clgraph <command> [options]\n\n"
    "commands:\n"
    "  devices   list OpenCL devices and their limits\n"
    "  train     train a network (today: the engine demo MLP) and print the falling loss\n"
    "  dump      write a graph as DOT (for dot -Tsvg) or JSON\n"
    "  bench     kernel benchmarks (gemm, peak)\n\n"
    "Run 'clgraph <command> --help' for the options of a command.\n"
    "Environment: CLGRAPH_DEVICE (device index or name), CLGRAPH_CACHE_DIR (kernel binary cache).\n";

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

int cmd_train(int argc, char** argv) {
  Args a("train",
         "Trains the engine demo: an MLP (2-64-64-1, tanh) regressing sin(1.5x)cos(1.5y) with Adam on the device.",
         {{"device", "SEL", "device index or name substring", ""},
          {"steps", "N", "training steps", "300"},
          {"batch", "N", "batch size", "256"},
          {"hidden", "N", "hidden width", "64"},
          {"lr", "X", "Adam learning rate", "0.01"},
          {"seed", "N", "seed of weights and data", "1"},
          {"profile", "", "print a per-kernel time table at the end", ""},
          {"json", "", "print the result as JSON", ""}});
  if (!a.parse(argc, argv)) return 0;
  clg::RuntimeOptions ro;
  ro.device = a.str("device");
  ro.profile = a.flag("profile");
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
                      {"losses", r.losses}}
                     .dump(2)
              << "\n";
  } else {
    std::printf("loss %.6f -> %.6f (%.1fx lower) in %d steps, %.2f s (%.1f steps/s), graph compiled in %.2f s\n",
                r.first_loss, r.final_loss, r.first_loss / r.final_loss, o.steps, r.seconds, o.steps / r.seconds,
                r.compile_seconds);
  }
  if (ro.profile) std::fputs(rt.profiler().table().c_str(), stdout);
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
          {"width", "W", "input width (monoindoor)", "320"}});
  if (!a.parse(argc, argv)) return 0;
  std::string model = a.str("model");
  std::string format = a.flag("json") ? "json" : a.str("format");
  if (format != "dot" && format != "json") throw clg::Error("dump: --format must be dot or json, not '" + format + "'");
  bool bwd = a.flag("backward");
  clg::Graph g;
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
      "  losses  warp, SSIM, photometric, smoothness forward/backward: GB/s vs measured bandwidth\n\n"
      "Run 'clgraph bench <kernel> --help' for its options.\n";
  if (argc < 1 || !std::strcmp(argv[0], "--help") || !std::strcmp(argv[0], "-h")) {
    std::fputs(usage, argc < 1 ? stderr : stdout);
    return argc < 1 ? 2 : 0;
  }
  std::string which = argv[0];
  if (which == "gemm") return clg::bench_gemm_main(argc, argv);
  if (which == "peak") return cmd_bench_peak(argc - 1, argv + 1);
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
  try {
    if (cmd == "--help" || cmd == "-h" || cmd == "help") {
      std::fputs(kUsage, stdout);
      return 0;
    }
    if (cmd == "devices") return cmd_devices(argc - 2, argv + 2);
    if (cmd == "train") return cmd_train(argc - 2, argv + 2);
    if (cmd == "dump") return cmd_dump(argc - 2, argv + 2);
    if (cmd == "bench") return cmd_bench(argc - 2, argv + 2);
    std::fprintf(stderr, "clgraph: unknown command '%s'\n\n%s", cmd.c_str(), kUsage);
    return 2;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "clgraph %s: error: %s\n", cmd.c_str(), e.what());
    return 1;
  }
}
