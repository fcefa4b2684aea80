#include "graph/tuner.h"

#include <clblast.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <functional>
#include <fstream>
#include <map>
#include <memory>
#include <optional>
#include <set>
#include <sstream>
#include <unordered_map>

#include "graph/autodiff.h"
#include "graph/executor.h"
#include "graph/ops.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {
namespace {

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

// Runs `work` for `seconds` and at least twice: short kernels on idle
// cores run slower until the load has lasted a while (bench/bench.h).
template <class Work>
void warm_up(double seconds, Work&& work) {
  const auto t0 = std::chrono::steady_clock::now();
  for (int r = 0; r < 2 || std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < seconds; ++r)
    work();
}

// A candidate's result may differ from the default's by the rounding of
// another summation order, no more.
double tolerance(DType t) { return t == DType::F64 ? 1e-10 : 1e-4; }

std::string gemm_shape_name(const GemmDims& d) {
  return std::string(dtype_name(d.dtype)) + " " + std::to_string(d.batch) + "x" + std::to_string(d.m) + "x" +
         std::to_string(d.n) + "x" + std::to_string(d.k) + (d.trans_a ? " A^T" : "") + (d.trans_b ? " B^T" : "");
}

TuneRow make_row(std::string kind, std::string key, std::string shape, std::string candidate, nlohmann::json choice,
                 bool is_default) {
  TuneRow r;
  r.kind = std::move(kind), r.key = std::move(key), r.shape = std::move(shape), r.candidate = std::move(candidate);
  r.choice = std::move(choice), r.is_default = is_default;
  return r;
}

nlohmann::json tiles_json(const GemmTiles& t) { return {{"tm", t.tm}, {"tn", t.tn}, {"pack_rows", t.pack_rows}}; }

double gemm_flops(const GemmDims& d) {
  return 2.0 * static_cast<double>(d.batch) * static_cast<double>(d.m) * static_cast<double>(d.n) *
         static_cast<double>(d.k);
}

// One candidate in a round of alternated timings: its row, and one timed
// run of it (seconds).
struct Trial {
  TuneRow* row;
  std::function<double()> once;
  std::vector<double> runs;
};

// Warms every candidate up, then times them in turn, round after round, so
// that the load of a shared machine falls on all of them alike (timed one
// after another, a candidate measured in a busy second loses by chance).
// A candidate that throws is rejected; each row's seconds are the median of
// its rounds.
void alternate(std::vector<Trial>& trials, const TuneOptions& o) {
  auto guarded = [](Trial& t, const std::function<void()>& f) {
    if (t.row->rejected) return;
    try {
      f();
    } catch (const std::exception& e) {
      t.row->rejected = true, t.row->why = e.what();
    }
  };
  for (Trial& t : trials) guarded(t, [&] { warm_up(o.warmup_seconds, t.once); });
  for (int r = 0; r < std::max(1, o.repeat); ++r)
    for (Trial& t : trials) guarded(t, [&] { t.runs.push_back(t.once()); });
  for (Trial& t : trials) t.row->seconds = median(t.runs);
}

// Checks row r's result against the default's (`ref`, the first one).
void check_result(const std::vector<double>& out, DType t, std::vector<double>* ref, TuneRow* r) {
  if (ref->empty()) {
    *ref = out;
    return;
  }
  r->max_rel_diff = max_rel_diff(out, *ref);
  if (!(r->max_rel_diff <= tolerance(t))) r->rejected = true, r->why = "result differs from the default's";
}

// Times the GEMM d of every row (rows[0]: the default) alternated, each
// run with `tiles` (the own kernel) or under `entries` (CLBlast's).
void measure_gemms(Runtime& rt, const GemmDims& d, GemmBackend backend, const std::vector<GemmTiles>& tiles,
                   const std::vector<TuningEntries>& entries, const TuneOptions& o, std::vector<TuneRow>& rows) {
  std::vector<Trial> trials;
  std::vector<double> ref;
  for (size_t i = 0; i < rows.size(); ++i) {
    auto run = [&rt, &d, backend, &tiles, &entries, i](bool keep) {
      std::optional<ScopedTuningOverride> scope;
      if (!entries.empty()) scope.emplace(entries[i]);
      return time_gemm(rt, d, backend, 1, keep, tiles.empty() ? nullptr : &tiles[i]);
    };
    try {
      check_result(run(true).c, d.dtype, &ref, &rows[i]);
    } catch (const std::exception& e) {
      rows[i].rejected = true, rows[i].why = e.what();
    }
    trials.push_back({&rows[i], [run] { return run(false).runs.at(0); }, {}});
  }
  alternate(trials, o);
}

void tune_gemm(Runtime& rt, const TuneOptions& o, std::vector<TuneRow>* rows) {
  std::vector<GemmTiles> cands = {GemmTiles{}};
  for (const GemmTiles& t : o.gemm_candidates.empty() ? default_gemm_candidates(o.quick) : o.gemm_candidates) {
    const std::string problem = gemm_tiles_problem(t);
    if (!problem.empty()) throw Error("tuner: GEMM candidate " + gemm_tiles_name(t) + ": " + problem);
    if (std::find(cands.begin(), cands.end(), t) == cands.end()) cands.push_back(t);
  }
  for (const GemmDims& d : o.gemm_shapes.empty() ? default_gemm_shapes(o.quick) : o.gemm_shapes) {
    std::vector<TuneRow> shape_rows;
    for (size_t i = 0; i < cands.size(); ++i) {
      shape_rows.push_back(make_row("gemm", gemm_tuning_key(d), gemm_shape_name(d), gemm_tiles_name(cands[i]),
                                    tiles_json(cands[i]), i == 0));
      shape_rows.back().flops = gemm_flops(d);
    }
    measure_gemms(rt, d, GemmBackend::Own, cands, {}, o, shape_rows);
    rows->insert(rows->end(), shape_rows.begin(), shape_rows.end());
  }
}

// CLBlast's own tuner's pick for `kernel` on shape d (TuneXgemm,
// TuneXgemmDirect over `fraction` of its search space).
std::map<std::string, size_t> clblast_tuner_pick(Runtime& rt, const std::string& kernel, const GemmDims& d,
                                                 double fraction) {
  cl_command_queue q = rt.queue();
  std::unordered_map<std::string, size_t> p;
  const auto m = static_cast<size_t>(d.m), n = static_cast<size_t>(d.n), k = static_cast<size_t>(d.k);
  clblast::StatusCode st;
  if (d.dtype == DType::F64)
    st = kernel == "Xgemm" ? clblast::TuneXgemm<double>(&q, m, n, k, fraction, p)
                           : clblast::TuneXgemmDirect<double>(&q, m, n, k, fraction, p);
  else
    st = kernel == "Xgemm" ? clblast::TuneXgemm<float>(&q, m, n, k, fraction, p)
                           : clblast::TuneXgemmDirect<float>(&q, m, n, k, fraction, p);
  if (st != clblast::StatusCode::kSuccess)
    throw Error("CLBlast's tuner for " + kernel + " failed with status " + std::to_string(static_cast<int>(st)));
  return {p.begin(), p.end()};
}

struct ClblastCandidate {
  std::string name;
  std::map<std::string, size_t> parameters;
};

// Small changes of CLBlast's defaults that keep its kernels' constraints
// for the defaults CLBlast 1.5 has for CPUs and most GPUs (a set that
// breaks them on some device fails to build there and is rejected).
std::vector<std::map<std::string, size_t>> clblast_deltas(const std::string& kernel) {
  if (kernel == "XgemmDirect") return {{{"WGD", 32}}, {{"WGD", 8}}, {{"VWMD", 2}, {"VWND", 2}}};
  return {{{"MWG", 64}, {"NWG", 64}}, {{"KWG", 16}}};
}

std::vector<ClblastCandidate> clblast_candidates(Runtime& rt, const std::string& kernel, const GemmDims& d,
                                                 const TuneOptions& o) {
  const std::map<std::string, size_t> def = clblast_default_parameters(rt, kernel, d.dtype);
  std::vector<ClblastCandidate> c = {{"CLBlast's defaults", def}};
  auto add = [&](const std::string& name, const std::map<std::string, size_t>& p) {
    for (const ClblastCandidate& e : c)
      if (e.parameters == p) return;
    c.push_back({name, p});
  };
  for (const auto& delta : clblast_deltas(kernel)) {
    std::map<std::string, size_t> p = def;
    std::string name;
    for (const auto& [k, v] : delta)
      if (p.count(k)) p[k] = v, name += (name.empty() ? "" : " ") + k + "=" + std::to_string(v);
    add(name, p);
    if (o.quick) break;
  }
  for (const ClblastTunerResult& r : o.clblast_results)
    if (r.kernel == kernel && r.dtype == d.dtype) add("from " + r.path, r.parameters);
  if (o.clblast_tuner) add("CLBlast's tuner", clblast_tuner_pick(rt, kernel, d, o.clblast_fraction));
  return c;
}

// Whether CLBlast's GEMM runs `kernel` for d: XgemmDirect below its
// GemmRoutine's XGEMM_MIN_INDIRECT_SIZE (cubed, against M*N*K), Xgemm from
// there on.
bool clblast_runs(Runtime& rt, const std::string& kernel, const GemmDims& d) {
  std::unordered_map<std::string, size_t> p;
  size_t min_indirect = 896;
  if (clblast::RetrieveParameters(rt.device().id, "GemmRoutine", d.dtype == DType::F64 ? clblast::Precision::kDouble
                                                                                         : clblast::Precision::kSingle,
                                  p) == clblast::StatusCode::kSuccess &&
      p.count("XGEMM_MIN_INDIRECT_SIZE"))
    min_indirect = p["XGEMM_MIN_INDIRECT_SIZE"];
  const double cube = static_cast<double>(min_indirect) * static_cast<double>(min_indirect) * static_cast<double>(min_indirect);
  const bool direct = static_cast<double>(d.m) * static_cast<double>(d.n) * static_cast<double>(d.k) < cube;
  return direct == (kernel == "XgemmDirect");
}

void tune_clblast(Runtime& rt, const TuneOptions& o, std::vector<TuneRow>* rows) {
  const std::vector<GemmDims> shapes = o.gemm_shapes.empty() ? default_gemm_shapes(o.quick) : o.gemm_shapes;
  const DType t = shapes.front().dtype;
  for (const std::string& kernel : clblast_tuned_kernels()) {
    const std::string key = clblast_tuning_key(kernel, t);
    std::vector<GemmDims> runs_it;
    for (const GemmDims& d : shapes)
      if (d.dtype == t && clblast_runs(rt, kernel, d)) runs_it.push_back(d);
    if (runs_it.empty()) continue;
    const std::vector<ClblastCandidate> cands = clblast_candidates(rt, kernel, runs_it.front(), o);
    for (const GemmDims& d : runs_it) {
      std::vector<TuneRow> shape_rows;
      std::vector<TuningEntries> entries;
      for (size_t i = 0; i < cands.size(); ++i) {
        nlohmann::json choice(cands[i].parameters);
        shape_rows.push_back(make_row("clblast/" + kernel, key, gemm_shape_name(d), cands[i].name, choice, i == 0));
        shape_rows.back().flops = gemm_flops(d);
        entries.push_back(i == 0 ? TuningEntries{} : TuningEntries{{key, {{"choice", choice}}}});
      }
      measure_gemms(rt, d, GemmBackend::CLBlast, {}, entries, o, shape_rows);
      rows->insert(rows->end(), shape_rows.begin(), shape_rows.end());
    }
  }
  ScopedTuningOverride none({});
  for (const std::string& kernel : clblast_tuned_kernels()) set_clblast_parameters(rt, kernel, t, {});
}

std::vector<double> pattern(int64_t n, int64_t mul) {
  std::vector<double> v(static_cast<size_t>(n));
  for (size_t i = 0; i < v.size(); ++i) v[i] = static_cast<double>(i * static_cast<size_t>(mul) % 1000) * 0.002 - 1.0;
  return v;
}

// One convolution's three passes as the training graph runs them, compiled
// under a tuning `entries`: each pass's output after one step, and one
// timed replay of a pass's launches back to back.
class ConvCase {
 public:
  ConvCase(Runtime& rt, const ConvShape& s, DType t, const TuningEntries& entries) : g_(t), store_(rt) {
    ScopedTuningOverride scope(entries);
    Tensor x = g_.input("x", {s.n, s.c, s.h, s.w});
    Tensor w = g_.param("w", {s.k, s.c, s.kernel, s.kernel}, Init::uniform(-0.1, 0.1, 1));
    Tensor y = conv2d(x, w, Tensor(), static_cast<int>(s.stride), static_cast<int>(s.padding), s.mode);
    Tensor gy = g_.input("gy", y.shape());
    Gradients grads = backward(sum(mul(y, gy)), {x, w});
    exe_ = std::make_unique<Executable>(rt, g_, store_, CompileOptions{{y, grads[x], grads[w]}});
    exe_->set_input(x, pattern(x.numel(), 7919));
    exe_->set_input(gy, pattern(gy.numel(), 104729));
    exe_->run();
    exe_->finish();
    out_["forward"] = exe_->read(y);
    out_["input_grad"] = exe_->read(grads[x]);
    out_["weight_grad"] = exe_->read(grads[w]);
    std::map<std::string, std::string> pass_of;
    for (const auto& n : g_.nodes()) {
      if (n.op == "conv2d") pass_of[n.label] = "forward";
      if (n.op == "conv2d_grad_input" || n.op == "reflect_pad2d_grad") pass_of[n.label] = "input_grad";
      if (n.op == "conv2d_grad_weight") pass_of[n.label] = "weight_grad";
    }
    for (size_t i = 0; i < exe_->launches().size(); ++i) {
      const std::string& name = exe_->launches()[i].name;
      auto it = pass_of.find(name.substr(0, name.rfind(':')));
      if (it != pass_of.end()) launches_of_[it->second].push_back(i);
    }
  }
  const std::vector<double>& out(const std::string& pass) const { return out_.at(pass); }
  double time(const std::string& pass) {
    const auto t0 = std::chrono::steady_clock::now();
    exe_->replay(launches_of_[pass]);
    exe_->finish();
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  }

