// The JSON training configuration (train --config FILE), as cmd_train reads
// it: parsed, its keys range-checked against the option tables, then
// applied to the training options and the model configuration validated.
#include <fstream>
#include <nlohmann/json.hpp>

#include "app/commands.h"
#include "fuzz/fuzz_input.h"
#include "train/trainer.h"

CLGRAPH_FUZZ_TARGET(config) {
  using namespace clg::fuzz;
  const auto path = (fresh_scratch() / "config.json").string();
  write_file(path, {reinterpret_cast<const char*>(data), size});
  static clg::cli::Args args = [] {
    clg::cli::Args a = clg::app::train_args();
    a.parse(0, nullptr);
    return a;
  }();
  nlohmann::json j;
  try {
    std::ifstream f(path);
    j = nlohmann::json::parse(f);
  } catch (const std::exception&) {
    return 0;  // cmd_train reports "<file>: not valid JSON: ..."
  }
  try {
    clg::app::check_train_config(j, path, args);
    clg::TrainOptions t = clg::TrainOptions::from_json(j, clg::TrainOptions{});
    t.model.validate();
    (void)t.to_json().dump();
  } catch (const nlohmann::json::exception& e) {
    // The settings' errors are the program's own, naming the setting (or
    // the file and the option whose range a value breaks); a library's
    // error escaping says nothing a user could act on.
    fail(std::string("a JSON library error escaped: ") + e.what());
  } catch (const std::logic_error& e) {
    fail(std::string("a standard library error escaped: ") + e.what());
  } catch (const std::exception&) {
  }
  return 0;
}
