// The .npy reader (depth maps of NYUv2 labelled exports, eval predictions).
#include "fuzz/fuzz_input.h"
#include "train/eval_io.h"

CLGRAPH_FUZZ_TARGET(npy) {
  const auto path = (clg::fuzz::fresh_scratch() / "depth.npy").string();
  clg::fuzz::write_file(path, {reinterpret_cast<const char*>(data), size});
  try {
    (void)clg::data::read_npy_header(path);
  } catch (const std::exception& e) {
    clg::fuzz::expect_named(e, {path});
  }
  try {
    const clg::data::NpyArray a = clg::data::load_npy(path);
    size_t n = 1;
    for (int64_t d : a.shape) n *= static_cast<size_t>(d);
    if (n != a.data.size()) clg::fuzz::fail("load_npy returned " + std::to_string(a.data.size()) + " values for a shape of " + std::to_string(n));
  } catch (const std::exception& e) {
    clg::fuzz::expect_named(e, {path});
  }
  return 0;
}
