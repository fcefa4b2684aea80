// `clgraph bench losses`: forward and backward of the loss-side ops at the
// training shape. Each op's kernels are timed with OpenCL profiling events;
// bytes are the ops' own counts (every input and output touched once: the
// minimum traffic of a fused op), compared with a measured triad bandwidth.
#include "bench/bench_losses.h"

#include <CL/cl.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <functional>
#include <iostream>
#include <map>
#include <nlohmann/json.hpp>
#include <set>
#include <string>

#include "app/cli.h"
#include "bench/bench.h"
#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/ops.h"
#include "graph/ops/geometry.h"
#include "graph/ops/loss.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"

namespace clg::bench {
namespace {

const char* kTriad = R"CL(
__kernel void triad(__global float4* restrict a, __global const float4* restrict b,
                    __global const float4* restrict c, const float s) {
  const size_t i = get_global_id(0);
  a[i] = b[i] + s * c[i];
}
)CL";

struct Case {
  std::string name;
  std::set<std::string> fwd_ops, bwd_ops;
  // Builds the op under test on inputs it creates; returns the output and
  // the tensors to differentiate with respect to.
  std::function<std::pair<Tensor, std::vector<Tensor>>(Graph&)> build;
};

struct Timing {
  double ms = 0, bytes = 0, flops = 0;
};

std::map<std::string, Timing> time_case(Runtime& rt, const Case& c, int repeat) {
  Graph g(DType::F32);
  auto [out, wrt] = c.build(g);
  // sum(out * w) drives every output element with a distinct gradient.
  Tensor w = g.input("bench_weights", out.shape());
  Tensor loss = sum(mul(out, w));
  Gradients gr = backward(loss, wrt);
  std::vector<Tensor> outs = {loss};
  for (auto& t : wrt) outs.push_back(gr[t]);
  StateStore store(rt);
  Executable exe(rt, g, store, {outs});
  for (size_t i = 0; i < g.num_tensors(); ++i) {
    const auto& t = g.tensor(static_cast<int>(i));
    if (t.kind != TensorKind::Input) continue;
    Tensor h(&g, t.id);
    exe.set_input(h, Init::uniform(0.05, 1.0, 17 + i).materialise(h.numel()));
  }
  std::map<std::string, std::string> op_of_label;
  for (const auto& n : g.nodes()) op_of_label[n.label] = n.op;
  warm_up(kBenchWarmupSeconds, [&] {
    exe.run();
    exe.finish();
    rt.profiler().reset();
  });
  for (int r = 0; r < repeat; ++r) exe.run();
  exe.finish();
  rt.profiler().collect();
  std::map<std::string, Timing> res;
  for (const auto& s : rt.profiler().stats()) {
    std::string label = s.name.substr(0, s.name.rfind(':'));
    auto it = op_of_label.find(label);
    if (it == op_of_label.end()) continue;
    const char* phase = c.fwd_ops.count(it->second) ? "forward" : c.bwd_ops.count(it->second) ? "backward" : nullptr;
    if (!phase) continue;
    Timing& t = res[phase];
    t.ms += s.total_ns * 1e-6 / repeat;
    t.bytes += s.bytes / static_cast<double>(s.calls) * (static_cast<double>(s.calls) / repeat);
    t.flops += s.flops / static_cast<double>(s.calls) * (static_cast<double>(s.calls) / repeat);
  }
  rt.profiler().reset();
  return res;
}

}  // namespace

double measure_stream_bandwidth_gbs(Runtime& rt) {
  const size_t n4 = (64u << 20) / 16;  // float4 elements per 64 MiB array
  cl_int err = CL_SUCCESS;
  const char* src = kTriad;
  cl_program prog = clCreateProgramWithSource(rt.context(), 1, &src, nullptr, &err);
  CLG_CHECK(err, "triad program");
  cl_device_id dev = rt.device().id;
  CLG_CHECK(clBuildProgram(prog, 1, &dev, "", nullptr, nullptr), "building the triad kernel");
  cl_kernel k = clCreateKernel(prog, "triad", &err);
  CLG_CHECK(err, "triad kernel");
  DeviceBuffer a = rt.alloc(n4 * 16, "triad a"), b = rt.alloc(n4 * 16, "triad b"), c = rt.alloc(n4 * 16, "triad c");
  rt.fill_zero(b->mem, 0, n4 * 16, "triad b");
  rt.fill_zero(c->mem, 0, n4 * 16, "triad c");
  float s = 3.0f;
  clSetKernelArg(k, 0, sizeof(cl_mem), &a->mem);
  clSetKernelArg(k, 1, sizeof(cl_mem), &b->mem);
  clSetKernelArg(k, 2, sizeof(cl_mem), &c->mem);
  clSetKernelArg(k, 3, sizeof(float), &s);
  size_t global = n4, local = std::min<size_t>(256, rt.device().max_work_group_size);
  double best = 0;
  // Best of five: the first pass also pays page faults and frequency ramp-up.
  for (int pass = 0; pass < 5; ++pass) {
    rt.finish();
    auto t0 = std::chrono::steady_clock::now();
    CLG_CHECK(clEnqueueNDRangeKernel(rt.queue(), k, 1, nullptr, &global, &local, 0, nullptr, nullptr), "triad");
    rt.finish();
    double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    best = std::max(best, 3.0 * static_cast<double>(n4 * 16) / secs * 1e-9);
  }
  clReleaseKernel(k);
  clReleaseProgram(prog);
  return best;
}