 private:
  Graph g_;
  StateStore store_;
  std::unique_ptr<Executable> exe_;
  std::map<std::string, std::vector<double>> out_;
  std::map<std::string, std::vector<size_t>> launches_of_;
};

void tune_conv_shape(Runtime& rt, const ConvShape& s, DType t, const TuneOptions& o, std::vector<TuneRow>* rows) {
  const Shape x = {s.n, s.c, s.h, s.w}, w = {s.k, s.c, s.kernel, s.kernel};
  const std::vector<ConvTuningCandidate> cands = conv_tuning_candidates(
      x, w, static_cast<int>(s.stride), static_cast<int>(s.padding), s.mode, t, o.quick);
  const int64_t hout = (s.h + 2 * s.padding - s.kernel) / s.stride + 1, wout = (s.w + 2 * s.padding - s.kernel) / s.stride + 1;
  const double flops = 2.0 * static_cast<double>(s.n * s.k * s.c * s.kernel * s.kernel * hout * wout);
  auto ref = std::make_shared<ConvCase>(rt, s, t, TuningEntries{});
  std::vector<TuneRow> shape_rows;
  std::vector<std::shared_ptr<ConvCase>> cases;
  for (const ConvTuningCandidate& c : cands) {
    shape_rows.push_back(make_row("conv/" + c.pass, c.key, conv_shape_name(s), c.name, c.choice, c.is_default));
    shape_rows.back().flops = flops;
    cases.push_back(ref);
    if (c.is_default) continue;
    try {
      cases.back() = std::make_shared<ConvCase>(rt, s, t, TuningEntries{{c.key, {{"choice", c.choice}}}});
      std::vector<double> reference = ref->out(c.pass);
      check_result(cases.back()->out(c.pass), t, &reference, &shape_rows.back());
    } catch (const std::exception& e) {
      shape_rows.back().rejected = true, shape_rows.back().why = e.what();
    }
  }
  std::vector<Trial> trials;
  for (size_t i = 0; i < cands.size(); ++i)
    trials.push_back({&shape_rows[i], [c = cases[i], pass = cands[i].pass] { return c->time(pass); }, {}});
  alternate(trials, o);
  rows->insert(rows->end(), shape_rows.begin(), shape_rows.end());
}

void tune_conv(Runtime& rt, const TuneOptions& o, std::vector<TuneRow>* rows) {
  if (!settings().conv_algorithms.empty())
    throw Error("CLGRAPH_CONV_ALGORITHMS='" + settings().conv_algorithms +
                "' forces convolution algorithms, which leaves nothing to tune: unset it");
  for (const ConvShape& s : o.conv_shapes.empty() ? default_conv_shapes(o.quick) : o.conv_shapes)
    tune_conv_shape(rt, s, DType::F32, o, rows);
}

}  // namespace

