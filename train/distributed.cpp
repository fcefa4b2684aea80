#include "train/distributed.h"

#include <algorithm>
#include <csignal>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <deque>
#include <functional>
#include <future>
#include <map>
#include <mutex>
#include <thread>

#include "graph/collective.h"
#include "runtime/cl_error.h"
#include "runtime/settings.h"

#ifdef CLGRAPH_HAVE_MPI
#include <mpi.h>
#endif

namespace clg::dist {
namespace {

Job g_job;
[[maybe_unused]] bool g_initialised = false;

[[maybe_unused]] double now_seconds() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

const char* env(const char* name) {
  const char* v = std::getenv(name);
  return v && *v ? v : nullptr;
}

}  // namespace

bool built_with_mpi() {
#ifdef CLGRAPH_HAVE_MPI
  return true;
#else
  return false;
#endif
}

bool launched_by_mpi() {
  // Open MPI's mpirun, PMIx and PMI launchers (MPICH's mpiexec, Slurm's srun).
  for (const char* v : {"OMPI_COMM_WORLD_SIZE", "PMIX_RANK", "PMI_SIZE", "PMI_RANK"})
    if (env(v)) return true;
  return false;
}

const Job& job() { return g_job; }

#ifdef CLGRAPH_HAVE_MPI
namespace {

MPI_Comm g_comm = MPI_COMM_NULL;      // collectives (a duplicate of MPI_COMM_WORLD)
MPI_Comm g_progress = MPI_COMM_NULL;  // progress reports to rank 0

// The one thread that calls MPI once the job runs: work is done in the
// order it is posted.
class CommThread {
 public:
  CommThread() : th_([this] { loop(); }) {}
  ~CommThread() {
    {
      std::lock_guard<std::mutex> lk(mu_);
      stop_ = true;
    }
    cv_.notify_all();
    th_.join();
  }
  void post(std::function<void()> f) {
    {
      std::lock_guard<std::mutex> lk(mu_);
      q_.push_back(std::move(f));
    }
    cv_.notify_all();
  }
  // Runs f on the thread, after what was posted before, and waits for it.
  void call(const std::function<void()>& f) {
    std::promise<void> done;
    post([&] {
      try {
        f();
        done.set_value();
      } catch (...) {
        done.set_exception(std::current_exception());
      }
    });
    done.get_future().get();
  }

