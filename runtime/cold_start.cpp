#include "runtime/cold_start.h"

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <thread>

#include "runtime/cl_error.h"
#include "runtime/hash.h"
#include "runtime/kernel_sources.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {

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

// Bundles pay where each program build has a large fixed cost: PoCL parses
// the OpenCL headers twice per program (0.17 s). Other drivers compile a
// program's kernels in clBuildProgram, where prebuild's threads may overlap
// separate programs; they keep a program per variant unless asked.
// CLGRAPH_BUNDLES=0 or 1 overrides.
bool bundles_wanted(const DeviceInfo& dev) {
  if (Switch s = settings().bundles; s != Switch::Auto) return s == Switch::On;
  return dev.is_pocl();
}

bool build_helper_wanted(const std::string& build_helper, const DeviceInfo& dev) {
  const Switch forced = settings().build_helper;
  if (build_helper.empty() || forced == Switch::Off) return false;
  if (forced == Switch::On) return true;
  // Only PoCL compiles at launch under one lock per process and hands
  // results between processes through its cache; other drivers build in
  // clBuildProgram, and prebuild's threads already overlap them.
  return dev.pocl_kernel_cache() && std::thread::hardware_concurrency() >= 2;
}

// Splits options into the shared precision option and -D defines; false
// if they are not all -D defines or there are no others.
bool variant_defines(const std::string& options, std::string* shared,
                     std::vector<std::pair<std::string, std::string>>* defines) {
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

// A thread per core, and no more than there are programs.
unsigned build_threads(size_t programs) {
  return std::max(1u, std::min<unsigned>(std::thread::hardware_concurrency(), static_cast<unsigned>(programs)));
}

bool bundleable(const std::string& family) {
  const auto& srcs = embedded_kernel_sources();
  auto it = srcs.find(family);
  return it != srcs.end() && it->second.find("CLG_VARIANT_KERNEL(") != std::string::npos;
}

}  // namespace

std::string kernel_name(cl_kernel k) {
  std::string name = function_name(k), base;
  size_t copy = 0;
  return split_copy_name(name, &base, &copy) ? base : name;
}

void ColdStart::prebuild(const ProgramList& programs) {
  if (programs.empty()) return;
  build_in_threads(programs, build_threads(programs.size()), [](size_t) { return false; });
}

void ColdStart::build_in_threads(const ProgramList& work, unsigned threads, const std::function<bool(size_t)>& skip) {
  std::atomic<size_t> next{0};
  std::vector<std::exception_ptr> errors(threads);
  std::vector<std::thread> pool;
  for (unsigned t = 0; t < threads; ++t) {
    pool.emplace_back([&, t] {
      try {
        for (size_t i = next++; i < work.size(); i = next++)
          if (!skip(i)) rt_.program(work[i].first, work[i].second);
      } catch (...) {
        errors[t] = std::current_exception();
      }
    });
  }
  for (auto& th : pool) th.join();
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
}

cl_program ColdStart::grouped_program(const std::string&, const std::string&) { return nullptr; }

void ColdStart::built_alone(cl_program, const std::string&, const std::string&) {}

std::string ColdStart::kernel_name_in(cl_program, const std::string&, const std::string&, const std::string& kernel) {
  return kernel;
}

void ColdStart::define_bundle(const std::string& family, const std::vector<std::string>&) {
  throw Error("kernels/" + family + ".cl: this runtime builds every program alone; no bundle");
}

void ColdStart::define_merged(const std::string& options, const std::vector<std::string>&) {
  throw Error("this runtime builds every program alone; no merged program [" + options + "]");
}

void ColdStart::count(ProgramCacheStats*) const {}

void ColdStart::note_launch(cl_kernel, cl_uint, const size_t*, const size_t*, std::vector<HelperArg>) {}

bool ColdStart::wait_for_helper(double) { return false; }

bool ColdStart::stage_builds(const ProgramList&) { return false; }

void ColdStart::note_deferred_launch(HelperLaunch) {}

PoclColdStart::PoclColdStart(Runtime& rt, Parts parts) : ColdStart(rt), parts_(std::move(parts)) {
  if (helper_wanted()) helper_ = std::make_unique<BuildHelper>(parts_.helper_exe, rt_.device().index);
}

PoclColdStart::~PoclColdStart() = default;

bool PoclColdStart::placed(const std::string& family, const std::string& options) const {
  std::string id = family + '\n' + options;
  return bundled_.count(id) || merged_of_.count(id) || rt_.built(family, options);
}

cl_program PoclColdStart::grouped_program(const std::string& family, const std::string& options) {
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
  if (merged) return rt_.cached_program(merged_id, [&] { return build_merged(*merged); });
  if (bundle) return rt_.cached_program(bundle_id, [&] { return build_bundle(bundle_id, *bundle); });
  return nullptr;
}