TuningEntries choose_winners(std::vector<TuneRow>& rows) {
  TuningEntries out;
  TuningEntries* entries = &out;
  std::map<std::string, std::set<std::string>> shapes_of;
  for (const TuneRow& r : rows) shapes_of[r.key].insert(r.shape);
  struct Sum {
    double seconds = 0;
    std::set<std::string> shapes;
    bool rejected = false, is_default = false;
    std::string name;
    nlohmann::json choice;
  };
  std::map<std::string, std::map<std::string, Sum>> sums;
  for (const TuneRow& r : rows) {
    Sum& s = sums[r.key][r.choice.dump()];
    s.seconds += r.seconds, s.shapes.insert(r.shape), s.rejected = s.rejected || r.rejected;
    s.is_default = s.is_default || r.is_default, s.name = r.candidate, s.choice = r.choice;
  }
  for (auto& [key, by_choice] : sums) {
    const Sum* best = nullptr;
    const Sum* def = nullptr;
    for (const auto& [choice, s] : by_choice) {
      if (s.is_default) def = &s;
      if (s.rejected || s.shapes != shapes_of[key]) continue;
      if (!best || s.seconds < best->seconds) best = &s;
    }
    if (def && best && best != def && !(best->seconds <= kMinGain * def->seconds)) best = def;
    if (!best) continue;
    nlohmann::json e = {{"choice", best->choice},
                        {"candidate", best->name},
                        {"seconds", best->seconds},
                        {"shapes", std::vector<std::string>(best->shapes.begin(), best->shapes.end())},
                        {"candidates", by_choice.size()}};
    if (def) e["default_seconds"] = def->seconds;
    (*entries)[key] = e;
    for (TuneRow& r : rows)
      if (r.key == key && r.choice == best->choice) r.chosen = true;
  }
  return out;
}