 private:
  void loop() {
    for (;;) {
      std::function<void()> f;
      {
        std::unique_lock<std::mutex> lk(mu_);
        cv_.wait(lk, [&] { return stop_ || !q_.empty(); });
        if (q_.empty()) return;
        f = std::move(q_.front());
        q_.pop_front();
      }
      f();
    }
  }
  std::mutex mu_;
  std::condition_variable cv_;
  std::deque<std::function<void()>> q_;
  bool stop_ = false;
  std::thread th_;
};

std::unique_ptr<CommThread> g_thread;

// Progress: every rank tells rank 0 how far it got (the step, and the
// number of collectives it has entered), in small messages never waited
// for; rank 0 reads them while it waits for a collective, and where one
// times out names the ranks that did not reach it.
struct Progress {
  int64_t step = 0, seq = 0;
};
Progress g_me;                          // this rank's
Progress g_sent;                        // the last one sent (ranks > 0)
MPI_Request g_send_req = MPI_REQUEST_NULL;
std::vector<Progress> g_rank;           // rank 0: the last heard of each rank
std::vector<Progress> g_recv;           // rank 0: receive buffers
std::vector<MPI_Request> g_recv_req;    // rank 0: one receive posted per rank
constexpr int kProgressTag = 7;

void poll_progress() {
  if (g_job.rank != 0) {
    if (g_me.seq == g_sent.seq && g_me.step == g_sent.step) return;
    int flag = 1;
    if (g_send_req != MPI_REQUEST_NULL) MPI_Test(&g_send_req, &flag, MPI_STATUS_IGNORE);
    if (!flag) return;  // rank 0 has not taken the last one yet
    g_sent = g_me;
    MPI_Isend(&g_sent, 2, MPI_INT64_T, 0, kProgressTag, g_progress, &g_send_req);
    return;
  }
  for (int r = 1; r < g_job.size; ++r) {
    const size_t i = static_cast<size_t>(r);
    for (int flag = 1; flag;) {
      MPI_Test(&g_recv_req[i], &flag, MPI_STATUS_IGNORE);
      if (flag) {
        g_rank[i] = g_recv[i];
        MPI_Irecv(&g_recv[i], 2, MPI_INT64_T, r, kProgressTag, g_progress, &g_recv_req[i]);
      }
    }
  }
}

[[noreturn]] void timed_out(const char* what, double seconds) {
  std::string who;
  if (g_job.rank == 0) {
    // The ranks that wait in this collective too have said so by now.
    for (int i = 0; i < 20; ++i) {
      poll_progress();
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
    int64_t step = g_me.step;
    for (int r = 1; r < g_job.size; ++r)
      if (g_rank[static_cast<size_t>(r)].seq < g_me.seq) {
        who += (who.empty() ? "" : ", ") + std::to_string(r);
        step = std::min(step, g_rank[static_cast<size_t>(r)].step);
      }
    who = who.empty() ? " (every rank reached this collective: the job's network is down or MPI hangs)"
                      : "; rank " + who + " did not reach it (last heard of at step " + std::to_string(step) +
                            ", rank 0 is in step " + std::to_string(g_me.step + 1) + "): it died or hangs";
  } else {
    who = "; rank 0 names the rank that fell behind";
  }
  char line[640];
  std::snprintf(line, sizeof line,
                "clgraph rank %d: error: %s: no answer from the other ranks within %.0f s (CLGRAPH_MPI_TIMEOUT)%s; "
                "ending the job\n",
                g_job.rank, what, seconds, who.c_str());
  std::fputs(line, stderr);
  std::fflush(stderr);
  MPI_Abort(MPI_COMM_WORLD, 124);
  std::_Exit(124);
}

// Broadcasts happen at the start, after each rank compiled its step: ranks
// that compile at different speeds (a cold kernel cache) wait longer.
constexpr double kStartTimeoutSeconds = 1800;

// Waits for a request, at most the job's timeout (at least `at_least`).
void wait_request(MPI_Request* req, const char* what, double at_least = 0) {
  ++g_me.seq;
  poll_progress();
  const double limit = std::max(g_job.timeout_seconds, at_least), deadline = now_seconds() + limit;
  for (long spins = 0;; ++spins) {
    int flag = 0;
    MPI_Test(req, &flag, MPI_STATUS_IGNORE);
    if (flag) return;
    if ((spins & 1023) == 0) {
      poll_progress();
      if (now_seconds() > deadline) timed_out(what, limit);
    }
    if (spins < 20000)
      std::this_thread::yield();
    else
      std::this_thread::sleep_for(std::chrono::microseconds(50));
  }
}

MPI_Datatype mpi_type(DType t) {
  if (t == DType::F32) return MPI_FLOAT;
  if (t == DType::F64) return MPI_DOUBLE;
  throw Error(std::string("data-parallel training: gradients of dtype ") + dtype_name(t) + " cannot be averaged");
}

class MpiCollective : public Collective {
 public:
  int size() const override { return g_job.size; }
  int rank() const override { return g_job.rank; }
  void allreduce_sum(std::vector<double>& v, const char* what) override {
    g_thread->call([&] {
      MPI_Request r;
      MPI_Iallreduce(MPI_IN_PLACE, v.data(), static_cast<int>(v.size()), MPI_DOUBLE, MPI_SUM, g_comm, &r);
      wait_request(&r, what);
    });
  }
};
MpiCollective g_collective;

}  // namespace

const Job& init(int* argc, char*** argv) {
  if (g_initialised || !launched_by_mpi()) return g_job;
  int provided = 0;
  MPI_Init_thread(argc, argv, MPI_THREAD_SERIALIZED, &provided);
  g_initialised = true;
  if (provided < MPI_THREAD_SERIALIZED) {
    std::fprintf(stderr, "clgraph: error: this MPI library gives no MPI_THREAD_SERIALIZED\n");
    MPI_Abort(MPI_COMM_WORLD, 1);
  }
  MPI_Comm_rank(MPI_COMM_WORLD, &g_job.rank);
  MPI_Comm_size(MPI_COMM_WORLD, &g_job.size);
  MPI_Comm local;
  MPI_Comm_split_type(MPI_COMM_WORLD, MPI_COMM_TYPE_SHARED, g_job.rank, MPI_INFO_NULL, &local);
  MPI_Comm_rank(local, &g_job.local_rank);
  MPI_Comm_size(local, &g_job.local_size);
  MPI_Comm_free(&local);
  MPI_Comm_dup(MPI_COMM_WORLD, &g_comm);
  MPI_Comm_dup(MPI_COMM_WORLD, &g_progress);
  g_job.timeout_seconds = settings().mpi_timeout;
  if (g_job.rank == 0) {
    g_rank.assign(static_cast<size_t>(g_job.size), Progress{});
    g_recv.assign(static_cast<size_t>(g_job.size), Progress{});
    g_recv_req.assign(static_cast<size_t>(g_job.size), MPI_REQUEST_NULL);
    for (int r = 1; r < g_job.size; ++r)
      MPI_Irecv(&g_recv[static_cast<size_t>(r)], 2, MPI_INT64_T, r, kProgressTag, g_progress,
                &g_recv_req[static_cast<size_t>(r)]);
  }
  g_thread = std::make_unique<CommThread>();
  if (g_job.active()) set_collective(&g_collective);
  return g_job;
}

void finalize() {
  if (!g_initialised) return;
  set_collective(nullptr);
  g_thread.reset();
  // A last barrier: no rank leaves while another still sends to it.
  MPI_Barrier(MPI_COMM_WORLD);
  for (MPI_Request& r : g_recv_req)
    if (r != MPI_REQUEST_NULL) {
      MPI_Cancel(&r);
      MPI_Request_free(&r);
    }
  if (g_send_req != MPI_REQUEST_NULL) MPI_Wait(&g_send_req, MPI_STATUS_IGNORE);
  MPI_Comm_free(&g_comm);
  MPI_Comm_free(&g_progress);
  MPI_Finalize();
  g_initialised = false;
}

void abort_job(const std::string& message, int code) {
  std::fprintf(stderr, "clgraph rank %d: error: %s\n", g_job.rank, message.c_str());
  std::fflush(stderr);
  if (g_initialised) MPI_Abort(MPI_COMM_WORLD, code);
  std::_Exit(code);
}

void broadcast(std::vector<unsigned char>& bytes, int root) {
  if (!g_job.active()) return;
  g_thread->call([&] {
    uint64_t n = bytes.size();
    MPI_Request r;
    MPI_Ibcast(&n, 1, MPI_UINT64_T, root, g_comm, &r);
    wait_request(&r, "broadcast", kStartTimeoutSeconds);
    bytes.resize(n);
    // In pieces: MPI counts are ints.
    constexpr uint64_t kPiece = 1u << 30;
    for (uint64_t off = 0; off < n; off += kPiece) {
      MPI_Ibcast(bytes.data() + off, static_cast<int>(std::min(kPiece, n - off)), MPI_BYTE, root, g_comm, &r);
      wait_request(&r, "broadcast of the model", kStartTimeoutSeconds);
    }
  });
}

void allreduce_sum(std::vector<double>& values, const char* what) {
  if (!g_job.active()) return;
  g_collective.allreduce_sum(values, what);
}

void report_progress(int64_t step) {
  if (!g_job.active()) return;
  g_thread->post([step] {
    g_me.step = step;
    poll_progress();
  });
}

#else  // no MPI

const Job& init(int*, char***) {
  if (launched_by_mpi())
    for (const char* v : {"OMPI_COMM_WORLD_SIZE", "PMI_SIZE"})
      if (env(v) && std::atoi(env(v)) > 1)
        throw Error("this clgraph was built without MPI (CMake option CLGRAPH_MPI off, or no MPI found): it cannot "
                    "run as one of " + std::string(env(v)) + " ranks; install libopenmpi-dev and rebuild");
  return g_job;
}
void finalize() {}
void abort_job(const std::string& message, int code) {
  std::fprintf(stderr, "clgraph: error: %s\n", message.c_str());
  std::_Exit(code);
}
void broadcast(std::vector<unsigned char>&, int) {}
void allreduce_sum(std::vector<double>&, const char*) {}
void report_progress(int64_t) {}

#endif

// ---- The training run's state ----

namespace {
bool is_running_statistic(const std::string& n) {
  auto ends_with = [&](const std::string& e) { return n.size() >= e.size() && n.compare(n.size() - e.size(), e.size(), e) == 0; };
  return ends_with(".running_mean") || ends_with(".running_var");
}
}  // namespace

nlohmann::json broadcast_json(const nlohmann::json& value) {
  if (!g_job.active()) return value;
  const std::string text = value.dump();
  std::vector<unsigned char> bytes(text.begin(), text.end());
  broadcast(bytes);
  return nlohmann::json::parse(std::string(bytes.begin(), bytes.end()));
}

void broadcast_tensors(StateStore& store, const std::vector<std::string>& names) {
  if (!g_job.active()) return;
  for (const std::string& name : names) {
    std::vector<unsigned char> b = g_job.rank == 0 ? store.read_bytes(name) : std::vector<unsigned char>();
    broadcast(b);
    if (g_job.rank != 0) store.write_bytes(name, b);
  }
}

void average_running_statistics(StateStore& store, const std::vector<std::string>& names) {
  if (!g_job.active()) return;
  for (const std::string& name : names) {
    if (!is_running_statistic(name)) continue;
    std::vector<double> v = store.read(name);
    allreduce_sum(v, "averaging the batch norm running statistics");
    for (double& x : v) x /= g_job.size;
    store.write(name, v);
  }
}

void check_replicas(StateStore& store, const std::vector<std::string>& names, bool running_statistics, int64_t step) {
  if (!g_job.active()) return;
  uint64_t h = 1469598103934665603ull;  // FNV-1a over the tensors' bytes
  for (const std::string& name : names) {
    if (is_running_statistic(name) && !running_statistics) continue;
    for (unsigned char c : store.read_bytes(name)) h = (h ^ c) * 1099511628211ull;
  }
  // (As two exact doubles: the hash's halves.)
  std::vector<double> mine = {static_cast<double>(h >> 32), static_cast<double>(h & 0xffffffffu)};
  std::vector<double> ref = mine;
  if (g_job.rank != 0) ref.assign(2, 0.0);
  allreduce_sum(ref, "comparing the ranks' weights");  // rank 0's halves: the others add zeros
  std::vector<double> differ(static_cast<size_t>(g_job.size), 0.0);
  differ[static_cast<size_t>(g_job.rank)] = ref != mine ? 1.0 : 0.0;
  allreduce_sum(differ, "comparing the ranks' weights");
  std::string which;
  for (int r = 0; r < g_job.size; ++r)
    if (differ[static_cast<size_t>(r)] > 0) which += (which.empty() ? "" : ", ") + std::to_string(r);
  if (!which.empty())
    throw Error("after step " + std::to_string(step) + " the weights of rank " + which + " differ from rank 0's");
}

void inject_fault(int64_t step) {
  const char* f = env("CLGRAPH_TEST_FAULT");
  if (!f) return;
  int rank = -1;
  long long at = -1;
  char what[16] = {0};
  if (std::sscanf(f, "%d:%lld:%15s", &rank, &at, what) != 3 || rank != g_job.rank || at != step) return;
  std::fprintf(stderr, "rank %d: CLGRAPH_TEST_FAULT: %s after step %lld\n", rank, what, at);
  std::fflush(stderr);
  if (std::string(what) == "kill") std::raise(SIGKILL);
  if (std::string(what) == "hang")
    for (;;) std::this_thread::sleep_for(std::chrono::seconds(1));
}

// ---- GradientReducer ----

struct GradientReducer::State {
  struct Bucket {
    size_t offset = 0, bytes = 0;
    DType dtype = DType::F32;
    std::vector<unsigned char> host;
    cl_event read = nullptr;
    bool done = true;
    double ready = 0, start = 0, end = 0;  // gradients on the host, MPI started, MPI done
  };
  Runtime* rt = nullptr;
  cl_mem arena = nullptr;
  std::vector<Bucket> buckets;
  mutable std::mutex mu;
  std::condition_variable cv;

