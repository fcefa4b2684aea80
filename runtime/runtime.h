#pragma once
// One OpenCL device in use: context, in-order queue, buffer pool, program
// builds with an on-disk binary cache, and optional profiling.
#include <CL/cl.h>

#include <atomic>
#include <chrono>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "runtime/buffer_pool.h"
#include "runtime/build_helper.h"
#include "runtime/device.h"
#include "runtime/profiler.h"

namespace clg {

// The on-disk program cache. Auto: on, except on PoCL with its own kernel
// cache on: there, exporting a program binary (clGetProgramInfo
// CL_PROGRAM_BINARIES) makes PoCL compile every kernel of the program for a
// dynamic work-group size, which makes the cold start of the training graph
// 5x slower (docs/performance.md, "Cold start"), while PoCL's cache already
// keeps the compiled kernels between processes.
enum class DiskCache { Auto, On, Off };

// Staged builds (Runtime::stage_builds): Off; Auto, where a build helper
// runs and the specialised builds have not been compiled on this machine
// before; Always (tests: without a helper the swap comes at the second run).
// $CLGRAPH_STAGED_BUILDS=0 turns them off, =1 forces them.
enum class Staging { Off, Auto, Always };

struct RuntimeOptions {
  std::string device;     // selector; empty: $CLGRAPH_DEVICE, then GPU, then first device
  bool profile = false;   // enable per-kernel profiling events
  std::string cache_dir;  // empty: $CLGRAPH_CACHE_DIR, then ~/.cache/clgraph
  DiskCache disk_cache = DiskCache::Auto;  // $CLGRAPH_DISK_CACHE=0/1 overrides Auto
  // An executable that runs build_helper_main when its first argument is
  // kBuildHelperFlag (the clgraph CLI). Set, and on PoCL with its kernel
  // cache on and two or more cores, cold builds get a helper process
  // (runtime/build_helper.h); $CLGRAPH_BUILD_HELPER=0 turns it off, =1 on
  // whatever the driver and core count.
  std::string build_helper;
  Staging staging = Staging::Off;
};

struct ProgramCacheStats {
  long memory_hits = 0;
  long disk_hits = 0;
  long source_builds = 0;
  long bundles = 0, bundled_variants = 0;  // of the source builds: bundles, and the variants they hold
  long merged = 0, merged_families = 0;    // ...and merged programs, and the families they hold
  long rejected_entries = 0;  // corrupt or stale files that were rebuilt
  double build_seconds = 0;   // wall time spent in clBuildProgram
};

// The function name of a kernel object (for a bundle's copy of a variant
// kernel, the name it has in its source: without the copy's suffix).
std::string kernel_name(cl_kernel k);

class Runtime {
 public:
  explicit Runtime(const RuntimeOptions& opts = {});
  ~Runtime();
  Runtime(const Runtime&) = delete;
  Runtime& operator=(const Runtime&) = delete;
  bool disk_cache_enabled() const { return disk_cache_; }

  const DeviceInfo& device() const { return dev_; }
  cl_context context() const { return ctx_; }
  cl_command_queue queue() const { return queue_; }
  bool profiling() const { return profile_; }
  Profiler& profiler() { return profiler_; }
  BufferPool& pool() { return *pool_; }
  const std::string& cache_dir() const { return cache_dir_; }

  DeviceBuffer alloc(size_t bytes, const std::string& what) { return pool_->acquire(bytes, what); }
  void write(cl_mem buf, size_t offset, size_t bytes, const void* src, const std::string& what);
  void read(cl_mem buf, size_t offset, size_t bytes, void* dst, const std::string& what);
  void fill_zero(cl_mem buf, size_t offset, size_t bytes, const std::string& what);
  void finish();

