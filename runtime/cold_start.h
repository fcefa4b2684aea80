#pragma once
// How a Runtime gets a graph's programs and kernels compiled before and
// during its first runs. ColdStart itself builds each program alone, in
// parallel threads: drivers that compile in clBuildProgram need nothing
// more. PoclColdStart (PoCL, which parses the OpenCL headers for every
// program and compiles each kernel at its first launch, one at a time per
// process) adds bundles, merged programs, a build helper process and staged
// builds. make_cold_start picks one.
#include <CL/cl.h>

#include <chrono>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <set>
#include <string>
#include <utility>
#include <vector>

#include "runtime/build_helper.h"

namespace clg {

class Runtime;
struct ProgramCacheStats;

// (family, build options): one program of kernels/<family>.cl.
using ProgramList = std::vector<std::pair<std::string, std::string>>;

// Staged builds (ColdStart::stage_builds): Off; Auto, where a build helper
// runs and the specialised builds have not been compiled on this machine
// before; Always (tests: without a helper the swap comes at the second run).
// $CLGRAPH_STAGED_BUILDS=0 turns them off, =1 forces them.
enum class Staging { Off, Auto, Always };

struct StagingReport {
  bool staged = false;       // some executable started on generic builds
  bool ready = false;        // their specialised builds were compiled
  double ready_seconds = 0;  // ...this long after the runtime started
};

// The function name of a kernel object (for a bundle's copy of a variant
// kernel, the name it has in its source: without the copy's suffix).
std::string kernel_name(cl_kernel k);

// The interface a Runtime drives its cold start through, and its default:
// every program built alone, no helper, no bundles, no staging.
class ColdStart {
 public:
  explicit ColdStart(Runtime& rt) : rt_(rt) {}
  virtual ~ColdStart() = default;
  ColdStart(const ColdStart&) = delete;
  ColdStart& operator=(const ColdStart&) = delete;

  // Builds several programs in parallel threads (the cold start of a graph).
  virtual void prebuild(const ProgramList& programs);
  // The program that holds the kernels of (family, options) where this
  // strategy builds it together with others, built at the first call;
  // nullptr where it is built alone (Runtime::program then builds it).
  virtual cl_program grouped_program(const std::string& family, const std::string& options);
  // Told of each program built alone, before anyone else gets it.
  virtual void built_alone(cl_program prog, const std::string& family, const std::string& options);
  // The name under which `prog`, built for (family, options), holds `kernel`.
  virtual std::string kernel_name_in(cl_program prog, const std::string& family, const std::string& options,
                                     const std::string& kernel);
  // Makes the variants `members` (build options) of `family` one bundle,
  // and the plain programs of `families` with `options` one merged program
  // (PoclColdStart); here they throw: every program builds alone.
  virtual void define_bundle(const std::string& family, const std::vector<std::string>& members);
  virtual void define_merged(const std::string& options, const std::vector<std::string>& families);
  // Adds what this strategy built (bundles, merged programs) to `stats`.
  virtual void count(ProgramCacheStats* stats) const;

  // The build helper (PoclColdStart): whether one runs, a launch per
  // kernel variant for it to compile (note_launch; the rest of a batch:
  // send_noted_launches), and the steps recorded and run once, after which
  // it is no longer needed. Here there is none, and these do nothing.
  virtual bool helper_running() const { return false; }
  virtual void note_launch(cl_kernel k, cl_uint dims, const size_t* global, const size_t* local,
                           std::vector<HelperArg> args);
  virtual void send_noted_launches() {}
  virtual void step_recorded() {}
  virtual void step_ran() {}
  // Waits for the helper to work through what it was sent (tests); false if
  // there is none or it died.
  virtual bool wait_for_helper(double seconds);
  // What the helpers did, so far (waits for a stopping one).
  virtual BuildHelperReport helper_report() { return {}; }