ClblastTunerResult read_clblast_tuner_json(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw Error("CLBlast tuner result " + path + ": cannot be read");
  std::stringstream text;
  text << in.rdbuf();
  const nlohmann::json j = nlohmann::json::parse(text.str(), nullptr, false);
  const char* expected = " (expected the JSON a CLBlast tuner writes, e.g. clblast_tuner_xgemm_direct's "
                         "clblast_xgemm_direct_1_32.json)";
  if (j.is_discarded() || !j.is_object() || !j.contains("kernel_family") || !j.contains("precision") ||
      !j.contains("best_parameters") || !j["best_parameters"].is_string())
    throw Error("CLBlast tuner result " + path + ": no kernel_family, precision and best_parameters" + expected);
  ClblastTunerResult r;
  r.path = path;
  const std::string family = j["kernel_family"].is_string() ? j["kernel_family"].get<std::string>() : "";
  if (family == "xgemm_1" || family == "xgemm_2")
    r.kernel = "Xgemm";
  else if (family == "xgemm_direct_1" || family == "xgemm_direct_2")
    r.kernel = "XgemmDirect";
  else
    throw Error("CLBlast tuner result " + path + ": kernel_family '" + family +
                "' is none of the GEMM kernels clgraph tunes (xgemm_1, xgemm_2, xgemm_direct_1, xgemm_direct_2)");
  const std::string precision = j["precision"].is_string() ? j["precision"].get<std::string>() : j["precision"].dump();
  if (precision != "32" && precision != "64")
    throw Error("CLBlast tuner result " + path + ": precision " + precision + " (clgraph runs 32 and 64)");
  r.dtype = precision == "64" ? DType::F64 : DType::F32;
  std::istringstream params(j["best_parameters"].get<std::string>());
  std::string kv;
  while (params >> kv) {
    const size_t eq = kv.find('=');
    if (eq == std::string::npos) throw Error("CLBlast tuner result " + path + ": best_parameters has '" + kv + "'");
    if (kv.substr(0, eq) == "PRECISION") continue;
    r.parameters[kv.substr(0, eq)] = std::stoul(kv.substr(eq + 1));
  }
  return r;
}