cl_program PoclColdStart::build_merged(const Merged& merged) {
  std::string what = "kernels/{";
  std::string key = "merged\n";
  for (const auto& f : merged.families) {
    what += (f == merged.families.front() ? "" : ",") + f;
    key += rt_.cache_key(f, merged.options);
  }
  what += "}.cl, one program" + (merged.options.empty() ? "" : " [" + merged.options + "]");
  cl_program prog = rt_.build_program(what, merged_source(merged), merged.options, key,
                                      rt_.cache_dir() + "/merged-" + hex64(fnv1a64(key)) + ".clbin");
  std::lock_guard<std::mutex> lock(mu_);
  // The helper names its kernels' program by any one member.
  program_ids_[prog] = {merged.families.front(), merged.options};
  ++merged_built_;
  merged_families_ += static_cast<long>(merged.families.size());
  return prog;
}

cl_program PoclColdStart::build_bundle(const std::string& bundle_id, const Bundle& bundle) {
  std::string what = "kernels/" + bundle.family + ".cl, a bundle of " + std::to_string(bundle.members.size()) +
                     " variants" + (bundle.options.empty() ? "" : " [" + bundle.options + "]");
  std::string src = bundle_source(bundle);
  std::string key =
      "bundle of " + rt_.cache_key(bundle.family, bundle.options) + "members=" + hex64(fnv1a64(src)) + "\n";
  std::string path = rt_.cache_dir() + "/" + bundle.family + "-bundle-" + hex64(fnv1a64(key)) + ".clbin";
  cl_program prog = rt_.build_program(what, src, bundle.options, key, path);
  std::lock_guard<std::mutex> lock(mu_);
  bundle_programs_[prog] = bundle_id;
  ++bundles_built_;
  bundled_variants_ += static_cast<long>(bundle.members.size());
  return prog;
}

void PoclColdStart::built_alone(cl_program prog, const std::string& family, const std::string& options) {
  std::lock_guard<std::mutex> lock(mu_);
  program_ids_[prog] = {family, options};
}

std::string PoclColdStart::kernel_name_in(cl_program prog, const std::string& family, const std::string& options,
                                          const std::string& kernel) {
  std::lock_guard<std::mutex> lock(mu_);
  auto it = bundled_.find(family + '\n' + options);
  if (it == bundled_.end() || !bundle_programs_.count(prog)) return kernel;
  return kernel + kCopySuffix + std::to_string(it->second.second);
}

void PoclColdStart::count(ProgramCacheStats* stats) const {
  std::lock_guard<std::mutex> lock(mu_);
  stats->bundles = bundles_built_;
  stats->bundled_variants = bundled_variants_;
  stats->merged = merged_built_;
  stats->merged_families = merged_families_;
}

std::string PoclColdStart::bundle_source(const Bundle& b) const {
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

void PoclColdStart::define_bundle(const std::string& family, const std::vector<std::string>& members) {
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
    if (!placed(family, b.members[i])) bundled_[family + '\n' + b.members[i]] = {id, i};
  }
  bundles_.emplace(id, std::move(b));
}

