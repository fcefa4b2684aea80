// `clgraph bench conv`: times the three passes of one convolution as the
// training graph runs them (conv2d, then clg::backward with respect to input
// and weight, compiled into one Executable), from OpenCL profiling events of
// each pass's launches (gathers and weight repacks included), median of the
// repeats after a warm-up of at least --warmup seconds (warm_up). Each pass
// is timed twice: inside whole steps, where it finds its inputs wherever
// the rest of the step left them, and
// looped (its launches replayed back to back), the way a timing loop over
// one call (PyTorch's in bench/conv_vs_torch.py) finds them: in cache.
// With --serve it then times passes on request from stdin, so that a
// comparison can alternate with another timer every few milliseconds.
#include "bench/bench_conv.h"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <stdexcept>
#include <string>
#include <vector>

#include "app/cli.h"
#include "bench/bench.h"
#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/ops.h"
#include "graph/ops/conv.h"
#include "runtime/runtime.h"

namespace clg::bench {
namespace {

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v.empty() ? 0 : v[v.size() / 2];
}

}  // namespace

cli::Args bench_conv_args() {
  char warmup[32];
  std::snprintf(warmup, sizeof warmup, "%g", kBenchWarmupSeconds);
  return cli::Args(
      "bench conv",
      "Times forward, input-gradient and weight-gradient of one conv2d(x [N,C,H,W], w [K,C,KS,KS]) and prints GFLOP/s "
      "and the share of the machine's measured fp32 peak. Each pass is timed inside whole steps (in step) and with "
      "its launches replayed back to back (looped, inputs in cache, as a timing loop over one call finds them). "
      "Short kernels on idle cores run up to 3x slower for the first ~0.2 s: --warmup runs each timed thing that "
      "long first. With --serve, after the results (one JSON line) it reads lines 'PASS R' from stdin (PASS: "
      "forward, input_grad or weight_grad) and answers each with a JSON line {\"seconds\": [...]}: R looped runs of "
      "that pass; it ends at the end of its input (bench/conv_vs_torch.py pairs them with PyTorch's).",
      {cli::integer("n", "N", "batch", "4", 1, 1024), cli::integer("c", "C", "input channels", "64", 1, 4096),
       cli::integer("k", "K", "output channels", "64", 1, 4096), cli::integer("h", "H", "input height", "64", 1, 4096),
       cli::integer("w", "W", "input width", "80", 1, 4096), cli::integer("kernel", "KS", "kernel size", "3", 1, 15),
       cli::integer("stride", "S", "stride", "1", 1, 8),
       cli::integer("padding", "P", "padding (default: kernel/2)", "", 0, 15),
       cli::choice("mode", "padding mode", "zeros", {"zeros", "reflect"}), cli::flag("bias", "with a bias"),
       cli::integer("repeat", "R", "timed runs", "10", 1, 10000),
       cli::number("warmup", "SECONDS", "run each timed thing this long first", warmup, cli::Bounds{0, 60}),
       cli::flag("kernels", "also each kernel's share of its pass (gather, repack, conv, ...)"),
       cli::flag("list-algorithms", "list the algorithms CLGRAPH_CONV_ALGORITHMS may force, and stop"),
       cli::text("device", "SEL", "device index or name substring"), cli::flag("json", "machine-readable output"),
       cli::flag("serve", "then time passes on request from stdin (implies --json)")});
}

