// EuRoC MAV: cam0/data.csv, cam0/sensor.yaml and the ground truth's
// data.csv, beside two images.
#include "fuzz/fuzz_dataset.h"
#include "fuzz/fuzz_input.h"

CLGRAPH_FUZZ_TARGET(euroc) {
  using namespace clg::fuzz;
  const auto root = fresh_scratch() / "V1_01";
  const auto cam = root / "mav0" / "cam0";
  const auto parts = split(data, size, 3);
  write_file(cam / "data" / "1000.png", tiny_png());
  write_file(cam / "data" / "2000.png", tiny_png());
  write_file(cam / "data.csv", parts[0]);
  write_file(cam / "sensor.yaml", parts[1]);
  write_file(root / "mav0" / "state_groundtruth_estimate0" / "data.csv", parts[2]);
  clg::data::ReaderOptions o;
  o.format = clg::data::DatasetFormat::EuRoC;
  open_and_load(root, o);
  return 0;
}
