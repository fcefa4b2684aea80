// `clgraph bench gemm`: the own tiled kernel against CLBlast on one shape,
// as GFLOP/s and as a share of the host's measured fp32 FMA peak.
#include <nlohmann/json.hpp>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <string>

#include "app/cli.h"
#include "bench/bench.h"
#include "graph/ops/matmul.h"
#include "runtime/runtime.h"

namespace clg {

cli::Args bench_gemm_args() {
  return cli::Args("bench gemm",
                   "C[b] = op(A[b]) * op(B[b]), row-major, with the own tiled kernel and with CLBlast: GFLOP/s and "
                   "share of the measured fp32 peak.",
                   {cli::integer("m", "M", "rows of C", "1024", 1, 65536),
                    cli::integer("n", "N", "columns of C", "1024", 1, 65536),
                    cli::integer("k", "K", "inner dimension", "1024", 1, 65536),
                    cli::integer("batch", "B", "matrices per call", "1", 1, 4096),
                    cli::flag("ta", "A transposed"), cli::flag("tb", "B transposed"),
                    cli::choice("dtype", "element type", "f32", {"f32", "f64"}),
                    cli::integer("repeat", "R", "timed runs (best of)", "5", 1, 10000),
                    cli::choice("backend", "which kernels to time", "both", {"both", "own", "clblast"}),
                    cli::text("device", "SEL", "device index or name substring"),
                    cli::flag("json", "machine-readable output")});
}

int bench_gemm_main(int argc, char** argv) {
  cli::Args a = bench_gemm_args();
  if (!a.parse(argc - 1, argv + 1)) return 0;
  GemmDims d;
  d.m = a.integer("m"), d.n = a.integer("n"), d.k = a.integer("k"), d.batch = a.integer("batch");
  d.trans_a = a.flag("ta"), d.trans_b = a.flag("tb");
  d.dtype = a.str("dtype") == "f64" ? DType::F64 : DType::F32;
  const int repeat = static_cast<int>(a.integer("repeat"));
  const bool json = a.flag("json");
  const std::string device = a.str("device"), backends = a.str("backend");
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
