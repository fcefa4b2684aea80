// Data-parallel training over MPI (docs/distributed.md): the sampler's
// shares, and whole jobs under `mpirun -np 2 --oversubscribe
// --allow-run-as-root`: 2 ranks x batch 1 with --sync-bn end with the
// weights of 1 process x batch 2, every rank holds the same weights after
// every step, and a rank that dies or hangs ends the job with an error
// naming it.
#include <gtest/gtest.h>
#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <string>

#include "op_test_util.h"
#include "graph/safetensors.h"
#include "train/data_loader.h"
#include "train/synthetic_scene.h"

namespace {
namespace fs = std::filesystem;

std::string binary() { return clg::test::clgraph_binary(); }

using Result = clg::test::CommandResult;

Result run_cmd(const std::string& command) { return clg::test::run_command(command); }

}  // namespace


// N ranks of batch b take, batch for batch, the samples of one process of
// batch N x b, with the same augmentation: positions r, r + N, ... of the
// epoch's order, each seeded by its position.
TEST(DistributedSampler, RanksTogetherSeeWhatOneProcessSees) {
  clg::data::SyntheticOptions so;
  so.frames = 13;
  so.height = 32;
  so.width = 32;
  auto ds = std::make_shared<clg::data::TripletDataset>(
      std::vector<clg::data::Sequence>{clg::data::make_synthetic_sequence(so)}, [] {
        clg::data::SampleOptions o;
        o.height = 32;
        o.width = 32;
        o.num_scales = 1;
        return o;
      }());
  ASSERT_EQ(ds->size(), 11u);
  clg::data::LoaderOptions one;
  one.batch_size = 2;
  one.workers = 0;
  one.seed = 5;
  clg::data::DataLoader single(ds, one);
  std::vector<std::unique_ptr<clg::data::DataLoader>> ranks;
  for (int r = 0; r < 2; ++r) {
    clg::data::LoaderOptions lo = one;
    lo.batch_size = 1;
    lo.rank = r;
    lo.world = 2;
    ranks.push_back(std::make_unique<clg::data::DataLoader>(ds, lo));
  }
  // 11 samples: shares of 6 (the last padded with the first position).
  EXPECT_EQ(ranks[0]->share(), 6u);
  EXPECT_EQ(ranks[0]->batches_per_epoch(), 6u);
  EXPECT_EQ(single.batches_per_epoch(), 5u);
  for (int epoch = 0; epoch < 2; ++epoch) {
    single.start_epoch(epoch);
    for (auto& r : ranks) r->start_epoch(epoch);
    const auto order = single.epoch_order(epoch);
    for (size_t b = 0; b < 6; ++b) {
      auto b0 = ranks[0]->next(), b1 = ranks[1]->next();
      ASSERT_TRUE(b0 && b1);
      EXPECT_EQ(b0->indices[0], order[2 * b]);
      EXPECT_EQ(b1->indices[0], order[(2 * b + 1) % order.size()]);
      if (b == 5) continue;  // past the one process's last whole batch
      auto s = single.next();
      ASSERT_TRUE(s);
      ASSERT_EQ(s->indices.size(), 2u);
      EXPECT_EQ(s->indices[0], b0->indices[0]);
      EXPECT_EQ(s->indices[1], b1->indices[0]);
      EXPECT_EQ(s->flipped[0], b0->flipped[0]);
      EXPECT_EQ(s->flipped[1], b1->flipped[0]);
      const auto& all = s->color_aug.at({0, 0});
      const auto& r0 = b0->color_aug.at({0, 0});
      const auto& r1 = b1->color_aug.at({0, 0});
      ASSERT_EQ(all.size(), r0.size() + r1.size());
      EXPECT_TRUE(std::equal(r0.begin(), r0.end(), all.begin())) << "epoch " << epoch << " batch " << b;
      EXPECT_TRUE(std::equal(r1.begin(), r1.end(), all.begin() + static_cast<std::ptrdiff_t>(r0.size())))
          << "epoch " << epoch << " batch " << b;
    }
    EXPECT_FALSE(ranks[0]->next());
    EXPECT_FALSE(single.next());
  }
}

#ifdef CLGRAPH_HAVE_MPI