std::string conv_shape_name(const ConvShape& s) {
  return std::to_string(s.n) + "x" + std::to_string(s.c) + "x" + std::to_string(s.h) + "x" + std::to_string(s.w) +
         " k" + std::to_string(s.kernel) + " s" + std::to_string(s.stride) + " p" + std::to_string(s.padding) +
         (s.mode == PaddingMode::Reflect ? " reflect" : "") + " -> " + std::to_string(s.k);
}

double max_rel_diff(const std::vector<double>& a, const std::vector<double>& b) {
  if (a.size() != b.size()) return NAN;
  double diff = 0, scale = 1;
  for (size_t i = 0; i < a.size(); ++i) {
    const double e = std::fabs(a[i] - b[i]);
    if (!(e <= diff)) diff = e;  // also takes a NaN, which std::max would drop
    scale = std::max(scale, std::fabs(b[i]));
  }
  return diff / scale;
}

std::vector<GemmDims> default_gemm_shapes(bool quick) {
  auto dims = [](int64_t m, int64_t n, int64_t k) {
    GemmDims d;
    d.m = m, d.n = n, d.k = k;
    return d;
  };
  if (quick) return {dims(256, 256, 256)};
  return {dims(256, 256, 256), dims(1024, 1024, 1024), dims(64, 1024, 1024), dims(1024, 64, 1024)};
}

