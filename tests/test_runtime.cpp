// Runtime: device selection, the on-disk program cache (hit, corrupt entry,
// stale key), build errors with logs, and error names.
#include <gtest/gtest.h>

#include <cstdlib>
#include <filesystem>
#include <cstring>
#include <fstream>
#include <functional>
#include <memory>
#include <sys/mman.h>
#include <unistd.h>

#include <numeric>
#include <sstream>

#include "runtime/cl_error.h"
#include "runtime/device.h"
#include "runtime/profiler.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {
namespace {
namespace fs = std::filesystem;

fs::path fresh_dir(const std::string& name) {
  fs::path p = fs::temp_directory_path() / ("clgraph-test-" + name + "-" + std::to_string(::getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

TEST(Devices, ListedWithLimits) {
  auto devs = list_devices();
  ASSERT_FALSE(devs.empty()) << "no OpenCL device: is pocl-opencl-icd installed?";
  for (const auto& d : devs) {
    EXPECT_FALSE(d.name.empty());
    EXPECT_GT(d.max_work_group_size, 0u);
    EXPECT_GT(d.global_mem_bytes, 0u);
    EXPECT_GT(d.mem_base_addr_align_bytes, 0u);
  }
}

TEST(Devices, SelectorByIndexAndName) {
  auto devs = list_devices();
  ASSERT_FALSE(devs.empty());
  EXPECT_EQ(select_device("0").name, devs[0].name);
  std::string part = devs[0].name.substr(0, std::min<size_t>(6, devs[0].name.size()));
  EXPECT_EQ(select_device(part).id, devs[0].id);
}

// f must throw an E whose message holds every one of `parts`.
template <typename E = std::exception>
void expect_error(const std::function<void()>& f, const std::vector<std::string>& parts, const char* what) {
  try {
    f();
    ADD_FAILURE() << what << ": no error";
  } catch (const E& e) {
    std::string msg = e.what();
    for (const auto& p : parts) EXPECT_NE(msg.find(p), std::string::npos) << what << ": '" << p << "' missing in: " << msg;
  }
}

TEST(Devices, BadSelectorGivesClearError) {
  // The message lists the devices ([0] ...).
  expect_error<Error>([] { select_device("no-such-device-xyz"); }, {"no-such-device-xyz", "[0]"},
                      "an unmatched selector");
  EXPECT_THROW(select_device("99"), Error);
  ScopedSetting device("CLGRAPH_DEVICE", "nothing-matches-this");
  expect_error<Error>([] { select_device(""); }, {"CLGRAPH_DEVICE", "nothing-matches-this"}, "a device setting");
}

// The small shape family (two kernels): a binary for the disk cache has
// every kernel of the program compiled, on PoCL one at a time.
TEST(ProgramCache, SecondProcessHitsTheDiskCache) {
  fs::path dir = fresh_dir("cache-hit");
  RuntimeOptions o;
  o.disk_cache = DiskCache::On;
  o.cache_dir = dir.string();
  {
    Runtime rt(o);
    rt.program("shape", "-DCLG_TEST_KEY=1");
    EXPECT_EQ(rt.cache_stats().source_builds, 1);
    EXPECT_EQ(rt.cache_stats().disk_hits, 0);
    rt.program("shape", "-DCLG_TEST_KEY=1");
    EXPECT_EQ(rt.cache_stats().memory_hits, 1);
    EXPECT_TRUE(fs::exists(rt.cache_path("shape", "-DCLG_TEST_KEY=1")));
  }
  Runtime rt2(o);
  rt2.program("shape", "-DCLG_TEST_KEY=1");
  EXPECT_EQ(rt2.cache_stats().disk_hits, 1);
  EXPECT_EQ(rt2.cache_stats().source_builds, 0);
  // Other options are another entry.
  rt2.program("shape", "-DCLG_TEST_KEY=2");
  EXPECT_EQ(rt2.cache_stats().source_builds, 1);
  fs::remove_all(dir);
}

TEST(ProgramCache, CorruptEntryIsRebuiltNotTrusted) {
  fs::path dir = fresh_dir("cache-corrupt");
  RuntimeOptions o;
  o.disk_cache = DiskCache::On;
  o.cache_dir = dir.string();
  std::string path;
  {
    Runtime rt(o);
    rt.program("shape", "");
    path = rt.cache_path("shape", "");
  }
  ASSERT_TRUE(fs::exists(path));
  auto size = fs::file_size(path);
  {
    // Flip bytes in the middle of the binary payload.
    std::fstream f(path, std::ios::in | std::ios::out | std::ios::binary);
    f.seekp(static_cast<std::streamoff>(size / 2));
    std::string junk(64, '\x5a');
    f.write(junk.data(), static_cast<std::streamsize>(junk.size()));
  }
  {
    Runtime rt(o);
    cl_kernel k = rt.create_kernel("shape", "permute", "");
    EXPECT_NE(k, nullptr);
    clReleaseKernel(k);
    EXPECT_EQ(rt.cache_stats().rejected_entries, 1);
    EXPECT_EQ(rt.cache_stats().source_builds, 1);
  }
  // Truncated entry.
  fs::resize_file(path, 20);
  {
    Runtime rt(o);
    rt.program("shape", "");
    EXPECT_EQ(rt.cache_stats().rejected_entries, 1);
    EXPECT_EQ(rt.cache_stats().source_builds, 1);
  }
  // The rebuilt entry is good again.
  Runtime rt(o);
  rt.program("shape", "");
  EXPECT_EQ(rt.cache_stats().disk_hits, 1);
  fs::remove_all(dir);
}

// Auto: off on PoCL with its kernel cache on (PoCL keeps generated code; our
// binary export made it generate every kernel again), on elsewhere; the
// setting CLGRAPH_DISK_CACHE overrides Auto, an explicit mode overrides the
// setting.
TEST(ProgramCache, DiskCacheModeFollowsDriverAndSetting) {
  ScopedSetting automatic("CLGRAPH_DISK_CACHE", "auto");
  RuntimeOptions o;
  bool expect_auto;
  {
    Runtime rt(o);
    const char* pc = std::getenv("POCL_KERNEL_CACHE");
    bool pocl = rt.device().platform_name.find("Portable Computing Language") != std::string::npos;
    expect_auto = !pocl || (pc && std::string(pc) == "0");
    EXPECT_EQ(rt.disk_cache_enabled(), expect_auto) << rt.device().platform_name;
  }
  {
    ScopedSetting forced("CLGRAPH_DISK_CACHE", expect_auto ? "0" : "1");
    EXPECT_EQ(Runtime(o).disk_cache_enabled(), !expect_auto);
  }
  o.disk_cache = DiskCache::On;
  {
    ScopedSetting off("CLGRAPH_DISK_CACHE", "0");
    EXPECT_TRUE(Runtime(o).disk_cache_enabled()) << "an explicit mode is not overridden by CLGRAPH_DISK_CACHE";
  }
  o.disk_cache = DiskCache::Off;
  ScopedSetting on("CLGRAPH_DISK_CACHE", "1");
  EXPECT_FALSE(Runtime(o).disk_cache_enabled());
}

TEST(ProgramCache, UnwritableCacheDirOnlyCostsSpeed) {
  RuntimeOptions o;
  o.disk_cache = DiskCache::On;
  o.cache_dir = "/proc/clgraph-cannot-write-here";
  Runtime rt(o);
  EXPECT_NE(rt.program("shape", ""), nullptr);
}

TEST(ProgramCache, ParallelPrebuild) {
  fs::path dir = fresh_dir("cache-parallel");
  RuntimeOptions o;
  o.disk_cache = DiskCache::On;
  o.cache_dir = dir.string();
  ScopedSetting bundles("CLGRAPH_BUNDLES", "0");  // a program per family, whatever the driver
  Runtime rt(o);
  rt.prebuild({{"elementwise", "-DOP_mul"}, {"reduce", ""}, {"shape", ""}, {"optim", ""}, {"reduce", ""}});
  EXPECT_EQ(rt.cache_stats().source_builds, 4);
  EXPECT_EQ(rt.cache_stats().merged, 0);
  fs::remove_all(dir);
}

// Plain programs (no -D constants of their own) of several families and one
// precision build as one merged program; each family's kernels come from
// it; a variant program, and another precision, stay apart.
TEST(ProgramCache, PlainProgramsOfSeveralFamiliesBuildAsOneMergedProgram) {
  ScopedSetting bundles("CLGRAPH_BUNDLES", "1");  // whatever the driver
  Runtime rt;
  std::vector<std::pair<std::string, std::string>> list = {
      {"elementwise", "-DOP_mul"}, {"reduce", ""}, {"shape", ""}, {"optim", ""}, {"reduce", ""}};
  if (rt.device().has_fp64) list.emplace_back("norm", rt.dtype_options(true));
  rt.prebuild(list);
  auto cs = rt.cache_stats();
  EXPECT_EQ(cs.merged, 1);
  EXPECT_EQ(cs.merged_families, 3);
  EXPECT_EQ(cs.source_builds, rt.device().has_fp64 ? 3 : 2);
  cl_program merged = rt.program("reduce", "");
  EXPECT_EQ(rt.program("shape", ""), merged);
  EXPECT_EQ(rt.program("optim", ""), merged);
  EXPECT_NE(rt.program("elementwise", "-DOP_mul"), merged);
  for (auto [family, kernel] : std::vector<std::pair<std::string, std::string>>{
           {"reduce", "reduce_small_sum"}, {"shape", "permute"}, {"optim", "adam"}}) {
    cl_kernel k = rt.create_kernel(family, kernel, "");
    ASSERT_NE(k, nullptr) << kernel;
    cl_program p = nullptr;
    clGetKernelInfo(k, CL_KERNEL_PROGRAM, sizeof p, &p, nullptr);
    EXPECT_EQ(p, merged) << kernel;
    EXPECT_EQ(kernel_name(k), kernel);
    clReleaseKernel(k);
  }
  EXPECT_EQ(rt.cache_stats().source_builds, cs.source_builds) << "nothing built twice";
}


// kMinBundle conv variants (distinct tap and tile constants).
std::vector<std::string> conv_variants(size_t n, int first_fp = 6) {
  std::vector<std::string> v;
  for (int fp = first_fp; v.size() < n; ++fp)
    for (int kh = 1; kh <= 2 && v.size() < n; ++kh)
      v.push_back(" -DFKV=2 -DFP=" + std::to_string(fp) + " -DKH=" + std::to_string(kh) +
                  " -DKW=1 -DSTRIDE=1 -DPHY=1 -DPHX=1");
  return v;
}

std::string function_name_of(cl_kernel k) {
  char name[128] = {0};
  clGetKernelInfo(k, CL_KERNEL_FUNCTION_NAME, sizeof name - 1, name, nullptr);
  return name;
}

// Many variants asked of one prebuild build as one program (a bundle); each
// member's kernel is its own copy in it, under the kernel's own name.
// Fewer variants keep a program each, and a variant built before stays.
TEST(ProgramCache, ManyVariantsBuildAsOneBundle) {
  ScopedSetting on("CLGRAPH_BUNDLES", "1");  // whatever the driver
  Runtime rt;
  auto vars = conv_variants(PoclColdStart::kMinBundle);
  std::vector<std::pair<std::string, std::string>> list;
  for (const auto& o : vars) list.emplace_back("conv", o);
  list.emplace_back("shape", "");
  rt.prebuild(list);
  auto cs = rt.cache_stats();
  EXPECT_EQ(cs.source_builds, 2);
  EXPECT_EQ(cs.bundles, 1);
  EXPECT_EQ(cs.bundled_variants, static_cast<long>(vars.size()));
  cl_program bundle = rt.program("conv", vars[0]);
  for (size_t i = 0; i < vars.size(); ++i) {
    EXPECT_EQ(rt.program("conv", vars[i]), bundle);
    cl_kernel k = rt.create_kernel("conv", "conv_fwd_t", vars[i]);
    EXPECT_EQ(kernel_name(k), "conv_fwd_t");
    EXPECT_EQ(function_name_of(k), "conv_fwd_t__v" + std::to_string(i));
    clReleaseKernel(k);
  }
  EXPECT_EQ(rt.cache_stats().source_builds, 2);

  auto few = conv_variants(PoclColdStart::kMinBundle - 1, 40);
  list.clear();
  for (const auto& o : few) list.emplace_back("conv", o);
  list.emplace_back("conv", vars[0]);  // already in the bundle
  rt.prebuild(list);
  EXPECT_EQ(rt.cache_stats().source_builds, 2 + static_cast<long>(few.size()));
  EXPECT_EQ(rt.cache_stats().bundles, 1);
  cl_kernel k = rt.create_kernel("conv", "conv_fwd_t", few[0]);
  EXPECT_EQ(function_name_of(k), "conv_fwd_t");
  clReleaseKernel(k);
}

// CLGRAPH_BUNDLES=0: a program per variant however many there are.
TEST(ProgramCache, BundlesCanBeTurnedOff) {
  ScopedSetting off("CLGRAPH_BUNDLES", "0");
  Runtime rt;
  auto vars = conv_variants(PoclColdStart::kMinBundle, 60);
  std::vector<std::pair<std::string, std::string>> list;
  for (const auto& o : vars) list.emplace_back("conv", o);
  rt.prebuild(list);
  EXPECT_EQ(rt.cache_stats().source_builds, static_cast<long>(vars.size()));
  EXPECT_EQ(rt.cache_stats().bundles, 0);
}

// A bundle that does not compile is reported with the build log, whose
// messages name the variant (the copy's options) they are about.
TEST(ProgramCache, BundleBuildFailureNamesTheVariant) {
  ScopedSetting on("CLGRAPH_BUNDLES", "1");  // whatever the driver
  Runtime rt;
  auto vars = conv_variants(2, 80);
  vars.push_back(" -DFKV=2 -DFP=no_such_value -DKH=1 -DKW=1 -DSTRIDE=1 -DPHY=1 -DPHX=1");
  rt.cold_start().define_bundle("conv", vars);
  expect_error<ClError>([&] { rt.program("conv", vars[0]); },
                        {"a bundle of 3 variants", "build log", "kernels/conv.cl [ -DFKV=2 -DFP=no_such_value"},
                        "a bundle with a broken variant");
}

// Only -D constants make a variant: other options are refused by name.
TEST(ProgramCache, BundleOfNonVariantOptionsIsRefused) {
  ScopedSetting on("CLGRAPH_BUNDLES", "1");  // whatever the driver
  Runtime rt;
  expect_error<Error>(
      [&] {
        rt.cold_start().define_bundle(
            "conv", {" -DFKV=2 -DFP=6 -DKH=1 -DKW=1 -DSTRIDE=1 -DPHY=1 -DPHX=1", "-cl-fast-relaxed-math"});
      },
      {"kernels/conv.cl", "-cl-fast-relaxed-math"}, "a bundle with a non-variant option");
  // A family whose kernels have one name whatever the variant cannot be
  // copied into one program.
  expect_error<Error>(
      [&] { rt.cold_start().define_bundle("gemm", {"-DGEMM_K=64 -DGEMM_AK=1", "-DGEMM_K=80 -DGEMM_AK=1"}); },
      {"kernels/gemm.cl", "CLG_VARIANT_KERNEL"}, "a bundle of a family without CLG_VARIANT_KERNEL");
}

std::string clgraph_binary() {
  const char* dir = std::getenv("CLGRAPH_BINARY_DIR");
  return std::string(dir ? dir : ".") + "/clgraph";
}

// With bundles, the build helper and staged builds all off (as on every
// driver but PoCL), the runtime gets the plain ColdStart: a prebuild builds
// each program alone, however many variants of a family it lists, and
// there is no helper to feed and no staging to wait for.
TEST(ProgramCache, DefaultColdStartBuildsEachProgramAlone) {
  ScopedSetting bundles("CLGRAPH_BUNDLES", "0");
  ScopedSetting helper("CLGRAPH_BUILD_HELPER", "0");
  ScopedSetting staged("CLGRAPH_STAGED_BUILDS", "0");
  RuntimeOptions o;
  o.build_helper = clgraph_binary();
  o.staging = Staging::Auto;
  Runtime rt(o);
  EXPECT_EQ(dynamic_cast<PoclColdStart*>(&rt.cold_start()), nullptr);
  auto vars = conv_variants(PoclColdStart::kMinBundle, 100);
  ProgramList list;
  for (const auto& v : vars) list.emplace_back("conv", v);
  list.emplace_back("reduce", "");
  list.emplace_back("shape", "");
  rt.prebuild(list);
  auto cs = rt.cache_stats();
  EXPECT_EQ(cs.source_builds + cs.disk_hits, static_cast<long>(list.size()));
  EXPECT_EQ(cs.bundles, 0);
  EXPECT_EQ(cs.merged, 0);
  EXPECT_NE(rt.program("reduce", ""), rt.program("shape", ""));
  cl_kernel k = rt.create_kernel("conv", "conv_fwd_t", vars[0]);
  EXPECT_EQ(function_name_of(k), "conv_fwd_t");
  clReleaseKernel(k);
  EXPECT_FALSE(rt.cold_start().helper_running());
  EXPECT_FALSE(rt.cold_start().helper_report().started);
  EXPECT_FALSE(rt.cold_start().stage_builds({{"conv", vars[0]}}));
  EXPECT_TRUE(rt.cold_start().specialised_ready());
  expect_error<Error>([&] { rt.cold_start().define_bundle("conv", vars); }, {"kernels/conv.cl", "alone"},
                      "a bundle where every program builds alone");
}

// A runtime with the build helper forced on, whatever the driver and cores.
class ForcedHelper : public ::testing::Test {
 protected:
  void SetUp() override {
    if (!fs::exists(clgraph_binary())) GTEST_SKIP() << clgraph_binary() << " is not built";
    RuntimeOptions o;
    o.build_helper = clgraph_binary();
    rt_ = std::make_unique<Runtime>(o);
  }
  ScopedSetting force_{"CLGRAPH_BUILD_HELPER", "1"};
  std::unique_ptr<Runtime> rt_;
};

// The helper protocol end to end: programs and one launch (buffer, scalar
// and local-memory arguments) reach the helper process, which builds and
// runs them and reports back; the launch's own buffers are untouched.
TEST_F(ForcedHelper, BuildsAndLaunchesWhatItIsSent) {
  Runtime& rt = *rt_;
  rt.prebuild({{"elementwise", "-DOP_fill"}, {"reduce", ""}});
  ASSERT_TRUE(rt.cold_start().helper_running()) << rt.cold_start().helper_report().first_error;
  cl_kernel k = rt.create_kernel("elementwise", "fill", "-DOP_fill");
  DeviceBuffer out = rt.alloc(37 * sizeof(float), "fill output");
  std::vector<float> before(37, 5.0f);
  rt.write(out->mem, 0, before.size() * sizeof(float), before.data(), "fill output");
  const size_t global[1] = {40}, local[1] = {8};
  std::vector<HelperArg> args(3);
  args[0].value = {37, 0, 0, 0};
  args[1].kind = HelperArg::Mem;
  args[1].bytes = 37 * sizeof(float);
  float one = 1.0f;
  args[2].value.resize(sizeof one);
  std::memcpy(args[2].value.data(), &one, sizeof one);
  rt.cold_start().note_launch(k, 1, global, local, args);
  rt.cold_start().note_launch(k, 1, global, local, args);  // the same variant: sent once
  // Programs already sent, or built here, are not sent again (a second
  // graph shares most of the first's).
  rt.prebuild({{"elementwise", "-DOP_fill"}, {"reduce", ""}});
  rt.cold_start().send_noted_launches();
  EXPECT_TRUE(rt.cold_start().wait_for_helper(120));
  auto r = rt.cold_start().helper_report();
  EXPECT_TRUE(r.started);
  EXPECT_EQ(r.errors, 0) << r.first_error;
  EXPECT_EQ(r.programs, 2);
  EXPECT_EQ(r.kernels, 1);
  std::vector<float> after(37);
  rt.read(out->mem, 0, after.size() * sizeof(float), after.data(), "fill output");
  EXPECT_EQ(after, before);
  clReleaseKernel(k);
}

// copy_block reading 1024 floats before and after a 64-float source, as
// conv2d reads its source in place into the read slack: the helper's
// buffers have the slack the launch declares around them and end at an
// inaccessible page, so with 4096 bytes declared the helper runs it, and
// with none its reads fault in the helper, which the parent reports.
void send_reads_around_source(Runtime& rt, size_t slack) {
  const std::string dtype = "";
  cl_kernel k = rt.create_kernel("shape", "copy_block", dtype);
  const int outer = 1, count = 1024 + 64 + 1024, inner = 1, src_axis = 64, src_start = -1024, dst_axis = count,
            dst_start = 0;
  std::vector<HelperArg> args(9);
  int ints[7] = {outer, count, inner, src_axis, src_start, dst_axis, dst_start};
  for (int i = 0; i < 7; ++i) {
    args[i].value.resize(sizeof(int));
    std::memcpy(args[i].value.data(), &ints[i], sizeof(int));
  }
  args[7].kind = args[8].kind = HelperArg::Mem;
  args[7].bytes = 64 * sizeof(float);
  args[8].bytes = count * sizeof(float);
  args[7].slack = args[8].slack = slack;
  const size_t global[3] = {static_cast<size_t>(count), 1, 1};
  rt.cold_start().note_launch(k, 3, global, nullptr, args);
  rt.cold_start().send_noted_launches();
  clReleaseKernel(k);
}

TEST_F(ForcedHelper, GivesBuffersTheReadSlackTheirLaunchDeclares) {
  Runtime& rt = *rt_;
  rt.prebuild({{"shape", ""}});
  ASSERT_TRUE(rt.cold_start().helper_running()) << rt.cold_start().helper_report().first_error;
  send_reads_around_source(rt, 4096);
  EXPECT_TRUE(rt.cold_start().wait_for_helper(120));
  auto r = rt.cold_start().helper_report();
  EXPECT_EQ(r.errors, 0) << r.first_error;
  EXPECT_EQ(r.kernels, 1);
}

TEST_F(ForcedHelper, DiesOfReadsPastTheDeclaredSlackAndSaysSo) {
  Runtime& rt = *rt_;
  rt.prebuild({{"shape", ""}});
  ASSERT_TRUE(rt.cold_start().helper_running()) << rt.cold_start().helper_report().first_error;
  send_reads_around_source(rt, 0);
  rt.cold_start().wait_for_helper(120);
  auto r = rt.cold_start().helper_report();
  EXPECT_GE(r.errors, 1) << "kernels " << r.kernels << ", programs " << r.programs;
  EXPECT_NE(r.first_error.find("signal 11"), std::string::npos) << r.first_error;
  EXPECT_FALSE(rt.cold_start().helper_running());
}


// The helper defines its parent's bundle, and a launch of a bundle's kernel
// there builds the bundle (found in PoCL's cache), not a program of its
// own: one build in all.
TEST_F(ForcedHelper, BuildsTheParentsBundles) {
  ScopedSetting on("CLGRAPH_BUNDLES", "1");
  RuntimeOptions o;
  o.build_helper = clgraph_binary();
  Runtime rt(o);
  auto vars = conv_variants(PoclColdStart::kMinBundle, 20);
  std::vector<std::pair<std::string, std::string>> list;
  for (const auto& v : vars) list.emplace_back("conv", v);
  rt.prebuild(list);
  ASSERT_TRUE(rt.cold_start().helper_running()) << rt.cold_start().helper_report().first_error;
  ASSERT_EQ(rt.cache_stats().bundles, 1);
  cl_kernel k = rt.create_kernel("conv", "conv_fwd_t", vars[3]);
  // conv_fwd_t (kernels/conv.cl) with every size zero (nothing to compute)
  // and small zeroed buffers for xq, wp, bias and out (the tap arguments,
  // read by a generic build only, zero too).
  cl_uint nargs = 0;
  clGetKernelInfo(k, CL_KERNEL_NUM_ARGS, sizeof nargs, &nargs, nullptr);
  ASSERT_EQ(nargs, 27u) << "conv_fwd_t's arguments changed: update this test";
  std::vector<HelperArg> args(nargs);
  for (cl_uint i = 0; i < nargs; ++i) {
    if (i == 7 || i == 8 || i == 9 || i == 16) {
      args[i].kind = HelperArg::Mem;
      args[i].bytes = 256;
    } else {
      args[i].value.assign(4, 0);
    }
  }
  const size_t global[3] = {1, 1, 1}, local[3] = {1, 1, 1};
  rt.cold_start().note_launch(k, 3, global, local, args);
  rt.cold_start().send_noted_launches();
  EXPECT_TRUE(rt.cold_start().wait_for_helper(120));
  auto r = rt.cold_start().helper_report();
  EXPECT_EQ(r.errors, 0) << r.first_error;
  EXPECT_EQ(r.programs, 0) << "the helper builds a bundle only for a launch";
  EXPECT_EQ(r.kernels, 1);
  EXPECT_EQ(r.builds, 1) << "the helper built a program of its own for the bundle's kernel";
  clReleaseKernel(k);
}

// train records a training and an evaluation step and runs the evaluation
// first: the helper must keep working until both have run once.
TEST_F(ForcedHelper, StopsOnceEveryRecordedStepHasRun) {
  Runtime& rt = *rt_;
  rt.prebuild({{"shape", ""}});
  ASSERT_TRUE(rt.cold_start().helper_running()) << rt.cold_start().helper_report().first_error;
  rt.cold_start().step_recorded();
  rt.cold_start().step_recorded();
  rt.cold_start().step_ran();
  EXPECT_TRUE(rt.cold_start().helper_running());
  rt.cold_start().step_ran();
  EXPECT_FALSE(rt.cold_start().helper_running());
  EXPECT_EQ(rt.cold_start().helper_report().errors, 0) << rt.cold_start().helper_report().first_error;
}

// Staged builds at the runtime's level: the specialised launches go to the
// helper as deferred work once the recorded step has run, the helper stays
// until it has compiled them, specialised_ready() then turns true and leaves
// a marker in the cache directory, and a later runtime on the same cache
// (the next process) starts specialised. Another set of specialised builds
// is staged again.
TEST_F(ForcedHelper, StagedBuildsDeferTheSpecialisedLaunchesAndRememberThem) {
  fs::path cache = fresh_dir("staged");
  RuntimeOptions o;
  o.build_helper = clgraph_binary();
  o.cache_dir = cache.string();
  o.staging = Staging::Auto;
  const std::string spec = " -DFKV=2 -DFP=8 -DKH=3 -DKW=3 -DSTRIDE=1 -DPHY=1 -DPHX=1";
  {
    Runtime rt(o);
    ASSERT_TRUE(rt.cold_start().stage_builds({{"conv", spec}}));
    rt.prebuild({{"conv", " -DFKV=2 -DFP=6"}});
    ASSERT_TRUE(rt.cold_start().helper_running()) << rt.cold_start().helper_report().first_error;
    // conv_fwd_t (kernels/conv.cl) with every size zero, small zeroed
    // buffers for xq, wp, bias and out.
    HelperLaunch l;
    l.family = "conv";
    l.options = spec;
    l.kernel = "conv_fwd_t";
    l.dims = 3;
    for (int d = 0; d < 3; ++d) l.global[d] = l.local[d] = 1;
    l.args.resize(27);
    for (size_t i = 0; i < l.args.size(); ++i) {
      if (i == 7 || i == 8 || i == 9 || i == 16) {
        l.args[i].kind = HelperArg::Mem;
        l.args[i].bytes = 256;
      } else {
        l.args[i].value.assign(4, 0);
      }
    }
    rt.cold_start().note_deferred_launch(l);
    rt.cold_start().step_recorded();
    rt.cold_start().step_ran();
    EXPECT_TRUE(rt.cold_start().helper_running()) << "the helper stays for the deferred work";
    bool ready = false;
    for (int i = 0; i < 1200 && !(ready = rt.cold_start().specialised_ready()); ++i) usleep(100000);
    ASSERT_TRUE(ready) << "the helper did not compile the deferred launch in 120 s";
    EXPECT_TRUE(rt.cold_start().staging_report().ready);
    EXPECT_FALSE(rt.cold_start().helper_running()) << "stopped once its deferred work was done";
    auto r = rt.cold_start().helper_report();
    EXPECT_EQ(r.errors, 0) << r.first_error;
    EXPECT_EQ(r.kernels, 1);
  }
  long markers = 0;
  for (const auto& e : fs::directory_iterator(cache)) markers += e.path().filename().string().rfind("staged-", 0) == 0;
  EXPECT_EQ(markers, 1);
  Runtime again(o);
  EXPECT_FALSE(again.cold_start().stage_builds({{"conv", spec}})) << "compiled before: starts specialised";
  EXPECT_TRUE(again.cold_start().stage_builds({{"conv", " -DFKV=2 -DFP=10 -DKH=3 -DKW=3 -DSTRIDE=1 -DPHY=1 -DPHX=1"}}));
  fs::remove_all(cache);
}

// A helper that cannot start, or dies, costs nothing but its help: no
// signal, no hang, the reason in the report.
TEST(BuildHelper, MissingOrDeadHelperIsHarmless) {
  {
    BuildHelper h("/nonexistent/clgraph-helper", 0);
    h.send_programs({{"elementwise", "-DOP_fill"}});
    h.stop();
    EXPECT_EQ(h.report().programs, 0);
    EXPECT_NE(h.report().first_error.find("could not be started"), std::string::npos) << h.report().first_error;
  }
  {
    BuildHelper h("/bin/true", 0);  // exits at once, reading nothing
    ::usleep(300000);
    h.send_programs({{"elementwise", "-DOP_fill"}});  // to a dead process: no SIGPIPE
    h.stop();
    EXPECT_EQ(h.report().programs, 0);
    EXPECT_GE(h.report().errors, 1);
    EXPECT_NE(h.report().first_error.find("stopped reading"), std::string::npos) << h.report().first_error;
  }
  ScopedSetting off("CLGRAPH_BUILD_HELPER", "0");
  RuntimeOptions o;
  o.build_helper = clgraph_binary();
  Runtime rt(o);
  rt.prebuild({{"elementwise", "-DOP_fill"}});
  EXPECT_FALSE(rt.cold_start().helper_running());
  EXPECT_FALSE(rt.cold_start().helper_report().started);
}

TEST(Errors, BuildFailureReportsTheLogAndKernel) {
  Runtime rt;
  expect_error<ClError>([&] { rt.program("elementwise", "-DOP_neg -Dx=))"); },
                        {"CL_BUILD_PROGRAM_FAILURE", "kernels/elementwise.cl", "build log"}, "a broken build");
  EXPECT_THROW(rt.program("no_such_family", ""), Error);
  expect_error<ClError>([&] { rt.create_kernel("elementwise", "no_such_kernel", "-DOP_add"); },
                        {"CL_INVALID_KERNEL_NAME", "no_such_kernel"}, "an unknown kernel");
}

TEST(Errors, NamesOfOpenCLErrors) {
  EXPECT_STREQ(cl_error_name(CL_OUT_OF_RESOURCES), "CL_OUT_OF_RESOURCES");
  EXPECT_STREQ(cl_error_name(CL_INVALID_WORK_GROUP_SIZE), "CL_INVALID_WORK_GROUP_SIZE");
  ClError e(CL_MEM_OBJECT_ALLOCATION_FAILURE, "op conv2d (encoder/conv1)");
  EXPECT_NE(std::string(e.what()).find("CL_MEM_OBJECT_ALLOCATION_FAILURE"), std::string::npos);
  EXPECT_NE(std::string(e.what()).find("encoder/conv1"), std::string::npos);
}

TEST(BufferPool, ReusesFreedBuffers) {
  Runtime rt;
  cl_mem first;
  {
    auto a = rt.alloc(10000, "test");
    first = a->mem;
    EXPECT_GE(a->bytes, 10000u);
    EXPECT_GE(rt.pool().bytes_in_use(), 10000u);
  }
  auto b = rt.alloc(9999, "test");
  EXPECT_EQ(b->mem, first) << "a buffer of the same size class should be reused";
  EXPECT_LE(BufferPool::size_class(10000), 10000u * 5 / 4);
  std::vector<float> host(2500, 3.0f), back(2500);
  rt.write(b->mem, 0, 10000, host.data(), "test");
  rt.read(b->mem, 0, 10000, back.data(), "test");
  EXPECT_EQ(host, back);
}

// A size class never rounds past the device's largest buffer (the default
// training step's 8.1 GiB arena had asked for a 10 GiB class against 8 GiB),
// and a buffer past it is refused by name, with the limit.
TEST(BufferPool, SizeClassesStopAtTheLargestBuffer) {
  Runtime rt;
  BufferPool pool(rt.context(), 10000);
  ASSERT_GT(BufferPool::size_class(9999), 10000u);
  auto a = pool.acquire(9999, "test arena");
  EXPECT_EQ(a->bytes, 9999u);
  auto b = pool.acquire(5000, "test");
  EXPECT_EQ(b->bytes, BufferPool::size_class(5000));
  expect_error<Error>([&] { pool.acquire(10001, "test arena"); }, {"test arena", "at most 10000 bytes"},
                      "a buffer past the device's limit");
  EXPECT_EQ(rt.pool().max_alloc(), static_cast<size_t>(rt.device().max_alloc_bytes));
}

// The VmFlags of the mapping of this process that holds `address`
// (/proc/self/smaps), or "" where none does.
std::string vm_flags_at(const void* address) {
  std::ifstream smaps("/proc/self/smaps");
  const auto a = reinterpret_cast<uintptr_t>(address);
  bool inside = false;
  for (std::string line; std::getline(smaps, line);) {
    unsigned long lo = 0, hi = 0;
    char dash = 0;
    std::istringstream head(line);
    if (line.find(':') > line.find(' ') && (head >> std::hex >> lo >> dash >> hi) && dash == '-') {
      inside = a >= lo && a < hi;
    } else if (inside && line.rfind("VmFlags:", 0) == 0) {
      return line;
    }
  }
  return "";
}

// A CPU device's buffers of 2 MiB and more are this process's memory, from
// a huge-page boundary and marked for huge pages (VmFlags "hg"), used by
// the driver in place; smaller ones, and CLGRAPH_HUGE_PAGES=0, leave the
// allocation to the driver; the mapping goes once the driver drops the
// buffer.
TEST(BufferPool, GivesLargeCpuBuffersHugePages) {
  Runtime rt;
  if (!rt.device().is_cpu) GTEST_SKIP() << "host pages are for CPU devices; this one is " << rt.device().name;
  EXPECT_TRUE(rt.pool().host_pages());
  BufferPool pool(rt.context(), 0, true);
  const size_t n = (3u << 20) / sizeof(float) + 7;
  auto big = pool.acquire(n * sizeof(float), "test");
  void* host = nullptr;
  cl_mem_flags flags = 0;
  ASSERT_EQ(clGetMemObjectInfo(big->mem, CL_MEM_HOST_PTR, sizeof host, &host, nullptr), CL_SUCCESS);
  ASSERT_EQ(clGetMemObjectInfo(big->mem, CL_MEM_FLAGS, sizeof flags, &flags, nullptr), CL_SUCCESS);
  ASSERT_NE(host, nullptr);
  EXPECT_TRUE(flags & CL_MEM_USE_HOST_PTR);
  EXPECT_EQ(reinterpret_cast<uintptr_t>(host) % BufferPool::kHugePage, 0u);
  if (fs::exists("/sys/kernel/mm/transparent_hugepage/enabled")) {
    EXPECT_NE(vm_flags_at(host).find(" hg"), std::string::npos) << vm_flags_at(host);
  }
  // The driver works on that memory: what the queue writes is there.
  std::vector<float> in(n), out(n);
  std::iota(in.begin(), in.end(), 1.0f);
  rt.write(big->mem, 0, n * sizeof(float), in.data(), "test");
  rt.finish();
  EXPECT_EQ(std::memcmp(host, in.data(), n * sizeof(float)), 0);
  rt.read(big->mem, 0, n * sizeof(float), out.data(), "test");
  EXPECT_EQ(in, out);

  auto small = pool.acquire(1u << 20, "test");
  void* small_host = nullptr;
  ASSERT_EQ(clGetMemObjectInfo(small->mem, CL_MEM_HOST_PTR, sizeof small_host, &small_host, nullptr), CL_SUCCESS);
  EXPECT_EQ(small_host, nullptr);

  big.reset();
  pool.trim();
  EXPECT_EQ(vm_flags_at(host), "") << "the mapping outlived its buffer";

  ScopedSetting no_huge_pages("CLGRAPH_HUGE_PAGES", "0");
  Runtime plain;
  EXPECT_FALSE(plain.pool().host_pages());
}

// The launch table: the longest launches first, only `top` of them, the
// total over all, and long names cut at their start (the kernel is at the
// end); the kernel table groups the same launches by kernel.
TEST(Profiler, LaunchTableListsTheLongestLaunchesFirst) {
  Profiler p;
  p.add("encoder/conv2d:conv_fwd", "conv2d:conv_fwd", 3e6, 6e9, 1e6);
  p.add("encoder/conv2d:conv_fwd", "conv2d:conv_fwd", 1e6, 2e9, 1e6);
  p.add("decoder/conv2d:conv_fwd", "conv2d:conv_fwd", 2e6, 1e9, 1e6);
  std::string long_name(100, 'x');
  p.add(long_name + "/add:binary_add", "add:binary_add", 5e6, 0, 4e7);
  p.add("tiny:fill", "fill:fill", 1e3, 0, 1);
  std::string t = p.launch_table(2);
  std::vector<std::string> lines;
  for (size_t a = 0, b; (b = t.find('\n', a)) != std::string::npos; a = b + 1) lines.push_back(t.substr(a, b - a));
  ASSERT_EQ(lines.size(), 4u) << t;  // header, 2 rows, total
  EXPECT_NE(lines[1].find("...xxx"), std::string::npos) << t;
  EXPECT_NE(lines[1].find("/add:binary_add"), std::string::npos) << t;
  EXPECT_NE(lines[1].find("5.000"), std::string::npos) << t;  // 5 ms
  EXPECT_EQ(lines[2].rfind("encoder/conv2d:conv_fwd", 0), 0u) << t;
  EXPECT_NE(lines[2].find(" 2 "), std::string::npos) << t;      // two calls
  EXPECT_NE(lines[2].find("2000.00"), std::string::npos) << t;  // 8 GFLOP in 4 ms
  EXPECT_EQ(t.find("decoder"), std::string::npos) << t;
  EXPECT_NE(lines[3].find("11.001"), std::string::npos) << t;  // every launch in the total
  std::string k = p.table();
  EXPECT_NE(k.find("conv2d:conv_fwd"), std::string::npos) << k;
  EXPECT_NE(k.find("6.000"), std::string::npos) << k;  // the three conv launches together
}

// Every setting is in the table with a help line; a scope sets one and gives
// the previous value back, also when scopes nest; a malformed value names the
// variable and what it accepts.
TEST(Settings, TableScopesAndChecks) {
  auto table = setting_table();
  ASSERT_GE(table.size(), 9u);
  for (const auto& s : table) {
    EXPECT_EQ(s.name.rfind("CLGRAPH_", 0), 0u) << s.name;
    EXPECT_FALSE(s.help.empty()) << s.name;
  }
  const bool before = settings().direct_convs;
  {
    ScopedSetting off("CLGRAPH_DIRECT_CONVS", "0");
    EXPECT_FALSE(settings().direct_convs);
    {
      ScopedSetting on("CLGRAPH_DIRECT_CONVS", "1");
      EXPECT_TRUE(settings().direct_convs);
    }
    EXPECT_FALSE(settings().direct_convs);
    for (const auto& s : setting_table()) {
      if (s.name == "CLGRAPH_DIRECT_CONVS") {
        EXPECT_EQ(s.source, "scoped");
      }
    }
  }
  {
    ScopedSetting timeout("CLGRAPH_MPI_TIMEOUT", "2.5");
    EXPECT_EQ(settings().mpi_timeout, 2.5);
  }
  EXPECT_EQ(settings().direct_convs, before);
  {
    ScopedSetting helper("CLGRAPH_BUILD_HELPER", "1");
    EXPECT_EQ(settings().build_helper, Switch::On);
  }
  expect_error<Error>([] { ScopedSetting bad("CLGRAPH_BUNDLES", "yes"); }, {"CLGRAPH_BUNDLES", "'yes'", "auto, 0 or 1"},
                      "a malformed switch");
  expect_error<Error>([] { ScopedSetting bad("CLGRAPH_GEMM", "cublas"); }, {"CLGRAPH_GEMM", "auto, own or clblast"},
                      "an unknown choice");
  for (const char* bad_seconds : {"0", "-1", "nan", "inf", "10s", ""})
    expect_error<Error>([&] { ScopedSetting bad("CLGRAPH_MPI_TIMEOUT", bad_seconds); },
                        {"CLGRAPH_MPI_TIMEOUT", "a number of seconds above 0"}, bad_seconds);
  expect_error<Error>([] { ScopedSetting bad("CLGRAPH_NO_SUCH_THING", "1"); }, {"CLGRAPH_NO_SUCH_THING"},
                      "an unknown setting");
}

}  // namespace
}  // namespace clg
