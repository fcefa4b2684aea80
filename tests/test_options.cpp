// Every option of every command, walked from the program's own option
// tables (`clgraph options --json`), so that a new option or command is
// walked too: each numeric option refuses NaN, infinity and values beyond
// either end of its range with an error that names the option, the
// accepted range and the value; every switch and choice refuses a value it
// does not list; every flag refuses a value; and the ends of every range
// are accepted. The hundreds of command lines go through
// `clgraph options --check`, which runs each command's own option parsing
// and stops there, in one process (a start of the program costs 0.1-0.3 s
// of dynamic linking here); a sample runs as separate processes to show
// that the program itself exits with the same status and message.
#include <gtest/gtest.h>

#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "op_test_util.h"

namespace {

using nlohmann::json;

std::string binary() { return clg::test::clgraph_binary(); }

using Result = clg::test::CommandResult;

Result run(const std::string& args) { return clg::test::run_command(binary() + " " + args); }

// A command line and what it must give.
struct Case {
  std::vector<std::string> args;
  int code;            // expected exit status
  std::string expect;  // text the error must hold (empty: none)
};

std::vector<std::string> split(const std::string& line) {
  std::vector<std::string> out;
  for (size_t at = 0; at < line.size();) {
    size_t end = line.find(' ', at);
    if (end == std::string::npos) end = line.size();
    if (end > at) out.push_back(line.substr(at, end - at));
    at = end + 1;
  }
  return out;
}

std::string joined(const std::vector<std::string>& args) {
  std::string out;
  for (const auto& a : args) out += (out.empty() ? "" : " ") + ("'" + a + "'");
  return out;
}

// All cases through one `clgraph options --check`.
void check_all(const std::vector<Case>& cases) {
  auto path = std::filesystem::temp_directory_path() / ("clgraph_check_" + std::to_string(::getpid()) + ".jsonl");
  {
    std::ofstream f(path);
    for (const auto& c : cases) f << json(c.args).dump() << "\n";
  }
  Result r = run("options --check " + path.string());
  std::filesystem::remove(path);
  ASSERT_EQ(r.code, 0) << r.out.substr(0, 2000);
  json results = json::parse(r.out);
  ASSERT_EQ(results.size(), cases.size());
  for (size_t i = 0; i < cases.size(); ++i) {
    const auto& c = cases[i];
    const auto& got = results[i];
    std::string error = got["error"];
    EXPECT_EQ(got["code"].get<int>(), c.code) << "clgraph " << joined(c.args) << ": " << error;
    if (!c.expect.empty()) {
      EXPECT_NE(error.find(c.expect), std::string::npos) << "clgraph " << joined(c.args) << ": " << error;
    }
  }
}

const json& tables() {
  static const json t = [] {
    Result r = run("options --json");
    EXPECT_EQ(r.code, 0) << r.out;
    return r.code == 0 ? json::parse(r.out) : json::array();
  }();
  return t;
}

std::string num(double v) {
  char buf[64];
  std::snprintf(buf, sizeof buf, "%.17g", v);
  return buf;
}

// Values an option must refuse: NaN, infinity, one step beyond each end,
// and for multiples a value between two. (The other malformed forms share
// one parser: MalformedNumbersAreRefused tries them on one option of each type.)
std::vector<std::string> bad_values(const json& o) {
  std::vector<std::string> bad = {"nan", "inf"};
  if (o["type"] == "integer") {
    int64_t lo = o["min"], hi = o["max"], m = o["multiple"];
    if (lo > INT64_MIN) bad.push_back(std::to_string(lo - 1));
    bad.push_back(hi < INT64_MAX ? std::to_string(hi + 1) : "9223372036854775808");
    if (m > 1) bad.push_back(std::to_string(lo + m / 2));
  } else {
    double lo = o["min"], hi = o["max"];
    bad.push_back(o["min_open"].get<bool>() ? num(lo) : num(lo - std::max(1.0, std::fabs(lo))));
    bad.push_back(o["max_open"].get<bool>() ? num(hi) : num(hi + std::max(1.0, std::fabs(hi))));
  }
  return bad;
}

// Values an option must take: both ends of its range (the open end of a
// number approached within a millionth of the range).
std::vector<std::string> good_values(const json& o) {
  std::string type = o["type"];
  if (type == "integer") {
    int64_t lo = o["min"], hi = o["max"];
    return {std::to_string(lo), std::to_string(hi)};
  }
  if (type == "number") {
    double lo = o["min"], hi = o["max"], eps = (hi - lo) * 1e-6;
    return {num(o["min_open"].get<bool>() ? lo + eps : lo), num(o["max_open"].get<bool>() ? hi - eps : hi)};
  }
  if (type == "switch") return {"on", "off", "true", "false", "1", "0"};
  if (type == "choice") return o["choices"].get<std::vector<std::string>>();
  return {};
}

TEST(Options, TablesCoverEveryCommandAndItsHelp) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  std::set<std::string> listed;
  for (const auto& t : tables()) listed.insert(t["command"].get<std::string>());
  // The commands of the top-level help, and the kernels of `bench --help`.
  auto commands_in = [](const std::string& help, const std::string& heading, const std::string& prefix) {
    std::vector<std::string> names;
    size_t at = help.find(heading);
    EXPECT_NE(at, std::string::npos) << help;
    for (at = help.find('\n', at) + 1; at < help.size() && help.compare(at, 2, "  ") == 0; at = help.find('\n', at) + 1)
      names.push_back(prefix + help.substr(at + 2, help.find(' ', at + 2) - at - 2));
    return names;
  };
  std::vector<std::string> expected = commands_in(run("--help").out, "commands:", "");
  for (auto& k : commands_in(run("bench --help").out, "kernels:", "bench ")) expected.push_back(k);
  expected.push_back("train --demo");
  EXPECT_GE(expected.size(), 12u);
  for (const auto& c : expected) {
    if (c == "bench") continue;  // a dispatcher: its kernels are listed
    EXPECT_TRUE(listed.count(c)) << "'clgraph " << c << "' has no option table in 'clgraph options --json'";
  }
  // --help of each command shows exactly its table's options.
  for (const auto& t : tables()) {
    Result h = run(t["command"].get<std::string>() + " --help");
    ASSERT_EQ(h.code, 0) << t["command"] << ": " << h.out;
    for (const auto& o : t["options"])
      EXPECT_NE(h.out.find("  --" + o["name"].get<std::string>()), std::string::npos) << t["command"] << ": " << o["name"];
  }
}

