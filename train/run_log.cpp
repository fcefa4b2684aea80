#include "train/run_log.h"

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <fstream>
#include <sstream>

#include "runtime/atomic_file.h"
#include "runtime/cl_error.h"

namespace clg {

std::string log_records_up_to(const std::string& text, int64_t step) {
  std::istringstream in(text);
  std::string kept;
  for (std::string line; std::getline(in, line);) {
    if (in.eof() && !text.empty() && text.back() != '\n') break;  // torn last line
    const nlohmann::json rec = nlohmann::json::parse(line, nullptr, false);
    if (!rec.is_object() || !rec.contains("step") || !rec["step"].is_number_integer()) continue;
    if (rec["step"].get<int64_t>() > step) continue;
    kept += line + "\n";
  }
  return kept;
}

RunLog::~RunLog() {
  if (fd_ >= 0) ::close(fd_);
}

void RunLog::open(const std::string& path, int64_t resume_step) {
  path_ = path;
  if (resume_step >= 0) {
    std::ifstream f(path, std::ios::binary);
    if (f) {
      const std::string text((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
      write_file_atomically(path, log_records_up_to(text, resume_step));
    }
  }
  const int flags = O_WRONLY | O_CREAT | O_APPEND | O_CLOEXEC | (resume_step >= 0 ? 0 : O_TRUNC);
  fd_ = ::open(path.c_str(), flags, 0644);
  if (fd_ < 0) throw Error("cannot write " + path + " (" + std::strerror(errno) + ")");
}

void RunLog::append(const nlohmann::json& record) {
  const std::string line = record.dump() + "\n";
  const ssize_t n = ::write(fd_, line.data(), line.size());
  if (n == static_cast<ssize_t>(line.size())) return;
  // A short write leaves a torn line, which the next --resume drops.
  const std::string why = n < 0 ? std::strerror(errno)
                                : "wrote " + std::to_string(n) + " of " + std::to_string(line.size()) +
                                      " bytes: the disk is full or the file size limit is reached";
  throw Error(path_ + ": cannot append the step record (" + why + ")");
}

}  // namespace clg
