#pragma once
// A second process that compiles kernels beside this one during a cold start.
//
// PoCL builds programs and generates each kernel's machine code (at its first
// launch, once per work-group size) under one process-wide lock, so a cold
// start uses one core however many threads ask (docs/performance.md). A
// helper process on the same device and the same PoCL cache directory builds
// the same programs and launches each (kernel, work-group size) once, from
// the far end of the lists, on zeroed buffers and a single work-group: what
// it compiles lands in PoCL's cache, where this process finds it when it
// gets there. Nothing the helper computes is read back; if it fails or is
// slow, this process only loses the help.
#include <CL/cl.h>
#include <sys/types.h>

#include <string>
#include <utility>
#include <vector>

namespace clg {

// The first argument that makes a host program run build_helper_main.
constexpr const char* kBuildHelperFlag = "--clgraph-build-helper";

// The path of the running executable (/proc/self/exe), empty if unknown.
std::string this_executable();

// Runs the helper side: reads work from file descriptor 0 (a socket to the
// parent) and reports there. argv: <exe> kBuildHelperFlag <device index>.
int build_helper_main(int argc, char** argv);

// One kernel launch as the helper recreates it: buffers by size (zeroed),
// scalars by value.
struct HelperArg {
  enum Kind { Mem, Value, Local } kind = Value;
  size_t bytes = 0;
  // Bytes before and after a buffer that its kernel may read (the read
  // slack the caller's own buffers have): the helper's buffer is a view
  // with as many zeros around it. Without them, a kernel whose loads run
  // past its source's ends (conv2d reading it in place) read outside the
  // helper's allocation, and at 256x320 the helper died of a SIGSEGV.
  size_t slack = 0;
  std::vector<unsigned char> value;
};

struct HelperLaunch {
  std::string family, options, kernel;
  cl_uint dims = 1;
  size_t global[3] = {1, 1, 1};
  size_t local[3] = {0, 0, 0};  // all zero: the driver chooses (the helper then runs the whole range)
  std::vector<HelperArg> args;
};

struct BuildHelperReport {
  bool started = false;
  long programs = 0;  // programs the helper built (or found in PoCL's cache)
  long builds = 0;    // of those, and of the ones its launches needed: clBuildProgram calls (a bundle is one)
  long kernels = 0;   // launches it ran, each compiling one kernel variant if no one had
  long errors = 0;
  std::string first_error;
};

// The parent side: one helper process, given work in batches, stopped when
// its help is no longer needed.
class BuildHelper {
 public:
  // Starts `exe kBuildHelperFlag device_index`. A helper that cannot start
  // leaves running() false and the reason in report().first_error.
  BuildHelper(const std::string& exe, int device_index);
  ~BuildHelper();
  BuildHelper(const BuildHelper&) = delete;
  BuildHelper& operator=(const BuildHelper&) = delete;

  bool running() const { return pid_ > 0 && fd_ >= 0 && !stop_requested_; }
  // The helper works through each batch from its end.
  void send_programs(const std::vector<std::pair<std::string, std::string>>& programs);
  // Variants (family, member options) the parent builds as one program
  // (ColdStart::define_bundle): the helper defines them on receipt.
  void send_bundles(const std::vector<std::pair<std::string, std::vector<std::string>>>& bundles);
  // Merged programs (ColdStart::define_merged), as (options, families).
  void send_merged(const std::vector<std::pair<std::string, std::vector<std::string>>>& merged);
  // Deferred launches run only once the helper has nothing else to do.
  void send_launches(const std::vector<HelperLaunch>& launches, bool deferred = false);
  // Whether the helper has worked through everything sent (no waiting).
  bool idle();
  // The programs it has reported built (or failed) so far, no waiting, and
  // a wait until it has reported `count` (false: it died or the time is up).
  long programs_reported();
  bool wait_programs(long count, double seconds);
  // Waits until the helper has worked through everything sent (true), or
  // has died or the time is up (false).
  bool wait_idle(double seconds);
  // Asks the helper to finish its current item and exit; returns at once.
  void request_stop();
  // request_stop(), then waits for the helper (at most grace_seconds, then
  // kills it) and collects its report.
  void stop(double grace_seconds = 5);
  const BuildHelperReport& report() const { return report_; }

 private:
  void send_file(const std::string& command, const std::string& contents);
  void read_reports(bool block);
  // Whether the helper process has ended; reaps it and notes how it ended
  // (note_exit: one that died of a signal is an error the report names).
  bool ended();
  void note_exit(int status);

  pid_t pid_ = -1;
  int fd_ = -1;  // our end of the socket pair
  bool stop_requested_ = false;
  long sent_ = 0;        // batches sent
  long idle_after_ = 0;  // the helper was idle after this many batches
  std::string partial_;
  std::vector<std::string> files_;
  BuildHelperReport report_;
};

}  // namespace clg
