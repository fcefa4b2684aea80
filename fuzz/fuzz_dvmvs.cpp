// DeepVideoMVS: poses.txt (one 4x4 per image) and K.txt, from the input
// (cut at the first NUL), beside two images and their depth maps.
#include "fuzz/fuzz_dataset.h"
#include "fuzz/fuzz_input.h"

CLGRAPH_FUZZ_TARGET(dvmvs) {
  using namespace clg::fuzz;
  const auto root = fresh_scratch() / "scene";
  const auto parts = split(data, size, 2);
  for (const char* n : {"0.png", "1.png"}) {
    write_file(root / "images" / n, tiny_png());
    write_file(root / "depth" / n, tiny_png(true));
  }
  write_file(root / "poses.txt", parts[0]);
  write_file(root / "K.txt", parts[1]);
  clg::data::ReaderOptions o;
  o.format = clg::data::DatasetFormat::DeepVideoMVS;
  open_and_load(root, o);
  return 0;
}
