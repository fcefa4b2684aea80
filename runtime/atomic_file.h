#pragma once
// Files that a crash, a kill or a full disk never leave half-written: the
// bytes go to a temporary file beside the target (<path>.tmp.<pid>), which
// is flushed to the disk, renamed over the target and the rename flushed
// too (the directory's fsync). A reader, or the next run after a SIGKILL or
// a power cut, finds either the previous complete file or the new complete
// one. A failed write (ENOSPC, EFBIG, EIO) removes the temporary file, names
// the file and the system's reason, and leaves the previous file untouched.
#include <cstddef>
#include <string>
#include <string_view>

namespace clg {

class AtomicFile {
 public:
  // Creates the temporary file; removes the temporaries of this path that
  // processes which no longer run (killed mid-write) left behind.
  explicit AtomicFile(std::string path);
  ~AtomicFile();  // an uncommitted file's temporary is removed
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;

  void write(const void* data, size_t size);
  void write(std::string_view bytes) { write(bytes.data(), bytes.size()); }
  // fsync, rename over the target, fsync the directory.
  void commit();

  const std::string& path() const { return path_; }
  const std::string& temp_path() const { return tmp_; }

 private:
  [[noreturn]] void fail(const std::string& what, int err);

  std::string path_, tmp_;
  int fd_ = -1;
  bool committed_ = false;
};

// The whole file at once.
void write_file_atomically(const std::string& path, std::string_view bytes);

// Makes a rename or a newly created file in `dir` durable.
void sync_directory(const std::string& dir);

}  // namespace clg
