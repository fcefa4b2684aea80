#pragma once
// Compiles a graph into a recorded list of launches with bound arguments, and
// replays it. Persistent tensors (params, state) live in a StateStore that
// several executables (training step, evaluation) share.
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <vector>

#include "graph/graph.h"
#include "graph/op.h"
#include "graph/plan.h"
#include "runtime/runtime.h"

namespace clg {

// A buffer with kReadSlackBytes (graph/op.h) of zeros before and after its
// bytes, which kernels may read but never write: the pooled block, and a
// sub-buffer over the bytes themselves that kernels and host copies are
// given. (Conv2d's direct forward reads up to a few rows before and after
// its input's planes, where the lanes are left out of its sums.)
class SlackBuffer {
 public:
  // zero_all: zeros in the bytes too, else only in the slack.
  SlackBuffer(Runtime& rt, size_t bytes, const std::string& what, bool zero_all);
  ~SlackBuffer();
  SlackBuffer(const SlackBuffer&) = delete;
  SlackBuffer& operator=(const SlackBuffer&) = delete;
  cl_mem mem() const { return view_; }
  // The pooled block itself, whose byte kReadSlackBytes is the buffer's
  // first: for sub-buffers (OpenCL makes none of a sub-buffer).
  cl_mem block() const { return block_->mem; }
  // A sub-buffer of `bytes` at `offset` into the bytes, which the caller
  // releases.
  cl_mem sub_buffer(size_t offset, size_t bytes, const std::string& what) const;
  // Empty while the slack still holds only zeros, else how many of its
  // bytes changed and on which side (for guarded executables).
  std::string slack_damage(Runtime& rt) const;

 private:
  size_t bytes_;
  DeviceBuffer block_;
  cl_mem view_ = nullptr;
};

// A persistent tensor's initial value (its Init) in its dtype's encoding.
std::vector<unsigned char> initial_bytes_of(const TensorInfo& t);

class StateStore {
 public:
  explicit StateStore(Runtime& rt) : rt_(rt) {}
  // The buffer of a persistent tensor, created and initialised on first use.
  // A tensor of the same name but another shape or dtype is an error.
  // initial_bytes: the tensor's initial value already encoded (from
  // initial_bytes_of), else it is drawn here.
  cl_mem bind(const TensorInfo& t, const std::vector<unsigned char>* initial_bytes = nullptr);
  bool has(const std::string& name) const { return entries_.count(name) != 0; }
  std::vector<std::string> names() const;
  const Shape& shape(const std::string& name) const;
  DType dtype(const std::string& name) const;
  std::vector<double> read(const std::string& name);
  // The tensor's bytes as the device holds them (its dtype's encoding):
  // checkpoints copy them without a round trip through doubles.
  std::vector<unsigned char> read_bytes(const std::string& name);
  // Writes bytes in the tensor's dtype encoding (read_bytes' inverse).
  void write_bytes(const std::string& name, const std::vector<unsigned char>& bytes);
  void write(const std::string& name, const std::vector<double>& values);
  Runtime& runtime() { return rt_; }
  const SlackBuffer& slack_buffer(const std::string& name) const { return *entry(name).buf; }
  // Counts the changes to the store's contents: every write, every new
  // tensor, every run of an executable that updates persistent tensors
  // (note_updated). Equal counts: the same contents.
  uint64_t generation() const { return generation_; }
  void note_updated() { ++generation_; }

 private:
  struct Entry {
    std::unique_ptr<SlackBuffer> buf;
    Shape shape;
    DType dtype;
  };
  const Entry& entry(const std::string& name) const;
  Runtime& rt_;
  std::map<std::string, Entry> entries_;
  uint64_t generation_ = 0;
};

struct CompileOptions {
  std::vector<Tensor> outputs;  // tensors to read back after a run
  bool reuse_memory = true;     // false gives every tensor its own bytes
  bool gradients = true;        // compute parameter gradients even if unused
  // > 0: checks that every op writes only its outputs (a test harness's
  // mode, slow). Each tensor of the arenas gets this many bytes (rounded up
  // to the alignment) of kGuardByte before and after it, and memory is not
  // reused. run() reads the guards after each node, with the slack (which
  // must stay zero) of the persistent tensors the node updates, and every
  // guard and the slack of every buffer it binds before and after the run,
  // throwing a GraphError naming the node, its op and the tensor beside the
  // first changed byte.
  size_t guard_bytes = 0;
  // Leave Launch::param_derived launches (packed weights) out of a run
  // where their kept memory already holds what they would make: this
  // executable updates no persistent tensor, and the state store is
  // unchanged since its last run (StateStore::generation). For repeated
  // inference over fixed weights; off, every run makes them again (a
  // benchmark times a training step's work).
  bool reuse_param_derived = false;
  // Memory that ops keep between nodes (packed weights) lives in the
  // activation arena between its first and last user, where tensors live
  // at other times. false: a buffer of its own for the whole run, which a
  // replay() of a pass whose packing another pass made needs, and
  // reuse_param_derived implies (the arena's bytes change between runs).
  bool kept_in_arena = true;
};

// The pattern of guard bytes: as float (-2.9e-16) and as double (-2.5e-127)
// a small finite value, so that a kernel that reads past its input (and
// drops those lanes) computes nothing different.
constexpr unsigned char kGuardByte = 0xA5;

class Executable {
 public:
  Executable(Runtime& rt, const Graph& g, StateStore& store, const CompileOptions& opts);
  ~Executable();
  Executable(const Executable&) = delete;
  Executable& operator=(const Executable&) = delete;

