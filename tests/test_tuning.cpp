// Per-device tuning (graph/tuning.h, graph/tuner.h): the tuner on a tiny
// search space writes a cache entry, a second lookup reads it, the tuned
// parameters reach the kernels' build options and the plan, results with
// tuned choices equal the defaults', and a corrupt, stale or foreign file
// is ignored with a warning naming it. Each case has a cache directory of
// its own, so that no tuning leaks into the other tests' runtime.
#include <clblast.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <functional>
#include <fstream>
#include <memory>
#include <set>
#include <string>
#include <unordered_map>

#include "graph/executor.h"
#include "graph/ops.h"
#include "graph/ops/conv.h"
#include "graph/ops/matmul.h"
#include "graph/tuner.h"
#include "graph/tuning.h"
#include "op_test_util.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg::test {
namespace {

namespace fs = std::filesystem;

// A runtime whose cache directory (and so tuning file) is the case's own.
class Tuning : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = fs::temp_directory_path() /
           ("clgraph-tuning-" + std::to_string(getpid()) + "-" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    RuntimeOptions ro;
    ro.cache_dir = dir_.string();
    rt_ = std::make_unique<Runtime>(ro);
    forget_tunings();
  }
  void TearDown() override {
    rt_.reset();
    forget_tunings();
    fs::remove_all(dir_);
  }
  Runtime& rt() { return *rt_; }
  std::string path() { return tuning_path(rt().cache_dir(), rt().device()); }

  fs::path dir_;
  std::unique_ptr<Runtime> rt_;
};

GemmDims dims(int64_t m, int64_t n, int64_t k) {
  GemmDims d;
  d.m = m, d.n = n, d.k = k;
  return d;
}

TuneOptions tiny() {
  TuneOptions o;
  o.gemm = o.conv = false;
  o.repeat = 1;
  o.warmup_seconds = 0;
  return o;
}

// One matmul through the executor: its result and launches.
struct GraphRun {
  std::vector<double> out;
  std::vector<Launch> launches;
  std::vector<std::string> build_options;  // of each kernel launch's program
};

std::string program_options(Runtime& rt, cl_kernel k) {
  cl_program p = nullptr;
  clGetKernelInfo(k, CL_KERNEL_PROGRAM, sizeof p, &p, nullptr);
  size_t n = 0;
  clGetProgramBuildInfo(p, rt.device().id, CL_PROGRAM_BUILD_OPTIONS, 0, nullptr, &n);
  std::string s(n, '\0');
  clGetProgramBuildInfo(p, rt.device().id, CL_PROGRAM_BUILD_OPTIONS, n, s.data(), nullptr);
  return s;
}

GraphRun run_graph(Runtime& rt, const std::function<Tensor(Graph&, std::vector<Tensor>&)>& build,
              const std::vector<Shape>& shapes) {
  Graph g(DType::F32);
  std::vector<Tensor> ins;
  for (size_t i = 0; i < shapes.size(); ++i) ins.push_back(g.input("in" + std::to_string(i), shapes[i]));
  Tensor out = build(g, ins);
  StateStore store(rt);
  Executable exe(rt, g, store, {{out}});
  for (size_t i = 0; i < ins.size(); ++i) exe.set_input(ins[i], random_values(ins[i].numel(), -1, 1, 7 + i));
  exe.run();
  GraphRun r;
  r.out = exe.read(out);
  r.launches = exe.launches();
  for (const Launch& l : r.launches) r.build_options.push_back(l.kernel ? program_options(rt, l.kernel) : "");
  return r;
}

GraphRun run_matmul(Runtime& rt, int64_t m, int64_t n, int64_t k, const std::string& backend = "own") {
  return run_graph(rt, [&](Graph&, std::vector<Tensor>& in) { return matmul(in[0], in[1], false, false, backend); },
                   {{m, k}, {k, n}});
}

const Launch* find_launch(const GraphRun& r, const std::string& kernel, size_t* index = nullptr) {
  for (size_t i = 0; i < r.launches.size(); ++i)
    if (r.launches[i].name.size() > kernel.size() &&
        r.launches[i].name.compare(r.launches[i].name.size() - kernel.size() - 1, std::string::npos, ":" + kernel) == 0) {
      if (index) *index = i;
      return &r.launches[i];
    }
  return nullptr;
}

