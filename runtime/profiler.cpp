#include "runtime/profiler.h"

#include <algorithm>
#include <cstdio>

#include "runtime/cl_error.h"

namespace clg {

void Profiler::record(const std::string& name, const std::string& group, cl_event ev, double flops, double bytes) {
  pending_.push_back({name, group, ev, flops, bytes});
}

void Profiler::add(const std::string& name, const std::string& group, double ns, double flops, double bytes) {
  for (auto* m : {&by_name_, &by_group_}) {
    const std::string& key = m == &by_name_ || group.empty() ? name : group;
    auto& s = (*m)[key];
    s.name = key;
    s.calls += 1;
    s.total_ns += ns;
    s.flops += flops;
    s.bytes += bytes;
  }
}

void Profiler::collect() {
  for (auto& p : pending_) {
    CLG_CHECK(clWaitForEvents(1, &p.ev), "waiting for profiled kernel " + p.name);
    cl_ulong t0 = 0, t1 = 0;
    CLG_CHECK(clGetEventProfilingInfo(p.ev, CL_PROFILING_COMMAND_START, sizeof t0, &t0, nullptr), p.name);
    CLG_CHECK(clGetEventProfilingInfo(p.ev, CL_PROFILING_COMMAND_END, sizeof t1, &t1, nullptr), p.name);
    clReleaseEvent(p.ev);
    add(p.name, p.group, static_cast<double>(t1 - t0), p.flops, p.bytes);
  }
  pending_.clear();
}

void Profiler::reset() {
  for (auto& p : pending_) clReleaseEvent(p.ev);
  pending_.clear();
  by_name_.clear();
  by_group_.clear();
}

std::vector<KernelStats> Profiler::stats() const {
  std::vector<KernelStats> v;
  for (const auto& [k, s] : by_name_) v.push_back(s);
  std::sort(v.begin(), v.end(), [](const KernelStats& a, const KernelStats& b) { return a.total_ns > b.total_ns; });
  return v;
}

namespace {

// Rows sorted by total time, `name_width` characters of each name (the
// launch table keeps a name's end, where the kernel is).
std::string stats_table(std::vector<KernelStats> v, const char* title, size_t top, int name_width, bool keep_end) {
  std::sort(v.begin(), v.end(), [](const KernelStats& a, const KernelStats& b) { return a.total_ns > b.total_ns; });
  double total = 0;
  for (const auto& s : v) total += s.total_ns;
  if (v.size() > top) v.resize(top);
  std::string out;
  char line[512];
  std::snprintf(line, sizeof line, "%-*s %8s %11s %10s %9s %9s\n", name_width, title, "calls", "total ms", "mean ms",
                "GFLOP/s", "GB/s");
  out += line;
  for (const auto& s : v) {
    double sec = s.total_ns * 1e-9;
    std::string name = s.name;
    if (static_cast<int>(name.size()) > name_width)
      name = keep_end ? "..." + name.substr(name.size() - static_cast<size_t>(name_width - 3))
                      : name.substr(0, static_cast<size_t>(name_width));
    std::snprintf(line, sizeof line, "%-*s %8ld %11.3f %10.4f %9.2f %9.2f\n", name_width, name.c_str(), s.calls,
                  s.total_ns * 1e-6, s.total_ns * 1e-6 / static_cast<double>(std::max(1L, s.calls)),
                  sec > 0 ? s.flops / sec * 1e-9 : 0.0, sec > 0 ? s.bytes / sec * 1e-9 : 0.0);
    out += line;
  }
  std::snprintf(line, sizeof line, "%-*s %8s %11.3f\n", name_width, "total", "", total * 1e-6);
  out += line;
  return out;
}

}  // namespace

std::string Profiler::table() const {
  std::vector<KernelStats> v;
  for (const auto& [k, s] : by_group_) v.push_back(s);
  return stats_table(std::move(v), "kernel", static_cast<size_t>(-1), 44, false);
}

std::string Profiler::launch_table(size_t top) const {
  return stats_table(stats(), "launch (node:kernel)", top, 72, true);
}

}  // namespace clg
