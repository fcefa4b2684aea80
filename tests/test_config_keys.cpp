// Every key of a training configuration file that no command-line option
// sets (the model's loss weights, depth ranges, attention sizes, ...) is
// range-checked as the options are: a value outside the range, of the
// wrong kind or not finite is an error naming the file and the key.
#include <gtest/gtest.h>

#include <cmath>
#include <nlohmann/json.hpp>
#include <string>

#include "app/commands.h"
#include "graph/graph.h"
#include "models/monoindoor.h"
#include "runtime/cl_error.h"
#include "train/trainer.h"

namespace {

using nlohmann::json;

// {"a": {"b": v}} from "a.b".
json nested(const std::string& dotted, const json& v) {
  const size_t dot = dotted.find('.');
  if (dot == std::string::npos) return json{{dotted, v}};
  return json{{dotted.substr(0, dot), nested(dotted.substr(dot + 1), v)}};
}

// Values just outside the range.
std::vector<json> outside(const clg::cli::Option& o) {
  if (o.type == clg::cli::Type::Integer)
    return {o.imin - 1, o.imax == INT64_MAX ? json(1e300) : json(o.imax + 1), 1.5};
  const double span = o.hi - o.lo;
  std::vector<json> v = {o.lo - 0.001 * span - 1e-9, o.hi + 0.001 * span + 1e-9, 1e300, -1e300};
  if (o.lo_open) v.push_back(o.lo);
  if (o.hi_open) v.push_back(o.hi);
  return v;
}

json inside(const clg::cli::Option& o) {
  if (o.type == clg::cli::Type::Integer) return o.imin;
  return o.lo_open ? o.lo + 0.001 * (o.hi - o.lo) : o.lo;
}

// What `train --config` does with a file: check, then apply.
void read_config(const json& j, const std::string& path) {
  static const clg::cli::Args args = clg::app::train_args();
  clg::app::check_train_config(j, path, args);
  (void)clg::TrainOptions::from_json(j, clg::TrainOptions{});
}

TEST(ConfigKeys, EveryConfigOnlyKeyIsRangeChecked) {
  const std::string path = "run.json";
  ASSERT_FALSE(clg::app::config_only_keys().empty());
  size_t model_keys = 0;
  for (const auto& [key, option] : clg::app::config_only_keys()) {
    model_keys += key.rfind("model.", 0) == 0;
    ASSERT_TRUE(option.type == clg::cli::Type::Integer || option.type == clg::cli::Type::Number) << key;
    EXPECT_NO_THROW(read_config(nested(key, inside(option)), path)) << key << " = " << inside(option).dump();
    for (const json& v : outside(option)) {
      try {
        read_config(nested(key, v), path);
        ADD_FAILURE() << key << " = " << v.dump() << " was accepted; expected " << option.accepts();
      } catch (const clg::Error& e) {
        EXPECT_NE(std::string(e.what()).find(path + ": \"" + key + "\" expects " + option.accepts()),
                  std::string::npos)
            << e.what();
      }
    }
    // A value of the wrong kind: the range check or the type check names
    // the setting.
    const std::string name = key.substr(key.rfind('.') + 1);
    for (const json& v : {json("3"), json(true), json::array()}) {
      try {
        read_config(nested(key, v), path);
        ADD_FAILURE() << key << " = " << v.dump() << " was accepted";
      } catch (const std::exception& e) {
        const std::string what = e.what();
        EXPECT_TRUE(what.find("\"" + key + "\" expects") != std::string::npos ||
                    what.find("'" + name + "' has the wrong type") != std::string::npos)
            << what;
      }
    }
  }
  // The model's settings without an option: every numeric one has a range.
  EXPECT_GE(model_keys, 14u);
}

// A weights file's stored configuration skips the option tables: the model
// refuses integers that do not fit their setting, and heads of 0 (a
// division by zero in validate()) before anything is computed from them.
TEST(ConfigKeys, StoredModelSettingsMustFitTheirTypes) {
  using clg::models::MonoIndoorConfig;
  const std::vector<std::pair<json, std::string>> cases = {
      {{{"attention_heads", 1e300}}, "'attention_heads' has the wrong type: expected an integer, got 1e+300"},
      {{{"attention_heads", int64_t{1} << 40}}, "'attention_heads' has the wrong type: expected an integer in [-2147483648, 2147483647]"},
      {{{"height", 1.5}}, "'height' has the wrong type: expected an integer, got 1.5"},
      {{{"seed", -1}}, "'seed' has the wrong type: expected an integer in [0, 18446744073709551615], got -1"},
      {{{"attention_heads", 0}}, "attention_heads and attention_key_dim must be at least 1"},
      {{{"height", 8192}}, "height and width must be positive multiples of 32 up to 4096, got 8192x320"}};
  for (const auto& [j, expect] : cases) {
    try {
      (void)MonoIndoorConfig::from_json(j);
      ADD_FAILURE() << j.dump() << " was accepted";
    } catch (const clg::GraphError& e) {
      EXPECT_NE(std::string(e.what()).find(expect), std::string::npos) << e.what();
    }
  }
  EXPECT_EQ(MonoIndoorConfig::from_json(json{{"attention_heads", 2}, {"seed", 7}}).scale.heads, 2);
}

}  // namespace
