#pragma once
// The option table of every clgraph command (app/options.cpp), the one place
// where each option's type and accepted range is declared, and the commands
// that app/main.cpp dispatches to.
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "app/cli.h"
#include "models/monoindoor.h"
#include "runtime/runtime.h"

namespace clg::app {

cli::Args devices_args();
cli::Args train_args();
cli::Args train_demo_args();
cli::Args eval_args();
cli::Args infer_args();
cli::Args export_args();
cli::Args dump_args();
cli::Args bench_peak_args();
cli::Args bench_infer_args();
cli::Args options_args();
// Every command's table, in the order of the top-level help; `clgraph
// options --json` prints them and tests/test_options walks them.
std::vector<cli::Args> all_commands();

// The model switches of `train` applied to a configuration (validated).
models::MonoIndoorConfig apply_model_switches(const cli::Args& a, models::MonoIndoorConfig c);
// Checks the values of a --config file against the option each key sets:
// the same ranges as on the command line, with the file and key named.
void check_train_config(const nlohmann::json& j, const std::string& path, const cli::Args& a);
// The keys of a --config file that no option sets ("model.num_scales"),
// each with the range check_train_config holds it to.
const std::vector<std::pair<std::string, cli::Option>>& config_only_keys();

// The runtime of a command that runs on a device.
RuntimeOptions runtime_options(const std::string& device);

int cmd_eval(int argc, char** argv);
int cmd_infer(int argc, char** argv);
int cmd_export(int argc, char** argv);
int cmd_bench_infer(int argc, char** argv);

}  // namespace clg::app
