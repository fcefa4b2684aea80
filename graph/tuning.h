#pragma once
// Per-device tuning: the kernel parameters `clgraph bench tune` measured
// fastest on a device (graph/tuner.h), cached in a file per device and
// driver under the cache directory, and looked up by the GEMM and
// convolution ops when they plan their launches. Where no tuning is cached
// for a parameter's shape class, the ops keep their built-in defaults (the
// ones measured on the development CPU), so nothing changes on a device
// that was never tuned.
//
// The file, <cache_dir>/tuning-<hash>.json, holds the device's identity
// (name, vendor, driver version, OpenCL version: the hash is of these) and
// one entry per shape class: {"choice": {...}, ...measurements}. A file
// that does not parse, was written in another format, or names another
// device is reported once on stderr, naming the file, and ignored.
#include <nlohmann/json.hpp>

#include <map>
#include <optional>
#include <string>

namespace clg {

class Runtime;
struct DeviceInfo;

// CLGRAPH_TUNE (runtime/settings.h): off, use (the default), first-use.
enum class TuneMode { Off, Use, FirstUse };
TuneMode tune_mode();

// The format the tuner writes; files of another one are stale.
constexpr int kTuningFormat = 1;

// What a tuning is cached under, and the file it is cached in.
std::string tuning_device_key(const DeviceInfo& d);
std::string tuning_path(const std::string& cache_dir, const DeviceInfo& d);

// Shape class -> entry ({"choice": parameters, measurements...}).
using TuningEntries = std::map<std::string, nlohmann::json>;

// The parameters tuned for shape class `key` on rt's device: an override
// (ScopedTuningOverride) first, then the device's cache file, read once per
// process; nullopt where there is none, under CLGRAPH_TUNE=off, or while
// the tuner measures. Under first-use, a device without a usable file is
// tuned quickly first (graph/tuner.h: run_quick_tuning).
std::optional<nlohmann::json> tuned_choice(Runtime& rt, const std::string& key);

// The entries of a device's file; nullopt, with *problem saying why, where
// it is missing, does not parse, is stale or names another device.
std::optional<TuningEntries> read_tuning_file(const std::string& path, const DeviceInfo& d, std::string* problem);

// Merges `entries` into rt's device file (those of the same class are
// replaced), writes it atomically and makes this process use it. Returns
// the path.
std::string store_tuning(Runtime& rt, const TuningEntries& entries);

// Forgets the files this process read (after one was rewritten by hand).
void forget_tunings();

// A warning about a tuning file or entry, printed once per process.
void tuning_warning(const std::string& message);

// Makes every lookup in this process see `entries` first (the tuner's
// candidates), and no cached file while it lives; scopes do not nest.
class ScopedTuningOverride {
 public:
  explicit ScopedTuningOverride(TuningEntries entries);
  ~ScopedTuningOverride();
  ScopedTuningOverride(const ScopedTuningOverride&) = delete;
  ScopedTuningOverride& operator=(const ScopedTuningOverride&) = delete;
};

// Shape classes: tuned parameters apply to every shape of the class.
// Sizes fall into buckets of powers of `base` (floor): 80 -> 64 at base 4.
int64_t tuning_bucket(int64_t v, int64_t base);

}  // namespace clg