namespace {

std::string tmp_dir(const std::string& name) {
  return (fs::temp_directory_path() / ("clgraph_dist_" + name + "_" + std::to_string(::getpid()))).string();
}

// The Monodepth2 configuration at a small size, a few steps.
std::string small_run(int batch, int steps, const std::string& out) {
  return "train --monodepth2 --height 64 --width 96 --synthetic-frames 16 --no-eval --workers 1 --batch " +
         std::to_string(batch) + " --steps " + std::to_string(steps) + " --out " + out;
}

// mpirun of 2 ranks on this machine (as root, as CI runs); env: VAR=value
// pairs passed to the ranks.
Result mpirun2(const std::string& args, const std::vector<std::string>& env = {}) {
  std::string cmd = "timeout 300 mpirun -np 2 --oversubscribe --allow-run-as-root";
  for (const std::string& e : env) cmd += " -x " + e;
  return run_cmd(cmd + " " + binary() + " " + args);
}

bool have_mpirun() { return run_cmd("command -v mpirun").code == 0; }

#define SKIP_WITHOUT_MPI()                                                                      \
  do {                                                                                          \
    if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";                   \
    if (!have_mpirun()) GTEST_SKIP() << "no mpirun (scripts/setup.sh installs openmpi-bin)"; \
  } while (0)

}  // namespace

// The acceptance test of data-parallel training: 2 ranks x batch 1 with
// synchronised batch norm are one process of batch 2, to float rounding
// (the sums run in another order), and every rank holds the same weights
// and optimizer state after every step.
TEST(Distributed, TwoRanksWithSyncBnMatchOneProcessOfTheGlobalBatch) {
  SKIP_WITHOUT_MPI();
  const int steps = 3;
  const std::string one = tmp_dir("one"), two = tmp_dir("two");
  Result a = run_cmd(binary() + " " + small_run(2, steps, one));
  ASSERT_EQ(a.code, 0) << a.out;
  Result b = mpirun2(small_run(1, steps, two) + " --sync-bn --check-replicas");
  ASSERT_EQ(b.code, 0) << b.out;
  EXPECT_NE(b.out.find("data-parallel over 2 ranks: global batch 2"), std::string::npos) << b.out;
  EXPECT_NE(b.out.find("identical on all 2 ranks after each of " + std::to_string(steps) + " steps"), std::string::npos)
      << b.out;
  const auto wa = clg::read_safetensors(one + "/checkpoint.safetensors");
  const auto wb = clg::read_safetensors(two + "/checkpoint.safetensors");
  ASSERT_EQ(wa.tensors.size(), wb.tensors.size());
  // Adam's first step moves every weight by lr (1e-4) whatever the size of
  // its gradient, so where a gradient is as small as its rounding the two
  // runs move it either way (after one step, 5 values in 10^5), and later
  // steps spread that a little: measured after 3 steps, 2% of the weights
  // differ by more than 1e-5, by at most 3.2e-4 (of 2 lr per step at most);
  // the running means of the deepest layers (6 values per channel at 2x3
  // pixels) by up to 1.9% of (0.01 + their size).
  const double lr = 1e-4;
  double worst_param = 0, worst_stat = 0;
  size_t count = 0, apart = 0;
  std::string worst_param_name, worst_stat_name;
  for (const auto& [name, ta] : wa.tensors) {
    ASSERT_TRUE(wb.tensors.count(name)) << name;
    if (name.rfind("optimizer.", 0) == 0) continue;
    const bool stat = name.find(".running_") != std::string::npos;
    const auto& tb = wb.tensors.at(name);
    ASSERT_EQ(ta.dtype, "F32") << name;
    ASSERT_EQ(ta.data.size(), tb.data.size()) << name;
    const float* pa = reinterpret_cast<const float*>(ta.data.data());
    const float* pb = reinterpret_cast<const float*>(tb.data.data());
    for (size_t i = 0; i < ta.data.size() / 4; ++i) {
      const double d = std::fabs(static_cast<double>(pa[i]) - pb[i]);
      if (stat) {
        const double rel = d / (1e-2 + std::fabs(static_cast<double>(pa[i])));
        if (rel > worst_stat) worst_stat = rel, worst_stat_name = name;
        continue;
      }
      ++count;
      apart += d > 1e-5;
      if (d > worst_param) worst_param = d, worst_param_name = name;
    }
  }
  ASSERT_GT(count, 1000000u);
  std::cout << "after " << steps << " steps: " << apart << " of " << count << " weights differ by more than 1e-5, "
            << "at most " << worst_param << " (" << worst_param_name << "); running statistics by at most "
            << worst_stat << " (" << worst_stat_name << ")\n";
  EXPECT_LE(worst_param, 2 * lr * steps) << worst_param_name;
  EXPECT_LT(static_cast<double>(apart) / static_cast<double>(count), 0.1);
  EXPECT_LT(worst_stat, 0.05) << worst_stat_name;
  // The step losses of the job are the one process's.
  auto losses = [](const std::string& dir) {
    std::vector<double> v;
    std::ifstream f(dir + "/log.jsonl");
    for (std::string line; std::getline(f, line);) {
      auto j = nlohmann::json::parse(line);
      if (j.contains("loss")) v.push_back(j["loss"].get<double>());
    }
    return v;
  };
  const auto la = losses(one), lb = losses(two);
  ASSERT_EQ(la.size(), static_cast<size_t>(steps));
  ASSERT_EQ(lb.size(), static_cast<size_t>(steps));
  for (int i = 0; i < steps; ++i) EXPECT_NEAR(la[i], lb[i], 1e-4 * la[i]) << "step " << i + 1;
  // The job's log times the gradient allreduce.
  std::ifstream f(two + "/log.jsonl");
  std::string first;
  std::getline(f, first);
  auto rec = nlohmann::json::parse(first);
  EXPECT_TRUE(rec.contains("allreduce_s") && rec.contains("allreduce_hidden_s")) << first;
  fs::remove_all(one);
  fs::remove_all(two);
}

// Per-rank batch norm: the ranks see other batches and keep their own
// running statistics, yet every rank's weights and optimizer state stay
// identical step after step; a checkpoint averages the running statistics.
TEST(Distributed, EveryRankHoldsTheSameWeightsAfterEveryStep) {
  SKIP_WITHOUT_MPI();
  const std::string dir = tmp_dir("replicas");
  Result r = mpirun2(small_run(1, 3, dir) + " --check-replicas --checkpoint-every 2");
  ASSERT_EQ(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("identical on all 2 ranks after each of 3 steps"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("per-rank batch norm"), std::string::npos) << r.out;
  // Rank 0 alone writes: one report, one log of 3 steps.
  EXPECT_EQ(r.out.find("configuration:"), r.out.rfind("configuration:")) << r.out;
  std::ifstream f(dir + "/log.jsonl");
  int lines = 0;
  for (std::string line; std::getline(f, line);) ++lines;
  EXPECT_EQ(lines, 3);
  EXPECT_TRUE(fs::exists(dir + "/checkpoint.safetensors"));
  // A job of one rank resumes the two ranks' checkpoint.
  const std::string more = tmp_dir("resumed");
  Result c = run_cmd(binary() + " " + small_run(1, 4, more) + " --resume " + dir + "/checkpoint.safetensors");
  ASSERT_EQ(c.code, 0) << c.out;
  EXPECT_NE(c.out.find("written by a job of 2 rank(s); this one has 1"), std::string::npos) << c.out;
  EXPECT_NE(c.out.find("at step 4"), std::string::npos) << c.out;
  fs::remove_all(dir);
  fs::remove_all(more);
}

TEST(Distributed, AKilledRankEndsTheJobWithAnErrorNamingIt) {
  SKIP_WITHOUT_MPI();
  const std::string dir = tmp_dir("killed");
  Result r = mpirun2(small_run(1, 6, dir), {"CLGRAPH_TEST_FAULT=1:2:kill"});
  EXPECT_NE(r.code, 0) << r.out;
  EXPECT_NE(r.code, 124) << "the job hung until timeout(1) ended it:\n" << r.out;
  EXPECT_NE(r.out.find("rank 1"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("Killed"), std::string::npos) << r.out;
  fs::remove_all(dir);
}

TEST(Distributed, AHungRankEndsTheJobWithinTheTimeout) {
  SKIP_WITHOUT_MPI();
  const std::string dir = tmp_dir("hung");
  Result r = mpirun2(small_run(1, 6, dir), {"CLGRAPH_TEST_FAULT=1:2:hang", "CLGRAPH_MPI_TIMEOUT=10"});
  EXPECT_NE(r.code, 0) << r.out;
  EXPECT_NE(r.out.find("no answer from the other ranks within 10 s"), std::string::npos) << r.out;
  EXPECT_NE(r.out.find("rank 1 did not reach it"), std::string::npos) << r.out;
  fs::remove_all(dir);
}

#else

// A build without MPI that an MPI launcher starts as one of several ranks
// says so instead of training N separate models.
TEST(Distributed, ABuildWithoutMpiRefusesToRunAsOneOfSeveralRanks) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  Result r = run_cmd("env OMPI_COMM_WORLD_SIZE=2 OMPI_COMM_WORLD_RANK=0 " + binary() +
                     " train --monodepth2 --height 64 --width 96 --steps 1 --no-eval");
  EXPECT_EQ(r.code, 1) << r.out;
  EXPECT_NE(r.out.find("built without MPI"), std::string::npos) << r.out;
}

#endif
