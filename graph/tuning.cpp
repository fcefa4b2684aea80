#include "graph/tuning.h"

#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <mutex>
#include <set>
#include <sstream>

#include "graph/tuner.h"
#include "runtime/atomic_file.h"
#include "runtime/cl_error.h"
#include "runtime/device.h"
#include "runtime/hash.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {
namespace {

struct State {
  std::mutex mu;
  // Path -> the file's entries as read (empty where unusable).
  std::map<std::string, std::shared_ptr<const TuningEntries>> files;
  std::set<std::string> warned;
  std::set<std::string> first_use_tried;
  std::unique_ptr<const TuningEntries> override_entries;
};

State& state() {
  static State s;
  return s;
}

nlohmann::json device_json(const DeviceInfo& d) {
  return {{"name", d.name}, {"vendor", d.vendor}, {"driver_version", d.driver_version},
          {"opencl_version", d.device_version}};
}

// The file's entries, read on the first lookup (a warning where unusable).
std::shared_ptr<const TuningEntries> file_entries(State& s, const std::string& path, const DeviceInfo& d,
                                                  bool* usable) {
  if (auto it = s.files.find(path); it != s.files.end()) {
    *usable = !it->second->empty();
    return it->second;
  }
  std::string problem;
  std::optional<TuningEntries> read = read_tuning_file(path, d, &problem);
  auto entries = std::make_shared<const TuningEntries>(read ? std::move(*read) : TuningEntries{});
  s.files[path] = entries;
  *usable = read.has_value();
  if (!read && std::filesystem::exists(path) && s.warned.insert(path).second)
    std::fprintf(stderr, "clgraph: warning: tuning file %s %s; ignored, the built-in defaults are used (`clgraph bench "
                 "tune` writes a new one)\n", path.c_str(), problem.c_str());
  return entries;
}

}  // namespace

TuneMode tune_mode() {
  const std::string m = settings().tune;
  return m == "off" ? TuneMode::Off : m == "first-use" ? TuneMode::FirstUse : TuneMode::Use;
}

std::string tuning_device_key(const DeviceInfo& d) {
  return "device=" + d.name + "\nvendor=" + d.vendor + "\ndriver=" + d.driver_version + "\nopencl=" + d.device_version +
         "\n";
}

std::string tuning_path(const std::string& cache_dir, const DeviceInfo& d) {
  return cache_dir + "/tuning-" + hex64(fnv1a64(tuning_device_key(d))) + ".json";
}

std::optional<TuningEntries> read_tuning_file(const std::string& path, const DeviceInfo& d, std::string* problem) {
  std::ifstream in(path);
  if (!in) {
    *problem = "cannot be read";
    return std::nullopt;
  }
  std::stringstream text;
  text << in.rdbuf();
  nlohmann::json j = nlohmann::json::parse(text.str(), nullptr, false);
  if (j.is_discarded() || !j.is_object()) {
    *problem = "is not valid JSON";
    return std::nullopt;
  }
  if (!j.contains("format") || !j["format"].is_number_integer() || j["format"].get<int>() != kTuningFormat) {
    *problem = "is stale: format " + (j.contains("format") ? j["format"].dump() : std::string("missing")) +
               ", expected " + std::to_string(kTuningFormat);
    return std::nullopt;
  }
  if (!j.contains("device") || j["device"] != device_json(d)) {
    *problem = "is for another device or driver (" + (j.contains("device") ? j["device"].dump() : std::string("none")) +
               ", this one is " + device_json(d).dump() + ")";
    return std::nullopt;
  }
  if (!j.contains("entries") || !j["entries"].is_object()) {
    *problem = "has no \"entries\" object";
    return std::nullopt;
  }
  TuningEntries entries;
  for (const auto& [key, entry] : j["entries"].items()) {
    if (!entry.is_object() || !entry.contains("choice") || !entry["choice"].is_object()) {
      *problem = "has an entry '" + key + "' without a \"choice\" object";
      return std::nullopt;
    }
    entries[key] = entry;
  }
  return entries;
}

std::optional<nlohmann::json> tuned_choice(Runtime& rt, const std::string& key) {
  State& s = state();
  const std::string path = tuning_path(rt.cache_dir(), rt.device());
  {
    std::lock_guard<std::mutex> lock(s.mu);
    if (s.override_entries) {
      auto it = s.override_entries->find(key);
      if (it == s.override_entries->end()) return std::nullopt;
      return it->second.at("choice");
    }
  }
  const TuneMode mode = tune_mode();
  if (mode == TuneMode::Off) return std::nullopt;
  bool usable = false, tune_now = false;
  {
    std::lock_guard<std::mutex> lock(s.mu);
    file_entries(s, path, rt.device(), &usable);
    tune_now = !usable && mode == TuneMode::FirstUse && s.first_use_tried.insert(path).second;
  }
  // (Outside the lock: the tuner plans graphs, whose ops look up again.)
  if (tune_now) run_quick_tuning(rt);
  std::lock_guard<std::mutex> lock(s.mu);
  auto entries = file_entries(s, path, rt.device(), &usable);
  auto it = entries->find(key);
  if (it == entries->end()) return std::nullopt;
  return it->second.at("choice");
}

std::string store_tuning(Runtime& rt, const TuningEntries& entries) {
  State& s = state();
  const std::string path = tuning_path(rt.cache_dir(), rt.device());
  std::lock_guard<std::mutex> lock(s.mu);
  std::string problem;
  TuningEntries merged = read_tuning_file(path, rt.device(), &problem).value_or(TuningEntries{});
  for (const auto& [key, entry] : entries) merged[key] = entry;
  nlohmann::json j = {{"format", kTuningFormat}, {"device", device_json(rt.device())},
                      {"entries", nlohmann::json::object()}};
  for (const auto& [key, entry] : merged) j["entries"][key] = entry;
  std::error_code ec;
  std::filesystem::create_directories(rt.cache_dir(), ec);
  write_file_atomically(path, j.dump(2) + "\n");
  s.files[path] = std::make_shared<const TuningEntries>(std::move(merged));
  return path;
}

void forget_tunings() {
  State& s = state();
  std::lock_guard<std::mutex> lock(s.mu);
  s.files.clear();
  s.warned.clear();
  s.first_use_tried.clear();
}

void tuning_warning(const std::string& message) {
  State& s = state();
  std::lock_guard<std::mutex> lock(s.mu);
  if (s.warned.insert(message).second) std::fprintf(stderr, "clgraph: warning: %s\n", message.c_str());
}

ScopedTuningOverride::ScopedTuningOverride(TuningEntries entries) {
  State& s = state();
  std::lock_guard<std::mutex> lock(s.mu);
  if (s.override_entries) throw Error("ScopedTuningOverride: scopes do not nest");
  s.override_entries = std::make_unique<const TuningEntries>(std::move(entries));
}

ScopedTuningOverride::~ScopedTuningOverride() {
  State& s = state();
  std::lock_guard<std::mutex> lock(s.mu);
  s.override_entries.reset();
}

int64_t tuning_bucket(int64_t v, int64_t base) {
  int64_t b = 1;
  while (b * base <= v) b *= base;
  return b;
}

}  // namespace clg