TEST_F(Tuning, GemmTunerWritesAnEntryThatASecondLookupReads) {
  TuneOptions o = tiny();
  o.gemm = true;
  o.gemm_shapes = {dims(40, 64, 24)};
  o.gemm_candidates = {{4, 32, 64}, {7, 32, 16}};
  const TuneReport rep = run_tuning(rt(), o);
  ASSERT_EQ(rep.rows.size(), 3u) << "the default and two candidates";
  EXPECT_TRUE(rep.rows[0].is_default);
  for (const TuneRow& r : rep.rows) {
    EXPECT_FALSE(r.rejected) << r.candidate << ": " << r.why;
    EXPECT_EQ(r.max_rel_diff, r.max_rel_diff) << "compared with the default's result";
    EXPECT_GT(r.seconds, 0);
  }
  const std::string key = gemm_tuning_key(dims(40, 64, 24));
  ASSERT_EQ(rep.entries.count(key), 1u);
  EXPECT_EQ(rep.path, path());
  ASSERT_TRUE(fs::exists(path()));
  // A fresh process's view: the file, read again.
  forget_tunings();
  const nlohmann::json choice = rep.entries.at(key).at("choice");
  const GemmTiles t = gemm_tiles(rt(), dims(40, 64, 24));
  EXPECT_EQ(t.tm, choice.at("tm").get<int>());
  EXPECT_EQ(t.pack_rows, choice.at("pack_rows").get<int>());
  std::string problem;
  ASSERT_TRUE(read_tuning_file(path(), rt().device(), &problem)) << problem;
}

TEST_F(Tuning, TunedTilesReachTheBuildOptionsAndThePlanAndComputeTheSame) {
  const GemmDims d = dims(50, 70, 30);
  ScopedSetting no_bundles("CLGRAPH_BUNDLES", "0");
  const GraphRun def = run_matmul(rt(), 50, 70, 30);
  size_t tile_index = 0;
  ASSERT_TRUE(find_launch(def, "gemm_tile", &tile_index));
  EXPECT_EQ(def.launches[tile_index].global[0], 9u) << "ceil(50 / 6) rows of tiles by default";
  EXPECT_EQ(def.build_options[tile_index].find("-DTM="), std::string::npos)
      << "the default tiles build as they always have: " << def.build_options[tile_index];

  store_tuning(rt(), {{gemm_tuning_key(d), {{"choice", {{"tm", 4}, {"tn", 32}, {"pack_rows", 16}}}}}});
  forget_tunings();
  EXPECT_EQ(gemm_tiles(rt(), d), (GemmTiles{4, 32, 16}));
  const GemmBuild b = gemm_build(rt(), d, gemm_tiles(rt(), d));
  EXPECT_NE(b.tile_options.find("-DTM=4"), std::string::npos) << b.tile_options;
  EXPECT_NE(b.pack_options.find("-DPACK_ROWS=16"), std::string::npos) << b.pack_options;

  const GraphRun tuned = run_matmul(rt(), 50, 70, 30);
  ASSERT_TRUE(find_launch(tuned, "gemm_tile", &tile_index));
  EXPECT_EQ(tuned.launches[tile_index].global[0], 13u) << "ceil(50 / 4)";
  EXPECT_NE(tuned.build_options[tile_index].find("-DTM=4"), std::string::npos) << tuned.build_options[tile_index];
  size_t pack_index = 0;
  ASSERT_TRUE(find_launch(tuned, "gemm_pack_b", &pack_index));
  EXPECT_EQ(tuned.launches[pack_index].global[0], 2u) << "ceil(30 / 16) packing work-items";
  EXPECT_NE(tuned.build_options[pack_index].find("-DPACK_ROWS=16"), std::string::npos);
  EXPECT_LE(max_rel_error(tuned.out, def.out), 1e-5);

  // Another shape class keeps the defaults; CLGRAPH_TUNE=off ignores the file.
  EXPECT_EQ(gemm_tiles(rt(), dims(300, 70, 30)), GemmTiles{});
  ScopedSetting off("CLGRAPH_TUNE", "off");
  EXPECT_EQ(gemm_tiles(rt(), d), GemmTiles{});
}

