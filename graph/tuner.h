#pragma once
// The tuner behind `clgraph bench tune` and CLGRAPH_TUNE=first-use: times
// the candidate parameters of the own GEMM kernel (its tiles), of CLBlast's
// GEMM kernels (CLBlast's in-process tuner's pick against its defaults)
// and of each convolution pass (its algorithm, and conv_fwd_t's pixel
// tile) on the device at hand, checks each candidate's result against the
// default's (a candidate that differs is rejected, never cached), and
// caches each shape class's fastest choice (graph/tuning.h).
#include <nlohmann/json.hpp>

#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "graph/ops/conv.h"
#include "graph/ops/matmul.h"
#include "graph/tuning.h"

namespace clg {

class Runtime;

struct ConvShape {
  int64_t n = 4, c = 64, k = 64, h = 32, w = 40, kernel = 3, stride = 1, padding = 1;
  PaddingMode mode = PaddingMode::Zeros;
};
std::string conv_shape_name(const ConvShape& s);  // "4x64x32x40 k3 s1 p1 -> 64"

// A CLBlast tuner binary's result (clblast-utils: clblast_tuner_xgemm,
// clblast_tuner_xgemm_direct write clblast_<family>_<precision>.json into
// the working directory): the kernel it tuned and its best parameters.
struct ClblastTunerResult {
  std::string path, kernel;  // "Xgemm" or "XgemmDirect"
  DType dtype = DType::F32;
  std::map<std::string, size_t> parameters;
};
ClblastTunerResult read_clblast_tuner_json(const std::string& path);  // throws clg::Error naming the file

struct TuneOptions {
  bool gemm = true, conv = true;
  // CLBlast's GEMM kernels: its defaults, a few changes of them, the
  // results of its tuner binaries given (clblast_results) and, where
  // clblast_tuner, its in-process tuner's pick (minutes on PoCL).
  bool clblast = false, clblast_tuner = false;
  std::vector<ClblastTunerResult> clblast_results;
  bool quick = false;    // fewer shapes and candidates
  std::vector<GemmDims> gemm_shapes;  // empty: default_gemm_shapes
  std::vector<ConvShape> conv_shapes;  // empty: default_conv_shapes
  std::vector<GemmTiles> gemm_candidates;  // empty: default_gemm_candidates (the default tiles always run)
  int repeat = 5;               // timed runs per candidate (median)
  double warmup_seconds = 0.1;  // each candidate runs this long first (and at least twice)
  double clblast_fraction = 0.02;  // the share of CLBlast's search space its tuner tries
  bool store = true;            // write the winners to the device's tuning file
};

// One candidate measured on one shape.
struct TuneRow {
  std::string kind;       // "gemm", "clblast/<kernel>", "conv/forward", "conv/input_grad", "conv/weight_grad"
  std::string key;        // the shape class its entry is cached under
  std::string shape;      // the shape measured
  std::string candidate;  // e.g. "TM=8 TN=32 PACK_ROWS=64", "lanes_in_place FP=10"
  nlohmann::json choice;
  bool is_default = false;
  double seconds = 0;  // median of the repeats
  double flops = 0;    // per run
  double max_rel_diff = 0;  // against the default's result, relative to its largest magnitude
  bool rejected = false;    // result differs (or it failed to build or run: why)
  std::string why;
  bool chosen = false;  // its class's winner
};

struct TuneReport {
  std::vector<TuneRow> rows;
  TuningEntries entries;  // the winners, per shape class
  std::string path;       // the tuning file written ("" unless stored)
};

TuneReport run_tuning(Runtime& rt, const TuneOptions& opts);

// A candidate replaces the default only where it takes at most this share
// of the default's time: smaller differences are within the noise of a
// shared machine, and would cache a choice at random.
constexpr double kMinGain = 0.97;

// Per shape class, the candidate fastest over all the class's shapes (of
// those measured on each and never rejected) where it beats the default by
// kMinGain, else the default; marks the winners' rows chosen.
TuningEntries choose_winners(std::vector<TuneRow>& rows);

// CLGRAPH_TUNE=first-use: a quick tuning of GEMM and convolution, stored;
// a failure is a warning, and the defaults stay.
void run_quick_tuning(Runtime& rt);

std::vector<GemmDims> default_gemm_shapes(bool quick);
std::vector<GemmTiles> default_gemm_candidates(bool quick);
std::vector<ConvShape> default_conv_shapes(bool quick);

// The largest |a - b| over the largest |b| (at least 1); NaN anywhere: NaN.
double max_rel_diff(const std::vector<double>& a, const std::vector<double>& b);

}  // namespace clg
