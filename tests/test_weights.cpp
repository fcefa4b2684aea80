// The weights users bring (train/weights_file.h, Predictor::load): a model
// configuration from the file's metadata or its tensors, depth-only weights
// for depth, the attention's relative-position tables resampled for another
// resolution, and weights-only files exported from a checkpoint. The files
// are made here from the model's own initial values.
#include <gtest/gtest.h>

#include <unistd.h>

#include <cmath>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "graph/safetensors.h"
#include "models/monoindoor.h"
#include "models/scale_regressor.h"
#include "op_test_util.h"
#include "train/predictor.h"
#include "train/weights_file.h"

namespace clg::test {
namespace {

namespace fs = std::filesystem;
using models::MonoIndoorConfig;

MonoIndoorConfig at(MonoIndoorConfig c, int64_t h, int64_t w) {
  c.height = h, c.width = w;
  return c;
}

// The model's tensors with their initial values (`values` false: shapes
// only, for the code that reads nothing else), modules limited to `keep`
// (prefixes; empty: all), and the configuration in the metadata when asked.
SafeTensors model_file(const MonoIndoorConfig& cfg, bool values, const std::vector<std::string>& keep = {},
                       bool with_config = true) {
  Graph g;
  models::make_monoindoor_nets(g, cfg);
  SafeTensors st;
  for (const auto& t : g.tensors()) {
    if (t.kind != TensorKind::Param && t.kind != TensorKind::State) continue;
    bool kept = keep.empty();
    for (const auto& k : keep) kept = kept || t.name.rfind(k, 0) == 0;
    if (!kept) continue;
    StoredTensor s;
    if (values) s = StoredTensor::from_doubles(t.init.materialise(numel(t.shape)), t.shape, DType::F32);
    s.shape = t.shape, s.dtype = "F32";
    st.tensors[t.name] = std::move(s);
  }
  if (with_config) st.metadata["config"] = nlohmann::json{{"model", cfg.to_json()}}.dump();
  return st;
}

const std::vector<std::string> kDepthModules = {"encoder.", "decoder.", "scale."};

TEST(Weights, RelativePositionTablesResampleLikeLinearInterpolation) {
  // Half-cell centres, clamped ends: PyTorch's interpolate(linear, align_corners=False).
  auto up = models::resample_relative_position_table({0, 10, 1, 11, 2, 12}, 3, 2, 5);
  std::vector<double> want = {0, 10, 0.4, 10.4, 1, 11, 1.6, 11.6, 2, 12};
  ASSERT_EQ(up.size(), want.size());
  for (size_t i = 0; i < want.size(); ++i) EXPECT_NEAR(up[i], want[i], 1e-12) << i;
  auto down = models::resample_relative_position_table({0, 1, 2, 3, 4}, 5, 1, 3);
  ASSERT_EQ(down.size(), 3u);
  EXPECT_NEAR(down[0], 1.0 / 3, 1e-12);
  EXPECT_NEAR(down[1], 2.0, 1e-12);  // offset 0 stays offset 0
  EXPECT_NEAR(down[2], 11.0 / 3, 1e-12);
  EXPECT_EQ(models::resample_relative_position_table({5, 6, 7}, 3, 1, 3), (std::vector<double>{5, 6, 7}));
  EXPECT_THROW(models::resample_relative_position_table({1, 2}, 3, 1, 5), GraphError);
  EXPECT_TRUE(models::is_relative_position_table("scale.attention.rel_h"));
  EXPECT_FALSE(models::is_relative_position_table("scale.attention.query.weight"));
}

TEST(Weights, ConfigurationFromMetadataOrTensors) {
  MonoIndoorConfig full = at(MonoIndoorConfig{}, 64, 96);
  auto f = model_file(full, false);
  ASSERT_TRUE(stored_config(f, "f").has_value());
  EXPECT_EQ(stored_config(f, "f")->to_json(), full.to_json());
  f.metadata["config"] = full.to_json().dump();  // the model's keys without "model"
  EXPECT_EQ(stored_config(f, "f")->to_json(), full.to_json());
  f.metadata["config"] = "{\"model\": {\"heigth\": 64}}";
  try {
    stored_config(f, "ckpt.safetensors");
    ADD_FAILURE() << "a misspelt key was taken";
  } catch (const std::exception& e) {
    EXPECT_NE(std::string(e.what()).find("ckpt.safetensors"), std::string::npos) << e.what();
    EXPECT_NE(std::string(e.what()).find("heigth"), std::string::npos) << e.what();
  }
  f.metadata.erase("config");
  EXPECT_FALSE(stored_config(f, "f").has_value());
  // Without metadata the tensors tell the modules and the training size.
  MonoIndoorConfig c = config_from_tensors(f);
  EXPECT_TRUE(c.depth_factorization && c.scale.attention && c.scale.probabilistic && c.coord_encoding && c.residual_pose);
  EXPECT_EQ(c.scale.bins, full.scale.bins);
  EXPECT_EQ(c.height, 64);
  EXPECT_EQ(c.width, 96);
  // Monodepth2's depth files: no scale network; the size encoder.pth recorded.
  auto md2 = model_file(MonoIndoorConfig::monodepth2(), false, {"encoder.", "decoder."}, false);
  md2.metadata = {{"monodepth2_height", "192"}, {"monodepth2_width", "640"}};
  c = config_from_tensors(md2);
  EXPECT_FALSE(c.depth_factorization || c.scale.attention || c.coord_encoding || c.residual_pose);
  EXPECT_EQ(c.height, 192);
  EXPECT_EQ(c.width, 640);
  c.validate();
}

// A checkpoint's shape: the model, the optimizer's state and the training
// options (model nested) in the metadata.
SafeTensors checkpoint_of(const MonoIndoorConfig& cfg) {
  SafeTensors ck = model_file(cfg, true);
  for (const char* p : {"encoder.conv1.weight", "decoder.0.conv.conv.bias"}) {
    const auto& t = ck.tensors.at(p);
    ck.tensors[std::string("optimizer.") + p + ".exp_avg"] = t;
    ck.tensors[std::string("optimizer.") + p + ".exp_avg_sq"] = t;
  }
  ck.tensors["optimizer.hyper"] = StoredTensor::from_doubles({1e-4, 0.9, 0.999, 1e-8}, {4}, DType::F32);
  ck.metadata = {{"format", "clgraph-checkpoint-1"},
                 {"step", "123"},
                 {"epoch", "4"},
                 {"batch", "0"},
                 {"config", nlohmann::json{{"model", cfg.to_json()}, {"lr", 1e-4}}.dump()}};
  return ck;
}

TEST(Weights, ExportKeepsParametersAndStatisticsOnly) {
  MonoIndoorConfig cfg = at(MonoIndoorConfig::monodepth2(), 64, 96);
  SafeTensors ck = checkpoint_of(cfg);
  fs::path dir = fs::temp_directory_path() / ("clgraph_weights_" + std::to_string(::getpid()));
  fs::create_directories(dir);
  std::string ck_path = (dir / "checkpoint.safetensors").string(), out = (dir / "weights.safetensors").string();
  write_safetensors(ck_path, ck);
  export_inference_weights(ck_path, out);
  SafeTensors w = read_safetensors(out);
  auto want = inference_tensors(cfg);
  EXPECT_EQ(w.tensors.size(), want.size());
  for (const auto& [name, shape] : want) {
    ASSERT_TRUE(w.tensors.count(name)) << name;
    EXPECT_EQ(w.tensors.at(name).shape, shape) << name;
    EXPECT_EQ(w.tensors.at(name).data, ck.tensors.at(name).data) << name;
  }
  for (const auto& [name, t] : w.tensors) EXPECT_NE(name.rfind("optimizer.", 0), 0u) << name;
  EXPECT_TRUE(w.tensors.count("encoder.bn1.running_var"));
  EXPECT_EQ(w.metadata.at("format"), kWeightsFormat);
  EXPECT_EQ(w.metadata.at("step"), "123");
  EXPECT_EQ(stored_config(w, out)->to_json(), cfg.to_json());
  EXPECT_LT(fs::file_size(out), fs::file_size(ck_path));
  // An export is itself exportable (the same file again).
  std::string again = (dir / "again.safetensors").string();
  export_inference_weights(out, again);
  EXPECT_EQ(read_safetensors(again).tensors.size(), want.size());

  auto fails_with = [&](const SafeTensors& bad, const std::string& what) {
    std::string p = (dir / "bad.safetensors").string();
    write_safetensors(p, bad);
    try {
      export_inference_weights(p, (dir / "bad_out.safetensors").string());
      ADD_FAILURE() << "exported: " << what;
    } catch (const std::exception& e) {
      EXPECT_NE(std::string(e.what()).find(p), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find(what), std::string::npos) << e.what();
    }
    EXPECT_FALSE(fs::exists(dir / "bad_out.safetensors"));
  };
  SafeTensors no_config = ck;
  no_config.metadata.erase("config");
  fails_with(no_config, "stores no model configuration");
  SafeTensors lacking = ck;
  lacking.tensors.erase("decoder.3.conv.conv.weight");
  fails_with(lacking, "'decoder.3.conv.conv.weight'");
  SafeTensors reshaped = ck;
  reshaped.tensors["encoder.bn1.bias"] = StoredTensor::from_doubles(std::vector<double>(3, 0.0), {3}, DType::F32);
  fails_with(reshaped, "'encoder.bn1.bias' has shape [3]");
  EXPECT_THROW(export_inference_weights(ck_path, ck_path), std::exception);
  EXPECT_EQ(read_safetensors(ck_path).tensors.size(), ck.tensors.size()) << "the checkpoint was overwritten";
  fs::remove_all(dir);
}

std::string error_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const std::exception& e) {
    return e.what();
  }
  return "";
}