TEST_F(Tuning, ConvTunerCoversEveryPassAndTheOpsFollowTheCache) {
  // 32 -> 32 channels, 3x3 at stride 1 on 8x10: conv_fwd_t reads in place
  // by default (lanes_in_place), conv_fwd can too (pixels_in_place).
  const Shape x = {1, 32, 8, 10}, w = {32, 32, 3, 3};
  TuneOptions o = tiny();
  o.conv = true;
  o.quick = true;
  o.conv_shapes = {ConvShape{1, 32, 32, 8, 10, 3, 1, 1}};
  const TuneReport rep = run_tuning(rt(), o);
  std::set<std::string> passes;
  for (const TuneRow& r : rep.rows) {
    passes.insert(r.kind);
    EXPECT_FALSE(r.rejected) << r.kind << " " << r.candidate << ": " << r.why;
  }
  EXPECT_EQ(passes, (std::set<std::string>{"conv/forward", "conv/input_grad", "conv/weight_grad"}));
  EXPECT_EQ(rep.entries.size(), 3u) << "an entry per pass";

  auto conv = [&](Graph&, std::vector<Tensor>& in) { return conv2d(in[0], in[1], Tensor(), 1, 1); };
  const GraphRun def = [&] {
    ScopedSetting off("CLGRAPH_TUNE", "off");
    return run_graph(rt(), conv, {x, w});
  }();
  ASSERT_TRUE(find_launch(def, "conv_fwd_t"));
  EXPECT_EQ(conv_algorithms(x, w, 1, 1, PaddingMode::Zeros).forward, "lanes_in_place");

  std::string forward_key;
  for (const ConvTuningCandidate& c : conv_tuning_candidates(x, w, 1, 1, PaddingMode::Zeros, DType::F32, true))
    if (c.pass == "forward") forward_key = c.key;
  store_tuning(rt(), {{forward_key, {{"choice", {{"algorithm", "pixels_in_place"}}}}}});
  forget_tunings();
  EXPECT_EQ(conv_algorithms(rt(), x, w, 1, 1, PaddingMode::Zeros).forward, "pixels_in_place");
  const GraphRun tuned = run_graph(rt(), conv, {x, w});
  EXPECT_FALSE(find_launch(tuned, "conv_fwd_t")) << "the forward runs conv_fwd now";
  ASSERT_TRUE(find_launch(tuned, "conv_fwd"));
  EXPECT_LE(max_rel_error(tuned.out, def.out), 1e-5);
}

TuneRow row(const std::string& key, const std::string& shape, int tm, double seconds, bool rejected = false) {
  TuneRow r;
  r.kind = "gemm", r.key = key, r.shape = shape, r.candidate = "TM=" + std::to_string(tm);
  r.choice = {{"tm", tm}}, r.is_default = tm == 6, r.seconds = seconds, r.rejected = rejected;
  return r;
}

TEST(TuningChoice, RejectedOrIncompleteCandidatesAndNoiseNeverWin) {
  std::vector<TuneRow> rows = {
      row("a", "s1", 6, 1.0),  row("a", "s1", 4, 0.5, true),  // fastest, but its result differed
      row("a", "s1", 8, 0.99),                                // within the noise margin
      row("b", "s1", 6, 1.0),  row("b", "s2", 6, 1.0),        // two shapes in class b
      row("b", "s1", 8, 0.5),                                 // measured on one of them only
      row("b", "s1", 10, 0.9), row("b", "s2", 10, 0.9),       // 0.9 of the default over both
  };
  const TuningEntries e = choose_winners(rows);
  EXPECT_EQ(e.at("a").at("choice").at("tm"), 6);
  EXPECT_EQ(e.at("b").at("choice").at("tm"), 10);
  EXPECT_DOUBLE_EQ(e.at("b").at("seconds").get<double>(), 1.8);
  EXPECT_DOUBLE_EQ(e.at("b").at("default_seconds").get<double>(), 2.0);
  EXPECT_FALSE(rows[1].chosen);
  EXPECT_TRUE(rows[0].chosen && rows[6].chosen && rows[7].chosen);
}

TEST_F(Tuning, ConvCandidatesKeepTheGraphsLayout) {
  // Stride 2 gathered by default: no in-place candidate may replace it.
  for (const ConvTuningCandidate& c :
       conv_tuning_candidates({1, 16, 9, 11}, {32, 16, 1, 1}, 2, 0, PaddingMode::Zeros, DType::F32, false)) {
    if (c.pass != "forward") continue;
    const std::string a = c.choice.at("algorithm");
    EXPECT_EQ(a.find("in_place"), std::string::npos) << a;
  }
}

