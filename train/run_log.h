#pragma once
// log.jsonl of a training run: one JSON record a line, each appended with a
// single write(2), so that a kill leaves no half line behind and a failed
// write (a full disk) is an error naming the file, not a silent gap. On
// --resume the log keeps what led to the checkpoint: records of steps
// after the checkpoint's step (run by a process that was killed before its
// next checkpoint) and a torn last line are dropped, since the resumed run
// writes those steps again.
#include <cstdint>
#include <nlohmann/json.hpp>
#include <string>

namespace clg {

class RunLog {
 public:
  RunLog() = default;
  ~RunLog();
  RunLog(const RunLog&) = delete;
  RunLog& operator=(const RunLog&) = delete;

  // A fresh log, or (resume_step >= 0) the existing one trimmed to the
  // records of steps up to resume_step.
  void open(const std::string& path, int64_t resume_step);
  void append(const nlohmann::json& record);
  const std::string& path() const { return path_; }

 private:
  std::string path_;
  int fd_ = -1;
};

// The complete records of steps up to `step` (records without a step, and
// lines that do not parse, are dropped), as the text of a log.
std::string log_records_up_to(const std::string& text, int64_t step);

}  // namespace clg
