// Every fuzz target (fuzz/) over its inputs in tests/fuzz_regressions/: the
// seeds and each input that once found a crash, a hang, a leak or an
// unexplained error. The targets check what the fuzzers check, here without
// clang or sanitizers (a CLGRAPH_SANITIZE build adds ASan and UBSan): no
// crash, and every error names the file at fault.
#include <gtest/gtest.h>

#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <string>
#include <vector>

#include "fuzz/fuzz_input.h"
#include "fuzz/fuzz_targets.h"
#include "tests/op_test_util.h"

namespace {

namespace fs = std::filesystem;
using Target = int (*)(const uint8_t*, size_t);

fs::path regressions_dir() { return fs::path(clg::test::source_dir()) / "tests" / "fuzz_regressions"; }

const std::map<std::string, Target>& targets() {
#define CLGRAPH_FUZZ_ENTRY_OF(name) {#name, &clgraph_fuzz_##name},
  static const std::map<std::string, Target> t = {CLGRAPH_FUZZ_TARGETS(CLGRAPH_FUZZ_ENTRY_OF)};
#undef CLGRAPH_FUZZ_ENTRY_OF
  return t;
}

std::string read_all(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>()};
}

class FuzzRegressions : public ::testing::TestWithParam<std::string> {};

TEST_P(FuzzRegressions, EveryInputGivesANamedErrorOrAResult) {
  const std::string name = GetParam();
  const fs::path dir = regressions_dir() / name;
  ASSERT_TRUE(fs::is_directory(dir)) << dir << " is missing: every fuzz target keeps its seeds there";
  clg::fuzz::throw_on_failure(true);
  size_t inputs = 0;
  for (const auto& e : fs::directory_iterator(dir)) {
    if (!e.is_regular_file()) continue;
    const std::string bytes = read_all(e.path());
    const auto t0 = std::chrono::steady_clock::now();
    try {
      targets().at(name)(reinterpret_cast<const uint8_t*>(bytes.data()), bytes.size());
    } catch (const clg::fuzz::HarnessFailure& f) {
      ADD_FAILURE() << e.path() << ": " << f.why;
    } catch (const std::exception& x) {
      ADD_FAILURE() << e.path() << ": an exception escaped the target: " << x.what();
    }
    // libFuzzer's -timeout in scripts/fuzz.sh is 20 s; an input that takes
    // a tenth of that without sanitizers is a hang in the making.
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    EXPECT_LT(s, 2.0) << e.path() << " took " << s << " s";
    ++inputs;
  }
  EXPECT_GT(inputs, 0u) << dir << " holds no inputs";
}

std::vector<std::string> target_names() {
  std::vector<std::string> n;
  for (const auto& [name, fn] : targets()) n.push_back(name);
  return n;
}

INSTANTIATE_TEST_SUITE_P(Targets, FuzzRegressions, ::testing::ValuesIn(target_names()),
                         [](const auto& param_info) { return param_info.param; });

}  // namespace
