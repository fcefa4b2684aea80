#include "fuzz/fuzz_input.h"

#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

namespace clg::fuzz {

namespace fs = std::filesystem;

namespace {
bool g_throw = false;
}  // namespace

void throw_on_failure(bool on) { g_throw = on; }

void fail(const std::string& why) {
  if (g_throw) throw HarnessFailure{why};
  std::fprintf(stderr, "fuzz harness: %s\n", why.c_str());
  std::abort();
}

fs::path fresh_scratch() {
  // Removed at exit, so that neither a fuzzer nor the regression test
  // leaves its folder behind.
  static const struct Scratch {
    fs::path dir = fs::temp_directory_path() / ("clgraph_fuzz_" + std::to_string(::getpid()));
    ~Scratch() {
      std::error_code ec;
      fs::remove_all(dir, ec);
    }
  } scratch;
  std::error_code ec;
  fs::remove_all(scratch.dir, ec);
  fs::create_directories(scratch.dir);
  return scratch.dir;
}

std::vector<std::string_view> split(const uint8_t* data, size_t size, size_t parts) {
  std::string_view rest(reinterpret_cast<const char*>(data), size);
  std::vector<std::string_view> out;
  while (out.size() + 1 < parts) {
    const size_t nul = rest.find('\0');
    if (nul == std::string_view::npos) break;
    out.push_back(rest.substr(0, nul));
    rest.remove_prefix(nul + 1);
  }
  out.push_back(rest);
  out.resize(parts);
  return out;
}

void write_file(const fs::path& path, std::string_view bytes) {
  fs::create_directories(path.parent_path());
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  if (!f) fail("cannot write " + path.string());
}

const std::string& tiny_png(bool depth16) {
  static const std::string colour = [] {
    std::vector<unsigned char> b;
    cv::imencode(".png", cv::Mat(6, 8, CV_8UC3, cv::Scalar(10, 120, 240)), b);
    return std::string(b.begin(), b.end());
  }();
  static const std::string depth = [] {
    std::vector<unsigned char> b;
    cv::imencode(".png", cv::Mat(6, 8, CV_16UC1, cv::Scalar(1500)), b);
    return std::string(b.begin(), b.end());
  }();
  return depth16 ? depth : colour;
}

const std::string& tiny_ppm() {
  static const std::string ppm = [] {
    std::vector<unsigned char> b;
    cv::imencode(".ppm", cv::Mat(6, 8, CV_8UC3, cv::Scalar(10, 120, 240)), b);
    return std::string(b.begin(), b.end());
  }();
  return ppm;
}

void expect_named(const std::exception& e, const std::vector<std::string>& names) {
  const std::string what = e.what();
  for (const std::string& n : names)
    if (!n.empty() && what.find(n) != std::string::npos) return;
  fail("an error that names none of the input files: " + what);
}

}  // namespace clg::fuzz
