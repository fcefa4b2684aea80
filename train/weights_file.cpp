#include "train/weights_file.h"

#include <filesystem>
#include <nlohmann/json.hpp>

#include "runtime/cl_error.h"

namespace clg {

std::optional<models::MonoIndoorConfig> stored_config(const SafeTensors& file, const std::string& path) {
  auto it = file.metadata.find("config");
  if (it == file.metadata.end()) return std::nullopt;
  try {
    auto j = nlohmann::json::parse(it->second);
    return models::MonoIndoorConfig::from_json(j.contains("model") ? j["model"] : j);
  } catch (const std::exception& e) {
    throw Error(path + ": the model configuration in its metadata is unusable: " + e.what());
  }
}

namespace {

const StoredTensor* tensor(const SafeTensors& f, const std::string& name) {
  auto it = f.tensors.find(name);
  return it == f.tensors.end() ? nullptr : &it->second;
}

// A map side in pixels from its relative-position table of 2m - 1 rows.
int64_t side_of_table(const StoredTensor& t) { return (t.shape[0] + 1) / 2 * 32; }

// Monodepth2's recorded training size (converter metadata), if it is one the model can take.
int64_t monodepth2_side(const SafeTensors& f, const char* key) {
  auto it = f.metadata.find(key);
  if (it == f.metadata.end()) return 0;
  try {
    int64_t v = std::stoll(it->second);
    return v > 0 && v % 32 == 0 ? v : 0;
  } catch (const std::exception&) {
    return 0;
  }
}

}  // namespace

models::MonoIndoorConfig config_from_tensors(const SafeTensors& f) {
  models::MonoIndoorConfig c = models::MonoIndoorConfig::monodepth2();
  c.depth_factorization = tensor(f, "scale.fc.0.weight") != nullptr;
  const StoredTensor* query = tensor(f, "scale.attention.query.weight");
  const StoredTensor* rel_h = tensor(f, "scale.attention.rel_h");
  const StoredTensor* rel_w = tensor(f, "scale.attention.rel_w");
  c.scale.attention = query && rel_h && rel_w && rel_h->shape.size() == 2 && rel_w->shape.size() == 2;
  if (c.scale.attention) {
    c.scale.key_dim = query->shape[0];
    if (rel_h->shape[1] > 0 && query->shape[0] % rel_h->shape[1] == 0)
      c.scale.heads = static_cast<int>(query->shape[0] / rel_h->shape[1]);
    c.height = side_of_table(*rel_h);
    c.width = side_of_table(*rel_w);
  } else if (monodepth2_side(f, "monodepth2_height") && monodepth2_side(f, "monodepth2_width")) {
    c.height = monodepth2_side(f, "monodepth2_height");
    c.width = monodepth2_side(f, "monodepth2_width");
  }
  if (const StoredTensor* head = tensor(f, "scale.fc.6.weight"); head && !head->shape.empty()) {
    c.scale.probabilistic = head->shape[0] > 1;
    if (c.scale.probabilistic) c.scale.bins = head->shape[0];
  }
  if (const StoredTensor* conv1 = tensor(f, "pose_encoder.encoder.conv1.weight"); conv1 && conv1->shape.size() == 4)
    c.coord_encoding = conv1->shape[1] == 8;
  c.residual_pose = tensor(f, "pose_residual.net.0.weight") != nullptr;
  return c;
}

TensorLoad load_tensors(const SafeTensors& file, const std::string& path, StateStore& store,
                        const std::vector<std::string>& names) {
  TensorLoad rep;
  std::vector<std::pair<std::string, const StoredTensor*>> todo;
  for (const auto& name : names) {
    const StoredTensor* t = tensor(file, name);
    if (!t) {
      rep.missing.push_back(name);
      continue;
    }
    const Shape& want = store.shape(name);
    bool resample = t->shape != want && models::is_relative_position_table(name) && t->shape.size() == 2 &&
                    want.size() == 2 && t->shape[1] == want[1] && t->shape[0] % 2 == 1 && want[0] % 2 == 1;
    if (t->shape != want && !resample)
      throw Error(path + ": tensor '" + name + "' has shape " + shape_str(t->shape) + " but the model expects " +
                  shape_str(want) + " (weights of another model configuration?)");
    if (resample) rep.resampled.push_back(name + " " + shape_str(t->shape) + " -> " + shape_str(want));
    todo.emplace_back(name, t);
  }
  // One tensor converted at a time: a checkpoint as doubles would be twice its size again.
  for (const auto& [name, t] : todo) {
    std::vector<double> v = t->to_doubles();
    const Shape& want = store.shape(name);
    if (t->shape != want) v = models::resample_relative_position_table(v, t->shape[0], t->shape[1], want[0]);
    store.write(name, v);
  }
  return rep;
}

std::map<std::string, Shape> inference_tensors(const models::MonoIndoorConfig& cfg) {
  Graph g;
  models::make_monoindoor_nets(g, cfg);
  std::map<std::string, Shape> out;
  for (const auto& t : g.tensors())
    if (t.kind == TensorKind::Param || t.kind == TensorKind::State) out[t.name] = t.shape;
  return out;
}

namespace {

std::map<std::string, std::string> weights_metadata(const models::MonoIndoorConfig& cfg) {
  return {{"format", kWeightsFormat}, {"config", nlohmann::json{{"model", cfg.to_json()}}.dump()}};
}

}  // namespace

SafeTensors inference_weights(const SafeTensors& checkpoint, const std::string& path) {
  auto cfg = stored_config(checkpoint, path);
  if (!cfg)
    throw Error(path + ": stores no model configuration (metadata \"config\"), so its model is unknown: not a clgraph "
                "checkpoint? (converted weights hold no optimizer state and need no export)");
  SafeTensors out;
  std::vector<std::string> missing;
  auto want = inference_tensors(*cfg);
  for (const auto& [name, shape] : want) {
    const StoredTensor* t = tensor(checkpoint, name);
    if (!t) {
      missing.push_back(name);
      continue;
    }
    if (t->shape != shape)
      throw Error(path + ": tensor '" + name + "' has shape " + shape_str(t->shape) + " but its stored configuration's "
                  "model has " + shape_str(shape));
    out.tensors[name] = *t;
  }
  if (!missing.empty())
    throw Error(path + ": lacks " + std::to_string(missing.size()) + " of the " + std::to_string(want.size()) +
                " parameters and BatchNorm statistics of its model, e.g. '" + missing.front() + "'");
  out.metadata = weights_metadata(*cfg);
  for (const char* key : {"step", "epoch"})
    if (checkpoint.metadata.count(key)) out.metadata[key] = checkpoint.metadata.at(key);
  out.metadata["exported_from"] = std::filesystem::path(path).filename().string();
  return out;
}

void export_inference_weights(const std::string& checkpoint, const std::string& out) {
  namespace fs = std::filesystem;
  std::error_code ec;
  if (fs::exists(out) && fs::equivalent(checkpoint, out, ec))
    throw Error(out + ": is the checkpoint itself; write the weights to another file");
  write_safetensors(out, inference_weights(read_safetensors(checkpoint), checkpoint));
}

void save_inference_weights(const std::string& out, StateStore& store, const models::MonoIndoorConfig& cfg,
                            const std::map<std::string, std::string>& metadata) {
  std::vector<std::string> names;
  for (const auto& [name, shape] : inference_tensors(cfg)) {
    if (!store.has(name)) throw Error("save_inference_weights: the state store has no '" + name + "'");
    if (store.shape(name) != shape)
      throw Error("save_inference_weights: '" + name + "' is " + shape_str(store.shape(name)) + " in the store but " +
                  shape_str(shape) + " in the model");
    names.push_back(name);
  }
  auto meta = weights_metadata(cfg);
  for (const auto& [k, v] : metadata) meta[k] = v;
  save_state(out, store, names, meta);
}

}  // namespace clg