TEST(Weights, DepthNeedsOnlyTheDepthNetwork) {
  MonoIndoorConfig cfg = at(MonoIndoorConfig::monodepth2(), 64, 96);
  SafeTensors depth_only = model_file(cfg, true, {"encoder.", "decoder."});
  StateStore store(runtime());
  Predictor model(runtime(), store, cfg);
  for (const auto& n : model.depth_tensors())
    EXPECT_TRUE(n.rfind("encoder.", 0) == 0 || n.rfind("decoder.", 0) == 0) << n;
  EXPECT_FALSE(model.load(depth_only, "depth.safetensors", /*pose=*/true)) << "no pose network to load";
  EXPECT_FALSE(store.has("pose.net.0.bias")) << "depth alone built the pose network";
  auto pred = model.depth(cv::Mat(48, 80, CV_8UC3, cv::Scalar(90, 120, 200)));
  EXPECT_EQ(pred.depth.rows, 64);
  EXPECT_TRUE(cv::checkRange(pred.depth, true, nullptr, 1e-6, 1e6));
  // The stored values, not the initial ones, are what the store holds.
  EXPECT_EQ(store.read("decoder.10.conv.bias"), depth_only.tensors.at("decoder.10.conv.bias").to_doubles());

  SafeTensors lacking = depth_only;
  lacking.tensors.erase("decoder.10.conv.weight");
  std::string e = error_of([&] { model.load(lacking, "lacking.safetensors", false); });
  EXPECT_NE(e.find("lacking.safetensors: lacks 1 of the"), std::string::npos) << e;
  EXPECT_NE(e.find("'decoder.10.conv.weight'"), std::string::npos) << e;
  // Half a pose network is an error, not a depth-only file.
  SafeTensors half = model_file(cfg, true, {"encoder.", "decoder.", "pose."});
  e = error_of([&] { model.load(half, "half.safetensors", true); });
  EXPECT_NE(e.find("tensors the pose network reads, e.g. 'pose_encoder."), std::string::npos) << e;
  // All of it: loaded, and relative_pose runs.
  SafeTensors all = model_file(cfg, true);
  EXPECT_TRUE(model.load(all, "all.safetensors", true));
  EXPECT_EQ(store.read("pose.net.3.bias"), all.tensors.at("pose.net.3.bias").to_doubles());
  cv::Mat a(48, 80, CV_8UC3, cv::Scalar(90, 120, 200)), b(48, 80, CV_8UC3, cv::Scalar(80, 130, 190));
  Eigen::Matrix3d K;
  K << 60, 0, 40, 0, 60, 24, 0, 0, 1;
  EXPECT_TRUE(model.relative_pose(a, b, K).allFinite());
}