cli::Args bench_losses_args() {
  return cli::Args("bench losses",
                   "Forward and backward of warp (bilinear sampling), SSIM, photometric error and edge-aware "
                   "smoothness at the training shape, in GB/s against the measured triad bandwidth.",
                   {cli::integer("batch", "N", "batch size", "4", 1, 64),
                    cli::integer("height", "H", "image height", "256", 8, 4096),
                    cli::integer("width", "W", "image width", "320", 8, 4096),
                    cli::integer("repeat", "R", "timed runs per case", "10", 1, 10000),
                    cli::text("device", "SEL", "OpenCL device index or name"),
                    cli::flag("json", "machine-readable output")});
}

int bench_losses_main(int argc, char** argv) {
  cli::Args a = bench_losses_args();
  if (!a.parse(argc, argv)) return 0;
  const int64_t N = a.integer("batch"), H = a.integer("height"), W = a.integer("width");
  const int repeat = static_cast<int>(a.integer("repeat"));
  RuntimeOptions ro;
  ro.device = a.str("device");
  ro.profile = true;
  Runtime rt(ro);
  double bw = measure_stream_bandwidth_gbs(rt);
  double peak = measure_fp32_peak_gflops();

  std::vector<Case> cases = {
      {"warp (bilinear_sample, C=3)", {"bilinear_sample"}, {"bilinear_sample_grad_image", "bilinear_sample_grad_coords"},
       [&](Graph& g) -> std::pair<Tensor, std::vector<Tensor>> {
         Tensor img = g.input("image", {N, 3, H, W});
         // Pixel coordinates: a smooth warp of the identity (inputs are in [0.05, 1)).
         Tensor co = mul_scalar(g.input("coords01", {N, H, W, 2}), static_cast<double>(std::min(H, W) - 1));
         return {bilinear_sample(img, co), {img, co}};
       }},
      {"ssim (per channel, C=3)", {"ssim"}, {"ssim_grad_stats", "ssim_grad_apply"},
       [&](Graph& g) -> std::pair<Tensor, std::vector<Tensor>> {
         Tensor x = g.input("x", {N, 3, H, W}), y = g.input("y", {N, 3, H, W});
         return {ssim(x, y), {x}};
       }},
      {"photometric_error (C=3)", {"photometric_error"}, {"ssim_grad_stats", "ssim_grad_apply"},
       [&](Graph& g) -> std::pair<Tensor, std::vector<Tensor>> {
         Tensor x = g.input("x", {N, 3, H, W}), y = g.input("y", {N, 3, H, W});
         return {photometric_error(x, y), {x}};
       }},
      {"smoothness (disp + C=3 image)", {"smoothness_map"}, {"smoothness_grad_disp"},
       [&](Graph& g) -> std::pair<Tensor, std::vector<Tensor>> {
         Tensor d = g.input("disp", {N, 1, H, W}), im = g.input("image", {N, 3, H, W});
         return {g.apply1("smoothness_map", {d, im}), {d}};
       }},
  };

  nlohmann::json out = {{"device", rt.device().name},
                        {"shape", {N, 3, H, W}},
                        {"repeat", repeat},
                        {"stream_bandwidth_gbs", bw},
                        {"fp32_peak_gflops", peak},
                        {"cases", nlohmann::json::array()}};
  if (!a.flag("json"))
    std::printf("device %s, batch %lld, %lldx%lld; triad bandwidth %.1f GB/s, fp32 FMA peak %.0f GFLOP/s\n\n"
                "%-32s %-9s %9s %9s %8s %9s\n",
                rt.device().name.c_str(), static_cast<long long>(N), static_cast<long long>(H),
                static_cast<long long>(W), bw, peak, "case", "pass", "ms", "GB/s", "of bw", "GFLOP/s");
  for (const auto& c : cases) {
    auto res = time_case(rt, c, repeat);
    for (const char* phase : {"forward", "backward"}) {
      const Timing& t = res[phase];
      double gbs = t.ms > 0 ? t.bytes / (t.ms * 1e-3) * 1e-9 : 0;
      double gfl = t.ms > 0 ? t.flops / (t.ms * 1e-3) * 1e-9 : 0;
      out["cases"].push_back({{"case", c.name}, {"pass", phase}, {"ms", t.ms}, {"bytes", t.bytes}, {"gbs", gbs},
                              {"fraction_of_bandwidth", gbs / bw}, {"gflops", gfl}});
      if (!a.flag("json"))
        std::printf("%-32s %-9s %9.3f %9.1f %7.0f%% %9.1f\n", c.name.c_str(), phase, t.ms, gbs, 100 * gbs / bw, gfl);
    }
  }
  if (a.flag("json")) std::cout << out.dump(2) << "\n";
  return 0;
}

}  // namespace clg::bench