  // Staged builds (PoclColdStart): whether executables start on the
  // generic builds of `specialised`'s kernels, their specialised launches
  // for the helper, and whether those are compiled. Here executables start
  // specialised.
  virtual bool stage_builds(const ProgramList& specialised);
  virtual void note_deferred_launch(HelperLaunch l);
  virtual bool specialised_ready() { return true; }
  virtual StagingReport staging_report() const { return {}; }

 protected:
  // Builds work[i] for each i that skip(i) leaves, in `threads` threads.
  void build_in_threads(const ProgramList& work, unsigned threads, const std::function<bool(size_t)>& skip);

  Runtime& rt_;
};

// The cold start for PoCL.
//
// Bundles: where one prebuild() asks for kMinBundle or more variants (-D
// options) of a family whose variant kernels are named with
// CLG_VARIANT_KERNEL (kernels/common.cl), they are built as one program, a
// bundle of copies of the source: PoCL spends about 0.17 s of every program
// build parsing the OpenCL headers, as long as a conv variant's own code
// takes. Runtime::program() and create_kernel() then hand out the bundle
// and its copy of a kernel. A bundle is cached (by PoCL, or on disk) as a
// whole: a graph with other variants builds a bundle of its own, so small
// lists (tests, benchmarks of one op) keep a program per variant. Merged
// programs do the same for the plain programs of several families.
//
// The build helper (runtime/build_helper.h): prebuild() starts it with the
// programs; note_launch() collects one launch per kernel variant and hands
// them over in batches. Once every recorded step has run once, this process
// has compiled all it needs and the helper is asked to stop (train records
// its training and evaluation steps, then runs the evaluation first).
//
// Staged builds, for a quick cold start: kernels with a generic build
// (quick to compile, the same arguments as their specialised builds:
// EmitContext::kernel) are recorded with the generic build if
// stage_builds(the specialised builds) says so; their specialised launches
// go to the helper as deferred work (after everything else:
// note_deferred_launch) once every recorded step has run, and
// specialised_ready() turns true when the helper has compiled them (at
// once where there is no helper: this process then compiles them at their
// first launch). The executable swaps them in between two runs. A marker in
// the cache directory remembers a compiled set, whose next process starts
// specialised.
class PoclColdStart : public ColdStart {
 public:
  // The parts wanted (make_cold_start).
  struct Parts {
    bool bundles = true;     // prebuild makes bundles and merged programs
    std::string helper_exe;  // empty: no build helper
    Staging staging = Staging::Off;
  };
  PoclColdStart(Runtime& rt, Parts parts);
  ~PoclColdStart() override;
  static constexpr size_t kMinBundle = 8;

  void prebuild(const ProgramList& programs) override;
  cl_program grouped_program(const std::string& family, const std::string& options) override;
  void built_alone(cl_program prog, const std::string& family, const std::string& options) override;
  std::string kernel_name_in(cl_program prog, const std::string& family, const std::string& options,
                             const std::string& kernel) override;
  // Members already built alone or in another bundle stay there. The
  // helper repeats its parent's bundles and merged programs.
  void define_bundle(const std::string& family, const std::vector<std::string>& members) override;
  // Their kernel names are unique across kernels/, so the families' sources
  // just follow each other.
  void define_merged(const std::string& options, const std::vector<std::string>& families) override;
  void count(ProgramCacheStats* stats) const override;

  bool helper_running() const override { return helper_ && helper_->running(); }
  void note_launch(cl_kernel k, cl_uint dims, const size_t* global, const size_t* local,
                   std::vector<HelperArg> args) override;
  void send_noted_launches() override;
  void step_recorded() override;
  void step_ran() override;
  bool wait_for_helper(double seconds) override { return helper_ && helper_->wait_idle(seconds); }
  BuildHelperReport helper_report() override;

  bool stage_builds(const ProgramList& specialised) override;
  void note_deferred_launch(HelperLaunch l) override;
  bool specialised_ready() override;
  StagingReport staging_report() const override { return staging_report_; }