TEST(Weights, AttentionTablesFollowTheResolution) {
  MonoIndoorConfig trained = at(MonoIndoorConfig{}, 64, 96);
  SafeTensors file = model_file(trained, true, kDepthModules);
  MonoIndoorConfig run = at(trained, 128, 160);
  StateStore store(runtime());
  Predictor model(runtime(), store, run);
  std::vector<std::string> notes;
  EXPECT_FALSE(model.load(file, "w", false, &notes));
  ASSERT_EQ(notes.size(), 2u);
  EXPECT_EQ(notes[0], "scale.attention.rel_h [3,64] -> [7,64]");
  EXPECT_EQ(notes[1], "scale.attention.rel_w [5,64] -> [9,64]");
  auto table = file.tensors.at("scale.attention.rel_h").to_doubles();
  auto want = models::resample_relative_position_table(table, 3, 64, 7);
  auto got = store.read("scale.attention.rel_h");
  ASSERT_EQ(got.size(), want.size());
  for (size_t i = 0; i < got.size(); ++i) ASSERT_NEAR(got[i], want[i], 1e-6) << i;
  auto pred = model.depth(cv::Mat(120, 160, CV_8UC3, cv::Scalar(60, 140, 30)));
  EXPECT_EQ(pred.depth.rows, 128);
  EXPECT_TRUE(cv::checkRange(pred.depth, true, nullptr, 1e-6, 1e6));
  // Any other tensor of another shape is still refused, naming both shapes.
  file.tensors["scale.fc.6.weight"] = StoredTensor::from_doubles(std::vector<double>(5 * 1024, 0.0), {5, 1024}, DType::F32);
  std::string e = error_of([&] { model.load(file, "w2", false); });
  EXPECT_NE(e.find("w2: tensor 'scale.fc.6.weight' has shape [5,1024] but the model expects [11,1024]"),
            std::string::npos)
      << e;
}

