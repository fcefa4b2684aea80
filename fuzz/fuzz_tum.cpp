// TUM RGB-D: rgb.txt, depth.txt, groundtruth.txt and (where the input has
// a fourth part) camera.txt, beside two images and a depth map. Without
// camera.txt the folder's name (freiburg1) picks the published calibration
// and its undistortion.
#include "fuzz/fuzz_dataset.h"
#include "fuzz/fuzz_input.h"

CLGRAPH_FUZZ_TARGET(tum) {
  using namespace clg::fuzz;
  const auto root = fresh_scratch() / "rgbd_dataset_freiburg1_desk";
  const auto parts = split(data, size, 4);
  write_file(root / "rgb" / "1.0.png", tiny_png());
  write_file(root / "rgb" / "2.0.png", tiny_png());
  write_file(root / "depth" / "1.0.png", tiny_png(true));
  write_file(root / "rgb.txt", parts[0]);
  write_file(root / "depth.txt", parts[1]);
  write_file(root / "groundtruth.txt", parts[2]);
  if (!parts[3].empty()) write_file(root / "camera.txt", parts[3]);
  clg::data::ReaderOptions o;
  o.format = clg::data::DatasetFormat::TUM;
  open_and_load(root, o);
  return 0;
}