TEST(Options, EveryNumericOptionHasARangeAndRefusesWhatLiesOutside) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  std::vector<Case> cases;
  size_t numeric = 0;
  for (const auto& t : tables()) {
    std::string cmd = t["command"];
    for (const auto& o : t["options"]) {
      std::string type = o["type"], name = o["name"];
      if (type != "integer" && type != "number") continue;
      ++numeric;
      std::string accepts = o["accepts"];
      EXPECT_TRUE(accepts.find('[') != std::string::npos || accepts.find('(') != std::string::npos) << cmd << " --" << name;
      for (const auto& v : bad_values(o)) {
        auto args = split(cmd + " --" + name);
        args.push_back(v);
        cases.push_back({args, 1, "--" + name + " expects " + accepts + ", got '" + v + "'"});
      }
    }
  }
  EXPECT_GE(numeric, 40u) << "the tables lost their numeric options";
  check_all(cases);
}

TEST(Options, SwitchesChoicesFlagsAndValuesRefuseWhatTheyDoNotTake) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  std::vector<Case> cases;
  for (const auto& t : tables()) {
    std::string cmd = t["command"];
    for (const auto& o : t["options"]) {
      std::string type = o["type"], name = o["name"];
      if (type == "switch" || type == "choice")
        cases.push_back({split(cmd + " --" + name + " maybe"), 1,
                         "--" + name + " expects " + o["accepts"].get<std::string>() + ", got 'maybe'"});
      else if (type == "flag" && name != "help")
        cases.push_back({split(cmd + " --" + name + "=1"), 1, "--" + name + " takes no value"});
      else if (type != "flag")
        cases.push_back({split(cmd + " --" + name), 1, "--" + name + " needs a value"});
    }
    cases.push_back({split(cmd + " --no-such-option"), 1, "unknown option --no-such-option"});
    cases.push_back({split(cmd + " stray"), 1, "unexpected argument 'stray'"});
  }
  check_all(cases);
}

// Every spelling that is not a plain finite number in range, on one
// integer and one number option (all numeric options share the parser).
TEST(Options, MalformedNumbersAreRefused) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  std::vector<Case> cases;
  for (std::string v : {"-inf", "+inf", "infinity", "NaN", "-nan", "1e400", "", " 5", "5 ", "0x10", "1.5", "1e2", "ten",
                        "+3", "--3"})
    cases.push_back({{"train", "--epochs", v}, 1, "--epochs expects an integer in [1, 100000], got '" + v + "'"});
  for (std::string v : {"-inf", "infinity", "NaN", "1e400", "-1e400", "", " 0.1", "0.1 ", "0.1x", "1e-4e2", "one"})
    cases.push_back({{"train", "--lr", v}, 1, "--lr expects a number in (0, 1], got '" + v + "'"});
  cases.push_back({{"train", "--lr=nan"}, 1, "--lr expects a number in (0, 1], got 'nan'"});
  cases.push_back({{"train", "--epochs=-1"}, 1, "--epochs expects an integer in [1, 100000], got '-1'"});
  check_all(cases);
}

