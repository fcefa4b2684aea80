#include "graph/safetensors.h"

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <set>

#include "graph/executor.h"
#include "runtime/atomic_file.h"

namespace clg {
namespace {

size_t dtype_bytes(const std::string& d) {
  static const std::map<std::string, size_t> sizes = {{"F64", 8}, {"F32", 4}, {"F16", 2}, {"BF16", 2}, {"I64", 8},
                                                      {"I32", 4}, {"I16", 2}, {"I8", 1},  {"U8", 1},   {"BOOL", 1}};
  auto it = sizes.find(d);
  return it == sizes.end() ? 0 : it->second;
}

double half_to_double(uint16_t h) {
  int sign = (h >> 15) & 1, exp = (h >> 10) & 0x1f, mant = h & 0x3ff;
  double v;
  if (exp == 0)
    v = std::ldexp(mant, -24);
  else if (exp == 31)
    v = mant ? NAN : INFINITY;
  else
    v = std::ldexp(mant + 1024, exp - 25);
  return sign ? -v : v;
}

}  // namespace

std::vector<double> StoredTensor::to_doubles() const {
  size_t n = static_cast<size_t>(numel(shape));
  std::vector<double> out(n);
  const unsigned char* p = data.data();
  for (size_t i = 0; i < n; ++i) {
    if (dtype == "F64") {
      double v;
      std::memcpy(&v, p + 8 * i, 8);
      out[i] = v;
    } else if (dtype == "F32") {
      float v;
      std::memcpy(&v, p + 4 * i, 4);
      out[i] = v;
    } else if (dtype == "F16") {
      uint16_t v;
      std::memcpy(&v, p + 2 * i, 2);
      out[i] = half_to_double(v);
    } else if (dtype == "BF16") {
      uint16_t v;
      std::memcpy(&v, p + 2 * i, 2);
      uint32_t bits = static_cast<uint32_t>(v) << 16;
      float f;
      std::memcpy(&f, &bits, 4);
      out[i] = f;
    } else if (dtype == "I64") {
      int64_t v;
      std::memcpy(&v, p + 8 * i, 8);
      out[i] = static_cast<double>(v);
    } else if (dtype == "I32") {
      int32_t v;
      std::memcpy(&v, p + 4 * i, 4);
      out[i] = v;
    } else {
      throw GraphError("tensor of dtype " + dtype + " cannot be converted to floating point");
    }
  }
  return out;
}

StoredTensor StoredTensor::from_doubles(const std::vector<double>& v, const Shape& shape, DType dtype) {
  StoredTensor t;
  t.shape = shape;
  if (dtype == DType::F64) {
    t.dtype = "F64";
    t.data.resize(v.size() * 8);
    std::memcpy(t.data.data(), v.data(), t.data.size());
  } else {
    t.dtype = "F32";
    t.data.resize(v.size() * 4);
    for (size_t i = 0; i < v.size(); ++i) {
      float f = static_cast<float>(v[i]);
      std::memcpy(t.data.data() + 4 * i, &f, 4);
    }
  }
  return t;
}

namespace {

[[noreturn]] void invalid_file(const std::string& path, const std::string& why) {
  throw GraphError(path + ": not a valid safetensors file: " + why);
}

std::map<std::string, std::string> read_metadata(const nlohmann::json& m, const std::string& path) {
  if (!m.is_object()) invalid_file(path, "__metadata__ is not an object");
  std::map<std::string, std::string> out;
  for (auto it = m.begin(); it != m.end(); ++it) {
    if (!it.value().is_string()) invalid_file(path, "metadata value '" + it.key() + "' is not a string");
    out[it.key()] = it.value().get<std::string>();
  }
  return out;
}

// One tensor's header entry, checked against the data section
// [data_start, data_start + data_len) of `bytes`: its dtype, a shape whose
// size cannot overflow, and offsets that span exactly its bytes.
StoredTensor read_tensor_entry(const std::string& name, const nlohmann::json& e, const std::string& bytes,
                               size_t data_start, size_t data_len, const std::string& path) {
  auto fail = [&](const std::string& why) { invalid_file(path, "tensor '" + name + "' " + why); };
  if (!e.is_object() || !e.contains("dtype") || !e.contains("shape") || !e.contains("data_offsets"))
    fail("lacks dtype, shape or data_offsets");
  StoredTensor t;
  if (!e["dtype"].is_string()) fail("has a dtype that is not a string");
  t.dtype = e["dtype"].get<std::string>();
  const size_t esize = dtype_bytes(t.dtype);
  if (!esize) fail("has unknown dtype " + t.dtype);
  if (!e["shape"].is_array()) fail("has a shape that is not a list");
  uint64_t count = 1;
  for (const auto& d : e["shape"]) {
    if (!d.is_number_integer() || d.get<int64_t>() < 0 || d.get<int64_t>() > INT32_MAX)
      fail("has a bad shape (sides must be integers in [0, 2^31))");
    t.shape.push_back(d.get<int64_t>());
    if (__builtin_mul_overflow(count, static_cast<uint64_t>(d.get<int64_t>()), &count))
      fail("has a shape whose size overflows");
  }
  const auto& off = e["data_offsets"];
  if (!off.is_array() || off.size() != 2 || !off[0].is_number_unsigned() || !off[1].is_number_unsigned())
    fail("has bad data_offsets (expected [begin, end], byte offsets)");
  const uint64_t b = off[0].get<uint64_t>(), en = off[1].get<uint64_t>();
  uint64_t want = 0;
  if (__builtin_mul_overflow(count, static_cast<uint64_t>(esize), &want)) fail("has a shape whose size overflows");
  if (en < b || en - b != want)
    fail("of shape " + shape_str(t.shape) + " " + t.dtype + " needs " + std::to_string(want) +
         " bytes but its data_offsets span " + std::to_string(en - b));
  if (en > data_len)
    fail("needs bytes up to " + std::to_string(en) + " but the data section has only " + std::to_string(data_len) +
         " (truncated file)");
  t.data.assign(bytes.begin() + static_cast<long>(data_start + b), bytes.begin() + static_cast<long>(data_start + en));
  return t;
}

}  // namespace

SafeTensors read_safetensors(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) throw GraphError(path + ": cannot open safetensors file");
  std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  if (bytes.size() < 8) invalid_file(path, "shorter than the 8-byte header length");
  uint64_t header_len = 0;
  for (int i = 7; i >= 0; --i) header_len = (header_len << 8) | static_cast<unsigned char>(bytes[static_cast<size_t>(i)]);
  if (header_len > bytes.size() - 8)
    invalid_file(path, "header claims " + std::to_string(header_len) + " bytes but the file has " +
                           std::to_string(bytes.size() - 8) + " after the length (truncated?)");
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(bytes.substr(8, header_len));
  } catch (const std::exception& e) {
    invalid_file(path, std::string("header is not JSON: ") + e.what());
  }
  if (!header.is_object()) invalid_file(path, "header is not a JSON object");
  const size_t data_start = 8 + header_len, data_len = bytes.size() - data_start;
  SafeTensors st;
  for (auto it = header.begin(); it != header.end(); ++it) {
    if (it.key() == "__metadata__")
      st.metadata = read_metadata(it.value(), path);
    else
      st.tensors.emplace(it.key(), read_tensor_entry(it.key(), it.value(), bytes, data_start, data_len, path));
  }
  return st;
}

