// The safetensors reader and what eval, infer and export read from a
// weights file: the tensors' values, the stored model configuration, the
// configuration the tensors show and the inference weights of a checkpoint.
#include "fuzz/fuzz_input.h"
#include "graph/safetensors.h"
#include "train/weights_file.h"

CLGRAPH_FUZZ_TARGET(safetensors) {
  const auto path = (clg::fuzz::fresh_scratch() / "weights.safetensors").string();
  clg::fuzz::write_file(path, {reinterpret_cast<const char*>(data), size});
  clg::SafeTensors st;
  try {
    st = clg::read_safetensors(path);
  } catch (const std::exception& e) {
    clg::fuzz::expect_named(e, {path});
    return 0;
  }
  for (const auto& [name, t] : st.tensors) {
    try {
      (void)t.to_doubles();
    } catch (const std::exception& e) {
      clg::fuzz::expect_named(e, {name, t.dtype});
    }
  }
  try {
    (void)clg::stored_config(st, path);
  } catch (const std::exception& e) {
    clg::fuzz::expect_named(e, {path});
  }
  try {
    (void)clg::config_from_tensors(st).validate();
  } catch (const std::exception&) {
    // A configuration the tensors show but the model cannot build is
    // refused by validate(); what matters here is that reading it is safe.
  }
  try {
    (void)clg::inference_weights(st, path);
  } catch (const std::exception& e) {
    clg::fuzz::expect_named(e, {path});
  }
  return 0;
}