  // A built program for kernels/<family>.cl with the given build options.
  // Programs are built once per process and cached on disk across processes.
  cl_program program(const std::string& family, const std::string& options);
  // Builds several programs in parallel threads (the cold start of a graph).
  // Where the list holds kMinBundle or more variants (-D options) of a family
  // whose variant kernels are named with CLG_VARIANT_KERNEL
  // (kernels/common.cl), they are built as one program, a bundle of copies
  // of the source: PoCL spends about 0.17 s of every program build parsing
  // the OpenCL headers, as long as a conv variant's own code takes. program()
  // and create_kernel() then hand out the bundle and its copy of a kernel.
  // A bundle is cached (by PoCL, or on disk) as a whole: a graph with other
  // variants builds a bundle of its own, so small lists (tests, benchmarks
  // of one op) keep a program per variant. On PoCL only, unless
  // CLGRAPH_BUNDLES=1 (0 turns them off there).
  void prebuild(const std::vector<std::pair<std::string, std::string>>& programs);
  static constexpr size_t kMinBundle = 8;
  // Makes the variants `members` (build options) of `family` one bundle,
  // built at the first program() or create_kernel() of any of them (the
  // build helper repeats its parent's bundles). Members already built alone
  // or in another bundle stay there.
  void define_bundle(const std::string& family, const std::vector<std::string>& members);
  // Makes the plain programs (no -D constants but the precision's) of
  // several families with the same options one program, a merged program:
  // PoCL's fixed cost of a program build, about 0.1-0.2 s of parsing the
  // OpenCL headers, is paid once for all of them. Their kernel names are
  // unique across kernels/, so the families' sources just follow each other.
  void define_merged(const std::string& options, const std::vector<std::string>& families);
  // The bundles and merged programs prebuild() makes of a list (kMinBundle
  // or more variants of a family, two or more plain programs of one
  // precision, not built yet), defined; returned as (family, members) and
  // (options, families). On PoCL only, as bundles.
  struct Groups {
    std::vector<std::pair<std::string, std::vector<std::string>>> bundles, merged;
  };
  Groups define_bundles(const std::vector<std::pair<std::string, std::string>>& programs, bool merge_plain = true);
  // A fresh kernel object: each recorded launch owns one, so that its bound
  // arguments survive from record to replay.
  cl_kernel create_kernel(const std::string& family, const std::string& kernel, const std::string& options);
  ProgramCacheStats cache_stats() const;

  // The build helper, if this runtime has one (RuntimeOptions::build_helper).
  // prebuild() starts it with the programs; note_launch() collects one
  // launch per kernel variant and hands them over in batches,
  // send_noted_launches() the rest. A recorded step calls step_recorded(),
  // its first run step_ran(): once every recorded step has run once, this
  // process has compiled all it needs and the helper is asked to stop
  // (train records its training and evaluation steps, then runs the
  // evaluation first).
  bool helper_running() const { return helper_ && helper_->running(); }
  void note_launch(cl_kernel k, cl_uint dims, const size_t* global, const size_t* local, std::vector<HelperArg> args);
  void send_noted_launches();
  void step_recorded();
  void step_ran();
  // Staged builds, for a quick cold start. Kernels with a generic build
  // (quick to compile, the same arguments as their specialised builds:
  // EmitContext::kernel) are recorded with the generic build if
  // stage_builds(the specialised builds) says so; their specialised
  // launches go to the build helper as deferred work (after everything
  // else: note_deferred_launch) once every recorded step has run, and
  // specialised_ready() turns true when the helper has compiled them (at
  // once where there is no helper: this process then compiles them at
  // their first launch). The executable swaps them in between two runs.
  // A marker in the cache directory remembers a compiled set, whose next
  // process starts specialised.
  bool stage_builds(const std::vector<std::pair<std::string, std::string>>& specialised);
  struct StagingReport {
    bool staged = false;       // some executable started on generic builds
    bool ready = false;        // their specialised builds were compiled
    double ready_seconds = 0;  // ...this long after the runtime started
  };
  StagingReport staging_report() const { return staging_report_; }
  void note_deferred_launch(HelperLaunch l);
  bool specialised_ready();
  // Waits for the helper to work through what it was sent (tests); false if
  // there is none or it died.
  bool wait_for_helper(double seconds) { return helper_ && helper_->wait_idle(seconds); }
  // What the helpers of this runtime did, so far (waits for a stopping one).
  BuildHelperReport helper_report();
  // The file an entry would be cached in (for tests of cache recovery).
  std::string cache_path(const std::string& family, const std::string& options) const;

