// The other readers' index files; the input's first byte picks the layout:
// 0 7-Scenes (frame pose.txt, TrainSplit.txt), 1 ScanNet (pose/0.txt,
// intrinsic_color.txt, intrinsic_depth.txt), 2 NYUv2 raw (INDEX.txt, an
// intrinsics file), 3 a plain folder (intrinsics.txt), 4 detection.
#include "fuzz/fuzz_dataset.h"
#include "fuzz/fuzz_input.h"

namespace {

using namespace clg::fuzz;
using clg::data::DatasetFormat;
namespace fs = std::filesystem;

DatasetFormat seven_scenes(const fs::path& root, const std::vector<std::string_view>& parts,
                           clg::data::ReaderOptions* o) {
  write_file(root / "seq-01" / "frame-000000.color.png", tiny_png());
  write_file(root / "seq-01" / "frame-000000.depth.png", tiny_png(true));
  write_file(root / "seq-01" / "frame-000000.pose.txt", parts[0]);
  if (!parts[1].empty()) {
    write_file(root / "TrainSplit.txt", parts[1]);
    o->split = "train";
  }
  return DatasetFormat::SevenScenes;
}

DatasetFormat scannet(const fs::path& root, const std::vector<std::string_view>& parts) {
  write_file(root / "color" / "0.png", tiny_png());
  write_file(root / "depth" / "0.png", tiny_png(true));
  write_file(root / "pose" / "0.txt", parts[0]);
  write_file(root / "intrinsic" / "intrinsic_color.txt", parts[1]);
  write_file(root / "intrinsic" / "intrinsic_depth.txt", parts[2]);
  return DatasetFormat::ScanNet;
}

DatasetFormat nyu_raw(const fs::path& root, const std::vector<std::string_view>& parts) {
  write_file(root / "r-1300000000.5-0.ppm", tiny_ppm());
  write_file(root / "r-1300000001.5-1.ppm", tiny_ppm());
  write_file(root / "INDEX.txt", parts[0]);
  if (!parts[1].empty()) write_file(root / "intrinsics.txt", parts[1]);
  return DatasetFormat::NYURaw;
}

}  // namespace

CLGRAPH_FUZZ_TARGET(index_files) {
  if (size == 0) return 0;
  const auto root = fresh_scratch() / "data";
  const auto parts = split(data + 1, size - 1, 3);
  clg::data::ReaderOptions o;
  switch (data[0] % 5) {
    case 0: o.format = seven_scenes(root, parts, &o); break;
    case 1: o.format = scannet(root, parts); break;
    case 2: o.format = nyu_raw(root, parts); break;
    case 3:
      write_file(root / "0.png", tiny_png());
      write_file(root / "intrinsics.txt", parts[0]);
      o.format = DatasetFormat::Folder;
      break;
    default:
      // Names from the input become files, so detection sees any layout.
      for (size_t i = 0; i < 3; ++i)
        if (!parts[i].empty() && parts[i].size() < 64 && parts[i].find_first_of(std::string_view("/\0", 2)) == std::string_view::npos &&
            parts[i] != "." && parts[i] != "..")
          write_file(root / std::string(parts[i]), tiny_png());
      write_file(root / "K.txt", "500 500 4 3\n");
      break;
  }
  open_and_load(root, o);
  return 0;
}