int bench_conv_main(int argc, char** argv) {
  cli::Args a = bench_conv_args();
  if (!a.parse(argc - 1, argv + 1)) return 0;
  if (a.flag("list-algorithms")) {
    for (const std::string& name : conv_algorithm_names()) std::printf("%s\n", name.c_str());
    return 0;
  }
  const int64_t N = a.integer("n"), C = a.integer("c"), K = a.integer("k"), H = a.integer("h"), W = a.integer("w");
  const int64_t ks = a.integer("kernel"), stride = a.integer("stride");
  int64_t pad = a.given("padding") ? a.integer("padding") : -1;
  const int repeat = static_cast<int>(a.integer("repeat"));
  const double warm_seconds = a.number("warmup");
  const bool serve = a.flag("serve"), json = a.flag("json") || serve, bias = a.flag("bias"), kernels = a.flag("kernels");
  const PaddingMode mode = a.str("mode") == "reflect" ? PaddingMode::Reflect : PaddingMode::Zeros;
  const std::string device = a.str("device");
  if (pad < 0) pad = ks / 2;

  try {
    RuntimeOptions ro;
    ro.device = device;
    ro.profile = true;
    Runtime rt(ro);
    Graph g(DType::F32);
    Tensor x = g.input("x", {N, C, H, W});
    Tensor w = g.param("w", {K, C, ks, ks}, Init::uniform(-0.1, 0.1, 1));
    Tensor b = bias ? g.param("b", {K}, Init::uniform(-0.1, 0.1, 2)) : Tensor();
    Tensor y = conv2d(x, w, b, static_cast<int>(stride), static_cast<int>(pad), mode);
    // A fixed upstream gradient: sum(y * gy) has gradient gy with respect to y.
    Tensor gy = g.input("gy", y.shape());
    Tensor loss = sum(mul(y, gy));
    Gradients grads = backward(loss, {x, w});
    StateStore store(rt);
    auto t0 = std::chrono::steady_clock::now();
    CompileOptions co;
    co.outputs = {loss, grads[x], grads[w]};
    co.kept_in_arena = false;  // the passes replayed alone read the forward's packed weights
    Executable exe(rt, g, store, co);
    double compile_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::vector<float> xv(static_cast<size_t>(x.numel())), gv(static_cast<size_t>(gy.numel()));
    for (size_t i = 0; i < xv.size(); ++i) xv[i] = static_cast<float>(static_cast<double>(i * 7919 % 1000) * 0.002 - 1.0);
    for (size_t i = 0; i < gv.size(); ++i) gv[i] = static_cast<float>(static_cast<double>(i * 104729 % 1000) * 0.002 - 1.0);
    exe.set_input(x, xv);
    exe.set_input(gy, gv);

    // Node label -> pass.
    std::map<std::string, std::string> pass_of;
    for (const auto& n : g.nodes()) {
      if (n.op == "conv2d") pass_of[n.label] = "forward";
      if (n.op == "conv2d_grad_input" || n.op == "reflect_pad2d_grad") pass_of[n.label] = "input_grad";
      if (n.op == "conv2d_grad_weight") pass_of[n.label] = "weight_grad";
    }
    const std::vector<std::string> passes = {"forward", "input_grad", "weight_grad"};
    std::map<std::string, std::vector<double>> seconds;
    // "pass/kernel" -> seconds per run, and the kernel's FLOPs and bytes per run.
    std::map<std::string, std::vector<double>> kernel_seconds;
    std::map<std::string, std::pair<double, double>> kernel_work;
    std::vector<double> step;
    warm_up(warm_seconds, [&] {
      exe.run();
      exe.finish();
      rt.profiler().reset();
    });
    for (int r = 0; r < repeat; ++r) {
      rt.profiler().reset();
      auto s0 = std::chrono::steady_clock::now();
      exe.run();
      exe.finish();
      double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - s0).count();
      rt.profiler().collect();
      step.push_back(wall);
      std::map<std::string, double> ns, kns;
      std::map<std::string, std::pair<double, double>> kwork;
      for (const auto& st : rt.profiler().stats()) {
        std::string label = st.name.substr(0, st.name.rfind(':'));
        auto it = pass_of.find(label);
        if (it == pass_of.end()) continue;
        ns[it->second] += st.total_ns;
        std::string key = it->second + "/" + st.name.substr(st.name.rfind(':') + 1);
        kns[key] += st.total_ns * 1e-9;
        kwork[key].first += st.flops;
        kwork[key].second += st.bytes;
      }
      for (const auto& [key, v] : kns) kernel_seconds[key].push_back(v);
      kernel_work = kwork;
      for (const auto& p : passes) seconds[p].push_back(ns[p] * 1e-9);
    }
    // The same passes looped: each one's launches replayed `repeat` times
    // after warming up on them.
    std::map<std::string, std::vector<size_t>> launches_of;
    const auto& launches = exe.launches();
    for (size_t i = 0; i < launches.size(); ++i) {
      auto it = pass_of.find(launches[i].name.substr(0, launches[i].name.rfind(':')));
      if (it != pass_of.end()) launches_of[it->second].push_back(i);
    }
    std::map<std::string, std::vector<double>> loop_seconds, loop_kernel_seconds;
    // One looped run of pass p: its launches' profiled seconds, per kernel
    // into `per_kernel` where given.
    auto looped_run = [&](const std::string& p, std::map<std::string, std::vector<double>>* per_kernel) {
      rt.profiler().reset();
      exe.replay(launches_of[p]);
      exe.finish();
      rt.profiler().collect();
      double ns = 0;
      std::map<std::string, double> kns;
      for (const auto& st : rt.profiler().stats()) {
        ns += st.total_ns;
        kns[p + "/" + st.name.substr(st.name.rfind(':') + 1)] += st.total_ns * 1e-9;
      }
      if (per_kernel)
        for (const auto& [key, v] : kns) (*per_kernel)[key].push_back(v);
      return ns * 1e-9;
    };
    for (const auto& p : passes) {
      warm_up(warm_seconds, [&] {
        exe.replay(launches_of[p]);
        exe.finish();
        rt.profiler().reset();
      });
      for (int r = 0; r < repeat; ++r) loop_seconds[p].push_back(looped_run(p, &loop_kernel_seconds));
    }
    double peak = measure_fp32_peak_gflops(0);
    double flops = 2.0 * static_cast<double>(N * K * C * ks * ks) * static_cast<double>(y.dim(2) * y.dim(3));

    nlohmann::json out = {{"device", rt.device().name},
                          {"shape",
                           {{"n", N}, {"c", C}, {"k", K}, {"h", H}, {"w", W}, {"kernel", ks}, {"stride", stride},
                            {"padding", pad}, {"mode", mode == PaddingMode::Reflect ? "reflect" : "zeros"},
                            {"bias", bias}, {"hout", y.dim(2)}, {"wout", y.dim(3)}}},
                          {"flops_per_pass", flops},
                          {"peak_gflops", peak},
                          {"peak_isa", fp32_peak_isa()},
                          {"repeat", repeat},
                          {"warmup_seconds", warm_seconds},
                          {"compile_seconds", compile_s},
                          {"step_wall_seconds", median(step)}};
    if (!json) {
      std::printf("conv2d x[%lld,%lld,%lld,%lld] w[%lld,%lld,%lld,%lld] stride %lld pad %lld -> [%lld,%lld,%lld,%lld] on %s\n",
                  (long long)N, (long long)C, (long long)H, (long long)W, (long long)K, (long long)C, (long long)ks,
                  (long long)ks, (long long)stride, (long long)pad, (long long)N, (long long)K,
                  (long long)y.dim(2), (long long)y.dim(3), rt.device().name.c_str());
      std::printf("%.3f GFLOP per pass; measured fp32 peak %.0f GFLOP/s (%s); median of %d runs\n", flops * 1e-9,
                  peak, fp32_peak_isa(), repeat);
      std::printf("in step: each pass inside whole steps; looped: the pass repeated back to back\n");
      std::printf("%-12s %10s %10s %8s %8s %10s %10s %8s  %s\n", "pass", "step ms", "GFLOP/s", "% peak", "GB/s",
                  "looped ms", "GFLOP/s", "% peak", "algorithm");
    }
    const ConvAlgorithmChoice choice = conv_algorithms(rt, {N, C, H, W}, {K, C, ks, ks}, static_cast<int>(stride),
                                                       static_cast<int>(pad), mode);
    const std::map<std::string, std::string> algorithm_of = {
        {"forward", choice.forward}, {"input_grad", choice.input_grad}, {"weight_grad", choice.weight_grad}};
    // Each pass's bytes: its launches' (gathers and repacks included), as
    // the ops count them.
    std::map<std::string, double> pass_bytes;
    for (const auto& [key, work] : kernel_work) pass_bytes[key.substr(0, key.find('/'))] += work.second;
    for (const auto& p : passes) {
      double s = median(seconds[p]), sl = median(loop_seconds[p]);
      double gbs = s > 0 ? pass_bytes[p] / s * 1e-9 : 0;
      double gf = s > 0 ? flops / s * 1e-9 : 0, gfl = sl > 0 ? flops / sl * 1e-9 : 0;
      out["passes"][p] = {{"seconds", s},
                          {"gflops", gf},
                          {"share_of_peak", gf / peak},
                          {"looped_seconds", sl},
                          {"looped_gflops", gfl},
                          {"looped_share_of_peak", gfl / peak},
                          {"bytes", pass_bytes[p]},
                          {"gbytes_per_s", gbs},
                          {"algorithm", algorithm_of.at(p)}};
      if (!json)
        std::printf("%-12s %10.3f %10.1f %7.1f%% %8.1f %10.3f %10.1f %7.1f%%  %s\n", p.c_str(), s * 1e3, gf,
                    100 * gf / peak, gbs, sl * 1e3, gfl, 100 * gfl / peak, algorithm_of.at(p).c_str());
    }
    if (kernels) {
      if (!json)
        std::printf("%-34s %10s %10s %10s %10s\n", "pass/kernel", "step ms", "GFLOP/s", "GB/s", "looped ms");
      for (const auto& [key, v] : kernel_seconds) {
        double s = median(v), sl = median(loop_kernel_seconds[key]);
        auto [kf, kb] = kernel_work[key];
        double gf = s > 0 ? kf / s * 1e-9 : 0, gb = s > 0 ? kb / s * 1e-9 : 0;
        out["kernels"][key] = {{"seconds", s}, {"gflops", gf}, {"gbytes_per_s", gb}, {"looped_seconds", sl}};
        if (!json) std::printf("%-34s %10.3f %10.1f %10.1f %10.3f\n", key.c_str(), s * 1e3, gf, gb, sl * 1e3);
      }
    }
    if (serve) {
      std::printf("%s\n", out.dump().c_str());
      std::fflush(stdout);
      char line[256];
      while (std::fgets(line, sizeof line, stdin)) {
        char name[64] = {0};
        int runs = 0;
        nlohmann::json answer;
        if (std::sscanf(line, "%63s %d", name, &runs) != 2 || !launches_of.count(name) || runs < 1 || runs > 10000) {
          answer["error"] = std::string("expected 'PASS R' (PASS forward, input_grad or weight_grad, R 1-10000), got '") +
                            std::string(line, strcspn(line, "\n")) + "'";
        } else {
          std::vector<double> secs;
          for (int r = 0; r < runs; ++r) secs.push_back(looped_run(name, nullptr));
          answer["seconds"] = secs;
        }
        std::printf("%s\n", answer.dump().c_str());
        std::fflush(stdout);
      }
    } else if (json) {
      std::printf("%s\n", out.dump(2).c_str());
    } else {
      std::printf("whole step (wall, incl. loss and sums) %.3f ms\n", median(step) * 1e3);
    }
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "clgraph bench conv: %s\n", e.what());
    return 1;
  }
}

}  // namespace clg::bench
