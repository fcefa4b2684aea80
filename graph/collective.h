#pragma once
// The reductions over the processes of a data-parallel job that ops inside
// a graph need (synchronised batch norm), without the graph library
// depending on MPI: train/distributed.cpp installs an implementation while
// a job of several processes runs; without one, a graph is one process's.
#include <vector>

namespace clg {

class Collective {
 public:
  virtual ~Collective() = default;
  // Processes in the job, and this one's rank among them.
  virtual int size() const = 0;
  virtual int rank() const = 0;
  // Sums `values` over every process, in place. Every process calls it with
  // as many values, in the same order (the same graph, the same schedule).
  virtual void allreduce_sum(std::vector<double>& values, const char* what) = 0;
};

// The job's reductions; nullptr in one process.
Collective* collective();
void set_collective(Collective* c);

// Where this process's batch sits in the job's global batch: sample n of it
// is sample n * mul + add of the global batch (DistributedSampler's
// interleaving, train/data_loader.h), {1, 0} in one process. Ops that draw
// random numbers per sample (the auto-mask's noise, dropout) hash the global
// index, so that N processes of batch b draw what one process of batch N x b
// draws.
struct SampleMap {
  int mul = 1, add = 0;
};
SampleMap sample_map();

}  // namespace clg
