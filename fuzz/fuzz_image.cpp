// The image loading path: the header probe that sizes every frame of a
// dataset without decoding it (probe_image_size, the project's own PNG,
// JPEG and PPM header parser), then Sequence::load_image and load_depth,
// which decode with OpenCV and convert to RGB and metres. The first byte
// picks the file's extension.
#include "fuzz/fuzz_input.h"
#include "train/dataset.h"

CLGRAPH_FUZZ_TARGET(image) {
  using namespace clg::fuzz;
  if (size == 0) return 0;
  static const char* const kExt[] = {".png", ".jpg", ".ppm", ".pgm", ".bmp", ".tif", ".npy"};
  const std::string ext = kExt[data[0] % 7];
  const auto path = (fresh_scratch() / ("frame" + ext)).string();
  write_file(path, {reinterpret_cast<const char*>(data + 1), size - 1});
  cv::Size sz;
  try {
    sz = clg::data::probe_image_size(path);
  } catch (const std::exception& e) {
    expect_named(e, {path});
    return 0;
  }
  if (sz.width <= 0 || sz.height <= 0)
    fail("probe_image_size returned " + std::to_string(sz.width) + "x" + std::to_string(sz.height) + " without an error");
  clg::data::Sequence s;
  s.root = path;
  s.width = sz.width;
  s.height = sz.height;
  clg::data::Frame f;
  f.image_path = path;
  f.depth_path = path;
  s.frames.push_back(f);
  try {
    (void)s.load_image(0);
  } catch (const std::exception& e) {
    expect_named(e, {path});
  }
  try {
    (void)s.load_depth(0);
  } catch (const std::exception& e) {
    expect_named(e, {path});
  }
  return 0;
}
