#pragma once
// One OpenCL device in use: context, in-order queue, buffer pool, program
// builds with an on-disk binary cache, and optional profiling. How a cold
// start gets its programs built is the ColdStart's (runtime/cold_start.h).
#include <CL/cl.h>

#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <string>

#include "runtime/buffer_pool.h"
#include "runtime/cold_start.h"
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

struct RuntimeOptions {
  std::string device;     // selector; empty: $CLGRAPH_DEVICE, then GPU, then first device
  bool profile = false;   // enable per-kernel profiling events
  std::string cache_dir;  // empty: $CLGRAPH_CACHE_DIR, then ~/.cache/clgraph
  DiskCache disk_cache = DiskCache::Auto;  // $CLGRAPH_DISK_CACHE=0/1 overrides Auto
  // An executable that runs build_helper_main when its first argument is
  // kBuildHelperFlag (the clgraph CLI): where make_cold_start wants one,
  // cold builds get a helper process (runtime/build_helper.h).
  std::string build_helper;
  Staging staging = Staging::Off;  // staged builds, where make_cold_start wants them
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
  ColdStart& cold_start() { return *cold_start_; }

  DeviceBuffer alloc(size_t bytes, const std::string& what) { return pool_->acquire(bytes, what); }
  void write(cl_mem buf, size_t offset, size_t bytes, const void* src, const std::string& what);
  void read(cl_mem buf, size_t offset, size_t bytes, void* dst, const std::string& what);
  void fill_zero(cl_mem buf, size_t offset, size_t bytes, const std::string& what);
  void finish();

  // A built program for kernels/<family>.cl with the given build options
  // (or the cold start's larger program that holds it). Programs are built
  // once per process and cached on disk across processes.
  cl_program program(const std::string& family, const std::string& options);
  // Builds several programs before their first use, as the cold start sees
  // fit (ColdStart::prebuild).
  void prebuild(const ProgramList& programs) { cold_start_->prebuild(programs); }
  // A fresh kernel object: each recorded launch owns one, so that its bound
  // arguments survive from record to replay.
  cl_kernel create_kernel(const std::string& family, const std::string& kernel, const std::string& options);
  ProgramCacheStats cache_stats() const;
  // The file an entry would be cached in (for tests of cache recovery).
  std::string cache_path(const std::string& family, const std::string& options) const;

  // Per-device default for double-precision support in build options.
  std::string dtype_options(bool double_precision) const;

  // The program cache, for a cold start's programs of its own sources
  // (bundles, merged programs). cached_program returns the program under
  // `id`, building it with build() in one thread while others that want it
  // wait. build_program builds `source` with `options`, through the disk
  // cache entry `path` checked against `key`, and counts it in
  // cache_stats(). cache_key is the key of kernels/<family>.cl with
  // `options`; built() tells whether this process has it.
  cl_program cached_program(const std::string& id, const std::function<cl_program()>& build);
  cl_program build_program(const std::string& what, const std::string& source, const std::string& options,
                           const std::string& key, const std::string& path);
  std::string cache_key(const std::string& family, const std::string& options) const;
  bool built(const std::string& family, const std::string& options) const;

 private:
  std::string full_source(const std::string& family) const;
  cl_program load_cached(const std::string& path, const std::string& key);
  void store_cached(const std::string& path, const std::string& key, cl_program prog);

  DeviceInfo dev_;
  cl_context ctx_ = nullptr;
  cl_command_queue queue_ = nullptr;
  bool profile_ = false;
  bool disk_cache_ = true;
  std::string cache_dir_;
  std::unique_ptr<BufferPool> pool_;
  Profiler profiler_;
  std::unique_ptr<ColdStart> cold_start_;

  mutable std::mutex mu_;
  std::map<std::string, cl_program> programs_;
  std::map<std::string, std::shared_ptr<std::mutex>> building_;
  ProgramCacheStats stats_;
};

}  // namespace clg
