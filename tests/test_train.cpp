// The training run end to end on the embedded synthetic room: the loss falls,
// a resumed run continues with exactly the losses of an uninterrupted one,
// and bad settings are refused with clear errors.
#include <cmath>
#include <filesystem>
#include <fstream>
#include <sstream>

#include "graph/ops/launch.h"
#include "graph/safetensors.h"
#include "op_test_util.h"
#include "train/trainer.h"

namespace clg::test {
namespace {
namespace fs = std::filesystem;

TrainOptions small_run(const std::string& name, bool monodepth2) {
  TrainOptions o;
  if (monodepth2) o.model = models::MonoIndoorConfig::monodepth2();
  o.model.height = 64;
  o.model.width = 96;
  o.model.batch = 2;
  o.synthetic_frames = 16;
  o.evaluate = false;
  o.progress = false;
  o.loader_workers = 1;
  o.out_dir = (fs::temp_directory_path() / ("clgraph_train_" + name + "_" + std::to_string(::getpid()))).string();
  return o;
}

TEST(Train, LossFallsOnTheSyntheticRoom) {
  TrainOptions o = small_run("falls", true);
  o.synthetic_frames = 6;  // four triplets: a few dozen steps see each many times
  o.steps = 40;
  o.lr = 3e-4;
  std::ostringstream log;
  auto r = train(runtime(), o, log);
  ASSERT_EQ(r.losses.size(), 40u) << log.str();
  EXPECT_NE(log.str().find("device memory: weights"), std::string::npos) << log.str();
  EXPECT_NE(log.str().find("workspace"), std::string::npos) << log.str();
  auto avg = [&](size_t from, size_t to) {
    double s = 0;
    for (size_t i = from; i < to; ++i) s += r.losses[i];
    return s / static_cast<double>(to - from);
  };
  // Measured here (PoCL, seed 0): mean of the first five losses 0.185, of the
  // last five 0.166 (10% lower). Networks trained from scratch start slowly;
  // the test asks for 5%.
  double first = avg(0, 5), last = avg(35, 40);
  EXPECT_LT(last, 0.95 * first) << "first " << first << ", last " << last;
  EXPECT_TRUE(fs::exists(o.out_dir + "/checkpoint.safetensors"));
  EXPECT_TRUE(fs::exists(o.out_dir + "/loss.png"));
  std::ifstream jl(o.out_dir + "/log.jsonl");
  int lines = 0;
  for (std::string line; std::getline(jl, line);) {
    auto j = nlohmann::json::parse(line);
    EXPECT_TRUE(j.contains("photometric") && j.contains("smoothness") && j.contains("lr"));
    ++lines;
  }
  EXPECT_EQ(lines, 40);
  fs::remove_all(o.out_dir);
}

TEST(Train, ResumeGivesTheSameLossesAsAnUninterruptedRun) {
  TrainOptions full = small_run("full", false);
  full.steps = 4;
  std::ostringstream log;
  auto a = train(runtime(), full, log);
  ASSERT_EQ(a.losses.size(), 4u);

  TrainOptions first = small_run("first", false);
  first.steps = 2;
  auto b = train(runtime(), first, log);
  ASSERT_EQ(b.losses.size(), 2u);
  TrainOptions second = small_run("second", false);
  second.steps = 4;
  second.resume = first.out_dir + "/checkpoint.safetensors";
  auto c = train(runtime(), second, log);
  ASSERT_EQ(c.losses.size(), 2u) << log.str();
  EXPECT_EQ(b.losses[0], a.losses[0]);
  EXPECT_EQ(b.losses[1], a.losses[1]);
  EXPECT_EQ(c.losses[0], a.losses[2]) << "the first resumed step differs";
  EXPECT_EQ(c.losses[1], a.losses[3]);
  auto meta = read_safetensors(c.checkpoint).metadata;
  EXPECT_EQ(meta.at("step"), "4");
  EXPECT_TRUE(nlohmann::json::parse(meta.at("config")).contains("model"));

  // Resuming with --steps not past the checkpoint's step says so instead of
  // training a negative number of steps.
  TrainOptions done = small_run("done", false);
  done.steps = 3;
  done.resume = second.out_dir + "/checkpoint.safetensors";
  try {
    train(runtime(), done, log);
    ADD_FAILURE() << "resumed a step-4 checkpoint with --steps 3";
  } catch (const std::exception& e) {
    for (const char* needle : {"is at step 4", "--steps 3", "nothing is left to train", "above 4"})
      EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what() << "\n  lacks: " << needle;
  }
  fs::remove_all(done.out_dir);

  // A checkpoint of another model configuration is refused by name. (The
  // setting changes no kernel: the refusal comes after the step is compiled.)
  TrainOptions other = small_run("other", false);
  other.model.random_coord_init = !other.model.random_coord_init;
  other.steps = 3;
  other.resume = second.resume;
  try {
    train(runtime(), other, log);
    ADD_FAILURE() << "resumed a checkpoint of another configuration";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("random_coord_init"), std::string::npos) << e.what();
  }
  for (const auto& d : {full.out_dir, first.out_dir, second.out_dir, other.out_dir}) fs::remove_all(d);
}

// launch_flat folds long launches into rows (PoCL compiles a kernel again for
// grids 65535 or more wide). Folding every flat launch of a MonoIndoor++
// training step into rows of one work-group must change nothing: the same
// kernels do the same arithmetic, so losses and weights agree bit for bit.
TEST(Train, FoldedFlatLaunchesGiveTheSameRun) {
  auto run = [](const std::string& name, size_t width) {
    ScopedFlatLaunchWidth folded(width);
    TrainOptions o = small_run(name, false);
    o.steps = 2;
    std::ostringstream log;
    TrainResult r = train(runtime(), o, log);
    auto st = read_safetensors(r.checkpoint);
    fs::remove_all(o.out_dir);
    return std::make_pair(r.losses, st);
  };
  auto [wide_losses, wide] = run("flat_wide", flat_launch_width());
  auto [folded_losses, folded] = run("flat_folded", 1);
  ASSERT_EQ(wide_losses.size(), 2u);
  EXPECT_EQ(folded_losses, wide_losses);
  ASSERT_EQ(folded.tensors.size(), wide.tensors.size());
  size_t compared = 0;
  for (const auto& [name, t] : wide.tensors) {
    auto it = folded.tensors.find(name);
    ASSERT_NE(it, folded.tensors.end()) << name;
    EXPECT_EQ(it->second.to_doubles(), t.to_doubles()) << name << " differs with folded launches";
    ++compared;
  }
  EXPECT_GT(compared, 100u);
}

TEST(Train, NonFiniteLossStopsAndKeepsTheLastGoodCheckpoint) {
  TrainOptions o = small_run("nan", true);
  o.synthetic_frames = 6;
  o.steps = 8;
  o.lr = 1e30;  // the first update sends the weights to about 1e30
  o.checkpoint_every = 1;
  std::ostringstream log;
  try {
    train(runtime(), o, log);
    ADD_FAILURE() << "training went on with a non-finite loss";
  } catch (const std::exception& e) {
    std::string msg = e.what();
    EXPECT_TRUE(msg.find("NaN") != std::string::npos || msg.find("infinite") != std::string::npos) << msg;
    EXPECT_NE(msg.find("last good checkpoint"), std::string::npos) << msg;
  }
  std::string ckpt = o.out_dir + "/checkpoint.safetensors";
  ASSERT_TRUE(fs::exists(ckpt));
  auto st = read_safetensors(ckpt);
  EXPECT_GE(std::stoi(st.metadata.at("step")), 1);
  for (const auto& [name, t] : st.tensors)
    for (double v : t.to_doubles()) ASSERT_TRUE(std::isfinite(v)) << name << " in the kept checkpoint is not finite";
  fs::remove_all(o.out_dir);
}

TEST(Train, BadSettingsAreRefused) {
  TrainOptions o = small_run("bad", true);
  o.model.height = 50;
  std::ostringstream log;
  EXPECT_THROW(train(runtime(), o, log), GraphError);
  o = small_run("bad2", true);
  o.data = "/nonexistent/dataset/folder";
  try {
    train(runtime(), o, log);
    ADD_FAILURE() << "a missing dataset was accepted";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("/nonexistent/dataset/folder"), std::string::npos) << e.what();
  }
  EXPECT_THROW(TrainOptions::from_json(nlohmann::json{{"lerning_rate", 1}}, TrainOptions{}), std::exception);
  EXPECT_THROW(TrainOptions::from_json(nlohmann::json{{"model", {{"no_such", 1}}}}, TrainOptions{}), std::exception);
  auto ok = TrainOptions::from_json(nlohmann::json{{"lr", 3e-4}, {"model", {{"residual_pose", false}}}}, TrainOptions{});
  EXPECT_DOUBLE_EQ(ok.lr, 3e-4);
  EXPECT_FALSE(ok.model.residual_pose);
  EXPECT_TRUE(ok.keep_intermediates);
  auto low = TrainOptions::from_json(nlohmann::json{{"keep_intermediates", false}}, TrainOptions{});
  EXPECT_FALSE(low.keep_intermediates);
  fs::remove_all(o.out_dir);
}

// The step keeps forward intermediates only where they fit the device: the
// 64x96 step (about 0.4 GB planned) fits 24 GiB, not 256 MiB.
TEST(Train, KeptIntermediatesOnlyWhereTheyFit) {
  models::MonoIndoorConfig cfg = small_run("fit", false).model;
  EXPECT_TRUE(kept_intermediates_fit(cfg, uint64_t{24} << 30));
  EXPECT_TRUE(kept_intermediates_fit(cfg, uint64_t{24} << 30, uint64_t{8} << 30));
  EXPECT_FALSE(kept_intermediates_fit(cfg, uint64_t{256} << 20));
  // Room enough in all, but not in one buffer (the activation arena).
  EXPECT_FALSE(kept_intermediates_fit(cfg, uint64_t{24} << 30, uint64_t{4} << 20));
}

}  // namespace
}  // namespace clg::test
