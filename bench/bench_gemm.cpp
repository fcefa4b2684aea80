// `clgraph bench gemm`: the own tiled kernel against CLBlast on one shape,
// as GFLOP/s and as a share of the host's measured fp32 FMA peak.
#include <nlohmann/json.hpp>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>

#include "bench/bench.h"
#include "graph/ops/matmul.h"
#include "runtime/runtime.h"

namespace clg {
namespace {

void usage() {
  std::fprintf(stderr,
               "usage: clgraph bench gemm [--m M] [--n N] [--k K] [--batch B] [--ta] [--tb]\n"
               "                          [--dtype f32|f64] [--repeat R] [--backend both|own|clblast]\n"
               "                          [--device SEL] [--json]\n"
               "C[b] = op(A[b]) * op(B[b]), row-major; defaults 1024^3, f32, 5 repeats, both backends.\n");
}

int64_t parse_positive(const char* flag, const char* v) {
  char* end = nullptr;
  long long x = std::strtoll(v, &end, 10);
  if (!end || *end || x <= 0) throw std::runtime_error(std::string(flag) + " needs a positive integer, got '" + v + "'");
  return x;
}

}  // namespace

int bench_gemm_main(int argc, char** argv) {
  GemmDims d;
  d.m = d.n = d.k = 1024;
  int repeat = 5;
  bool json = false;
  std::string device, backends = "both";
  try {
    for (int i = 1; i < argc; ++i) {
      std::string a = argv[i];
      auto value = [&]() -> const char* {
        if (i + 1 >= argc) throw std::runtime_error(a + " needs a value");
        return argv[++i];
      };
      if (a == "--m") d.m = parse_positive("--m", value());
      else if (a == "--n") d.n = parse_positive("--n", value());
      else if (a == "--k") d.k = parse_positive("--k", value());
      else if (a == "--batch") d.batch = parse_positive("--batch", value());
      else if (a == "--repeat") repeat = static_cast<int>(parse_positive("--repeat", value()));
      else if (a == "--ta") d.trans_a = true;
      else if (a == "--tb") d.trans_b = true;
      else if (a == "--json") json = true;
      else if (a == "--device") device = value();
      else if (a == "--backend") {
        backends = value();
        if (backends != "both" && backends != "own" && backends != "clblast")
          throw std::runtime_error("--backend is both, own or clblast, got '" + backends + "'");
      } else if (a == "--dtype") {
        std::string t = value();
        if (t == "f32") d.dtype = DType::F32;
        else if (t == "f64") d.dtype = DType::F64;
        else throw std::runtime_error("--dtype is f32 or f64, got '" + t + "'");
      } else if (a == "-h" || a == "--help") {
        usage();
        return 0;
      } else {
        throw std::runtime_error("unknown option '" + a + "'");
      }
    }
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench gemm: %s\n", e.what());
    usage();
    return 2;
  }
  try {
    RuntimeOptions ro;
    ro.device = device;
    Runtime rt(ro);
    const double peak = measure_fp32_peak_gflops(0);
    nlohmann::json out = {{"device", rt.device().name},
                          {"m", d.m},
                          {"n", d.n},
                          {"k", d.k},
                          {"batch", d.batch},
                          {"trans_a", d.trans_a},
                          {"trans_b", d.trans_b},
                          {"dtype", dtype_name(d.dtype)},
                          {"repeat", repeat},
                          {"peak_fp32_gflops", peak},
                          {"peak_isa", fp32_peak_isa()},
                          {"auto_backend", gemm_backend_name(resolve_gemm_backend(rt, d, GemmBackend::Auto))}};
    if (!json)
      std::printf("device %s; C = op(A) op(B), %s, batch %lld, M=%lld N=%lld K=%lld%s%s; best of %d\n"
                  "host fp32 peak (%s, 12 FMA chains/thread): %.1f GFLOP/s\n",
                  rt.device().name.c_str(), dtype_name(d.dtype), static_cast<long long>(d.batch),
                  static_cast<long long>(d.m), static_cast<long long>(d.n), static_cast<long long>(d.k),
                  d.trans_a ? " A^T" : "", d.trans_b ? " B^T" : "", repeat, fp32_peak_isa(), peak);
    std::vector<double> own_c;
    for (GemmBackend b : {GemmBackend::Own, GemmBackend::CLBlast}) {
      if (backends != "both" && backends != gemm_backend_name(b)) continue;
      GemmTiming t = time_gemm(rt, d, b, repeat, backends == "both");
      nlohmann::json r = {{"seconds", t.seconds}, {"gflops", t.gflops}, {"share_of_peak", t.gflops / peak}};
      if (b == GemmBackend::Own) {
        own_c = std::move(t.c);
      } else if (!own_c.empty()) {
        // Both ran on the same operands: their agreement guards the numbers.
        double diff = 0, scale = 1;
        for (size_t i = 0; i < own_c.size(); ++i) {
          const double e = std::fabs(own_c[i] - t.c[i]);
          if (!(e <= diff)) diff = e;  // also takes a NaN, which std::max would drop
          scale = std::max(scale, std::fabs(t.c[i]));
        }
        out["max_rel_diff_own_vs_clblast"] = diff / scale;
      }
      out[gemm_backend_name(b)] = r;
      if (!json)
        std::printf("%-8s %9.3f ms  %8.1f GFLOP/s  %5.1f%% of peak\n", gemm_backend_name(b), t.seconds * 1e3, t.gflops,
                    100.0 * t.gflops / peak);
    }
    if (json)
      std::printf("%s\n", out.dump(2).c_str());
    else if (out.contains("max_rel_diff_own_vs_clblast"))
      std::printf("own vs clblast max relative difference %.2e; auto picks %s here\n",
                  out["max_rel_diff_own_vs_clblast"].get<double>(), out["auto_backend"].get<std::string>().c_str());
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench gemm: %s\n", e.what());
    return 1;
  }
}

}  // namespace clg