TEST_F(Tuning, CorruptStaleOrBadFilesAreIgnoredWithAWarningNamingThem) {
  const GemmDims d = dims(50, 70, 30);
  auto lookup_warning = [&](const std::string& content) {
    { std::ofstream(path()) << content; }
    forget_tunings();
    ::testing::internal::CaptureStderr();
    const GemmTiles t = gemm_tiles(rt(), d);
    const std::string err = ::testing::internal::GetCapturedStderr();
    EXPECT_EQ(t, GemmTiles{}) << "the defaults";
    EXPECT_NE(err.find(path()), std::string::npos) << err;
    return err;
  };
  EXPECT_NE(lookup_warning("{\"format\": 1, \"dev").find("not valid JSON"), std::string::npos);
  EXPECT_NE(lookup_warning("{\"format\": 0, \"entries\": {}}").find("stale"), std::string::npos);
  // A valid file whose entry asks for tiles the kernel does not take.
  store_tuning(rt(), {{gemm_tuning_key(d), {{"choice", {{"tm", 99}}}}}});
  std::ifstream in(path());
  const std::string bad_entry((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const std::string err = lookup_warning(bad_entry);
  EXPECT_NE(err.find("TM=99"), std::string::npos) << err;
  EXPECT_NE(err.find(gemm_tuning_key(d)), std::string::npos) << err;
  // Conv entries naming no algorithm of their pass.
  const Shape x = {1, 32, 8, 10}, w = {32, 32, 3, 3};
  std::string key;
  for (const ConvTuningCandidate& c : conv_tuning_candidates(x, w, 1, 1, PaddingMode::Zeros, DType::F32, true))
    if (c.pass == "weight_grad") key = c.key;
  store_tuning(rt(), {{key, {{"choice", {{"algorithm", "no_such_algorithm"}}}}}});
  forget_tunings();
  ::testing::internal::CaptureStderr();
  const ConvAlgorithmChoice c = conv_algorithms(rt(), x, w, 1, 1, PaddingMode::Zeros);
  const std::string conv_err = ::testing::internal::GetCapturedStderr();
  EXPECT_EQ(c.weight_grad, conv_algorithms(x, w, 1, 1, PaddingMode::Zeros).weight_grad);
  EXPECT_NE(conv_err.find("no_such_algorithm"), std::string::npos) << conv_err;
}

TEST_F(Tuning, AnotherDeviceOrDriverDoesNotMatch) {
  const GemmDims d = dims(50, 70, 30);
  store_tuning(rt(), {{gemm_tuning_key(d), {{"choice", {{"tm", 4}}}}}});
  DeviceInfo other = rt().device();
  other.driver_version += "-next";
  EXPECT_NE(tuning_path(rt().cache_dir(), other), path()) << "another driver, another file";
  std::string problem;
  EXPECT_FALSE(read_tuning_file(path(), other, &problem));
  EXPECT_NE(problem.find("another device or driver"), std::string::npos) << problem;
  // The file copied to the other device's name is still not taken for it.
  fs::copy_file(path(), tuning_path(rt().cache_dir(), other));
  EXPECT_FALSE(read_tuning_file(tuning_path(rt().cache_dir(), other), other, &problem));
  other = rt().device();
  other.name += " (another card)";
  EXPECT_FALSE(read_tuning_file(path(), other, &problem));
  EXPECT_TRUE(read_tuning_file(path(), rt().device(), &problem)) << problem;
}

TEST_F(Tuning, ClblastTunerResultsReachClblastThroughOverrideParameters) {
  // A CLBlast tuner binary's result file, as clblast_tuner_xgemm_direct
  // writes it: CLBlast's defaults with wider work-groups, unrolled 8 times.
  std::map<std::string, size_t> p = clblast_default_parameters(rt(), "XgemmDirect", DType::F32);
  p["WGD"] = 32, p["KWID"] = 8;
  std::string best;
  for (const auto& [k, v] : p) best += k + "=" + std::to_string(v) + " ";
  const std::string file = (dir_ / "clblast_xgemm_direct_1_32.json").string();
  std::ofstream(file) << nlohmann::json{{"kernel_family", "xgemm_direct_1"}, {"precision", "32"},
                                         {"best_parameters", best + "PRECISION=32"}}.dump();
  const ClblastTunerResult imported = read_clblast_tuner_json(file);
  EXPECT_EQ(imported.kernel, "XgemmDirect");
  EXPECT_EQ(imported.parameters, p);

  TuneOptions o = tiny();
  o.clblast = true;
  o.quick = true;
  o.gemm_shapes = {dims(32, 32, 32)};
  o.clblast_results = {imported};
  o.store = false;
  const TuneReport rep = run_tuning(rt(), o);
  bool timed = false;
  for (const TuneRow& r : rep.rows) {
    EXPECT_EQ(r.kind, "clblast/XgemmDirect") << "a 32^3 product runs XgemmDirect only";
    EXPECT_FALSE(r.rejected) << r.candidate << ": " << r.why;
    timed = timed || r.candidate == "from " + file;
  }
  EXPECT_TRUE(timed);

  const GraphRun def = run_matmul(rt(), 32, 32, 32, "clblast");
  store_tuning(rt(), {{clblast_tuning_key("XgemmDirect", DType::F32), {{"choice", p}}}});
  const GraphRun tuned = run_matmul(rt(), 32, 32, 32, "clblast");
  std::unordered_map<std::string, size_t> now;
  ASSERT_EQ(clblast::RetrieveParameters(rt().device().id, "XgemmDirect", clblast::Precision::kSingle, now),
            clblast::StatusCode::kSuccess);
  EXPECT_EQ(now.at("WGD"), 32u) << "the tuned parameters are CLBlast's now";
  EXPECT_EQ(now.at("KWID"), 8u);
  EXPECT_LE(max_rel_error(tuned.out, def.out), 1e-5);
  // Without the entry, CLBlast's own come back.
  fs::remove(path());
  forget_tunings();
  run_matmul(rt(), 32, 32, 32, "clblast");
  ASSERT_EQ(clblast::RetrieveParameters(rt().device().id, "XgemmDirect", clblast::Precision::kSingle, now),
            clblast::StatusCode::kSuccess);
  EXPECT_EQ(now.at("WGD"), clblast_default_parameters(rt(), "XgemmDirect", DType::F32).at("WGD"));

  std::ofstream(file) << "{\"kernel_family\": \"xaxpy\", \"precision\": \"32\", \"best_parameters\": \"WGS=64\"}";
  try {
    read_clblast_tuner_json(file);
    ADD_FAILURE() << "a tuner result for another kernel is refused";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(file), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("xaxpy"), std::string::npos) << e.what();
  }
}

TEST_F(Tuning, TheSettingTakesItsThreeModesOnly) {
  try {
    ScopedSetting bad("CLGRAPH_TUNE", "always");
    ADD_FAILURE() << "CLGRAPH_TUNE=always is refused";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("off, use or first-use"), std::string::npos) << e.what();
  }
  EXPECT_EQ(tune_mode(), TuneMode::Use) << "the default";
}

