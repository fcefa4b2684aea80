// safetensors: round trips, a hand-made file in the published layout, and
// refusal (never a crash, never a half-written file) of bad input.
#include <filesystem>
#include <fstream>

#include "graph/safetensors.h"
#include "op_test_util.h"

namespace clg::test {
namespace {
namespace fs = std::filesystem;

std::string temp_path(const std::string& name) {
  return (fs::temp_directory_path() / ("clgraph_st_" + std::to_string(::getpid()) + "_" + name)).string();
}

TEST(SafeTensors, RoundTripKeepsValuesShapesAndMetadata) {
  SafeTensors st;
  st.metadata = {{"step", "42"}, {"config", "{\"lr\":0.0001}"}};
  st.tensors["encoder.conv1.weight"] = StoredTensor::from_doubles({1.5, -2, 3.25, 0, 1e-3, 7}, {2, 3}, DType::F32);
  st.tensors["bias"] = StoredTensor::from_doubles({0.1, 0.2}, {2}, DType::F64);
  std::string p = temp_path("roundtrip.safetensors");
  write_safetensors(p, st);
  SafeTensors back = read_safetensors(p);
  EXPECT_EQ(back.metadata, st.metadata);
  ASSERT_EQ(back.tensors.size(), 2u);
  EXPECT_EQ(back.tensors["encoder.conv1.weight"].shape, (Shape{2, 3}));
  EXPECT_EQ(back.tensors["encoder.conv1.weight"].dtype, "F32");
  EXPECT_EQ(back.tensors["encoder.conv1.weight"].to_doubles(), (std::vector<double>{1.5, -2, 3.25, 0, static_cast<float>(1e-3), 7}));
  EXPECT_EQ(back.tensors["bias"].to_doubles(), (std::vector<double>{0.1, 0.2}));
  // Header length is 8-byte aligned, as the format recommends.
  std::ifstream f(p, std::ios::binary);
  unsigned char lb[8];
  f.read(reinterpret_cast<char*>(lb), 8);
  EXPECT_EQ(lb[0] % 8, 0);
  fs::remove(p);
}

TEST(SafeTensors, ReadsAHandMadeFile) {
  std::string header = R"({"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F16","shape":[1],"data_offsets":[8,10]}})";
  std::string p = temp_path("handmade.safetensors");
  {
    std::ofstream out(p, std::ios::binary);
    uint64_t n = header.size();
    out.write(reinterpret_cast<const char*>(&n), 8);  // little-endian host
    out << header;
    float a[2] = {0.5f, -4.0f};
    out.write(reinterpret_cast<const char*>(a), 8);
    uint16_t h = 0x3c00;  // 1.0 in IEEE half
    out.write(reinterpret_cast<const char*>(&h), 2);
  }
  auto st = read_safetensors(p);
  EXPECT_EQ(st.tensors.at("a").to_doubles(), (std::vector<double>{0.5, -4.0}));
  EXPECT_EQ(st.tensors.at("b").to_doubles(), (std::vector<double>{1.0}));
  fs::remove(p);
}

void expect_refused(const std::string& path, const std::string& needle) {
  try {
    read_safetensors(path);
    ADD_FAILURE() << "accepted a bad file; expected an error mentioning '" << needle << "'";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find(path), std::string::npos) << msg;
    EXPECT_NE(msg.find(needle), std::string::npos) << msg;
  }
}

TEST(SafeTensors, RefusesTruncatedAndMalformedFiles) {
  SafeTensors st;
  st.tensors["layer.weight"] = StoredTensor::from_doubles(std::vector<double>(100, 1.0), {10, 10}, DType::F32);
  std::string p = temp_path("bad.safetensors");
  write_safetensors(p, st);
  fs::resize_file(p, fs::file_size(p) - 17);
  expect_refused(p, "layer.weight");
  fs::resize_file(p, 5);
  expect_refused(p, "8-byte");
  {
    std::ofstream out(p, std::ios::binary | std::ios::trunc);
    uint64_t n = 9;
    out.write(reinterpret_cast<const char*>(&n), 8);
    out << "{not json";
  }
  expect_refused(p, "JSON");
  {
    std::ofstream out(p, std::ios::binary | std::ios::trunc);
    std::string h = R"({"w":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}})";
    uint64_t n = h.size();
    out.write(reinterpret_cast<const char*>(&n), 8);
    out << h << std::string(8, '\0');
  }
  expect_refused(p, "'w'");
  EXPECT_THROW(read_safetensors(temp_path("does-not-exist")), GraphError);
  fs::remove(p);
}

TEST(SafeTensors, FailedWriteLeavesThePreviousFileIntact) {
  std::string dir = temp_path("readonly_dir");
  fs::create_directories(dir);
  std::string p = dir + "/ckpt.safetensors";
  SafeTensors st;
  st.tensors["x"] = StoredTensor::from_doubles({1, 2, 3}, {3}, DType::F32);
  write_safetensors(p, st);
  auto before = fs::file_size(p);
  // A tensor whose bytes do not match its shape is refused before writing.
  SafeTensors bad;
  bad.tensors["x"] = StoredTensor{"F32", {4}, std::vector<unsigned char>(3)};
  EXPECT_THROW(write_safetensors(p, bad), GraphError);
  EXPECT_EQ(fs::file_size(p), before);
  EXPECT_EQ(read_safetensors(p).tensors.at("x").to_doubles(), (std::vector<double>{1, 2, 3}));
  for (auto& e : fs::directory_iterator(dir)) EXPECT_EQ(e.path().filename(), "ckpt.safetensors") << "temporary file left behind";
  fs::remove_all(dir);
}

TEST(SafeTensors, StateLoadChecksShapesBeforeWriting) {
  Graph g;
  Tensor w = g.param("net.weight", {2, 3}, Init::constant(1.0));
  Tensor b = g.param("net.bias", {3}, Init::constant(2.0));
  Tensor out = w * b;
  StateStore store(runtime());
  Executable exe(runtime(), g, store, {{out}});
  std::string p = temp_path("state.safetensors");
  store.write("net.weight", {1, 2, 3, 4, 5, 6});
  save_state(p, store, {"net.weight", "net.bias"}, {{"step", "7"}});
  store.write("net.weight", std::vector<double>(6, 0.0));
  std::map<std::string, std::string> meta;
  auto rep = load_state(p, store, true, &meta);
  EXPECT_EQ(rep.loaded.size(), 2u);
  EXPECT_EQ(meta.at("step"), "7");
  EXPECT_EQ(store.read("net.weight"), (std::vector<double>{1, 2, 3, 4, 5, 6}));

  SafeTensors wrong;
  wrong.tensors["net.weight"] = StoredTensor::from_doubles(std::vector<double>(8, 9.0), {2, 4}, DType::F32);
  wrong.tensors["net.bias"] = StoredTensor::from_doubles({7, 7, 7}, {3}, DType::F32);
  write_safetensors(p, wrong);
  try {
    load_state(p, store, false);
    FAIL() << "a mismatched shape was loaded";
  } catch (const GraphError& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("net.weight"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,4]"), std::string::npos) << msg;
    EXPECT_NE(msg.find("[2,3]"), std::string::npos) << msg;
  }
  EXPECT_EQ(store.read("net.bias"), (std::vector<double>{2, 2, 2})) << "nothing is written when any tensor is refused";

  SafeTensors partial;
  partial.tensors["net.bias"] = StoredTensor::from_doubles({5, 5, 5}, {3}, DType::F32);
  write_safetensors(p, partial);
  EXPECT_THROW(load_state(p, store, true), GraphError);
  auto rep2 = load_state(p, store, false);
  EXPECT_EQ(rep2.missing, (std::vector<std::string>{"net.weight"}));
  EXPECT_EQ(store.read("net.bias"), (std::vector<double>{5, 5, 5}));
  fs::remove(p);
}

}  // namespace
}  // namespace clg::test
