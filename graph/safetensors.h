#pragma once
// The safetensors file format (https://huggingface.co/docs/safetensors):
// an 8-byte little-endian header length, a JSON header naming each tensor's
// dtype, shape and byte range, then the raw little-endian data. Reading
// validates every field and names the file and tensor on any problem;
// writing is atomic (runtime/atomic_file.h), so a crash, a kill or a full
// disk during a write never leaves a corrupt checkpoint behind.
#include <map>
#include <string>
#include <vector>

#include "graph/graph.h"

namespace clg {

class StateStore;

struct StoredTensor {
  std::string dtype;  // "F32", "F64", "F16", "BF16", "I64", "I32", "U8", ...
  Shape shape;
  std::vector<unsigned char> data;
  std::vector<double> to_doubles() const;  // F64, F32, F16, BF16, I64, I32
  static StoredTensor from_doubles(const std::vector<double>& v, const Shape& shape, DType dtype);
};

struct SafeTensors {
  std::map<std::string, std::string> metadata;
  std::map<std::string, StoredTensor> tensors;
};

SafeTensors read_safetensors(const std::string& path);
void write_safetensors(const std::string& path, const SafeTensors& st);

// Copies the named persistent tensors of a store into a file (with metadata).
void save_state(const std::string& path, StateStore& store, const std::vector<std::string>& names,
                const std::map<std::string, std::string>& metadata);

// Loads tensors into a store. Each file tensor whose name is in the store
// must match the store's shape (dtype is converted); a mismatch is refused
// before anything is written, naming the tensor and both shapes. Names the
// store lacks are returned in `unused`; store names the file lacks, in
// `missing`; with `strict`, either is an error.
struct LoadReport {
  std::vector<std::string> loaded, unused, missing;
};
LoadReport load_state(const std::string& path, StateStore& store, bool strict,
                      std::map<std::string, std::string>* metadata = nullptr);

}  // namespace clg
