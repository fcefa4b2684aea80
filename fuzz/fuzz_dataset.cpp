#include "fuzz/fuzz_dataset.h"

#include "fuzz/fuzz_input.h"

namespace clg::fuzz {

void open_and_load(const std::filesystem::path& root, const data::ReaderOptions& o) {
  std::vector<data::Sequence> seqs;
  try {
    seqs = data::open_dataset(root.string(), o);
  } catch (const std::exception& e) {
    expect_named(e, {root.string()});
    return;
  }
  for (const data::Sequence& s : seqs) {
    if (s.frames.empty()) fail("open_dataset returned the empty sequence '" + s.name + "'");
    for (size_t i : {size_t{0}, s.size() - 1}) {
      try {
        (void)s.load_image(i);
        (void)s.load_depth(i);
      } catch (const std::exception& e) {
        expect_named(e, {root.string()});
      }
    }
  }
}

}  // namespace clg::fuzz
