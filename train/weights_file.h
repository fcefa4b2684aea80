#pragma once
// Weights files as eval, infer and export read them: training checkpoints
// (parameters, BatchNorm statistics and the optimizer's moments),
// weights-only files (parameters and BatchNorm statistics, written by
// export_inference_weights) and converted Monodepth2 weights
// (tools/convert_monodepth2.py), all safetensors with the graph's names.
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "graph/executor.h"
#include "graph/safetensors.h"
#include "models/monoindoor.h"

namespace clg {

// The metadata "format" of a weights-only file.
inline constexpr const char* kWeightsFormat = "clgraph-weights-1";

// The model configuration in a file's metadata: "config" holds either a
// checkpoint's training options (the model under "model") or the model's
// keys alone. nullopt when the file stores none; a stored one that does not
// parse is an error naming the file.
std::optional<models::MonoIndoorConfig> stored_config(const SafeTensors& file, const std::string& path);

// The configuration that a file's tensors show, for files that store none:
// which modules are there (scale network, attention, probabilistic head,
// residual pose decoder), the pose encoder's input width, and the training
// resolution from the attention tables (else Monodepth2's recorded
// height/width, else the default).
models::MonoIndoorConfig config_from_tensors(const SafeTensors& file);

// Writes the named store tensors from the file (dtype converted). The scale
// network's relative-position tables are resampled to the store's
// resolution when the file's were trained at another
// (models::resample_relative_position_table). Names the file lacks are left
// as they are and reported; any other shape mismatch is an error naming the
// tensor and both shapes, raised before anything is written.
struct TensorLoad {
  std::vector<std::string> missing;    // names the file lacks
  std::vector<std::string> resampled;  // relative-position tables resampled, as "name [3,64] -> [15,64]"
};
TensorLoad load_tensors(const SafeTensors& file, const std::string& path, StateStore& store,
                        const std::vector<std::string>& names);

// The parameters and BatchNorm statistics of a model: what a weights-only
// file holds.
std::map<std::string, Shape> inference_tensors(const models::MonoIndoorConfig& cfg);

// A checkpoint's inference weights: every inference tensor of its model,
// nothing else (no optimizer moments), with the model configuration (and
// the step and epoch, where the checkpoint has them) in the metadata. A
// checkpoint without a stored configuration or lacking a tensor, or with a
// tensor of another shape, is an error naming the file and the tensor.
SafeTensors inference_weights(const SafeTensors& checkpoint, const std::string& path);

// Reads a training checkpoint and writes its inference weights to `out`
// (atomically: a temporary file renamed into place).
void export_inference_weights(const std::string& checkpoint, const std::string& out);

// The same from a live StateStore (a training run's, say), without reading
// the checkpoint back: the inference tensors of `cfg`, with `metadata`
// added to the format and configuration.
void save_inference_weights(const std::string& out, StateStore& store, const models::MonoIndoorConfig& cfg,
                            const std::map<std::string, std::string>& metadata = {});

}  // namespace clg