  void start(size_t k);
  void finish(size_t k);
};

#ifdef CLGRAPH_HAVE_MPI
void GradientReducer::State::start(size_t k) {
  Bucket& b = buckets[k];
  {
    std::lock_guard<std::mutex> lk(mu);
    b.done = false;
  }
  cl_int err = clEnqueueReadBuffer(rt->queue(), arena, CL_FALSE, b.offset, b.bytes, b.host.data(), 0, nullptr, &b.read);
  if (err != CL_SUCCESS) throw_cl_error(err, "reading a gradient bucket");
  clFlush(rt->queue());  // the device starts on what is enqueued, the backward pass so far
  g_thread->post([this, k] {
    Bucket& bk = buckets[k];
    cl_int e = clWaitForEvents(1, &bk.read);
    clReleaseEvent(bk.read);
    bk.read = nullptr;
    if (e != CL_SUCCESS) abort_job("reading a gradient bucket failed: " + std::string(cl_error_name(e)));
    bk.ready = bk.start = now_seconds();
    const MPI_Datatype t = mpi_type(bk.dtype);
    const size_t n = bk.bytes / dtype_size(bk.dtype);
    MPI_Request r;
    MPI_Iallreduce(MPI_IN_PLACE, bk.host.data(), static_cast<int>(n), t, MPI_SUM, g_comm, &r);
    wait_request(&r, "gradient allreduce");
    if (bk.dtype == DType::F32) {
      float* p = reinterpret_cast<float*>(bk.host.data());
      const float s = 1.0f / static_cast<float>(g_job.size);
      for (size_t i = 0; i < n; ++i) p[i] *= s;
    } else {
      double* p = reinterpret_cast<double*>(bk.host.data());
      const double s = 1.0 / g_job.size;
      for (size_t i = 0; i < n; ++i) p[i] *= s;
    }
    bk.end = now_seconds();
    {
      std::lock_guard<std::mutex> lk(mu);
      bk.done = true;
    }
    cv.notify_all();
  });
}
#else
void GradientReducer::State::start(size_t) {}
#endif

void GradientReducer::State::finish(size_t k) {
  Bucket& b = buckets[k];
  {
    std::unique_lock<std::mutex> lk(mu);
    cv.wait(lk, [&] { return b.done; });
  }
  // The host copy stays untouched until the next step's read of it, which
  // the in-order queue runs after this write.
  cl_int err = clEnqueueWriteBuffer(rt->queue(), arena, CL_FALSE, b.offset, b.bytes, b.host.data(), 0, nullptr, nullptr);
  if (err != CL_SUCCESS) throw_cl_error(err, "writing back an averaged gradient bucket");
}

namespace {

// A bucket: bytes [lo, hi) of the gradient arena, ready after the node at
// schedule position `ready`, needed by the node at `wait`.
struct BucketPlan {
  size_t lo = 0, hi = 0;
  int ready = -1, wait = 0;
  DType dtype = DType::F32;
};

std::vector<BucketPlan> plan_buckets(const Executable& exe, const Graph& g, size_t bucket_bytes,
                                     size_t first_bucket_bytes) {
  const MemoryPlan& plan = exe.plan();
  const std::vector<int>& sched = exe.schedule();
  const int never = static_cast<int>(sched.size());
  // Per gradient (its root tensor): the last node that writes it and the
  // first node after that which reads it.
  std::map<int, int> last_write, first_read;
  auto root = [&](int t) { return plan.alias_root[static_cast<size_t>(t)]; };
  auto is_grad = [&](int t) { return plan.grad_offset[static_cast<size_t>(t)] >= 0; };
  for (size_t pos = 0; pos < sched.size(); ++pos) {
    const Node& n = g.node(sched[pos]);
    for (const auto* list : {&n.outputs, &n.mutates})
      for (int t : *list)
        if (is_grad(root(t))) last_write[root(t)] = static_cast<int>(pos);
  }
  for (size_t pos = 0; pos < sched.size(); ++pos)
    for (int t : g.node(sched[pos]).inputs) {
      const int r = root(t);
      if (is_grad(r) && last_write.count(r) && static_cast<int>(pos) > last_write[r] && !first_read.count(r))
        first_read[r] = static_cast<int>(pos);
    }
  std::vector<int> grads;
  for (const auto& [t, pos] : last_write) grads.push_back(t);
  // Reverse parameter order: the arena holds the gradients in parameter order.
  std::sort(grads.begin(), grads.end(), [&](int a, int b) { return plan.grad_offset[a] > plan.grad_offset[b]; });
  std::vector<BucketPlan> out;
  for (int t : grads) {
    const size_t off = static_cast<size_t>(plan.grad_offset[static_cast<size_t>(t)]);
    const BucketPlan one{off, off + g.tensor(t).bytes(), last_write[t], first_read.count(t) ? first_read[t] : never,
                         g.tensor(t).dtype};
    if (one.dtype != DType::F32 && one.dtype != DType::F64)
      throw Error("data-parallel training: the gradient of '" + g.tensor(t).name + "' is " + dtype_name(one.dtype) +
                  ", and only F32 and F64 gradients are averaged");
    BucketPlan* cur = out.empty() ? nullptr : &out.back();
    const size_t limit = out.size() <= 1 ? first_bucket_bytes : bucket_bytes;
    // A bucket closes when full, at a change of dtype, or where one of its
    // gradients would be read before another is done.
    if (!cur || cur->hi - cur->lo >= limit || one.dtype != cur->dtype ||
        std::min(cur->wait, one.wait) <= std::max(cur->ready, one.ready)) {
      out.push_back(one);
      continue;
    }
    cur->lo = std::min(cur->lo, one.lo), cur->hi = std::max(cur->hi, one.hi);
    cur->ready = std::max(cur->ready, one.ready), cur->wait = std::min(cur->wait, one.wait);
  }
  return out;
}

}  // namespace

GradientReducer::GradientReducer(Runtime& rt, Executable& exe, const Graph& g, size_t bucket_bytes,
                                 size_t first_bucket_bytes)
    : s_(std::make_shared<State>()) {
  s_->rt = &rt;
  s_->arena = exe.gradient_buffer();
  if (!s_->arena) return;
  const std::vector<BucketPlan> plans = plan_buckets(exe, g, bucket_bytes, first_bucket_bytes);
  // Launch index of the first launch of the node at a schedule position.
  const std::vector<int>& lp = exe.launch_positions();
  auto launch_at = [&](int pos) {
    return static_cast<size_t>(std::lower_bound(lp.begin(), lp.end(), pos) - lp.begin());
  };
  std::map<size_t, std::vector<std::pair<int, size_t>>> actions;  // launch -> (0 start / 1 finish, bucket)
  s_->buckets.resize(plans.size());
  for (size_t k = 0; k < plans.size(); ++k) {
    auto& b = s_->buckets[k];
    b.offset = plans[k].lo;
    b.bytes = plans[k].hi - plans[k].lo;
    b.dtype = plans[k].dtype;
    b.host.resize(b.bytes);
    actions[launch_at(plans[k].ready + 1)].emplace_back(0, k);
    actions[launch_at(plans[k].wait)].emplace_back(1, k);
  }
  std::map<size_t, std::function<void()>> hooks;
  for (auto& [index, list] : actions) {
    // Starts before finishes at one launch: a bucket may be needed by the
    // very next node.
    std::stable_sort(list.begin(), list.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
    std::weak_ptr<State> ws = s_;
    hooks[index] = [ws, list = list] {
      auto s = ws.lock();
      if (!s) return;
      for (const auto& [what, k] : list) {
        if (what == 0)
          s->start(k);
        else
          s->finish(k);
      }
    };
  }
  exe.set_hooks(std::move(hooks));
}

GradientReducer::~GradientReducer() {
  // No bucket may still be read or reduced into memory that goes away.
  for (size_t k = 0; k < s_->buckets.size(); ++k) {
    std::unique_lock<std::mutex> lk(s_->mu);
    s_->cv.wait(lk, [&] { return s_->buckets[k].done; });
  }
}

GradientReducer::Times GradientReducer::last_step() const {
  Times t;
  double ready = 0, end = 0;
  std::lock_guard<std::mutex> lk(s_->mu);
  for (const auto& b : s_->buckets) {
    t.allreduce_seconds += b.end - b.start;
    ready = std::max(ready, b.ready);
    end = std::max(end, b.end);
  }
  t.exposed_seconds = std::min(t.allreduce_seconds, std::max(0.0, end - ready));
  return t;
}

size_t GradientReducer::buckets() const { return s_->buckets.size(); }

size_t GradientReducer::bytes() const {
  size_t n = 0;
  for (const auto& b : s_->buckets) n += b.bytes;
  return n;
}

}  // namespace clg::dist