std::vector<GemmTiles> default_gemm_candidates(bool quick) {
  std::vector<GemmTiles> c;
  for (int tm : quick ? std::vector<int>{4, 8} : std::vector<int>{2, 4, 8, 10, 12, 14}) c.push_back({tm, 32, 64});
  if (!quick)
    for (int pr : {16, 128}) c.push_back({6, 32, pr});
  return c;
}

std::vector<ConvShape> default_conv_shapes(bool quick) {
  // ResNet-18's kinds of layer at 128x160 input, batch 2: 3x3 at stride 1
  // and 2, the 1x1 stride-2 downsample, the 7x7 stem.
  std::vector<ConvShape> s = {{2, 64, 64, 32, 40, 3, 1, 1}, {2, 64, 128, 32, 40, 3, 2, 1}};
  if (quick) return s;
  s.push_back({2, 64, 128, 32, 40, 1, 2, 0});
  s.push_back({2, 128, 128, 16, 20, 3, 1, 1});
  s.push_back({2, 256, 256, 8, 10, 3, 1, 1});
  s.push_back({2, 3, 64, 128, 160, 7, 2, 3});
  return s;
}

TuneReport run_tuning(Runtime& rt, const TuneOptions& o) {
  TuneReport rep;
  if (o.gemm) tune_gemm(rt, o, &rep.rows);
  if (o.clblast) tune_clblast(rt, o, &rep.rows);
  if (o.conv) tune_conv(rt, o, &rep.rows);
  rep.entries = choose_winners(rep.rows);
  if (o.store && !rep.entries.empty()) rep.path = store_tuning(rt, rep.entries);
  return rep;
}

void run_quick_tuning(Runtime& rt) {
  std::fprintf(stderr, "clgraph: CLGRAPH_TUNE=first-use: a quick tuning of %s (once; `clgraph bench tune` does a full one)\n",
               rt.device().name.c_str());
  TuneOptions o;
  o.quick = true;
  o.clblast = !rt.device().is_cpu;
  o.repeat = 3;
  o.warmup_seconds = 0.05;
  try {
    const TuneReport rep = run_tuning(rt, o);
    std::fprintf(stderr, "clgraph: tuning written to %s\n", rep.path.c_str());
  } catch (const std::exception& e) {
    tuning_warning(std::string("the quick tuning (CLGRAPH_TUNE=first-use) failed: ") + e.what() +
                   "; the built-in defaults are used");
  }
}

}  // namespace clg
