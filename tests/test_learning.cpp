// Learning, not only running: a short self-supervised run on the embedded
// room scores better on frames it never trained on (a second walk through
// the room) than before training and than a constant depth, and its loss
// falls. The main job (scripts/main_job.sh) is the long version of this.
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <numeric>
#include <sstream>

#include "op_test_util.h"
#include "train/trainer.h"

namespace clg::test {
namespace {
namespace fs = std::filesystem;

double abs_rel(const nlohmann::json& report) { return report.at("depth").at("abs_rel").get<double>(); }

double mean(const std::vector<double>& v, size_t from, size_t to) {
  return std::accumulate(v.begin() + static_cast<std::ptrdiff_t>(from), v.begin() + static_cast<std::ptrdiff_t>(to),
                         0.0) /
         static_cast<double>(to - from);
}

// A Monodepth2 run at 64x96 on the embedded room, scored on its held-out walk.
TrainOptions room_run(const std::string& name, int64_t batch, int frames, int val_frames, int eval_frames) {
  TrainOptions o;
  o.model = models::MonoIndoorConfig::monodepth2();
  o.model.height = 64;
  o.model.width = 96;
  o.model.batch = batch;
  o.synthetic_frames = frames;
  o.synthetic_val_frames = val_frames;
  o.eval_frames = eval_frames;
  o.progress = false;
  o.loader_workers = 1;
  o.out_dir = (fs::temp_directory_path() / ("clgraph_learning_" + name + std::to_string(::getpid()))).string();
  return o;
}

TEST(Learning, HeldOutDepthImprovesOnTheEmbeddedRoom) {
  TrainOptions o = room_run("improves", 4, 120, 12, 6);
  o.frame_stride = 2;
  o.steps = 60;
  o.lr = 5e-4;
  o.warmup_steps = 20;
  std::ostringstream log;
  const TrainResult r = train(runtime(), o, log);
  ASSERT_EQ(r.losses.size(), 60u) << log.str();
  const double before = abs_rel(r.before), after = abs_rel(r.after), constant = abs_rel(r.baseline);
  std::printf("[learning] held-out abs_rel: constant depth %.4f, before %.4f, after %.4f; loss %.4f -> %.4f\n",
              constant, before, after, mean(r.losses, 0, 10), mean(r.losses, 50, 60));
  EXPECT_NE(r.eval_frames.find("held-out"), std::string::npos) << r.eval_frames;
  EXPECT_LT(after, 0.95 * before) << log.str();
  EXPECT_LT(after, 0.95 * constant) << log.str();
  EXPECT_LT(mean(r.losses, 50, 60), 0.95 * mean(r.losses, 0, 10));
  EXPECT_TRUE(r.warnings.empty()) << r.warnings.front();
  // The run leaves what a user looks at: the picture, the curves, the
  // validation scores in the log, and weights that infer can read.
  for (const char* f : {"depth.png", "loss.png", "checkpoint.safetensors", "weights.safetensors"})
    EXPECT_TRUE(fs::exists(o.out_dir + "/" + f)) << f;
  std::ifstream jl(o.out_dir + "/log.jsonl");
  bool scored = false;
  for (std::string line; std::getline(jl, line);) scored |= nlohmann::json::parse(line).contains("val_abs_rel");
  EXPECT_TRUE(scored) << "log.jsonl has no held-out score";
  fs::remove_all(o.out_dir);
}

// --init starts a fresh run from another run's weights: its "before"
// scores are the other run's "after" scores, bit for bit, although its
// own seed would have initialised other weights.
TEST(Learning, InitStartsFromTheGivenWeights) {
  auto small = [](const std::string& name, uint64_t seed) {
    TrainOptions o = room_run("init_" + name, 2, 8, 4, 2);
    o.steps = 2;
    o.seed = seed;
    o.model.seed = seed;
    return o;
  };
  std::ostringstream log;
  TrainOptions a = small("a", 0);
  const TrainResult ra = train(runtime(), a, log);
  TrainOptions b = small("b", 7);
  b.seed = 0;  // the same data and held-out walk, other initial weights
  b.init = a.out_dir + "/weights.safetensors";
  std::ostringstream b_log;
  const TrainResult rb = train(runtime(), b, b_log);
  EXPECT_EQ(abs_rel(rb.before), abs_rel(ra.after)) << b_log.str();
  // A run's weights file holds every tensor of the model (the optimizer's
  // state, which starts afresh, is not counted as one).
  const std::string text = b_log.str();
  const size_t at = text.find("initialised ");
  ASSERT_NE(at, std::string::npos) << text;
  unsigned loaded = 0, of = 0;
  ASSERT_EQ(std::sscanf(text.c_str() + at, "initialised %u of the model's %u tensors", &loaded, &of), 2) << text;
  EXPECT_EQ(loaded, of) << text;
  EXPECT_EQ(text.find("the rest keep their random initialisation"), std::string::npos) << text;
  TrainOptions c = small("c", 7);
  c.seed = 0;
  c.steps = 1;
  const TrainResult rc = train(runtime(), c, log);
  EXPECT_NE(abs_rel(rc.before), abs_rel(ra.after)) << "the seed does not change the initial weights";
  c.init = "/nonexistent/weights.safetensors";
  EXPECT_THROW(train(runtime(), c, log), std::exception);
  for (const auto& d : {a.out_dir, b.out_dir, c.out_dir}) fs::remove_all(d);
}

TEST(Learning, ValidationSplitsAreCheckedAndCut) {
  std::vector<data::Sequence> seqs(1);
  seqs[0].name = "walk";
  seqs[0].frames.resize(20);
  std::vector<data::Sequence> val;
  auto train_part = split_validation(seqs, "last:5", &val);
  ASSERT_EQ(val.size(), 1u);
  EXPECT_EQ(train_part[0].size(), 15u);
  EXPECT_EQ(val[0].size(), 5u);
  train_part = split_validation(seqs, "0.25", &val);
  EXPECT_EQ(train_part[0].size(), 15u);
  EXPECT_EQ(val[0].size(), 5u);
  train_part = split_validation(seqs, "none", &val);
  EXPECT_TRUE(val.empty());
  EXPECT_EQ(train_part[0].size(), 20u);
  // One count per sequence, in order (two datasets of different lengths).
  std::vector<data::Sequence> two(2);
  two[0].name = "office", two[1].name = "kitchen";
  two[0].frames.resize(20), two[1].frames.resize(50);
  auto both = split_validation(two, "last:4,10", &val);
  ASSERT_EQ(val.size(), 2u);
  EXPECT_EQ(both[0].size(), 16u);
  EXPECT_EQ(val[0].size(), 4u);
  EXPECT_EQ(both[1].size(), 40u);
  EXPECT_EQ(val[1].size(), 10u);
  try {
    split_validation(two, "last:4,10,3", &val);
    ADD_FAILURE() << "accepted three counts for two sequences";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("3 counts for 2 sequence(s) (office, kitchen)"), std::string::npos) << e.what();
  }
  for (const char* bad : {"last:0", "last:x", "1.5", "0", "-0.2", "half", "last:18", "last:4,", "last:4,0", "last:,4",
                          "last:3,3"}) {
    try {
      split_validation(seqs, bad, &val);
      ADD_FAILURE() << "accepted --val-split " << bad;
    } catch (const std::exception& e) {
      EXPECT_NE(std::string(e.what()).find("--val-split"), std::string::npos) << e.what();
    }
  }
}

TEST(Learning, WarmUpRaisesTheRateLinearlyThenTheEpochDropApplies) {
  TrainOptions o;
  o.lr = 1e-3;
  o.warmup_steps = 10;
  o.lr_drop_epoch = 2;
  o.lr_gamma = 0.1;
  EXPECT_DOUBLE_EQ(learning_rate(o, 1, 0, 100), 1e-4);
  EXPECT_DOUBLE_EQ(learning_rate(o, 5, 0, 100), 5e-4);
  EXPECT_DOUBLE_EQ(learning_rate(o, 10, 0, 100), 1e-3);
  EXPECT_DOUBLE_EQ(learning_rate(o, 50, 1, 100), 1e-3);
  EXPECT_DOUBLE_EQ(learning_rate(o, 50, 2, 100), 1e-4);
  o.cosine_decay = true;
  EXPECT_DOUBLE_EQ(learning_rate(o, 10, 0, 110), 1e-3);
  EXPECT_NEAR(learning_rate(o, 60, 0, 110), 1e-3 * (0.05 + 0.95 * 0.5), 1e-12);
  EXPECT_NEAR(learning_rate(o, 110, 0, 110), 1e-3 * 0.05, 1e-12);
  o.warmup_steps = 0;
  o.cosine_decay = false;
  EXPECT_DOUBLE_EQ(learning_rate(o, 1, 0, 100), 1e-3);
}

TEST(Learning, PoseOnlyStepsHoldTheDepthNetworksStillThenRaiseTheirRate) {
  TrainOptions o;
  o.pose_only_steps = 100;
  o.warmup_steps = 10;
  EXPECT_EQ(depth_learning_rate(o, 1, 3e-4), 0.0);
  EXPECT_EQ(depth_learning_rate(o, 100, 3e-4), 0.0);
  EXPECT_DOUBLE_EQ(depth_learning_rate(o, 101, 3e-4), 3e-5);
  EXPECT_DOUBLE_EQ(depth_learning_rate(o, 105, 3e-4), 1.5e-4);
  EXPECT_DOUBLE_EQ(depth_learning_rate(o, 110, 3e-4), 3e-4);
  EXPECT_DOUBLE_EQ(depth_learning_rate(o, 500, 2e-4), 2e-4);
  o.warmup_steps = 0;
  EXPECT_DOUBLE_EQ(depth_learning_rate(o, 101, 3e-4), 3e-4);
  // The group's prefixes name exactly the depth path's parameters of the
  // full model: everything else is a pose network's.
  Graph g;
  models::MonoIndoorConfig cfg;
  cfg.height = 64;
  cfg.width = 96;
  cfg.batch = 1;
  models::make_monoindoor_nets(g, cfg);
  size_t depth = 0, pose = 0;
  for (const Tensor& p : g.params()) {
    const std::string& n = p.name();
    bool in_depth = false;
    for (const auto& prefix : models::depth_parameter_prefixes()) in_depth |= n.rfind(prefix, 0) == 0;
    depth += in_depth;
    pose += !in_depth;
    EXPECT_EQ(!in_depth, n.rfind("pose", 0) == 0) << n;
  }
  EXPECT_GT(depth, 100u);
  EXPECT_GT(pose, 50u);
}

}  // namespace
}  // namespace clg::test