  // Per-device default for double-precision support in build options.
  std::string dtype_options(bool double_precision) const;

 private:
  struct Bundle {
    std::string family, options;       // options shared by the members (the precision)
    std::vector<std::string> members;  // each member's own options
    std::vector<std::vector<std::pair<std::string, std::string>>> defines;  // ...as (name, value)
  };
  std::string full_source(const std::string& family) const;
  std::string bundle_source(const Bundle& b) const;
  std::string cache_key(const std::string& family, const std::string& options) const;
  // Returns the program under `id`, building it with make() in one thread
  // while others that want it wait.
  cl_program get_or_build(const std::string& id, const std::function<cl_program()>& make);
  cl_program build(const std::string& family, const std::string& options);
  cl_program build_source(const std::string& what, const std::string& src, const std::string& options,
                          const std::string& key, const std::string& path);
  // Splits options into the shared precision option and -D defines; false
  // if they are not all -D defines or there are no others.
  bool variant_defines(const std::string& options, std::string* shared,
                       std::vector<std::pair<std::string, std::string>>* defines) const;
  bool bundleable(const std::string& family) const;
  cl_program load_cached(const std::string& path, const std::string& key, const std::string& what);
  void store_cached(const std::string& path, const std::string& key, cl_program prog);

  DeviceInfo dev_;
  cl_context ctx_ = nullptr;
  cl_command_queue queue_ = nullptr;
  bool profile_ = false;
  bool disk_cache_ = true;
  std::string cache_dir_;
  std::unique_ptr<BufferPool> pool_;
  Profiler profiler_;

  mutable std::mutex mu_;
  std::map<std::string, cl_program> programs_;
  std::map<std::string, std::shared_ptr<std::mutex>> building_;
  std::map<std::string, Bundle> bundles_;                          // by bundle id
  std::map<std::string, std::pair<std::string, size_t>> bundled_;  // member id -> (bundle id, copy)
  std::map<cl_program, std::string> bundle_programs_;              // built bundle -> bundle id
  struct Merged {
    std::string options;
    std::vector<std::string> families;
  };
  std::map<std::string, Merged> merged_;       // by merged id
  std::map<std::string, std::string> merged_of_;  // member id (family, options) -> merged id
  std::string merged_source(const Merged& m) const;
  ProgramCacheStats stats_;

  bool helper_wanted_ = false;
  bool make_bundles_ = true;  // prebuild makes bundles (bundles_wanted)
  std::string helper_exe_;
  std::unique_ptr<BuildHelper> helper_;
  std::mutex helper_mu_;  // prebuild's threads reading the helper's reports
  BuildHelperReport helper_done_;  // helpers already stopped
  std::map<cl_program, std::pair<std::string, std::string>> program_ids_;
  std::vector<HelperLaunch> noted_;
  std::set<std::string> noted_keys_;
  std::set<std::string> helper_programs_;  // programs sent to a helper
  int steps_not_run_ = 0;
  Staging staging_ = Staging::Off;
  bool staging_active_ = false;  // staged kernels wait for their specialised builds
  bool staging_done_ = false;    // a staging of this process has finished
  StagingReport staging_report_;
  std::chrono::steady_clock::time_point started_ = std::chrono::steady_clock::now();
  Groups staged_groups_;  // for the helper
  std::vector<std::string> staged_markers_;
  std::vector<HelperLaunch> deferred_;
  std::string staged_marker(const std::vector<std::pair<std::string, std::string>>& specialised) const;
  void collect_helper();
  // prebuild's steps: the order of the builds, the part sent to the helper
  // (position: where each item is in the helper's list, -1 where not sent),
  // and whether the helper has got to an item.
  struct HelperShare {
    std::vector<long> position;
    long reported_before = 0, sent = 0;
  };
  std::vector<std::pair<std::string, std::string>> prebuild_order(
      const Groups& groups, const std::vector<std::pair<std::string, std::string>>& programs);
  HelperShare send_to_helper(const Groups& groups, const std::vector<std::pair<std::string, std::string>>& work);
  bool helper_has(const HelperShare& share, size_t i);
};

}  // namespace clg
