#include "runtime/runtime.h"

#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <thread>

#include "runtime/cl_error.h"
#include "runtime/hash.h"
#include "runtime/kernel_sources.h"
#include "runtime/settings.h"

namespace clg {
namespace fs = std::filesystem;

namespace {

constexpr char kCacheMagic[8] = {'C', 'L', 'G', 'B', 'I', 'N', '1', '\0'};

std::string default_cache_dir() {
  if (std::string dir = settings().cache_dir; !dir.empty()) return dir;
  if (const char* xdg = std::getenv("XDG_CACHE_HOME"); xdg && *xdg) return std::string(xdg) + "/clgraph";
  if (const char* home = std::getenv("HOME"); home && *home) return std::string(home) + "/.cache/clgraph";
  return "/tmp/clgraph-cache";
}

std::string build_log(cl_program prog, cl_device_id dev) {
  size_t n = 0;
  clGetProgramBuildInfo(prog, dev, CL_PROGRAM_BUILD_LOG, 0, nullptr, &n);
  std::string log(n, '\0');
  clGetProgramBuildInfo(prog, dev, CL_PROGRAM_BUILD_LOG, n, log.data(), nullptr);
  while (!log.empty() && (log.back() == '\0' || log.back() == '\n')) log.pop_back();
  return log;
}

void put_u64(std::string& s, uint64_t v) { s.append(reinterpret_cast<const char*>(&v), sizeof v); }

bool get_u64(const std::string& s, size_t& pos, uint64_t& v) {
  if (pos + sizeof v > s.size()) return false;
  std::memcpy(&v, s.data() + pos, sizeof v);
  pos += sizeof v;
  return true;
}

bool disk_cache_wanted(DiskCache mode, const DeviceInfo& dev) {
  if (mode != DiskCache::Auto) return mode == DiskCache::On;
  if (Switch s = settings().disk_cache; s != Switch::Auto) return s == Switch::On;
  return !dev.is_pocl() || !dev.pocl_kernel_cache();
}

}  // namespace

Runtime::Runtime(const RuntimeOptions& opts)
    : dev_(select_device(opts.device)), profile_(opts.profile) {
  cache_dir_ = opts.cache_dir.empty() ? default_cache_dir() : opts.cache_dir;
  disk_cache_ = disk_cache_wanted(opts.disk_cache, dev_);
  // Made first: a build helper it starts now has its LLVM start-up (0.7 s)
  // overlap the graph's construction rather than delay the first builds.
  cold_start_ = make_cold_start(*this, opts.build_helper, opts.staging);
  cl_int err = CL_SUCCESS;
  cl_context_properties props[] = {CL_CONTEXT_PLATFORM, reinterpret_cast<cl_context_properties>(dev_.platform), 0};
  ctx_ = clCreateContext(props, 1, &dev_.id, nullptr, nullptr, &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateContext for device " + dev_.name);
  cl_command_queue_properties qprops = profile_ ? CL_QUEUE_PROFILING_ENABLE : 0;
#if defined(__GNUC__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wdeprecated-declarations"
#endif
  // The 1.2 entry point keeps the runtime usable on OpenCL 1.2 drivers.
  queue_ = clCreateCommandQueue(ctx_, dev_.id, qprops, &err);
#if defined(__GNUC__)
#pragma GCC diagnostic pop
#endif
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateCommandQueue for device " + dev_.name);
  pool_ = std::make_unique<BufferPool>(ctx_, static_cast<size_t>(dev_.max_alloc_bytes),
                                       dev_.is_cpu && settings().huge_pages);
}

Runtime::~Runtime() {
  cold_start_.reset();
  if (queue_) clFinish(queue_);
  profiler_.reset();
  for (auto& [k, p] : programs_) clReleaseProgram(p);
  pool_.reset();
  if (queue_) clReleaseCommandQueue(queue_);
  if (ctx_) clReleaseContext(ctx_);
}

void Runtime::write(cl_mem buf, size_t offset, size_t bytes, const void* src, const std::string& what) {
  CLG_CHECK(clEnqueueWriteBuffer(queue_, buf, CL_TRUE, offset, bytes, src, 0, nullptr, nullptr), "writing " + what);
}

void Runtime::read(cl_mem buf, size_t offset, size_t bytes, void* dst, const std::string& what) {
  CLG_CHECK(clEnqueueReadBuffer(queue_, buf, CL_TRUE, offset, bytes, dst, 0, nullptr, nullptr), "reading " + what);
}

void Runtime::fill_zero(cl_mem buf, size_t offset, size_t bytes, const std::string& what) {
  if (bytes == 0) return;
  // The byte pattern keeps this valid for any element type.
  cl_uchar zero = 0;
  CLG_CHECK(clEnqueueFillBuffer(queue_, buf, &zero, 1, offset, bytes, 0, nullptr, nullptr), "zeroing " + what);
}

void Runtime::finish() { CLG_CHECK(clFinish(queue_), "clFinish"); }

std::string Runtime::dtype_options(bool double_precision) const {
  if (double_precision) {
    if (!dev_.has_fp64) throw Error("device " + dev_.name + " has no fp64 support (cl_khr_fp64)");
    return kDoubleOption;
  }
  return "";
}

std::string Runtime::full_source(const std::string& family) const {
  const auto& srcs = embedded_kernel_sources();
  auto it = srcs.find(family);
  if (it == srcs.end()) throw Error("no kernel source kernels/" + family + ".cl is embedded in this build");
  auto common = srcs.find("common");
  std::string out;
  if (common != srcs.end() && family != "common") out = common->second + "\n";
  out += "#line 1\n" + it->second;
  return out;
}

std::string Runtime::cache_key(const std::string& family, const std::string& options) const {
  return "family=" + family + "\nsource=" + hex64(fnv1a64(full_source(family))) + "\noptions=" + options +
         "\ndevice=" + dev_.name + "\ndevice_version=" + dev_.device_version + "\ndriver=" + dev_.driver_version +
         "\nplatform=" + dev_.platform_name + "\n";
}

std::string Runtime::cache_path(const std::string& family, const std::string& options) const {
  return cache_dir_ + "/" + family + "-" + hex64(fnv1a64(cache_key(family, options))) + ".clbin";
}

bool Runtime::built(const std::string& family, const std::string& options) const {
  std::lock_guard<std::mutex> lock(mu_);
  return programs_.count(family + '\n' + options) != 0;
}

cl_program Runtime::load_cached(const std::string& path, const std::string& key) {
  std::ifstream f(path, std::ios::binary);
  if (!f) return nullptr;
  std::string data((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  auto reject = [&]() -> cl_program {
    std::lock_guard<std::mutex> lock(mu_);
    ++stats_.rejected_entries;
    return nullptr;
  };
  size_t pos = sizeof kCacheMagic;
  uint64_t key_len = 0, payload_len = 0, payload_hash = 0;
  if (data.size() < pos || std::memcmp(data.data(), kCacheMagic, sizeof kCacheMagic) != 0) return reject();
  if (!get_u64(data, pos, key_len) || pos + key_len > data.size()) return reject();
  if (data.compare(pos, key_len, key) != 0 || key_len != key.size()) return reject();
  pos += key_len;
  if (!get_u64(data, pos, payload_len) || !get_u64(data, pos, payload_hash)) return reject();
  if (pos + payload_len != data.size()) return reject();
  if (fnv1a64(data.data() + pos, payload_len) != payload_hash) return reject();
  const auto* bin = reinterpret_cast<const unsigned char*>(data.data() + pos);
  size_t len = payload_len;
  cl_int status = CL_SUCCESS, err = CL_SUCCESS;
  cl_program prog = clCreateProgramWithBinary(ctx_, 1, &dev_.id, &len, &bin, &status, &err);
  if (err != CL_SUCCESS || status != CL_SUCCESS) {
    if (prog) clReleaseProgram(prog);
    return reject();
  }
  if (clBuildProgram(prog, 1, &dev_.id, nullptr, nullptr, nullptr) != CL_SUCCESS) {
    clReleaseProgram(prog);
    return reject();
  }
  return prog;
}

void Runtime::store_cached(const std::string& path, const std::string& key, cl_program prog) {
  size_t bin_size = 0;
  if (clGetProgramInfo(prog, CL_PROGRAM_BINARY_SIZES, sizeof bin_size, &bin_size, nullptr) != CL_SUCCESS || bin_size == 0)
    return;
  std::string payload(bin_size, '\0');
  unsigned char* ptr = reinterpret_cast<unsigned char*>(payload.data());
  if (clGetProgramInfo(prog, CL_PROGRAM_BINARIES, sizeof ptr, &ptr, nullptr) != CL_SUCCESS) return;
  std::string file(kCacheMagic, sizeof kCacheMagic);
  put_u64(file, key.size());
  file += key;
  put_u64(file, payload.size());
  put_u64(file, fnv1a64(payload.data(), payload.size()));
  file += payload;
  std::error_code ec;
  fs::create_directories(cache_dir_, ec);
  // Write then rename, so that a reader never sees a half-written entry.
  std::string tmp = path + ".tmp" + std::to_string(std::hash<std::thread::id>{}(std::this_thread::get_id()));
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) return;  // an unwritable cache only costs speed
    out.write(file.data(), static_cast<std::streamsize>(file.size()));
    if (!out) {
      fs::remove(tmp, ec);
      return;
    }
  }
  fs::rename(tmp, path, ec);
  if (ec) fs::remove(tmp, ec);
}

cl_program Runtime::build_program(const std::string& what, const std::string& src, const std::string& options,
                                  const std::string& key, const std::string& path) {
  auto t0 = std::chrono::steady_clock::now();
  if (disk_cache_) {
    if (cl_program prog = load_cached(path, key)) {
      std::lock_guard<std::mutex> lock(mu_);
      ++stats_.disk_hits;
      stats_.build_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      return prog;
    }
  }
  const char* text = src.c_str();
  size_t len = src.size();
  cl_int err = CL_SUCCESS;
  cl_program prog = clCreateProgramWithSource(ctx_, 1, &text, &len, &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateProgramWithSource for " + what);
  std::string opts = "-cl-std=CL1.2 " + options;
  err = clBuildProgram(prog, 1, &dev_.id, opts.c_str(), nullptr, nullptr);
  if (err != CL_SUCCESS) {
    std::string log = build_log(prog, dev_.id);
    clReleaseProgram(prog);
    throw ClError(err, "building " + what + " for " + dev_.name + "; build log:\n" + log);
  }
  if (disk_cache_) store_cached(path, key, prog);
  std::lock_guard<std::mutex> lock(mu_);
  ++stats_.source_builds;
  stats_.build_seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return prog;
}

cl_program Runtime::cached_program(const std::string& id, const std::function<cl_program()>& build) {
  std::shared_ptr<std::mutex> gate;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = programs_.find(id);
    if (it != programs_.end()) {
      ++stats_.memory_hits;
      return it->second;
    }
    auto& g = building_[id];
    if (!g) g = std::make_shared<std::mutex>();
    gate = g;
  }
  // One thread builds a given program; others wanting it wait on its gate.
  std::lock_guard<std::mutex> build_lock(*gate);
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = programs_.find(id);
    if (it != programs_.end()) return it->second;
  }
  cl_program prog = build();
  std::lock_guard<std::mutex> lock(mu_);
  programs_[id] = prog;
  return prog;
}

cl_program Runtime::program(const std::string& family, const std::string& options) {
  if (cl_program grouped = cold_start_->grouped_program(family, options)) return grouped;
  return cached_program(family + '\n' + options, [&] {
    std::string what = "kernels/" + family + ".cl" + (options.empty() ? "" : " [" + options + "]");
    cl_program prog =
        build_program(what, full_source(family), options, cache_key(family, options), cache_path(family, options));
    cold_start_->built_alone(prog, family, options);
    return prog;
  });
}

cl_kernel Runtime::create_kernel(const std::string& family, const std::string& kernel, const std::string& options) {
  cl_program prog = program(family, options);
  std::string name = cold_start_->kernel_name_in(prog, family, options, kernel);
  cl_int err = CL_SUCCESS;
  cl_kernel k = clCreateKernel(prog, name.c_str(), &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateKernel '" + kernel + "' from kernels/" + family + ".cl");
  return k;
}

ProgramCacheStats Runtime::cache_stats() const {
  ProgramCacheStats stats;
  {
    std::lock_guard<std::mutex> lock(mu_);
    stats = stats_;
  }
  // Not under mu_: the cold start asks the runtime while it holds its own lock.
  cold_start_->count(&stats);
  return stats;
}

}  // namespace clg