PoclColdStart::Groups PoclColdStart::define_bundles(const ProgramList& programs,
                                        bool merge_plain) {
  // Bundles of the variants not built yet, by family and precision; merged
  // programs of the plain ones, by precision.
  std::map<std::pair<std::string, std::string>, std::vector<std::string>> groups;
  std::map<std::string, std::vector<std::string>> plain;
  if (!parts_.bundles) return {};
  {
    std::lock_guard<std::mutex> lock(mu_);
    std::set<std::string> seen;
    for (const auto& [family, options] : programs) {
      std::string id = family + '\n' + options;
      if (placed(family, options) || !seen.insert(id).second) continue;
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

void PoclColdStart::define_merged(const std::string& options, const std::vector<std::string>& families) {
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
    if (!placed(f, options)) merged_of_[f + '\n' + options] = id;
  }
  merged_.emplace(id, std::move(m));
}

std::string PoclColdStart::merged_source(const Merged& m) const {
  const auto& srcs = embedded_kernel_sources();
  auto common = srcs.find("common");
  std::string out = common != srcs.end() ? common->second + "\n" : "";
  for (const auto& f : m.families) out += "#line 1 \"kernels/" + f + ".cl\"\n" + srcs.at(f) + "\n";
  return out;
}

// Bundles first (the longest builds), the merged programs last: the
// helper, which takes the list from its end, builds them while this process
// builds the bundles.
ProgramList PoclColdStart::prebuild_order(
    const Groups& groups, const ProgramList& programs) {
  ProgramList work;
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
PoclColdStart::HelperShare PoclColdStart::send_to_helper(const Groups& groups,
                                             const ProgramList& work) {
  HelperShare share;
  share.position.assign(work.size(), -1);
  if (helper_ && !helper_->running()) collect_helper();
  if (!helper_) helper_ = std::make_unique<BuildHelper>(parts_.helper_exe, rt_.device().index);
  ProgramList fresh;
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
      if (!rt_.built(work[i].first, work[i].second) && !bundled_.count(id) && helper_programs_.insert(id).second) {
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
bool PoclColdStart::helper_has(const HelperShare& share, size_t i) {
  if (share.position[i] < 0) return false;
  std::lock_guard<std::mutex> lock(helper_mu_);
  if (!helper_running()) return false;
  long done = helper_->programs_reported() - share.reported_before;
  return share.position[i] >= share.sent - 1 - done;
}

void PoclColdStart::prebuild(const ProgramList& programs) {
  if (programs.empty()) return;
  Groups groups = define_bundles(programs);
  ProgramList work = prebuild_order(groups, programs);
  HelperShare share;
  share.position.assign(work.size(), -1);
  if (helper_wanted()) share = send_to_helper(groups, work);
  std::atomic<bool> left_to_helper{false};
  // One thread beside a helper: PoCL builds under one lock per process, and
  // a second thread waiting on it would claim a program the helper gets to
  // first.
  build_in_threads(work, helper_running() ? 1u : build_threads(work.size()), [&](size_t i) {
    if (!helper_has(share, i)) return false;
    left_to_helper = true;
    return true;
  });
  // The recording's kernels need them: wait for the helper's builds (they
  // land in PoCL's cache). One that dies or stalls leaves the rest to
  // program(), at the first kernel of each.
  if (left_to_helper) {
    std::lock_guard<std::mutex> lock(helper_mu_);
    if (helper_running()) helper_->wait_programs(share.reported_before + share.sent, 300);
  }
}

void PoclColdStart::note_launch(cl_kernel k, cl_uint dims, const size_t* global, const size_t* local,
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

void PoclColdStart::send_noted_launches() {
  if (helper_running() && !noted_.empty()) helper_->send_launches(noted_);
  noted_.clear();
}

std::string PoclColdStart::staged_marker(const ProgramList& specialised) const {
  // PoCL keeps the compiled kernels under its own cache directory: another
  // one has not seen them.
  std::string key = "pocl_cache=" + std::string(std::getenv("POCL_CACHE_DIR") ? std::getenv("POCL_CACHE_DIR") : "") +
                    "\nxdg_cache=" + std::string(std::getenv("XDG_CACHE_HOME") ? std::getenv("XDG_CACHE_HOME") : "") +
                    "\n";
  auto sorted = specialised;
  std::sort(sorted.begin(), sorted.end());
  sorted.erase(std::unique(sorted.begin(), sorted.end()), sorted.end());
  for (const auto& [family, options] : sorted) key += rt_.cache_key(family, options);
  return rt_.cache_dir() + "/staged-" + hex64(fnv1a64(key));
}

bool PoclColdStart::stage_builds(const ProgramList& specialised) {
  if (specialised.empty() || parts_.staging == Staging::Off) return false;
  std::string marker = staged_marker(specialised);
  if (parts_.staging == Staging::Auto) {
    if (!helper_wanted() || staging_done_) return false;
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

void PoclColdStart::note_deferred_launch(HelperLaunch l) {
  if (!helper_running()) return;
  if (!noted_keys_.insert(compile_key(l)).second) return;
  deferred_.push_back(std::move(l));
}

bool PoclColdStart::specialised_ready() {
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
      std::filesystem::create_directories(rt_.cache_dir(), ec);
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

void PoclColdStart::step_recorded() {
  send_noted_launches();
  ++steps_not_run_;
}

void PoclColdStart::step_ran() {
  // The deferred launches go out once every recorded step has been
  // enqueued: the helper then works on them while this process trains.
  if (--steps_not_run_ > 0 || !helper_) return;
  if (staging_active_) {
    specialised_ready();
    return;
  }
  helper_->request_stop();
}

void PoclColdStart::collect_helper() {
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

BuildHelperReport PoclColdStart::helper_report() {
  collect_helper();
  return helper_done_;
}

std::unique_ptr<ColdStart> make_cold_start(Runtime& rt, const std::string& build_helper, Staging staging) {
  PoclColdStart::Parts parts;
  parts.bundles = bundles_wanted(rt.device());
  if (build_helper_wanted(build_helper, rt.device())) parts.helper_exe = build_helper;
  parts.staging = staging;
  if (settings().staged_builds == Switch::Off) parts.staging = Staging::Off;
  if (settings().staged_builds == Switch::On) parts.staging = Staging::Always;
  // Staging::Auto stages nothing without a helper.
  bool staged = parts.staging == Staging::Always || (parts.staging == Staging::Auto && !parts.helper_exe.empty());
  if (!parts.bundles && parts.helper_exe.empty() && !staged) return std::make_unique<ColdStart>(rt);
  return std::make_unique<PoclColdStart>(rt, std::move(parts));
}

}  // namespace clg