namespace {

struct EntryHeader {
  std::string dtype;
  Shape shape;
};

// Writes the header of the given tensors (in map order, which is the
// format's byte order here) and then, per tensor, the bytes that
// `bytes_of` returns, so that only one tensor is in host memory at a time.
void write_streamed(const std::string& path, const std::map<std::string, std::string>& metadata,
                    const std::map<std::string, EntryHeader>& entries,
                    const std::function<void(const std::string&, AtomicFile&)>& write_bytes_of) {
  nlohmann::json header = nlohmann::json::object();
  if (!metadata.empty()) header["__metadata__"] = metadata;
  uint64_t offset = 0;
  for (const auto& [name, e] : entries) {
    size_t esize = dtype_bytes(e.dtype);
    if (!esize) throw GraphError("cannot write tensor '" + name + "' of unknown dtype " + e.dtype);
    const uint64_t bytes = static_cast<uint64_t>(numel(e.shape)) * esize;
    header[name] = {{"dtype", e.dtype}, {"shape", e.shape}, {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
  }
  std::string h = header.dump();
  while ((h.size() + 8) % 8) h += ' ';  // keeps the data section 8-byte aligned
  AtomicFile out(path);
  const uint64_t len = h.size();
  unsigned char lb[8];
  for (int i = 0; i < 8; ++i) lb[i] = static_cast<unsigned char>(len >> (8 * i));
  out.write(lb, 8);
  out.write(h);
  for (const auto& [name, e] : entries) write_bytes_of(name, out);
  out.commit();
}

}  // namespace

void write_safetensors(const std::string& path, const SafeTensors& st) {
  std::map<std::string, EntryHeader> entries;
  for (const auto& [name, t] : st.tensors) {
    size_t esize = dtype_bytes(t.dtype);
    if (esize && t.data.size() != static_cast<size_t>(numel(t.shape)) * esize)
      throw GraphError("tensor '" + name + "' has " + std::to_string(t.data.size()) + " bytes for shape " +
                       shape_str(t.shape));
    entries[name] = {t.dtype, t.shape};
  }
  write_streamed(path, st.metadata, entries, [&](const std::string& name, AtomicFile& out) {
    const auto& data = st.tensors.at(name).data;
    out.write(data.data(), data.size());
  });
}

void save_state(const std::string& path, StateStore& store, const std::vector<std::string>& names,
                const std::map<std::string, std::string>& metadata) {
  // The device's bytes are already the file's encoding (F32 or F64,
  // little-endian as every OpenCL device we target and the format are).
  // They are read one tensor at a time: a checkpoint of MonoIndoor++ holds
  // 455 MiB of weights and moments, which a whole host copy would add to
  // the run's peak memory.
  std::map<std::string, EntryHeader> entries;
  for (const auto& n : names) entries[n] = {store.dtype(n) == DType::F64 ? "F64" : "F32", store.shape(n)};
  write_streamed(path, metadata, entries, [&](const std::string& name, AtomicFile& out) {
    const std::vector<unsigned char> bytes = store.read_bytes(name);
    out.write(bytes.data(), bytes.size());
  });
}

LoadReport load_state(const std::string& path, StateStore& store, bool strict,
                      std::map<std::string, std::string>* metadata) {
  SafeTensors st = read_safetensors(path);
  LoadReport rep;
  std::set<std::string> in_store;
  for (const auto& n : store.names()) in_store.insert(n);
  // Check everything first: a refused file leaves the store as it was.
  for (const auto& [name, t] : st.tensors) {
    if (!in_store.count(name)) {
      rep.unused.push_back(name);
      continue;
    }
    if (t.shape != store.shape(name))
      throw GraphError(path + ": tensor '" + name + "' has shape " + shape_str(t.shape) + " but the model expects " +
                       shape_str(store.shape(name)));
    rep.loaded.push_back(name);
  }
  for (const auto& n : in_store)
    if (!st.tensors.count(n)) rep.missing.push_back(n);
  if (strict && (!rep.unused.empty() || !rep.missing.empty())) {
    std::string msg = path + ": does not match the model:";
    if (!rep.missing.empty()) msg += " missing '" + rep.missing.front() + "'" + (rep.missing.size() > 1 ? " and " + std::to_string(rep.missing.size() - 1) + " more" : "");
    if (!rep.unused.empty()) msg += " unexpected '" + rep.unused.front() + "'" + (rep.unused.size() > 1 ? " and " + std::to_string(rep.unused.size() - 1) + " more" : "");
    throw GraphError(msg);
  }
  for (const auto& n : rep.loaded) store.write(n, st.tensors.at(n).to_doubles());
  if (metadata) *metadata = st.metadata;
  return rep;
}

}  // namespace clg
