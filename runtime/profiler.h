#pragma once
// Per-kernel timing from OpenCL profiling events, with FLOP and byte counts so
// that the table reports achieved GFLOP/s and GB/s.
#include <CL/cl.h>

#include <map>
#include <string>
#include <vector>

namespace clg {

struct KernelStats {
  std::string name;
  long calls = 0;
  double total_ns = 0;
  double flops = 0;
  double bytes = 0;
};

class Profiler {
 public:
  // Takes ownership of the event; resolved at collect(). `name` identifies
  // the launch (stats()); `group` is its row in table() (empty: the name).
  void record(const std::string& name, const std::string& group, cl_event ev, double flops, double bytes);
  void add(const std::string& name, const std::string& group, double ns, double flops, double bytes);
  void collect();  // waits for pending events and folds them into the stats
  void reset();
  std::vector<KernelStats> stats() const;  // per launch name, sorted by total time, descending
  std::string table() const;               // per group (kernel), with GFLOP/s and GB/s
  // The `top` launches (node label:kernel) that took longest in total, the
  // same columns: which nodes a slow kernel's time comes from.
  std::string launch_table(size_t top) const;
  bool empty() const { return by_name_.empty() && pending_.empty(); }

 private:
  struct Pending {
    std::string name, group;
    cl_event ev;
    double flops, bytes;
  };
  std::vector<Pending> pending_;
  std::map<std::string, KernelStats> by_name_, by_group_;
};

}  // namespace clg
