#include "runtime/atomic_file.h"

#include <fcntl.h>
#include <signal.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>

#include "runtime/cl_error.h"

namespace clg {
namespace {

namespace fs = std::filesystem;

std::string parent_dir(const std::string& path) {
  const fs::path p = fs::path(path).parent_path();
  return p.empty() ? "." : p.string();
}

// <name>.tmp.<pid> files of processes that are gone: a SIGKILL during a
// write leaves its temporary (a checkpoint's is hundreds of MB), and the
// next writer of the same file clears it.
void remove_dead_temporaries(const std::string& path) {
  const std::string prefix = fs::path(path).filename().string() + ".tmp.";
  std::error_code ec;
  for (fs::directory_iterator it(parent_dir(path), ec), end; !ec && it != end; it.increment(ec)) {
    const std::string name = it->path().filename().string();
    if (name.size() <= prefix.size() || name.compare(0, prefix.size(), prefix) != 0) continue;
    const std::string digits = name.substr(prefix.size());
    if (digits.find_first_not_of("0123456789") != std::string::npos || digits.size() > 9) continue;
    const pid_t pid = static_cast<pid_t>(std::stol(digits));
    if (pid == ::getpid() || ::kill(pid, 0) == 0 || errno != ESRCH) continue;
    std::error_code rm;
    fs::remove(it->path(), rm);
  }
}

}  // namespace

AtomicFile::AtomicFile(std::string path) : path_(std::move(path)) {
  remove_dead_temporaries(path_);
  tmp_ = path_ + ".tmp." + std::to_string(::getpid());
  fd_ = ::open(tmp_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd_ < 0) {
    const int err = errno;
    throw Error(path_ + ": cannot create the temporary file " + tmp_ + " (" + std::strerror(err) + ")");
  }
}

AtomicFile::~AtomicFile() {
  if (committed_) return;
  if (fd_ >= 0) ::close(fd_);
  ::unlink(tmp_.c_str());
}

void AtomicFile::fail(const std::string& what, int err) {
  ::close(fd_);
  fd_ = -1;
  ::unlink(tmp_.c_str());
  std::string why = std::strerror(err);
  if (err == ENOSPC || err == EDQUOT) why += ": the disk is full";
  if (err == EFBIG) why += ": the file size limit (ulimit -f) or the file system's largest file is reached";
  throw Error(path_ + ": " + what + " failed (" + why + "); the previous " + fs::path(path_).filename().string() +
              ", if any, is untouched");
}

void AtomicFile::write(const void* data, size_t size) {
  if (fd_ < 0) throw Error(path_ + ": write after the file was committed or failed");
  const char* p = static_cast<const char*>(data);
  while (size > 0) {
    const ssize_t n = ::write(fd_, p, size);
    if (n < 0) {
      if (errno == EINTR) continue;
      fail("writing", errno);
    }
    p += n;
    size -= static_cast<size_t>(n);
  }
}

void AtomicFile::commit() {
  if (fd_ < 0) throw Error(path_ + ": commit after the file was committed or failed");
  // Data first: a rename that reaches the disk before the data would leave
  // an empty or partial file under the target's name after a power cut.
  if (::fsync(fd_) != 0) fail("flushing to disk", errno);
  if (::close(fd_) != 0) {
    fd_ = -1;
    const int err = errno;
    ::unlink(tmp_.c_str());
    throw Error(path_ + ": closing failed (" + std::strerror(err) + "); the previous file, if any, is untouched");
  }
  fd_ = -1;
  if (::rename(tmp_.c_str(), path_.c_str()) != 0) {
    const int err = errno;
    ::unlink(tmp_.c_str());
    throw Error(path_ + ": cannot rename " + tmp_ + " into place (" + std::strerror(err) + ")");
  }
  committed_ = true;
  sync_directory(parent_dir(path_));
}

void write_file_atomically(const std::string& path, std::string_view bytes) {
  AtomicFile f(path);
  f.write(bytes);
  f.commit();
}

void sync_directory(const std::string& dir) {
  // Best effort: the rename is done; a file system that cannot sync a
  // directory (some network ones) still has it.
  const int fd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (fd < 0) return;
  ::fsync(fd);
  ::close(fd);
}

}  // namespace clg
