#pragma once
// What every fuzz target shares: the readers take paths, so each input is
// written to files in a scratch folder of its own (under $TMPDIR, one per
// process), and an input may hold several files, separated by NUL bytes.
//
// The rule each target checks: bad input gives an exception whose message
// names the file (or folder) that was read, never a crash, a hang, a leak
// or an unexplained error. Anything else goes to fail(), which aborts
// (libFuzzer reports a crash with the input that caused it) or, in the
// regression test, throws a HarnessFailure.
//
// Each target's body is a function clgraph_fuzz_<name> (fuzz_targets.h), so
// that the regression test, a plain gtest, calls every target; the fuzz
// build (CLGRAPH_FUZZ_ENTRY) adds libFuzzer's entry point.
#include <cstddef>
#include <cstdint>
#include <exception>
#include <filesystem>
#include <string>
#include <string_view>
#include <vector>

#ifdef CLGRAPH_FUZZ_ENTRY
#define CLGRAPH_FUZZ_TARGET(name)                                                  \
  int clgraph_fuzz_##name(const uint8_t* data, size_t size);                       \
  extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {        \
    return clgraph_fuzz_##name(data, size);                                        \
  }                                                                                \
  int clgraph_fuzz_##name(const uint8_t* data, size_t size)
#else
#define CLGRAPH_FUZZ_TARGET(name) int clgraph_fuzz_##name(const uint8_t* data, size_t size)
#endif

namespace clg::fuzz {

// Not a std::exception, so that no target's catch clause takes it.
struct HarnessFailure {
  std::string why;
};
// false (the default): fail() prints and aborts; true: it throws.
void throw_on_failure(bool on);
[[noreturn]] void fail(const std::string& why);

// This process's scratch folder, emptied: a fresh place for one input.
std::filesystem::path fresh_scratch();

// The input cut at NUL bytes into at most `parts` pieces (the last keeps
// any further NULs); missing pieces are empty.
std::vector<std::string_view> split(const uint8_t* data, size_t size, size_t parts);

void write_file(const std::filesystem::path& path, std::string_view bytes);

// A small PNG (8x6, 3 channels, or 16-bit single channel with `depth16`).
const std::string& tiny_png(bool depth16 = false);
const std::string& tiny_ppm();  // the same colour image as binary PPM

// fail()s when the message names none of `names` (paths or their parts):
// an error the user could not trace to the file at fault.
void expect_named(const std::exception& e, const std::vector<std::string>& names);

}  // namespace clg::fuzz
