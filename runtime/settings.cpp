#include "runtime/settings.h"

#include <cmath>
#include <cstdlib>
#include <map>
#include <mutex>

#include "runtime/cl_error.h"

namespace clg {
namespace {

enum class Kind { Switch, Bool, Seconds, Text, Choice };

struct Row {
  const char* name;
  Kind kind;
  const char* choices;  // Choice: "a|b|c"
  const char* default_value;
  const char* help;
  void (*apply)(Settings&, const std::string&);
};

Switch parse_switch(const std::string& v) {
  if (v == "0") return Switch::Off;
  if (v == "1") return Switch::On;
  return Switch::Auto;
}

// The settings' only definition: adding one is a row here and a field in
// Settings.
const Row kRows[] = {
    {"CLGRAPH_DEVICE", Kind::Text, "", "",
     "OpenCL device: an index from `clgraph devices` or part of its name (--device overrides); unset: a GPU, "
     "then the first device",
     [](Settings& s, const std::string& v) { s.device = v; }},
    {"CLGRAPH_CACHE_DIR", Kind::Text, "", "",
     "folder of the kernel binary cache; unset: $XDG_CACHE_HOME/clgraph, then ~/.cache/clgraph",
     [](Settings& s, const std::string& v) { s.cache_dir = v; }},
    {"CLGRAPH_DISK_CACHE", Kind::Switch, "", "auto",
     "clgraph's own binary cache of built programs; auto: off on PoCL, whose kernel cache already keeps them, "
     "on elsewhere",
     [](Settings& s, const std::string& v) { s.disk_cache = parse_switch(v); }},
    {"CLGRAPH_BUILD_HELPER", Kind::Switch, "", "auto",
     "a second process that compiles kernels beside a cold start; auto: on PoCL with two or more cores",
     [](Settings& s, const std::string& v) { s.build_helper = parse_switch(v); }},
    {"CLGRAPH_BUNDLES", Kind::Switch, "", "auto",
     "build many variants of a kernel family as one program; auto: on PoCL, where each build parses the "
     "headers again",
     [](Settings& s, const std::string& v) { s.bundles = parse_switch(v); }},
    {"CLGRAPH_STAGED_BUILDS", Kind::Switch, "", "auto",
     "a cold start's first steps run generic kernels while the specialised ones compile; auto: where a build "
     "helper runs and they were not compiled before; 1 forces them",
     [](Settings& s, const std::string& v) { s.staged_builds = parse_switch(v); }},
    {"CLGRAPH_HUGE_PAGES", Kind::Bool, "", "1",
     "a CPU device's large buffers in transparent huge pages (0: in the driver's memory)",
     [](Settings& s, const std::string& v) { s.huge_pages = v == "1"; }},
    {"CLGRAPH_DIRECT_CONVS", Kind::Bool, "", "1",
     "the direct convolution kernels where they apply (0: the GEMM-based paths only, an A/B or a device "
     "whose masked FMAs are slow)",
     [](Settings& s, const std::string& v) { s.direct_convs = v == "1"; }},
    {"CLGRAPH_CONV_ALGORITHMS", Kind::Text, "", "",
     "convolution algorithms to run where they can, comma-separated, one of each kind at most (`clgraph bench conv "
     "--list-algorithms` names them; `clgraph bench conv` prints which ran); empty: each pass's own choice",
     [](Settings& s, const std::string& v) { s.conv_algorithms = v; }},
    {"CLGRAPH_GEMM", Kind::Choice, "auto|own|clblast", "auto",
     "matrix products: auto (clgraph's kernels where they win, CLBlast elsewhere), own, or clblast",
     [](Settings& s, const std::string& v) { s.gemm = v; }},
    {"CLGRAPH_TUNE", Kind::Choice, "off|use|first-use", "use",
     "per-device tuning of the GEMM and convolution kernels (`clgraph bench tune`): use (a cached tuning where one "
     "exists for the device and driver, else the built-in defaults), off (the defaults), or first-use (as use, "
     "and a quick tuning first where none is cached)",
     [](Settings& s, const std::string& v) { s.tune = v; }},
    {"CLGRAPH_MPI_TIMEOUT", Kind::Seconds, "", "600",
     "under mpirun: how long a rank waits for the others at a collective before it ends the job naming the "
     "rank that fell behind (the start-up broadcasts wait at least 30 minutes)",
     [](Settings& s, const std::string& v) { s.mpi_timeout = std::strtod(v.c_str(), nullptr); }},
};

const Row* find_row(const std::string& name) {
  for (const Row& r : kRows)
    if (name == r.name) return &r;
  return nullptr;
}

std::string accepted(const Row& r) {
  switch (r.kind) {
    case Kind::Switch: return "auto, 0 or 1";
    case Kind::Bool: return "0 or 1";
    case Kind::Seconds: return "a number of seconds above 0";
    case Kind::Choice: {
      std::string c = r.choices;
      size_t last = c.rfind('|');
      std::string out;
      for (size_t i = 0; i < c.size(); ++i)
        out += c[i] != '|' ? std::string(1, c[i]) : i == last ? std::string(" or ") : std::string(", ");
      return out;
    }
    default: return "any text";
  }
}

bool valid(const Row& r, const std::string& v) {
  switch (r.kind) {
    case Kind::Switch: return v == "auto" || v == "0" || v == "1";
    case Kind::Bool: return v == "0" || v == "1";
    case Kind::Seconds: {
      char* end = nullptr;
      const double s = std::strtod(v.c_str(), &end);
      return !v.empty() && end && *end == '\0' && std::isfinite(s) && s > 0;
    }
    case Kind::Choice: return ("|" + std::string(r.choices) + "|").find("|" + v + "|") != std::string::npos;
    default: return true;
  }
}

void check_value(const Row& r, const std::string& v, const char* where) {
  if (!valid(r, v))
    throw Error(std::string(r.name) + "='" + v + "' (" + where + "): expected " + accepted(r) +
                " (clgraph devices --settings lists every setting)");
}

struct Value {
  std::string text;
  std::string source;
};

// The values, read from the environment at the first use; ScopedSetting
// replaces entries for a scope.
class Store {
 public:
  static Store& instance() {
    static Store s;
    return s;
  }
  std::mutex mutex;
  std::map<std::string, Value> values;

