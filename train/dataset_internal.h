#pragma once
// Shared between dataset.cpp and dataset_readers.cpp; not a public interface.
#include <filesystem>
#include <string>
#include <vector>

#include "train/dataset.h"

namespace clg::data::detail {

namespace fs = std::filesystem;

[[noreturn]] void fail(const std::string& msg);
std::string read_text(const fs::path& p);
// Whitespace/comma separated numbers of one line; a non-number throws naming file:line.
std::vector<double> parse_numbers(const std::string& line, const fs::path& file, size_t line_no);
// Non-empty, non-comment ('#' or '%') lines with their 1-based numbers.
std::vector<std::pair<size_t, std::string>> data_lines(const fs::path& file);
std::vector<fs::path> list_images(const fs::path& dir);
bool is_image_ext(const fs::path& p);
bool is_video_ext(const fs::path& p);
Eigen::Matrix4d pose_from_numbers(const std::vector<double>& v, const fs::path& file, size_t line_no);
Eigen::Matrix4d pose_from_tq(double tx, double ty, double tz, double qx, double qy, double qz, double qw);
// Checks every image (and depth) header: one size for all, readable headers.
void validate_sizes(Sequence& s);
// Applies crop/undistortion bookkeeping to K and size.
void setup_undistortion(Sequence& s, const std::vector<double>& dist, bool enable);
void apply_crop(Sequence& s, int border);
void limit_frames(Sequence& s, int max_frames);
// "frame-000012.color.png" (or .color.jpg) -> "frame-000012"; empty for any
// other name. Detection and the 7-Scenes reader share it.
std::string seven_scenes_stem(const std::string& file_name);
// Nearest timestamp within tol in a sorted vector; -1 when none.
long nearest_index(const std::vector<double>& sorted, double t, double tol);

std::vector<Sequence> read_deepvideomvs(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_tum(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_7scenes(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_scannet(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_euroc(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_nyu_raw(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_nyu_labelled(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_folder(const fs::path& root, const ReaderOptions& o);
std::vector<Sequence> read_video(const fs::path& file, const ReaderOptions& o);

}  // namespace clg::data::detail