// From a live store (a training run's): the same tensors as an export.
TEST(Weights, SaveInferenceWeightsFromAStore) {
  MonoIndoorConfig cfg = at(MonoIndoorConfig::monodepth2(), 64, 96);
  Graph g;
  models::make_monoindoor_nets(g, cfg);
  std::vector<Tensor> persistent;
  for (const auto& t : g.tensors())
    if (t.kind == TensorKind::Param || t.kind == TensorKind::State) persistent.push_back(g.find(t.name));
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {persistent});
  std::string out = (fs::temp_directory_path() / ("clgraph_store_weights_" + std::to_string(::getpid()))).string();
  save_inference_weights(out, store, cfg, {{"step", "7"}});
  SafeTensors w = read_safetensors(out);
  fs::remove(out);
  auto want = inference_tensors(cfg);
  EXPECT_EQ(w.tensors.size(), want.size());
  EXPECT_EQ(w.tensors.at("decoder.13.conv.bias").to_doubles(), store.read("decoder.13.conv.bias"));
  EXPECT_EQ(w.metadata.at("step"), "7");
  EXPECT_EQ(w.metadata.at("format"), kWeightsFormat);
  EXPECT_EQ(stored_config(w, out)->to_json(), cfg.to_json());
  // A store without the whole model (a predictor's) is refused by name.
  StateStore partial(runtime());
  Predictor model(runtime(), partial, cfg);
  std::string e = error_of([&] { save_inference_weights(out, partial, cfg); });
  EXPECT_NE(e.find("the state store has no '"), std::string::npos) << e;
  EXPECT_FALSE(fs::exists(out));
}

}  // namespace
}  // namespace clg::test