TEST_F(Tuning, FirstUseTunesOnceWhereNothingIsCached) {
  ScopedSetting first("CLGRAPH_TUNE", "first-use");
  ASSERT_FALSE(fs::exists(path()));
  ::testing::internal::CaptureStderr();
  const GraphRun tuned = run_matmul(rt(), 50, 70, 30);
  const std::string err = ::testing::internal::GetCapturedStderr();
  EXPECT_NE(err.find("first-use"), std::string::npos) << err;
  ASSERT_TRUE(fs::exists(path())) << "the quick tuning ran at the first lookup and was stored";
  std::string problem;
  const auto entries = read_tuning_file(path(), rt().device(), &problem);
  ASSERT_TRUE(entries) << problem;
  EXPECT_TRUE(entries->count(gemm_tuning_key(default_gemm_shapes(true).front())));
  ScopedSetting off("CLGRAPH_TUNE", "off");
  EXPECT_LE(max_rel_error(tuned.out, run_matmul(rt(), 50, 70, 30).out), 1e-5);
}

TEST_F(Tuning, BenchTuneFromTheCommandLine) {
  const std::string cmd = "CLGRAPH_CACHE_DIR=" + dir_.string() + " " + clgraph_binary() +
                          " bench tune --gemm --tm 4 --shapes gemm:48x64x32 --repeat 1 --warmup 0 --json";
  const CommandResult r = run_command(cmd);
  ASSERT_EQ(r.code, 0) << r.out;
  const nlohmann::json j = nlohmann::json::parse(r.out.substr(r.out.find('{')));
  EXPECT_EQ(j.at("rows").size(), 2u);
  EXPECT_TRUE(j.at("entries").contains(gemm_tuning_key(dims(48, 64, 32))));
  EXPECT_EQ(j.at("path"), path());
  const CommandResult help = run_command(clgraph_binary() + " bench tune --help");
  EXPECT_EQ(help.code, 0);
  EXPECT_NE(help.out.find("--shapes"), std::string::npos) << help.out;
  const CommandResult bad = run_command(clgraph_binary() + " bench tune --shapes gemm:12x3 --no-store");
  EXPECT_NE(bad.code, 0);
  EXPECT_NE(bad.out.find("gemm:12x3"), std::string::npos) << bad.out;
}

}  // namespace
}  // namespace clg::test
