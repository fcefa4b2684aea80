#include "runtime/runtime.h"

#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

#include "runtime/cl_error.h"
#include "runtime/hash.h"
#include "runtime/kernel_sources.h"
#include "runtime/settings.h"

namespace clg {
namespace fs = std::filesystem;

namespace {

constexpr char kCacheMagic[8] = {'C', 'L', 'G', 'B', 'I', 'N', '1', '\0'};
// Selects double precision for `real` (kernels/common.cl).
constexpr const char* kDoubleOption = "-DCLG_DOUBLE=1";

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

bool env_set(const char* name, const char* value) {
  const char* env = std::getenv(name);
  return env && std::string(env) == value;
}

bool disk_cache_wanted(DiskCache mode, const DeviceInfo& dev) {
  if (mode != DiskCache::Auto) return mode == DiskCache::On;
  if (Switch s = settings().disk_cache; s != Switch::Auto) return s == Switch::On;
  bool pocl = dev.platform_name.find("Portable Computing Language") != std::string::npos;
  return !pocl || env_set("POCL_KERNEL_CACHE", "0");
}

bool build_helper_wanted(const RuntimeOptions& opts, const DeviceInfo& dev) {
  const Switch forced = settings().build_helper;
  if (opts.build_helper.empty() || forced == Switch::Off) return false;
  if (forced == Switch::On) return true;
  // Only PoCL compiles at launch under one lock per process and hands
  // results between processes through its cache; other drivers build in
  // clBuildProgram, and prebuild's threads already overlap them.
  bool pocl = dev.platform_name.find("Portable Computing Language") != std::string::npos;
  return pocl && !env_set("POCL_KERNEL_CACHE", "0") && std::thread::hardware_concurrency() >= 2;
}

}  // namespace

namespace {

// A bundle's copy i of variant kernel `name` is called name + "__v" + i
// (kernels/common.cl, CLG_VARIANT_KERNEL).
constexpr const char* kCopySuffix = "__v";

std::string function_name(cl_kernel k) {
  size_t len = 0;
  clGetKernelInfo(k, CL_KERNEL_FUNCTION_NAME, 0, nullptr, &len);
  std::string name(len, '\0');
  clGetKernelInfo(k, CL_KERNEL_FUNCTION_NAME, len, name.data(), nullptr);
  while (!name.empty() && name.back() == '\0') name.pop_back();
  return name;
}

// Splits a bundle copy's function name into the source name and the copy.
bool split_copy_name(const std::string& name, std::string* base, size_t* copy) {
  size_t at = name.rfind(kCopySuffix);
  if (at == std::string::npos || at == 0) return false;
  std::string digits = name.substr(at + std::strlen(kCopySuffix));
  if (digits.empty() || digits.find_first_not_of("0123456789") != std::string::npos) return false;
  *base = name.substr(0, at);
  *copy = static_cast<size_t>(std::stoul(digits));
  return true;
}

// Bundles pay where each program build has a large fixed cost: PoCL parses
// the OpenCL headers twice per program (0.17 s). Other drivers compile a
// program's kernels in clBuildProgram, where prebuild's threads may overlap
// separate programs; they keep a program per variant unless asked.
// CLGRAPH_BUNDLES=0 or 1 overrides.
// What PoCL compiles a launch's kernel for: one variant per program, kernel
// and work-group size (the global size matters only where the driver picks
// the work-group size).
std::string compile_key(const HelperLaunch& l) {
  std::string key = l.family + '\n' + l.options + '\n' + l.kernel + '\n' + std::to_string(l.dims);
  for (int d = 0; d < 3; ++d) key += ' ' + std::to_string(l.local[d]);
  if (!l.local[0])
    for (int d = 0; d < 3; ++d) key += ' ' + std::to_string(l.global[d]);
  return key;
}

bool bundles_wanted(const DeviceInfo& dev) {
  if (Switch s = settings().bundles; s != Switch::Auto) return s == Switch::On;
  return dev.platform_name.find("Portable Computing Language") != std::string::npos;
}

}  // namespace

std::string kernel_name(cl_kernel k) {
  std::string name = function_name(k), base;
  size_t copy = 0;
  return split_copy_name(name, &base, &copy) ? base : name;
}

Runtime::Runtime(const RuntimeOptions& opts)
    : dev_(select_device(opts.device)), profile_(opts.profile) {
  cache_dir_ = opts.cache_dir.empty() ? default_cache_dir() : opts.cache_dir;
  disk_cache_ = disk_cache_wanted(opts.disk_cache, dev_);
  helper_wanted_ = build_helper_wanted(opts, dev_);
  make_bundles_ = bundles_wanted(dev_);
  helper_exe_ = opts.build_helper;
  staging_ = opts.staging;
  if (settings().staged_builds == Switch::Off) staging_ = Staging::Off;
  if (settings().staged_builds == Switch::On) staging_ = Staging::Always;
  // Started now, its LLVM start-up (0.7 s) overlaps the graph's
  // construction rather than delaying the first builds.
  if (helper_wanted_) helper_ = std::make_unique<BuildHelper>(helper_exe_, dev_.index);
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
  helper_.reset();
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

cl_program Runtime::load_cached(const std::string& path, const std::string& key, const std::string& what) {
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
  (void)what;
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

cl_program Runtime::build(const std::string& family, const std::string& options) {
  std::string what = "kernels/" + family + ".cl" + (options.empty() ? "" : " [" + options + "]");
  return build_source(what, full_source(family), options, cache_key(family, options), cache_path(family, options));
}

cl_program Runtime::build_source(const std::string& what, const std::string& src, const std::string& options,
                                 const std::string& key, const std::string& path) {
  auto t0 = std::chrono::steady_clock::now();
  if (disk_cache_) {
    if (cl_program prog = load_cached(path, key, what)) {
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

cl_program Runtime::get_or_build(const std::string& id, const std::function<cl_program()>& make) {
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
  cl_program prog = make();
  std::lock_guard<std::mutex> lock(mu_);
  programs_[id] = prog;
  return prog;
}

cl_program Runtime::program(const std::string& family, const std::string& options) {
  std::string id = family + '\n' + options;
  const Bundle* bundle = nullptr;
  const Merged* merged = nullptr;
  std::string bundle_id, merged_id;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = bundled_.find(id);
    if (it != bundled_.end()) {
      bundle_id = it->second.first;
      bundle = &bundles_.at(bundle_id);  // std::map: stays valid as bundles are added
    }
    auto mt = merged_of_.find(id);
    if (mt != merged_of_.end()) {
      merged_id = mt->second;
      merged = &merged_.at(merged_id);
    }
  }
  if (merged) {
    return get_or_build(merged_id, [&] {
      std::string what = "kernels/{";
      std::string key = "merged\n";
      for (const auto& f : merged->families) {
        what += (f == merged->families.front() ? "" : ",") + f;
        key += cache_key(f, merged->options);
      }
      what += "}.cl, one program" + (merged->options.empty() ? "" : " [" + merged->options + "]");
      cl_program prog = build_source(what, merged_source(*merged), merged->options, key,
                                     cache_dir_ + "/merged-" + hex64(fnv1a64(key)) + ".clbin");
      std::lock_guard<std::mutex> lock(mu_);
      // The helper names its kernels' program by any one member.
      program_ids_[prog] = {merged->families.front(), merged->options};
      ++stats_.merged;
      stats_.merged_families += static_cast<long>(merged->families.size());
      return prog;
    });
  }
  if (bundle) {
    return get_or_build(bundle_id, [&] {
      std::string what = "kernels/" + bundle->family + ".cl, a bundle of " + std::to_string(bundle->members.size()) +
                         " variants" + (bundle->options.empty() ? "" : " [" + bundle->options + "]");
      std::string src = bundle_source(*bundle);
      std::string key = "bundle of " + cache_key(bundle->family, bundle->options) + "members=" +
                        hex64(fnv1a64(src)) + "\n";
      cl_program prog = build_source(what, src, bundle->options, key,
                                     cache_dir_ + "/" + bundle->family + "-bundle-" + hex64(fnv1a64(key)) + ".clbin");
      std::lock_guard<std::mutex> lock(mu_);
      bundle_programs_[prog] = bundle_id;
      ++stats_.bundles;
      stats_.bundled_variants += static_cast<long>(bundle->members.size());
      return prog;
    });
  }
  return get_or_build(id, [&] {
    cl_program prog = build(family, options);
    std::lock_guard<std::mutex> lock(mu_);
    program_ids_[prog] = {family, options};
    return prog;
  });
}

bool Runtime::bundleable(const std::string& family) const {
  const auto& srcs = embedded_kernel_sources();
  auto it = srcs.find(family);
  return it != srcs.end() && it->second.find("CLG_VARIANT_KERNEL(") != std::string::npos;
}

bool Runtime::variant_defines(const std::string& options, std::string* shared,
                              std::vector<std::pair<std::string, std::string>>* defines) const {
  std::istringstream is(options);
  shared->clear();
  defines->clear();
  for (std::string tok; is >> tok;) {
    if (tok == kDoubleOption) {
      *shared = kDoubleOption;
      continue;
    }
    if (tok.rfind("-D", 0) != 0 || tok.size() < 3) return false;
    size_t eq = tok.find('=');
    std::string name = tok.substr(2, eq == std::string::npos ? std::string::npos : eq - 2);
    std::string value = eq == std::string::npos ? "1" : tok.substr(eq + 1);
    if (name.empty() || name.find_first_not_of("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_") !=
                            std::string::npos)
      return false;
    defines->emplace_back(name, value);
  }
  return !defines->empty();
}

std::string Runtime::bundle_source(const Bundle& b) const {
  const auto& srcs = embedded_kernel_sources();
  auto common = srcs.find("common");
  std::string out = common != srcs.end() ? common->second + "\n" : "";
  const std::string& body = srcs.at(b.family);
  for (size_t i = 0; i < b.members.size(); ++i) {
    out += "#undef CLG_VARIANT_KERNEL\n#define CLG_VARIANT_KERNEL(name) name##" + std::string(kCopySuffix) +
           std::to_string(i) + "\n";
    for (const auto& [name, value] : b.defines[i]) out += "#define " + name + " " + value + "\n";
    // A build log then names the copy a message is about.
    out += "#line 1 \"kernels/" + b.family + ".cl [" + b.members[i] + "]\"\n" + body + "\n";
    for (const auto& [name, value] : b.defines[i]) out += "#undef " + name + "\n";
  }
  return out;
}

void Runtime::define_bundle(const std::string& family, const std::vector<std::string>& members) {
  if (members.empty()) return;
  if (!bundleable(family))
    throw Error("kernels/" + family + ".cl has no kernels named through CLG_VARIANT_KERNEL; no bundle");
  Bundle b;
  b.family = family;
  std::string first_shared;
  for (const auto& m : members) {
    std::string shared;
    std::vector<std::pair<std::string, std::string>> defines;
    if (!variant_defines(m, &shared, &defines))
      throw Error("kernels/" + family + ".cl: options [" + m + "] are not variant -D constants; no bundle");
    if (b.members.empty()) first_shared = shared;
    if (shared != first_shared)
      throw Error("kernels/" + family + ".cl: a bundle's variants must share their precision options");
    b.members.push_back(m);
    b.defines.push_back(std::move(defines));
  }
  b.options = first_shared;
  std::string id = "bundle\n" + family + '\n' + b.options;
  for (const auto& m : members) id += '\n' + m;
  std::lock_guard<std::mutex> lock(mu_);
  if (bundles_.count(id)) return;
  for (size_t i = 0; i < b.members.size(); ++i) {
    std::string mid = family + '\n' + b.members[i];
    if (!programs_.count(mid) && !bundled_.count(mid)) bundled_[mid] = {id, i};
  }
  bundles_.emplace(id, std::move(b));
}

Runtime::Groups Runtime::define_bundles(const std::vector<std::pair<std::string, std::string>>& programs,
                                        bool merge_plain) {
  // Bundles of the variants not built yet, by family and precision; merged
  // programs of the plain ones, by precision.
  std::map<std::pair<std::string, std::string>, std::vector<std::string>> groups;
  std::map<std::string, std::vector<std::string>> plain;
  if (!make_bundles_) return {};
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::set<std::string> seen;
    for (const auto& [family, options] : programs) {
      std::string id = family + '\n' + options;
      if (programs_.count(id) || bundled_.count(id) || merged_of_.count(id) || !seen.insert(id).second) continue;
      std::string shared;
      std::vector<std::pair<std::string, std::string>> defines;
      if (variant_defines(options, &shared, &defines)) {
        if (bundleable(family)) groups[{family, shared}].push_back(options);
      } else if (merge_plain && family != "common" && (options.find_first_not_of(' ') == std::string::npos ||
                                        options.substr(options.find_first_not_of(' ')) == kDoubleOption)) {
        plain[options].push_back(family);
      }
    }
  }
  Groups out;
  for (auto& [key, members] : groups)
    if (members.size() >= kMinBundle) {
      define_bundle(key.first, members);
      out.bundles.emplace_back(key.first, members);
    }
  for (auto& [options, families] : plain)
    if (families.size() >= 2) {
      define_merged(options, families);
      out.merged.emplace_back(options, families);
    }
  return out;
}

void Runtime::define_merged(const std::string& options, const std::vector<std::string>& families) {
  if (families.size() < 2) return;
  const auto& srcs = embedded_kernel_sources();
  Merged m{options, families};
  std::string id = "merged\n" + options;
  for (const auto& f : families) {
    if (!srcs.count(f)) throw Error("no kernel source kernels/" + f + ".cl is embedded in this build; no merged program");
    id += '\n' + f;
  }
  std::lock_guard<std::mutex> lock(mu_);
  if (merged_.count(id)) return;
  for (const auto& f : families) {
    std::string mid = f + '\n' + options;
    if (!programs_.count(mid) && !bundled_.count(mid) && !merged_of_.count(mid)) merged_of_[mid] = id;
  }
  merged_.emplace(id, std::move(m));
}

std::string Runtime::merged_source(const Merged& m) const {
  const auto& srcs = embedded_kernel_sources();
  auto common = srcs.find("common");
  std::string out = common != srcs.end() ? common->second + "\n" : "";
  for (const auto& f : m.families) out += "#line 1 \"kernels/" + f + ".cl\"\n" + srcs.at(f) + "\n";
  return out;
}

// Bundles first (the longest builds), the merged programs last: the
// helper, which takes the list from its end, builds them while this process
// builds the bundles.
std::vector<std::pair<std::string, std::string>> Runtime::prebuild_order(
    const Groups& groups, const std::vector<std::pair<std::string, std::string>>& programs) {
  std::vector<std::pair<std::string, std::string>> work;
  for (const auto& [family, members] : groups.bundles) work.emplace_back(family, members.front());
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (const auto& p : programs) {
      std::string id = p.first + '\n' + p.second;
      if (!bundled_.count(id) && !merged_of_.count(id)) work.push_back(p);
    }
  }
  for (const auto& [options, families] : groups.merged) work.emplace_back(families.front(), options);
  return work;
}

// Only what neither process has yet: a second graph (train's evaluation
// step) shares most programs with the first. The helper defines the same
// bundles and merged programs, and builds this process's list but its
// bundles (built here, first) from the end.
Runtime::HelperShare Runtime::send_to_helper(const Groups& groups,
                                             const std::vector<std::pair<std::string, std::string>>& work) {
  HelperShare share;
  share.position.assign(work.size(), -1);
  if (helper_ && !helper_->running()) collect_helper();
  if (!helper_) helper_ = std::make_unique<BuildHelper>(helper_exe_, dev_.index);
  std::vector<std::pair<std::string, std::string>> fresh;
  std::vector<std::pair<std::string, std::vector<std::string>>> fresh_bundles, fresh_merged;
  {
    std::lock_guard<std::mutex> lock(mu_);
    for (const auto& b : groups.bundles) {
      std::string id = "bundle\n" + b.first;
      for (const auto& m : b.second) id += '\n' + m;
      if (helper_programs_.insert(id).second) fresh_bundles.push_back(b);
    }
    for (const auto& m : groups.merged) {
      std::string id = "merged\n" + m.first;
      for (const auto& f : m.second) id += '\n' + f;
      if (helper_programs_.insert(id).second) fresh_merged.push_back(m);
    }
    for (size_t i = 0; i < work.size(); ++i) {
      std::string id = work[i].first + '\n' + work[i].second;
      if (!programs_.count(id) && !bundled_.count(id) && helper_programs_.insert(id).second) {
        share.position[i] = static_cast<long>(fresh.size());
        fresh.push_back(work[i]);
      }
    }
  }
  // The staged kernels' bundles too, so that the helper's builds of them
  // (deferred launches) have the source this process builds at the swap.
  fresh_bundles.insert(fresh_bundles.end(), staged_groups_.bundles.begin(), staged_groups_.bundles.end());
  fresh_merged.insert(fresh_merged.end(), staged_groups_.merged.begin(), staged_groups_.merged.end());
  staged_groups_ = {};
  if (!fresh_bundles.empty()) helper_->send_bundles(fresh_bundles);
  if (!fresh_merged.empty()) helper_->send_merged(fresh_merged);
  if (!fresh.empty()) {
    std::lock_guard<std::mutex> lock(helper_mu_);
    share.reported_before = helper_->programs_reported();
    helper_->send_programs(fresh);
  }
  share.sent = static_cast<long>(fresh.size());
  return share;
}

// Whether the helper has built work[i] or is building it: it takes its list
// from the end and reports each program, so after `done` reports it is on
// fresh[sent - 1 - done]. Building it here as well would only repeat it (a
// merged program: 1.5 s).
bool Runtime::helper_has(const HelperShare& share, size_t i) {
  if (share.position[i] < 0) return false;
  std::lock_guard<std::mutex> lock(helper_mu_);
  if (!helper_running()) return false;
  long done = helper_->programs_reported() - share.reported_before;
  return share.position[i] >= share.sent - 1 - done;
}

void Runtime::prebuild(const std::vector<std::pair<std::string, std::string>>& programs) {
  if (programs.empty()) return;
  Groups groups = define_bundles(programs);
  std::vector<std::pair<std::string, std::string>> work = prebuild_order(groups, programs);
  HelperShare share;
  share.position.assign(work.size(), -1);
  if (helper_wanted_) share = send_to_helper(groups, work);
  std::atomic<bool> left_to_helper{false};
  // One thread beside a helper: PoCL builds under one lock per process, and
  // a second thread waiting on it would claim a program the helper gets to
  // first.
  unsigned n = helper_running()
                   ? 1u
                   : std::max(1u, std::min<unsigned>(std::thread::hardware_concurrency(),
                                                     static_cast<unsigned>(work.size())));
  std::atomic<size_t> next{0};
  std::vector<std::exception_ptr> errors(n);
  std::vector<std::thread> threads;
  for (unsigned t = 0; t < n; ++t) {
    threads.emplace_back([&, t] {
      try {
        for (size_t i = next++; i < work.size(); i = next++) {
          if (helper_has(share, i)) {
            left_to_helper = true;
            continue;
          }
          program(work[i].first, work[i].second);
        }
      } catch (...) {
        errors[t] = std::current_exception();
      }
    });
  }
  for (auto& th : threads) th.join();
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
  // The recording's kernels need them: wait for the helper's builds (they
  // land in PoCL's cache). One that dies or stalls leaves the rest to
  // program(), at the first kernel of each.
  if (left_to_helper) {
    std::lock_guard<std::mutex> lock(helper_mu_);
    if (helper_running()) helper_->wait_programs(share.reported_before + share.sent, 300);
  }
}

cl_kernel Runtime::create_kernel(const std::string& family, const std::string& kernel, const std::string& options) {
  cl_program prog = program(family, options);
  std::string name = kernel;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = bundled_.find(family + '\n' + options);
    if (it != bundled_.end() && bundle_programs_.count(prog)) name += kCopySuffix + std::to_string(it->second.second);
  }
  cl_int err = CL_SUCCESS;
  cl_kernel k = clCreateKernel(prog, name.c_str(), &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateKernel '" + kernel + "' from kernels/" + family + ".cl");
  return k;
}

void Runtime::note_launch(cl_kernel k, cl_uint dims, const size_t* global, const size_t* local,
                          std::vector<HelperArg> args) {
  if (!helper_running()) return;
  cl_program prog = nullptr;
  if (clGetKernelInfo(k, CL_KERNEL_PROGRAM, sizeof prog, &prog, nullptr) != CL_SUCCESS) return;
  HelperLaunch l;
  l.kernel = function_name(k);
  {
    // The helper names a bundle's kernel as a member of the bundle: (family,
    // member options, source name).
    std::lock_guard<std::mutex> lock(mu_);
    auto it = program_ids_.find(prog);
    auto bt = bundle_programs_.find(prog);
    size_t copy = 0;
    std::string base;
    if (it != program_ids_.end()) {
      l.family = it->second.first;
      l.options = it->second.second;
    } else if (bt != bundle_programs_.end() && split_copy_name(l.kernel, &base, &copy)) {
      const Bundle& b = bundles_.at(bt->second);
      if (copy >= b.members.size()) return;
      l.family = b.family;
      l.options = b.members[copy];
      l.kernel = base;
    } else {
      return;
    }
  }
  l.dims = dims;
  for (cl_uint d = 0; d < dims; ++d) l.global[d] = global[d], l.local[d] = local ? local[d] : 0;
  if (!noted_keys_.insert(compile_key(l)).second) return;
  l.args = std::move(args);
  noted_.push_back(std::move(l));
  // In batches while the step is being recorded, so that the helper starts
  // compiling before this process starts running.
  if (noted_.size() >= 16) send_noted_launches();
}

void Runtime::send_noted_launches() {
  if (helper_running() && !noted_.empty()) helper_->send_launches(noted_);
  noted_.clear();
}

std::string Runtime::staged_marker(const std::vector<std::pair<std::string, std::string>>& specialised) const {
  // PoCL keeps the compiled kernels under its own cache directory: another
  // one has not seen them.
  std::string key = "pocl_cache=" + std::string(std::getenv("POCL_CACHE_DIR") ? std::getenv("POCL_CACHE_DIR") : "") +
                    "\nxdg_cache=" + std::string(std::getenv("XDG_CACHE_HOME") ? std::getenv("XDG_CACHE_HOME") : "") +
                    "\n";
  auto sorted = specialised;
  std::sort(sorted.begin(), sorted.end());
  sorted.erase(std::unique(sorted.begin(), sorted.end()), sorted.end());
  for (const auto& [family, options] : sorted) key += cache_key(family, options);
  return cache_dir_ + "/staged-" + hex64(fnv1a64(key));
}

bool Runtime::stage_builds(const std::vector<std::pair<std::string, std::string>>& specialised) {
  if (specialised.empty() || staging_ == Staging::Off) return false;
  std::string marker = staged_marker(specialised);
  if (staging_ == Staging::Auto) {
    if (!helper_wanted_ || staging_done_) return false;
    std::error_code ec;
    if (std::filesystem::exists(marker, ec)) return false;
  }
  // (Plain programs among them are the generic builds' own programs too:
  // prebuild merges them.)
  Groups groups = define_bundles(specialised, false);
  staged_groups_.bundles.insert(staged_groups_.bundles.end(), groups.bundles.begin(), groups.bundles.end());
  staged_groups_.merged.insert(staged_groups_.merged.end(), groups.merged.begin(), groups.merged.end());
  staged_markers_.push_back(marker);
  staging_active_ = true;
  staging_report_.staged = true;
  return true;
}

void Runtime::note_deferred_launch(HelperLaunch l) {
  if (!helper_running()) return;
  if (!noted_keys_.insert(compile_key(l)).second) return;
  deferred_.push_back(std::move(l));
}

bool Runtime::specialised_ready() {
  if (!staging_active_) return true;
  if (helper_running()) {
    send_noted_launches();
    if (!deferred_.empty()) helper_->send_launches(deferred_, true);
    deferred_.clear();
    if (!helper_->idle()) return false;
    // Compiled by the helper into the driver's cache: a later process on
    // this machine starts with the specialised builds.
    if (helper_->report().errors == 0) {
      std::error_code ec;
      std::filesystem::create_directories(cache_dir_, ec);
      for (const auto& m : staged_markers_) std::ofstream(m, std::ios::trunc) << "specialised builds compiled\n";
    }
  }
  // Without a helper (it died, or staging was forced) this process compiles
  // them itself at their first launch.
  staging_active_ = false;
  staging_done_ = true;
  staging_report_.ready = true;
  staging_report_.ready_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - started_).count();
  staged_markers_.clear();
  if (steps_not_run_ <= 0 && helper_) helper_->request_stop();
  return true;
}

void Runtime::step_recorded() {
  send_noted_launches();
  ++steps_not_run_;
}

void Runtime::step_ran() {
  // The deferred launches go out once every recorded step has been
  // enqueued: the helper then works on them while this process trains.
  if (--steps_not_run_ > 0 || !helper_) return;
  if (staging_active_) {
    specialised_ready();
    return;
  }
  helper_->request_stop();
}

void Runtime::collect_helper() {
  if (!helper_) return;
  // A helper still on deferred work (specialised builds for later steps)
  // has nothing this process waits for: it is killed at once, not waited
  // for through a code generation of up to a second. (PoCL writes each
  // cache entry to a temporary file and renames it.)
  helper_->stop(staging_active_ ? 0.0 : 5.0);
  const auto& r = helper_->report();
  helper_done_.started = helper_done_.started || r.started;
  helper_done_.programs += r.programs;
  helper_done_.kernels += r.kernels;
  helper_done_.builds += r.builds;
  helper_done_.errors += r.errors;
  if (helper_done_.first_error.empty()) helper_done_.first_error = r.first_error;
  helper_.reset();
}

BuildHelperReport Runtime::helper_report() {
  collect_helper();
  return helper_done_;
}

ProgramCacheStats Runtime::cache_stats() const {
  std::lock_guard<std::mutex> lock(mu_);
  return stats_;
}

}  // namespace clg
