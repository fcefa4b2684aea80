// Intrinsics files: K.txt, camera.txt, intrinsics.txt, calib.txt and
// ScanNet's 4x4 intrinsic_color.txt all go through read_intrinsics_file.
#include "fuzz/fuzz_input.h"
#include "train/dataset.h"

CLGRAPH_FUZZ_TARGET(intrinsics) {
  const auto path = (clg::fuzz::fresh_scratch() / "K.txt").string();
  clg::fuzz::write_file(path, {reinterpret_cast<const char*>(data), size});
  try {
    cv::Size image_size;
    (void)clg::data::read_intrinsics_file(path, &image_size);
  } catch (const std::exception& e) {
    clg::fuzz::expect_named(e, {path});
  }
  return 0;
}
