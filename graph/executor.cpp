#include "graph/executor.h"

#include <algorithm>
#include <chrono>
#include <atomic>
#include <exception>
#include <thread>

#include "runtime/cl_error.h"

namespace clg {
namespace {

std::vector<unsigned char> encode(const std::vector<double>& v, DType t) {
  std::vector<unsigned char> out(v.size() * dtype_size(t));
  if (t == DType::F64) {
    std::memcpy(out.data(), v.data(), out.size());
  } else {
    auto* f = reinterpret_cast<float*>(out.data());
    for (size_t i = 0; i < v.size(); ++i) f[i] = static_cast<float>(v[i]);
  }
  return out;
}

std::vector<double> decode(const std::vector<unsigned char>& bytes, DType t) {
  size_t n = bytes.size() / dtype_size(t);
  std::vector<double> out(n);
  if (t == DType::F64) {
    std::memcpy(out.data(), bytes.data(), bytes.size());
  } else {
    const auto* f = reinterpret_cast<const float*>(bytes.data());
    for (size_t i = 0; i < n; ++i) out[i] = f[i];
  }
  return out;
}

}  // namespace

SlackBuffer::SlackBuffer(Runtime& rt, size_t bytes, const std::string& what, bool zero_all)
    : bytes_(bytes), block_(rt.alloc(bytes + 2 * kReadSlackBytes, what)) {
  if (zero_all) {
    rt.fill_zero(block_->mem, 0, bytes + 2 * kReadSlackBytes, what);
  } else {
    rt.fill_zero(block_->mem, 0, kReadSlackBytes, what);
    rt.fill_zero(block_->mem, kReadSlackBytes + bytes, kReadSlackBytes, what);
  }
  view_ = sub_buffer(0, std::max<size_t>(bytes, 1), what);
}

SlackBuffer::~SlackBuffer() {
  if (view_) clReleaseMemObject(view_);
}

cl_mem SlackBuffer::sub_buffer(size_t offset, size_t bytes, const std::string& what) const {
  cl_buffer_region region{kReadSlackBytes + offset, bytes};
  cl_int err = CL_SUCCESS;
  cl_mem m = clCreateSubBuffer(block_->mem, CL_MEM_READ_WRITE, CL_BUFFER_CREATE_TYPE_REGION, &region, &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateSubBuffer for " + what);
  return m;
}

std::string SlackBuffer::slack_damage(Runtime& rt) const {
  std::vector<unsigned char> slack(kReadSlackBytes);
  const std::pair<size_t, const char*> sides[] = {{0, "before"}, {kReadSlackBytes + bytes_, "after"}};
  for (const auto& [offset, side] : sides) {
    rt.read(block_->mem, offset, slack.size(), slack.data(), "read slack");
    size_t written = 0;
    for (unsigned char b : slack) written += b != 0;
    if (written)
      return std::to_string(written) + " of the " + std::to_string(kReadSlackBytes) + " read-only bytes " + side;
  }
  return "";
}

std::vector<unsigned char> initial_bytes_of(const TensorInfo& t) {
  return encode(t.init.materialise(numel(t.shape)), t.dtype);
}

cl_mem StateStore::bind(const TensorInfo& t, const std::vector<unsigned char>* initial_bytes) {
  auto it = entries_.find(t.name);
  if (it != entries_.end()) {
    if (it->second.shape != t.shape || it->second.dtype != t.dtype)
      throw GraphError("persistent tensor '" + t.name + "' is " + shape_str(it->second.shape) + " " +
                       dtype_name(it->second.dtype) + " in the state store but the graph wants " + shape_str(t.shape) +
                       " " + dtype_name(t.dtype));
    return it->second.buf->mem();
  }
  // (Optimizer moments, Init::Zeros: twice the parameters, which as host
  // vectors of doubles had cost a warm start half a second of page faults.)
  Entry e{std::make_unique<SlackBuffer>(rt_, t.bytes(), "'" + t.name + "'", t.init.kind == Init::Zeros), t.shape,
          t.dtype};
  if (t.init.kind != Init::Zeros) {
    std::vector<unsigned char> drawn;
    if (!initial_bytes) drawn = initial_bytes_of(t);
    const std::vector<unsigned char>& bytes = initial_bytes ? *initial_bytes : drawn;
    if (bytes.size() != t.bytes())
      throw GraphError("initial value of '" + t.name + "' has " + std::to_string(bytes.size()) + " bytes, not " +
                       std::to_string(t.bytes()));
    rt_.write(e.buf->mem(), 0, bytes.size(), bytes.data(), "initial value of '" + t.name + "'");
  }
  cl_mem m = e.buf->mem();
  entries_.emplace(t.name, std::move(e));
  ++generation_;
  return m;
}

std::vector<std::string> StateStore::names() const {
  std::vector<std::string> out;
  for (const auto& [k, v] : entries_) out.push_back(k);
  return out;
}

const StateStore::Entry& StateStore::entry(const std::string& name) const {
  auto it = entries_.find(name);
  if (it == entries_.end()) throw GraphError("state store has no tensor named '" + name + "'");
  return it->second;
}

const Shape& StateStore::shape(const std::string& name) const { return entry(name).shape; }
DType StateStore::dtype(const std::string& name) const { return entry(name).dtype; }

std::vector<unsigned char> StateStore::read_bytes(const std::string& name) {
  const Entry& e = entry(name);
  std::vector<unsigned char> bytes(static_cast<size_t>(numel(e.shape)) * dtype_size(e.dtype));
  rt_.read(e.buf->mem(), 0, bytes.size(), bytes.data(), "'" + name + "'");
  return bytes;
}

void StateStore::write_bytes(const std::string& name, const std::vector<unsigned char>& bytes) {
  const Entry& e = entry(name);
  if (bytes.size() != static_cast<size_t>(numel(e.shape)) * dtype_size(e.dtype))
    throw GraphError("writing " + std::to_string(bytes.size()) + " bytes into '" + name + "' of shape " +
                     shape_str(e.shape));
  rt_.write(e.buf->mem(), 0, bytes.size(), bytes.data(), "'" + name + "'");
  ++generation_;
}

std::vector<double> StateStore::read(const std::string& name) { return decode(read_bytes(name), dtype(name)); }

void StateStore::write(const std::string& name, const std::vector<double>& values) {
  const Entry& e = entry(name);
  if (static_cast<int64_t>(values.size()) != numel(e.shape))
    throw GraphError("writing " + std::to_string(values.size()) + " values into '" + name + "' of shape " +
                     shape_str(e.shape));
  auto bytes = encode(values, e.dtype);
  rt_.write(e.buf->mem(), 0, bytes.size(), bytes.data(), "'" + name + "'");
  ++generation_;
}

Executable::Executable(Runtime& rt, const Graph& g, StateStore& store, const CompileOptions& opts)
    : rt_(rt), g_(g), store_(store) {
  auto t0 = std::chrono::steady_clock::now();
  for (const auto& t : opts.outputs) {
    if (!t.valid() || &t.graph() != &g) throw GraphError("an output of the compiled graph is not a tensor of it");
    outputs_.push_back(t.id());
  }
  schedule_ = schedule_nodes(g, outputs_, opts.gradients);
  size_t align = std::max<size_t>(rt.device().mem_base_addr_align_bytes, 256);
  std::vector<std::pair<std::string, std::string>> programs;
  ScratchArena arena = collect(align, programs);
  plan_ = plan_memory(g, schedule_, outputs_, align, opts.reuse_memory, opts.guard_bytes,
                      plan_kept_memory(arena, opts));
  if (kept_in_arena_) {
    size_t i = 0;  // plan_kept_memory's order: the map's
    for (auto& [key, where] : arena.kept) where.first = static_cast<size_t>(plan_.extra_offset[i++]);
  }
  guard_bytes_ = plan_.guard_bytes;
  reuse_param_derived_ = opts.reuse_param_derived;
  for (int n : schedule_) updates_persistent_ = updates_persistent_ || !g.node(n).mutates.empty();
  // The buffers, and the initial values drawn on the host for every new
  // parameter (MonoIndoor++: 28M normal samples, about 1.4 s), come from a
  // second thread while this one builds the step's programs (collected
  // above with the kept memory that the plan places): else a cold start's
  // builds and its build helper would wait for the draws, one core idle.
  std::exception_ptr alloc_error;
  std::thread allocator([this, &alloc_error] {
    try {
      allocate();
    } catch (...) {
      alloc_error = std::current_exception();
    }
  });
  try {
    build_programs(programs);
  } catch (...) {
    allocator.join();
    throw;
  }
  allocator.join();
  if (alloc_error) std::rethrow_exception(alloc_error);
  record(arena);
  compile_seconds_ = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
}

Executable::~Executable() {
  if (recorded_ && !ran_) rt_.cold_start().step_ran();  // a step that will never run needs no help
  clFinish(rt_.queue());
  for (auto& l : launches_)
    if (l.kernel) clReleaseKernel(l.kernel);
  for (cl_mem m : sub_buffers_) clReleaseMemObject(m);
}

namespace {

// The tensors the schedule or the requested outputs touch; the rest get no memory.
std::vector<char> used_tensors(const Graph& g, const std::vector<int>& schedule, const std::vector<int>& outputs) {
  std::vector<char> used(g.num_tensors(), 0);
  for (int nid : schedule) {
    const Node& n = g.node(nid);
    for (int t : n.inputs) used[static_cast<size_t>(t)] = 1;
    for (int t : n.outputs) used[static_cast<size_t>(t)] = 1;
    for (int t : n.mutates) used[static_cast<size_t>(t)] = 1;
  }
  for (int t : outputs) used[static_cast<size_t>(t)] = 1;
  return used;
}

// The random initial values of the used parameters and states the store
// lacks, drawn on every core (MonoIndoor++: 28M normal samples, 1.4 s on
// one); each tensor's own seed makes them the same however the work is split.
std::map<std::string, std::vector<unsigned char>> draw_initial_values(const Graph& g, const std::vector<char>& used,
                                                                      const StateStore& store) {
  std::vector<const TensorInfo*> to_draw;
  std::map<std::string, std::vector<unsigned char>> initial;  // one entry per name, filled by one thread
  for (size_t id = 0; id < g.num_tensors(); ++id) {
    const TensorInfo& t = g.tensor(static_cast<int>(id));
    if (used[id] && (t.kind == TensorKind::Param || t.kind == TensorKind::State) && !store.has(t.name) &&
        t.init.kind != Init::Zeros && initial.emplace(t.name, std::vector<unsigned char>()).second)
      to_draw.push_back(&t);
  }
  std::atomic<size_t> next{0};
  std::vector<std::exception_ptr> errors(to_draw.size());
  auto work = [&] {
    for (size_t i = next++; i < to_draw.size(); i = next++) {
      try {
        initial.at(to_draw[i]->name) = initial_bytes_of(*to_draw[i]);
      } catch (...) {
        errors[i] = std::current_exception();
      }
    }
  };
  unsigned n = std::max(1u, std::min<unsigned>(std::thread::hardware_concurrency(), 8));
  std::vector<std::thread> threads;
  for (unsigned i = 1; i < n && i < to_draw.size(); ++i) threads.emplace_back(work);
  work();
  for (auto& th : threads) th.join();
  for (auto& e : errors)
    if (e) std::rethrow_exception(e);
  return initial;
}

}  // namespace

void Executable::allocate() {
  buffer_of_.assign(g_.num_tensors(), nullptr);
  if (plan_.arena_bytes + plan_.extra_bytes) {
    // Reads past the last tensor land in zeros, not in whatever the pool
    // left there (denormal garbage would slow the lanes that are dropped).
    arena_ = std::make_unique<SlackBuffer>(rt_, plan_.arena_bytes + plan_.extra_bytes, "activation arena", false);
  }
  // Gradients that are only accumulated into must start from zero.
  if (plan_.grad_bytes) grad_arena_ = std::make_unique<SlackBuffer>(rt_, plan_.grad_bytes, "gradient arena", true);
  const std::vector<char> used = used_tensors(g_, schedule_, outputs_);
  const auto initial = draw_initial_values(g_, used, store_);
  for (size_t id = 0; id < g_.num_tensors(); ++id)
    if (used[id]) bind_tensor(g_.tensor(static_cast<int>(id)), id, initial);
  if (guard_bytes_) {
    guarded_.reserve(2);
    if (arena_)
      fill_guards(guarded_.emplace_back(GuardedArena{arena_.get(), "activation arena", 0, {}}), plan_.arena_offset,
                  plan_.arena_bytes, false);
    if (grad_arena_)
      fill_guards(guarded_.emplace_back(GuardedArena{grad_arena_.get(), "gradient arena", 0, {}}), plan_.grad_offset,
                  plan_.grad_bytes, true);
    for (const auto& b : owned_) slack_watched_.push_back({b.get(), "an input or constant", -1});
    if (arena_) slack_watched_.push_back({arena_.get(), "the activation arena", -1});
    if (grad_arena_) slack_watched_.push_back({grad_arena_.get(), "the gradient arena", -1});
  }
  // Views take their root's memory (roots precede views in creation order).
  for (size_t id = 0; id < g_.num_tensors(); ++id) {
    int r = plan_.alias_root[id];
    if (r != static_cast<int>(id) && used[id]) buffer_of_[id] = buffer_of_[static_cast<size_t>(r)];
  }
}

// Memory for one tensor by its kind: the store's for parameters and states,
// its own buffer for inputs and constants, the arenas' for intermediates.
void Executable::bind_tensor(const TensorInfo& t, size_t id, const std::map<std::string, std::vector<unsigned char>>& initial) {
  auto sub = [&](const SlackBuffer& arena, int64_t offset, const std::string& what) {
    cl_mem m = arena.sub_buffer(static_cast<size_t>(offset), t.bytes(), what);
    sub_buffers_.push_back(m);
    return m;
  };
  switch (t.kind) {
    case TensorKind::Param:
    case TensorKind::State:
      buffer_of_[id] = store_.bind(t, initial.count(t.name) ? &initial.at(t.name) : nullptr);
      if (guard_bytes_) slack_watched_.push_back({&store_.slack_buffer(t.name), "'" + t.name + "'", t.id});
      break;
    case TensorKind::Input:
      owned_.push_back(std::make_unique<SlackBuffer>(rt_, t.bytes(), "input '" + t.name + "'", true));
      buffer_of_[id] = owned_.back()->mem();
      break;
    case TensorKind::Const: {
      owned_.push_back(std::make_unique<SlackBuffer>(rt_, t.bytes(), "constant '" + t.name + "'", false));
      auto bytes = encode(t.init.materialise(numel(t.shape)), t.dtype);
      rt_.write(owned_.back()->mem(), 0, bytes.size(), bytes.data(), "constant '" + t.name + "'");
      buffer_of_[id] = owned_.back()->mem();
      break;
    }
    case TensorKind::Intermediate:
      if (plan_.grad_offset[id] >= 0)
        buffer_of_[id] = sub(*grad_arena_, plan_.grad_offset[id], "gradient " + t.name);
      else if (plan_.arena_offset[id] >= 0)
        buffer_of_[id] = sub(*arena_, plan_.arena_offset[id], t.name);
      break;
  }
}

// Pass 1 of the recording: every program the step needs, and the scratch
// and kept memory its ops ask for (with the span of nodes that use each
// kept block). No buffer exists yet: ops that collect programs read none.
ScratchArena Executable::collect(size_t alignment, std::vector<std::pair<std::string, std::string>>& programs) {
  ScratchArena arena;
  arena.alignment = alignment;
  arena.sub_buffers = &sub_buffers_;
  auto no_buffer = [](int) -> cl_mem { return nullptr; };
  for (size_t pos = 0; pos < schedule_.size(); ++pos) {
    const Node& n = g_.node(schedule_[pos]);
    arena.cursor = 0;
    arena.position = static_cast<int>(pos);
    EmitContext ctx(rt_, g_, n, no_buffer, true, nullptr, &programs, &arena);
    ctx.set_staging(&staging_);
    n.def->emit(ctx);
  }
  return arena;
}

// Kept memory goes into the activation arena, live only between its first
// and last user, unless the options keep it apart (CompileOptions::
// kept_in_arena; reuse_param_derived, whose packed weights outlive a run)
// or the arenas reuse nothing (guarded executables check
// every byte between their tensors). Gives each key its arena offset and
// returns the blocks for plan_memory.
std::vector<ArenaExtra> Executable::plan_kept_memory(ScratchArena& arena, const CompileOptions& opts) {
  kept_total_ = arena.kept_bytes;
  kept_in_arena_ = opts.kept_in_arena && !opts.reuse_param_derived && opts.reuse_memory && opts.guard_bytes == 0 &&
                   arena.kept_bytes > 0;
  if (!kept_in_arena_) return {};
  std::vector<ArenaExtra> extras;
  for (const auto& [key, where] : arena.kept) {
    const auto& span = arena.kept_span.at(key);
    extras.push_back({where.second, span.first, span.second});
  }
  return extras;
}

// The programs of pass 1, built in parallel.
void Executable::build_programs(std::vector<std::pair<std::string, std::string>>& programs) {
  staging_.staged = rt_.cold_start().stage_builds(staging_.specialised);
  const auto& chosen = staging_.staged ? staging_.generic : staging_.specialised;
  programs.insert(programs.end(), chosen.begin(), chosen.end());
  std::sort(programs.begin(), programs.end());
  programs.erase(std::unique(programs.begin(), programs.end()), programs.end());
  rt_.prebuild(programs);
}

void Executable::record(ScratchArena& arena) {
  auto buffer_of = [this](int id) -> cl_mem {
    cl_mem m = buffer_of_.at(static_cast<size_t>(id));
    if (!m) throw GraphError("tensor '" + g_.tensor(id).name + "' has no memory in this executable");
    return m;
  };
  if (arena.needed) {
    scratch_ = rt_.alloc(arena.needed, "node scratch");
    arena.mem = scratch_->mem;
  }
  if (kept_in_arena_) {
    arena.kept_mem = arena_->block();
    arena.kept_base = kReadSlackBytes;
  } else if (arena.kept_bytes) {
    kept_ = rt_.alloc(arena.kept_bytes, "kept node memory");
    arena.kept_mem = kept_->mem;
  }
  arena.kept_produced.clear();
  // Pass 2 records the launches with their arguments bound.
  for (size_t pos = 0; pos < schedule_.size(); ++pos) {
    const Node& n = g_.node(schedule_[pos]);
    size_t before = launches_.size();
    arena.cursor = 0;
    EmitContext ctx(rt_, g_, n, buffer_of, false, &launches_, nullptr, &arena);
    ctx.set_staging(&staging_);
    n.def->emit(ctx);
    // Unless the op split its counts itself, the node's totals are spread
    // over its launches so that profiles add up per node.
    size_t count = launches_.size() - before;
    launch_pos_.resize(launches_.size(), static_cast<int>(pos));
    if (count == 0) continue;
    double f = n.def->flops(g_, n), b = n.def->bytes(g_, n);
    for (size_t i = before; i < launches_.size(); ++i) {
      if (launches_[i].flops < 0) launches_[i].flops = f / static_cast<double>(count);
      if (launches_[i].bytes < 0) launches_[i].bytes = b / static_cast<double>(count);
    }
  }
  rt_.cold_start().step_recorded();
  recorded_ = true;
}

void Executable::run() {
  // Between two runs, never before the first: the generic builds run at
  // least once.
  if (ran_ && staging_.staged && rt_.cold_start().specialised_ready()) swap_in_specialised();
  if (guard_bytes_) check_guards("between runs, the host or another executable wrote into this one's guard bytes");
  // What the parameters alone determine (packed weights) is still in kept
  // memory from the last run where nothing has written the store since and
  // this executable updates no persistent tensor.
  const bool derived_kept =
      reuse_param_derived_ && ran_ && !updates_persistent_ && derived_generation_ == store_.generation();
  ++runs_;
  auto hook = hooks_.begin();
  for (size_t i = 0; i < launches_.size(); ++i) {
    for (; hook != hooks_.end() && hook->first <= i; ++hook) hook->second();
    if (derived_kept && launches_[i].param_derived) {
      ++derived_skipped_;
      continue;
    }
    enqueue(launches_[i]);
    const int pos = launch_pos_[i];
    if (guard_bytes_ && (i + 1 == launches_.size() || launch_pos_[i + 1] != pos)) {
      const Node& n = g_.node(schedule_[static_cast<size_t>(pos)]);
      check_guards("node '" + n.label + "' (op " + n.op + ") wrote outside its outputs", &n);
    }
  }
  if (guard_bytes_) check_guards("a node of the run wrote outside its outputs");
  for (; hook != hooks_.end(); ++hook) hook->second();
  if (updates_persistent_) store_.note_updated();
  derived_generation_ = store_.generation();
  if (rt_.profiling()) rt_.profiler().collect();
  // The first run compiles every kernel variant of this step that the
  // helper has not.
  if (!ran_) {
    if (rt_.cold_start().helper_running()) rt_.finish();
    rt_.cold_start().step_ran();
  }
  ran_ = true;
}

void Executable::swap_in_specialised() {
  for (auto& l : launches_) {
    if (!l.specialised) continue;
    const SpecialisedKernel& sp = *l.specialised;
    cl_kernel k = nullptr;
    try {
      k = rt_.create_kernel(sp.family, sp.kernel, sp.options);
      set_kernel_args(k, sp.args, l.name);
    } catch (const std::exception& e) {
      if (k) clReleaseKernel(k);
      throw GraphError(l.name + ": swapping in the specialised build: " + e.what());
    }
    // (A kernel still queued keeps its own reference.)
    clReleaseKernel(l.kernel);
    l.kernel = k;
    std::copy(sp.global, sp.global + 3, l.global);
    l.name = sp.name;
    l.profile = sp.profile;
    l.specialised.reset();
    ++specialised_swaps_;
  }
  derived_generation_ = UINT64_MAX;  // the next run makes everything with the new kernels
  staging_.staged = false;
}

// The arena's bytes outside its tensors take the guard pattern, and so do
// the tensors' own bytes (which their producers overwrite) unless
// zero_tensors (gradients that are only accumulated into start from zero).
void Executable::fill_guards(GuardedArena& arena, const std::vector<int64_t>& offsets, size_t bytes,
                             bool zero_tensors) {
  arena.bytes = bytes;
  for (size_t id = 0; id < offsets.size(); ++id)
    if (offsets[id] >= 0) arena.tensors.emplace_back(static_cast<size_t>(offsets[id]), static_cast<int>(id));
  std::sort(arena.tensors.begin(), arena.tensors.end());
  std::vector<unsigned char> image(bytes, kGuardByte);
  if (zero_tensors)
    for (auto [offset, id] : arena.tensors)
      std::fill_n(image.begin() + static_cast<std::ptrdiff_t>(offset), g_.tensor(id).bytes(), 0);
  rt_.write(arena.buffer->mem(), 0, image.size(), image.data(), "guard bytes of the " + arena.what);
}

// Empty while every byte of the arena outside its tensors holds the guard
// pattern, else the tensor beside the first changed byte.
std::string Executable::guard_damage(const GuardedArena& arena) const {
  std::vector<unsigned char> image(arena.bytes);
  rt_.read(arena.buffer->mem(), 0, image.size(), image.data(), "guard bytes of the " + arena.what);
  size_t gap_begin = 0;
  for (size_t k = 0; k <= arena.tensors.size(); ++k) {
    const size_t gap_end = k < arena.tensors.size() ? arena.tensors[k].first : arena.bytes;
    for (size_t b = gap_begin; b < gap_end; ++b) {
      if (image[b] == kGuardByte) continue;
      size_t changed = 0;
      for (size_t c = gap_begin; c < gap_end; ++c) changed += image[c] != kGuardByte;
      // The nearer neighbour: an overrun of the tensor before the gap, or an
      // underrun of the one after it.
      const bool after_previous = k > 0 && (k == arena.tensors.size() || b - gap_begin < gap_end - b);
      const TensorInfo& t = g_.tensor(arena.tensors[after_previous ? k - 1 : k].second);
      const size_t distance = after_previous ? b - gap_begin : gap_end - 1 - b;
      return std::to_string(changed) + " guard bytes " + (after_previous ? "after" : "before") + " tensor '" + t.name +
             "' " + shape_str(t.shape) + " in the " + arena.what + " changed (the nearest " + std::to_string(distance) +
             " bytes " + (after_previous ? "past its end" : "before its start") + ")";
    }
    if (k < arena.tensors.size()) gap_begin = gap_end + g_.tensor(arena.tensors[k].second).bytes();
  }
  return "";
}

void Executable::check_guards(const std::string& culprit, const Node* node) const {
  std::string damage;
  for (const auto& arena : guarded_)
    if (damage.empty()) damage = guard_damage(arena);
  for (const auto& watched : slack_watched_) {
    if (!damage.empty()) break;
    if (node && std::find(node->mutates.begin(), node->mutates.end(), watched.tensor) == node->mutates.end()) continue;
    std::string slack = watched.buffer->slack_damage(rt_);
    if (!slack.empty()) damage = slack + " " + watched.what + " changed";
  }
  if (!damage.empty()) throw GraphError(culprit + ": " + damage);
}

void Executable::replay(const std::vector<size_t>& which) {
  if (!ran_) throw GraphError("replay before the first run of the step");
  for (size_t i : which) {
    if (i >= launches_.size())
      throw GraphError("replay: launch " + std::to_string(i) + " of " + std::to_string(launches_.size()));
    enqueue(launches_[i]);
  }
  if (guard_bytes_) check_guards("the replayed launches wrote outside their outputs");
  if (rt_.profiling()) rt_.profiler().collect();
}

void Executable::enqueue(const Launch& l) {
  cl_command_queue q = rt_.queue();
  bool prof = rt_.profiling();
  cl_event ev = nullptr;
  cl_event* evp = prof ? &ev : nullptr;
  cl_int err = CL_SUCCESS;
  switch (l.kind) {
    case Launch::Kernel:
      err = clEnqueueNDRangeKernel(q, l.kernel, l.dims, nullptr, l.global, l.local[0] ? l.local : nullptr, 0, nullptr,
                                   evp);
      break;
    case Launch::Copy:
      err = clEnqueueCopyBuffer(q, l.src, l.dst, l.src_offset, l.dst_offset, l.bytes_moved, 0, nullptr, evp);
      break;
    case Launch::Fill: {
      cl_uchar zero = 0;
      err = clEnqueueFillBuffer(q, l.dst, &zero, 1, l.dst_offset, l.bytes_moved, 0, nullptr, evp);
      break;
    }
    case Launch::Host:
      try {
        l.host(q);
      } catch (const std::exception& e) {
        throw GraphError(l.name + ": " + e.what());
      }
      break;
  }
  if (err != CL_SUCCESS) throw_cl_error(err, "enqueueing " + l.name);
  if (ev) rt_.profiler().record(l.name, l.profile, ev, l.flops, l.bytes);
}

void Executable::check_readable(Tensor t) const {
  if (!t.valid() || &t.graph() != &g_) throw GraphError("tensor is not part of the compiled graph");
  if (!buffer_of_.at(static_cast<size_t>(t.id())))
    throw GraphError("tensor '" + t.name() + "' is not used by this executable; list it in CompileOptions::outputs");
  const auto& info = t.info();
  bool persistent = info.kind != TensorKind::Intermediate;
  bool out = std::find(outputs_.begin(), outputs_.end(), t.id()) != outputs_.end();
  if (!persistent && !out && info.grad_of < 0)
    throw GraphError("tensor '" + t.name() + "' may be overwritten during the step; list it in CompileOptions::outputs");
}

cl_mem Executable::buffer(Tensor t) const {
  check_readable(t);
  return buffer_of_[static_cast<size_t>(t.id())];
}

void Executable::set_input(Tensor t, const std::vector<double>& values) {
  if (!t.valid() || &t.graph() != &g_) throw GraphError("set_input: tensor is not part of the compiled graph");
  const auto& info = t.info();
  if (info.kind != TensorKind::Input)
    throw GraphError("set_input: '" + info.name + "' is a " + tensor_kind_name(info.kind) + ", not an input");
  if (static_cast<int64_t>(values.size()) != t.numel())
    throw GraphError("set_input: '" + info.name + "' has shape " + shape_str(info.shape) + " (" +
                     std::to_string(t.numel()) + " values) but " + std::to_string(values.size()) + " were given");
  cl_mem m = buffer_of_[static_cast<size_t>(t.id())];
  if (!m) return;  // an input the scheduled step never reads
  auto bytes = encode(values, info.dtype);
  rt_.write(m, 0, bytes.size(), bytes.data(), "input '" + info.name + "'");
}

void Executable::set_input(Tensor t, const std::vector<float>& values) {
  // Float inputs of float tensors (images, every step) skip the conversion.
  if (t.valid() && &t.graph() == &g_ && t.info().kind == TensorKind::Input && t.dtype() == DType::F32 &&
      static_cast<int64_t>(values.size()) == t.numel()) {
    if (cl_mem m = buffer_of_[static_cast<size_t>(t.id())])
      rt_.write(m, 0, values.size() * sizeof(float), values.data(), "input '" + t.name() + "'");
    return;
  }
  set_input(t, std::vector<double>(values.begin(), values.end()));
}

std::vector<double> Executable::read(Tensor t) {
  check_readable(t);
  std::vector<unsigned char> bytes(t.info().bytes());
  rt_.read(buffer_of_[static_cast<size_t>(t.id())], 0, bytes.size(), bytes.data(), "'" + t.name() + "'");
  return decode(bytes, t.dtype());
}

std::vector<float> Executable::read_f32(Tensor t) {
  auto d = read(t);
  return std::vector<float>(d.begin(), d.end());
}

}  // namespace clg
