#pragma once
// The environment settings (CLGRAPH_*), in one typed table: each has a
// name, a type, a default and a help line; the environment is read once, at
// the first use, and a bad value is an error that names the variable and the
// values it accepts. Tests override a setting for a scope (ScopedSetting),
// so that no test leaves a process-wide switch flipped for the next.
// `clgraph devices --settings` lists them with their current values.
#include <string>
#include <vector>

namespace clg {

// A choice the runtime makes by itself (Auto: by the driver and the machine)
// unless the user forces it.
enum class Switch { Auto, Off, On };

struct Settings {
  std::string device;                  // CLGRAPH_DEVICE: index or name; empty: a GPU, then the first device
  std::string cache_dir;               // CLGRAPH_CACHE_DIR: empty: $XDG_CACHE_HOME/clgraph, ~/.cache/clgraph
  Switch disk_cache = Switch::Auto;    // CLGRAPH_DISK_CACHE
  Switch build_helper = Switch::Auto;  // CLGRAPH_BUILD_HELPER
  Switch bundles = Switch::Auto;       // CLGRAPH_BUNDLES
  Switch staged_builds = Switch::Auto; // CLGRAPH_STAGED_BUILDS
  bool huge_pages = true;              // CLGRAPH_HUGE_PAGES
  bool direct_convs = true;            // CLGRAPH_DIRECT_CONVS
  std::string conv_algorithms;         // CLGRAPH_CONV_ALGORITHMS: comma-separated names to force
  std::string gemm = "auto";           // CLGRAPH_GEMM: auto, own or clblast
  std::string tune = "use";            // CLGRAPH_TUNE: off, use or first-use (graph/tuning.h)
  double mpi_timeout = 600;            // CLGRAPH_MPI_TIMEOUT: seconds a rank waits for the others
};

// One row of the table, for listings.
struct SettingInfo {
  std::string name;
  std::string type;           // "switch" (auto, 0, 1), "bool" (0, 1), "seconds", "text", or the choices "a|b|c"
  std::string default_value;  // as the variable would spell it; "" for text that is found otherwise
  std::string help;
  std::string value;          // current value, as set; the default where unset
  std::string source;         // "default", "environment" or "scoped" (a ScopedSetting)
};

// The current settings. Throws clg::Error on a malformed variable.
Settings settings();
// Every setting with its current value and where that value comes from.
std::vector<SettingInfo> setting_table();
// Checks every variable of the table now (the command line calls it at
// start, so that a typo fails before minutes of work rather than at the
// first use of the setting).
void check_settings();

// Sets a setting for the lifetime of the object, as if its variable held
// `value` (checked like the environment's); the previous value comes back
// at destruction. Scopes nest.
class ScopedSetting {
 public:
  ScopedSetting(const std::string& name, const std::string& value);
  ~ScopedSetting();
  ScopedSetting(const ScopedSetting&) = delete;
  ScopedSetting& operator=(const ScopedSetting&) = delete;

 private:
  std::string name_;
  std::string previous_value_, previous_source_;
};

}  // namespace clg