// The defaults and both ends of every range are taken: all of a command's
// options at once (each value is checked as it is read; the last one
// counts).
TEST(Options, DefaultsAndRangeEndsAreAccepted) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  std::vector<Case> cases;
  for (const auto& t : tables()) {
    std::string cmd = t["command"];
    auto args = split(cmd);
    for (const auto& o : t["options"]) {
      std::string name = o["name"], dflt = o["default"];
      if (o["type"] == "flag" || o["type"] == "text") continue;
      std::vector<std::string> values = good_values(o);
      if (!dflt.empty()) values.push_back(dflt);
      for (const auto& v : values) {
        args.push_back("--" + name);
        args.push_back(v);
        cases.push_back({{args.begin(), args.end()}, 0, ""});
      }
    }
  }
  check_all(cases);
}

// A --config file's values meet the same ranges as the options they stand
// for, and the error names the file and the key.
TEST(Options, TrainConfigFileValuesAreCheckedLikeTheOptions) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto dir = std::filesystem::temp_directory_path() / ("clgraph_options_" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  struct ConfigCase {
    json config;
    std::string expect;
  };
  std::vector<ConfigCase> configs = {
      {{{"lr", -1}}, "\"lr\" (as --lr) expects a number in (0, 1], got '-1'"},
      {{{"lr", 1e300}}, "\"lr\" (as --lr) expects a number in (0, 1]"},
      {{{"epochs", 0}}, "\"epochs\" (as --epochs) expects an integer in [1, "},
      {{{"loader_workers", 1000}}, "\"loader_workers\" (as --workers) expects an integer in [0, "},
      {{{"frame_stride", "2"}}, ""},  // a string where a number belongs: from_json names the key
      {{{"model", {{"height", 50}}}}, "\"model.height\" (as --height) expects a multiple of 32"},
      {{{"model", {{"consistency_weight", -0.5}}}}, "\"model.consistency_weight\" (as --gamma) expects a number in [0, "},
      {{{"lr_gamma", 0}}, "\"lr_gamma\" expects a number in (0, 1], got '0'"},
      {{{"eval_frames", -3}}, "\"eval_frames\" (as --val-images) expects an integer in [0, 100000]"}};
  for (size_t i = 0; i < configs.size(); ++i) {
    std::string path = (dir / ("c" + std::to_string(i) + ".json")).string();
    std::ofstream(path) << configs[i].config.dump();
    std::string expect = configs[i].expect.empty() ? "'frame_stride' has the wrong type" : path + ": " + configs[i].expect;
    Result r = run("train --no-eval --config " + path);
    EXPECT_EQ(r.code, 1) << configs[i].config << ": " << r.out;
    EXPECT_NE(r.out.find(expect), std::string::npos) << configs[i].config << ": " << r.out;
  }
  std::filesystem::remove_all(dir);
}

// --monodepth2 turns the architecture switches off and leaves a --config
// file's other model settings as they are (a side-by-side run needs its
// dropout and automask noise off). The configuration is printed before the
// data is opened, so a missing dataset ends the run there.
TEST(Options, Monodepth2KeepsTheConfigFilesOtherModelSettings) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  auto path = std::filesystem::temp_directory_path() / ("clgraph_md2_config_" + std::to_string(::getpid()) + ".json");
  std::ofstream(path) << json{{"model", {{"automask_noise", false}, {"scale_dropout", 0.0}, {"ssim_weight", 0.5}}}}.dump();
  Result r = run("train --no-eval --monodepth2 --config " + path.string() + " --data /nonexistent/clgraph_dataset");
  std::filesystem::remove(path);
  const size_t at = r.out.find("configuration: ");
  ASSERT_NE(at, std::string::npos) << r.out;
  const json cfg = json::parse(r.out.substr(at + 15, r.out.find('\n', at) - at - 15))["model"];
  EXPECT_FALSE(cfg["residual_pose"].get<bool>());
  EXPECT_FALSE(cfg["depth_factorization"].get<bool>());
  EXPECT_FALSE(cfg["automask_noise"].get<bool>());
  EXPECT_EQ(cfg["scale_dropout"].get<double>(), 0.0);
  EXPECT_EQ(cfg["ssim_weight"].get<double>(), 0.5);
}

// The program itself, one process per command: the first numeric option
// of each refuses NaN with exit status 1 and the message the check gives.
TEST(Options, TheProgramExitsWithTheCheckedError) {
  if (!std::filesystem::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  size_t runs = 0;
  for (const auto& t : tables()) {
    std::string cmd = t["command"];
    for (const auto& o : t["options"]) {
      if (o["type"] != "integer" && o["type"] != "number") continue;
      std::string name = o["name"];
      Result r = run(cmd + " --" + name + " nan");
      EXPECT_EQ(r.code, 1) << cmd << ": " << r.out;
      EXPECT_NE(r.out.find("--" + name + " expects " + o["accepts"].get<std::string>() + ", got 'nan'"), std::string::npos)
          << cmd << ": " << r.out;
      ++runs;
      break;
    }
  }
  EXPECT_GE(runs, 9u);
}

}  // namespace