  // Enqueues the whole step and returns; reads wait for it. The hooks
  // (set_hooks) run on the calling thread as the step is enqueued.
  void run();
  // hooks[i] is called just before launch i is enqueued, hooks[launches().size()]
  // after the last: a data-parallel step reads its gradients as they are
  // done and writes back the averaged ones before the optimizer reads them.
  void set_hooks(std::map<size_t, std::function<void()>> hooks) { hooks_ = std::move(hooks); }
  // Per launch: its node's position in schedule().
  const std::vector<int>& launch_positions() const { return launch_pos_; }
  // Enqueues only the given launches (indices into launches()), in that
  // order, after a first run(): a benchmark repeats one pass back to back.
  // (A pass that reads weights another pass packed needs
  // CompileOptions::kept_in_arena false.)
  void replay(const std::vector<size_t>& which);
  void set_input(Tensor t, const std::vector<double>& values);
  void set_input(Tensor t, const std::vector<float>& values);
  std::vector<double> read(Tensor t);
  std::vector<float> read_f32(Tensor t);
  void finish() { rt_.finish(); }

  const MemoryPlan& plan() const { return plan_; }
  const std::vector<int>& schedule() const { return schedule_; }
  const std::vector<Launch>& launches() const { return launches_; }
  double compile_seconds() const { return compile_seconds_; }
  // All parameter gradients, one contiguous buffer (a view per parameter).
  cl_mem gradient_buffer() const { return grad_arena_ ? grad_arena_->mem() : nullptr; }
  size_t gradient_bytes() const { return plan_.grad_bytes; }
  size_t scratch_bytes() const { return scratch_ ? scratch_->bytes : 0; }
  // Memory kept between nodes (packed weights), all of it, and what it adds
  // to the device memory: beside the tensors in the activation arena
  // (CompileOptions::kept_in_arena), only what does not fit where they are not.
  size_t kept_bytes() const { return kept_total_; }
  size_t kept_added_bytes() const { return kept_in_arena_ ? plan_.extra_bytes : kept_total_; }
  cl_mem buffer(Tensor t) const;
  // Staged builds (ColdStart::stage_builds): whether launches still run a
  // generic build, and how many were swapped to their specialised one.
  bool staged() const { return staging_.staged; }
  long specialised_swaps() const { return specialised_swaps_; }
  // Launch::param_derived launches left out of runs so far (their kept
  // memory still held what they make), and runs so far.
  long derived_launches_skipped() const { return derived_skipped_; }
  long runs() const { return runs_; }

 private:
  void swap_in_specialised();
  void allocate();
  void bind_tensor(const TensorInfo& t, size_t id, const std::map<std::string, std::vector<unsigned char>>& initial);
  ScratchArena collect(size_t alignment, std::vector<std::pair<std::string, std::string>>& programs);
  std::vector<ArenaExtra> plan_kept_memory(ScratchArena& arena, const CompileOptions& opts);
  void build_programs(std::vector<std::pair<std::string, std::string>>& programs);
  void record(ScratchArena& arena);
  void enqueue(const Launch& l);
  void check_readable(Tensor t) const;
  // Guarded executables (CompileOptions::guard_bytes).
  struct GuardedArena {
    const SlackBuffer* buffer = nullptr;
    std::string what;
    size_t bytes = 0;
    std::vector<std::pair<size_t, int>> tensors;  // (offset, tensor id), by offset
  };
  void fill_guards(GuardedArena& arena, const std::vector<int64_t>& offsets, size_t bytes, bool zero_tensors);
  std::string guard_damage(const GuardedArena& arena) const;
  struct WatchedSlack {
    const SlackBuffer* buffer = nullptr;
    std::string what;
    int tensor = -1;  // the persistent tensor it holds, else -1
  };
  // Throws a GraphError that begins with `culprit` where a guard or a
  // slack changed. After a node (`node` given): the arenas' guards and the
  // slack of the persistent tensors the node updates, the only buffers
  // outside the arenas that it writes; else every guard and slack.
  void check_guards(const std::string& culprit, const Node* node = nullptr) const;

  Runtime& rt_;
  const Graph& g_;
  StateStore& store_;
  std::vector<int> outputs_;
  std::vector<int> schedule_;
  MemoryPlan plan_;
  std::unique_ptr<SlackBuffer> arena_, grad_arena_;
  std::vector<std::unique_ptr<SlackBuffer>> owned_;  // inputs and consts
  DeviceBuffer scratch_;                // node-private memory, shared over time
  DeviceBuffer kept_;                   // memory one node writes and later nodes read (packed weights)
  size_t kept_total_ = 0;
  bool kept_in_arena_ = false;          // kept memory lies in arena_ instead of kept_
  std::vector<cl_mem> sub_buffers_;     // released on destruction
  std::vector<cl_mem> buffer_of_;       // per tensor id
  std::vector<Launch> launches_;
  std::vector<int> launch_pos_;
  std::map<size_t, std::function<void()>> hooks_;
  double compile_seconds_ = 0;
  KernelStaging staging_;
  long specialised_swaps_ = 0;
  bool recorded_ = false, ran_ = false;
  bool reuse_param_derived_ = false;
  bool updates_persistent_ = false;  // some scheduled node mutates a persistent tensor
  uint64_t derived_generation_ = UINT64_MAX;  // the store's generation after the last run
  long derived_skipped_ = 0, runs_ = 0;
  size_t guard_bytes_ = 0;
  std::vector<GuardedArena> guarded_;
  std::vector<WatchedSlack> slack_watched_;
};

}  // namespace clg