 private:
  Store() {
    for (const Row& r : kRows) {
      const char* env = std::getenv(r.name);
      if (env && *env)
        values[r.name] = {env, "environment"};
      else
        values[r.name] = {r.default_value, "default"};
    }
  }
};

const Row& row_or_throw(const std::string& name) {
  const Row* r = find_row(name);
  if (!r) throw Error("no setting named '" + name + "' (clgraph devices --settings lists them)");
  return *r;
}

}  // namespace

Settings settings() {
  Store& store = Store::instance();
  std::lock_guard<std::mutex> lock(store.mutex);
  Settings s;
  for (const Row& r : kRows) {
    const Value& v = store.values.at(r.name);
    check_value(r, v.text, v.source == "environment" ? "from the environment" : "set in a scope");
    r.apply(s, v.text);
  }
  return s;
}

void check_settings() { (void)settings(); }

std::vector<SettingInfo> setting_table() {
  Store& store = Store::instance();
  std::lock_guard<std::mutex> lock(store.mutex);
  std::vector<SettingInfo> out;
  for (const Row& r : kRows) {
    std::string type = r.kind == Kind::Switch    ? "switch"
                       : r.kind == Kind::Bool    ? "bool"
                       : r.kind == Kind::Seconds ? "seconds"
                       : r.kind == Kind::Text    ? "text"
                                                 : r.choices;
    const Value& v = store.values.at(r.name);
    out.push_back({r.name, type, r.default_value, r.help, v.text, v.source});
  }
  return out;
}

ScopedSetting::ScopedSetting(const std::string& name, const std::string& value) : name_(name) {
  const Row& r = row_or_throw(name);
  check_value(r, value, "ScopedSetting");
  Store& store = Store::instance();
  std::lock_guard<std::mutex> lock(store.mutex);
  Value& v = store.values.at(name);
  previous_value_ = v.text;
  previous_source_ = v.source;
  v = {value, "scoped"};
}

ScopedSetting::~ScopedSetting() {
  Store& store = Store::instance();
  std::lock_guard<std::mutex> lock(store.mutex);
  store.values.at(name_) = {previous_value_, previous_source_};
}

}  // namespace clg
