#pragma once
// Data-parallel training over MPI (docs/distributed.md): the job of
// `mpirun -np N clgraph train ...`, its collectives, and the gradient
// reducer that averages a step's gradients in buckets while its backward
// pass still runs.
//
// Every MPI call of a process goes through one communication thread, in the
// order the calls are made: the bucket reductions that a step starts as its
// gradients are done, the synchronised batch norm of the step's own graph
// (graph/collective.h) and the trainer's calls between steps. Every call
// waits at most Job::timeout_seconds for the other ranks (the broadcasts at
// the start, after each rank compiled its step, 30 minutes); past that the
// job ends (MPI_Abort) with a message naming the rank that fell behind.
//
// Built without MPI (CMake option CLGRAPH_MPI off), or in a process not
// started by an MPI launcher, the job is one process and none of this runs.
#include <cstddef>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>

#include "graph/executor.h"
#include "graph/graph.h"

namespace clg::dist {

struct Job {
  int rank = 0, size = 1;              // in MPI_COMM_WORLD
  int local_rank = 0, local_size = 1;  // among the ranks of this host
  double timeout_seconds = 600;        // CLGRAPH_MPI_TIMEOUT
  bool active() const { return size > 1; }
};

// Whether this build has MPI.
bool built_with_mpi();
// Whether an MPI launcher (mpirun, mpiexec, srun) started this process.
bool launched_by_mpi();
// Starts MPI where an MPI launcher started this process, before any OpenCL
// call (the device and the CPU threads depend on the local rank). One
// process without a launcher gets the one-process job and no MPI. Throws
// where the process was launched by mpirun but the build has no MPI.
const Job& init(int* argc, char*** argv);
const Job& job();
// Ends MPI (after the communication thread); a no-op in one process.
void finalize();
// Ends every rank of the job at once with this message (MPI_Abort).
[[noreturn]] void abort_job(const std::string& message, int code = 1);

// Collectives between steps, from the training thread. Each waits for the
// communication thread's earlier work first.
void broadcast(std::vector<unsigned char>& bytes, int root = 0);  // resized on the other ranks
void allreduce_sum(std::vector<double>& values, const char* what);
// This rank is at `step`: rank 0 learns how far every rank got, which names
// the rank that fell behind when a collective times out.
void report_progress(int64_t step);

// The training run's state across the ranks (no-ops in one process).
// Rank 0's value on every rank.
nlohmann::json broadcast_json(const nlohmann::json& value);
// Rank 0's bytes of each named tensor of the store, on every rank.
void broadcast_tensors(StateStore& store, const std::vector<std::string>& names);
// Per-rank batch norm lets the ranks' running statistics (names ending in
// .running_mean / .running_var) drift apart: their mean over the ranks.
void average_running_statistics(StateStore& store, const std::vector<std::string>& names);
// Compares a checksum of the named tensors (the running statistics only
// where `running_statistics`) with rank 0's; throws naming the ranks that
// differ after `step`.
void check_replicas(StateStore& store, const std::vector<std::string>& names, bool running_statistics, int64_t step);
// CLGRAPH_TEST_FAULT=RANK:STEP:kill|hang: that rank dies (SIGKILL) or hangs
// after that step, for the tests of a job that loses a rank.
void inject_fault(int64_t step);

// Averages an executable's parameter gradients over the ranks: buckets of
// about bucket_bytes of its gradient arena, in reverse parameter order (the
// last parameters' gradients are done first in the backward pass; the first
// bucket is small, first_bucket_bytes, so that communication starts early),
// each started as soon as the last node writing into it has been enqueued
// and written back before the first node reading it (the optimizer).
class GradientReducer {
 public:
  GradientReducer(Runtime& rt, Executable& exe, const Graph& g, size_t bucket_bytes = 25u << 20,
                  size_t first_bucket_bytes = 1u << 20);
  ~GradientReducer();
  GradientReducer(const GradientReducer&) = delete;
  GradientReducer& operator=(const GradientReducer&) = delete;

  struct Times {
    double allreduce_seconds = 0;  // in MPI over the step's buckets
    double exposed_seconds = 0;    // of that, after the last bucket's gradients were done
    double hidden_seconds() const { return allreduce_seconds > exposed_seconds ? allreduce_seconds - exposed_seconds : 0; }
  };
  // Of the last step; call after reading its results.
  Times last_step() const;
  size_t buckets() const;
  size_t bytes() const;

 private:
  struct State;
  std::shared_ptr<State> s_;
};

}  // namespace clg::dist
