// `clgraph bench tune`: the per-device tuner (graph/tuner.h) from the
// command line: times the candidates, prints them against the measured
// peak, and caches each shape class's winner (graph/tuning.h).
#include "bench/bench_tune.h"

#include <nlohmann/json.hpp>

#include <cstdio>
#include <exception>
#include <sstream>
#include <string>
#include <vector>

#include "app/cli.h"
#include "bench/bench.h"
#include "graph/tuner.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"

namespace clg::bench {
namespace {

std::vector<std::string> split(const std::string& s, char sep) {
  std::vector<std::string> out;
  std::string part;
  std::istringstream in(s);
  while (std::getline(in, part, sep))
    if (!part.empty()) out.push_back(part);
  return out;
}

int64_t positive(const std::string& v, const std::string& what) {
  size_t used = 0;
  long long x = 0;
  try {
    x = std::stoll(v, &used);
  } catch (const std::exception&) {
    used = 0;
  }
  if (used != v.size() || x < 1 || x > 65536)
    throw Error("bench tune: --shapes: " + what + " '" + v + "' is not an integer in [1, 65536]");
  return x;
}

// "gemm:MxNxK" or "conv:NxCxHxW:K:KERNEL:STRIDE[:PADDING]".
void parse_shape(const std::string& spec, TuneOptions* o) {
  const std::vector<std::string> f = split(spec, ':');
  const char* expected =
      " (expected gemm:MxNxK or conv:NxCxHxW:K:KERNEL:STRIDE[:PADDING], comma-separated)";
  if (f.size() == 2 && f[0] == "gemm") {
    const std::vector<std::string> mnk = split(f[1], 'x');
    if (mnk.size() != 3) throw Error("bench tune: --shapes: '" + spec + "'" + expected);
    GemmDims d;
    d.m = positive(mnk[0], "M"), d.n = positive(mnk[1], "N"), d.k = positive(mnk[2], "K");
    o->gemm_shapes.push_back(d);
    return;
  }
  if ((f.size() == 5 || f.size() == 6) && f[0] == "conv") {
    const std::vector<std::string> x = split(f[1], 'x');
    if (x.size() != 4) throw Error("bench tune: --shapes: '" + spec + "'" + expected);
    ConvShape s;
    s.n = positive(x[0], "N"), s.c = positive(x[1], "C"), s.h = positive(x[2], "H"), s.w = positive(x[3], "W");
    s.k = positive(f[2], "K"), s.kernel = positive(f[3], "KERNEL"), s.stride = positive(f[4], "STRIDE");
    s.padding = f.size() == 6 ? (f[5] == "0" ? 0 : positive(f[5], "PADDING")) : s.kernel / 2;
    if (s.h + 2 * s.padding < s.kernel || s.w + 2 * s.padding < s.kernel)
      throw Error("bench tune: --shapes: '" + spec + "': the kernel is larger than the padded input");
    o->conv_shapes.push_back(s);
    return;
  }
  throw Error("bench tune: --shapes: '" + spec + "'" + expected);
}

TuneOptions options_from(const cli::Args& a, const Runtime& rt) {
  TuneOptions o;
  for (const std::string& path : split(a.str("clblast-json"), ','))
    o.clblast_results.push_back(read_clblast_tuner_json(path));
  o.clblast_tuner = a.flag("clblast-tuner");
  const bool clblast = a.flag("clblast") || o.clblast_tuner || !o.clblast_results.empty();
  const bool any = a.flag("gemm") || a.flag("conv") || clblast;
  o.gemm = !any || a.flag("gemm");
  o.conv = !any || a.flag("conv");
  // CLBlast runs where Auto may pick it: devices other than CPUs.
  o.clblast = any ? clblast : !rt.device().is_cpu;
  o.quick = a.flag("quick");
  o.repeat = static_cast<int>(a.integer("repeat"));
  o.warmup_seconds = a.number("warmup");
  o.clblast_fraction = a.number("clblast-fraction");
  o.store = !a.flag("no-store");
  for (const std::string& spec : split(a.str("shapes"), ',')) parse_shape(spec, &o);
  for (const std::string& tm : split(a.str("tm"), ',')) o.gemm_candidates.push_back({static_cast<int>(positive(tm, "TM")), 32, 64});
  return o;
}

nlohmann::json row_json(const TuneRow& r, double peak) {
  const double gf = r.seconds > 0 ? r.flops / r.seconds * 1e-9 : 0;
  nlohmann::json j = {{"kind", r.kind},       {"key", r.key},         {"shape", r.shape},
                      {"candidate", r.candidate}, {"choice", r.choice}, {"default", r.is_default},
                      {"seconds", r.seconds}, {"gflops", gf},        {"share_of_peak", peak > 0 ? gf / peak : 0},
                      {"max_rel_diff", r.max_rel_diff}, {"rejected", r.rejected}, {"chosen", r.chosen}};
  if (!r.why.empty()) j["why"] = r.why;
  return j;
}

void print_table(const TuneReport& rep, double peak) {
  std::printf("%-18s %-30s %-36s %9s %9s %7s %9s  %s\n", "pass", "shape", "candidate", "ms", "GFLOP/s", "% peak",
              "max diff", "");
  for (const TuneRow& r : rep.rows) {
    const double gf = r.seconds > 0 ? r.flops / r.seconds * 1e-9 : 0;
    std::string status = r.rejected ? "rejected: " + r.why : r.chosen ? "chosen" : "";
    if (r.is_default) status = "(default) " + status;
    std::printf("%-18s %-30s %-36s %9.3f %9.1f %6.1f%% %9.1e  %s\n", r.kind.c_str(), r.shape.c_str(),
                r.candidate.c_str(), r.seconds * 1e3, gf, peak > 0 ? 100 * gf / peak : 0, r.max_rel_diff,
                status.c_str());
  }
}

}  // namespace

cli::Args bench_tune_args() {
  return cli::Args(
      "bench tune",
      "Tunes the GEMM and convolution kernels for this device: times each candidate (a warm-up, then the median of "
      "--repeat runs), checks its result against the default's (a candidate that differs is rejected), prints "
      "time, GFLOP/s and the share of the measured fp32 peak, and caches each shape class's winner in "
      "<cache dir>/tuning-<hash>.json, keyed by device name, vendor, driver and OpenCL version. The GEMM "
      "candidates are the own kernel's tiles (TM rows x 32 columns, PACK_ROWS), the convolution ones each pass's "
      "algorithms and conv_fwd_t's pixel tiles; CLBlast's (Xgemm, XgemmDirect) its defaults, a few changes of "
      "them, the results of CLBlast's tuner binaries given with --clblast-json and, with --clblast-tuner, its "
      "in-process tuner's pick, handed to CLBlast through OverrideParameters. The ops use the cached "
      "choices under CLGRAPH_TUNE=use (the default); without --gemm, --conv or --clblast all run that apply "
      "(CLBlast not on CPUs, where the own kernel always runs).",
      {cli::flag("gemm", "tune the own GEMM kernel's tiles"), cli::flag("conv", "tune the convolution passes"),
       cli::flag("clblast", "tune CLBlast's GEMM kernels (on the GEMM shapes)"),
       cli::text("clblast-json", "FILES",
                 "results of CLBlast's tuner binaries to time as candidates, comma-separated (clblast-utils' "
                 "clblast_tuner_xgemm and clblast_tuner_xgemm_direct write clblast_xgemm_1_32.json, "
                 "clblast_xgemm_direct_1_32.json, ... into their working directory); implies --clblast"),
       cli::flag("clblast-tuner", "also CLBlast's in-process tuner's pick (minutes on PoCL); implies --clblast"),
       cli::flag("quick", "fewer shapes and candidates (what CLGRAPH_TUNE=first-use runs)"),
       cli::text("shapes", "LIST",
                 "shapes to tune instead of the built-in set, comma-separated: gemm:MxNxK, "
                 "conv:NxCxHxW:K:KERNEL:STRIDE[:PADDING] (padding default KERNEL/2)"),
       cli::text("tm", "LIST", "the GEMM tile heights to try, comma-separated (default: a built-in set); the "
                               "default 6 always runs"),
       cli::integer("repeat", "R", "timed runs per candidate (median)", "5", 1, 1000),
       cli::number("warmup", "SECONDS", "run each candidate this long first", "0.1", cli::Bounds{0, 60}),
       cli::number("clblast-fraction", "F", "share of CLBlast's search space its tuner tries", "0.02",
                   cli::Bounds{0, 1, true, false}),
       cli::flag("no-store", "time and print only; write no tuning file"),
       cli::text("device", "SEL", "device index or name substring"), cli::flag("json", "machine-readable output")});
}

int bench_tune_main(int argc, char** argv) {
  cli::Args a = bench_tune_args();
  if (!a.parse(argc - 1, argv + 1)) return 0;
  try {
    RuntimeOptions ro;
    ro.device = a.str("device");
    Runtime rt(ro);
    const TuneOptions o = options_from(a, rt);
    const bool json = a.flag("json");
    const double peak = measure_fp32_peak_gflops(0);
    if (!json)
      std::printf("tuning %s (%s, driver %s, %s)%s; measured fp32 peak %.1f GFLOP/s (%s)\n", rt.device().name.c_str(),
                  rt.device().vendor.c_str(), rt.device().driver_version.c_str(), rt.device().device_version.c_str(),
                  o.quick ? ", quick" : "", peak, fp32_peak_isa());
    const TuneReport rep = run_tuning(rt, o);
    if (json) {
      nlohmann::json out = {{"device", rt.device().name}, {"peak_fp32_gflops", peak}, {"peak_isa", fp32_peak_isa()},
                            {"rows", nlohmann::json::array()}, {"entries", rep.entries}, {"path", rep.path}};
      for (const TuneRow& r : rep.rows) out["rows"].push_back(row_json(r, peak));
      std::printf("%s\n", out.dump(2).c_str());
    } else {
      print_table(rep, peak);
      if (!rep.path.empty())
        std::printf("%zu shape classes tuned; written to %s\n", rep.entries.size(), rep.path.c_str());
    }
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "clgraph bench tune: %s\n", e.what());
    return 1;
  }
}

}  // namespace clg::bench