 private:
  struct Bundle {
    std::string family, options;       // options shared by the members (the precision)
    std::vector<std::string> members;  // each member's own options
    std::vector<std::vector<std::pair<std::string, std::string>>> defines;  // ...as (name, value)
  };
  struct Merged {
    std::string options;
    std::vector<std::string> families;
  };
  // The bundles and merged programs made of a list (kMinBundle or more
  // variants of a family, two or more plain programs of one precision, not
  // built yet), defined; as (family, members) and (options, families).
  struct Groups {
    std::vector<std::pair<std::string, std::vector<std::string>>> bundles, merged;
  };
  Groups define_bundles(const ProgramList& programs, bool merge_plain = true);
  cl_program build_bundle(const std::string& bundle_id, const Bundle& bundle);
  cl_program build_merged(const Merged& merged);
  std::string bundle_source(const Bundle& b) const;
  std::string merged_source(const Merged& m) const;
  // Whether this process has built (family, options) alone or has it in a
  // bundle or merged program; under mu_.
  bool placed(const std::string& family, const std::string& options) const;

  // prebuild's steps: the order of the builds, the part sent to the helper
  // (position: where each item is in the helper's list, -1 where not sent),
  // and whether the helper has got to an item.
  struct HelperShare {
    std::vector<long> position;
    long reported_before = 0, sent = 0;
  };
  ProgramList prebuild_order(const Groups& groups, const ProgramList& programs);
  HelperShare send_to_helper(const Groups& groups, const ProgramList& work);
  bool helper_has(const HelperShare& share, size_t i);
  void collect_helper();
  std::string staged_marker(const ProgramList& specialised) const;

  bool helper_wanted() const { return !parts_.helper_exe.empty(); }

  Parts parts_;

  mutable std::mutex mu_;
  std::map<std::string, Bundle> bundles_;                          // by bundle id
  std::map<std::string, std::pair<std::string, size_t>> bundled_;  // member id -> (bundle id, copy)
  std::map<cl_program, std::string> bundle_programs_;              // built bundle -> bundle id
  std::map<std::string, Merged> merged_;                           // by merged id
  std::map<std::string, std::string> merged_of_;  // member id (family, options) -> merged id
  std::map<cl_program, std::pair<std::string, std::string>> program_ids_;  // the helper's name of a program
  long bundles_built_ = 0, bundled_variants_ = 0, merged_built_ = 0, merged_families_ = 0;

  std::unique_ptr<BuildHelper> helper_;
  std::mutex helper_mu_;           // prebuild's threads reading the helper's reports
  BuildHelperReport helper_done_;  // helpers already stopped
  std::vector<HelperLaunch> noted_;
  std::set<std::string> noted_keys_;
  std::set<std::string> helper_programs_;  // programs sent to a helper
  int steps_not_run_ = 0;

  bool staging_active_ = false;  // staged kernels wait for their specialised builds
  bool staging_done_ = false;    // a staging of this process has finished
  StagingReport staging_report_;
  std::chrono::steady_clock::time_point started_ = std::chrono::steady_clock::now();
  Groups staged_groups_;  // for the helper
  std::vector<std::string> staged_markers_;
  std::vector<HelperLaunch> deferred_;
};

// PoclColdStart where any of its parts is wanted: bundles on PoCL; the
// build helper where `build_helper` names an executable that runs
// build_helper_main, on PoCL with its kernel cache on and two or more
// cores; staged builds where `staging` asks for them and, for
// Staging::Auto, a helper runs. CLGRAPH_BUNDLES, CLGRAPH_BUILD_HELPER and
// CLGRAPH_STAGED_BUILDS turn each part off or force it on whatever the
// driver. ColdStart where none is wanted.
std::unique_ptr<ColdStart> make_cold_start(Runtime& rt, const std::string& build_helper, Staging staging);

}  // namespace clg
