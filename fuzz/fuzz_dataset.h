#pragma once
// The dataset targets: a layout folder whose index files come from the
// input, opened as the training and evaluation commands open it, then the
// first and last frame of each sequence loaded.
#include <filesystem>

#include "train/dataset.h"

namespace clg::fuzz {

// open_dataset, then load_image and load_depth of the first and last frame
// of every sequence; every error must name a file under `root`.
void open_and_load(const std::filesystem::path& root, const data::ReaderOptions& o);

}  // namespace clg::fuzz
