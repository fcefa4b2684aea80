// Crash safety of `clgraph train`: SIGKILL at any moment leaves a
// checkpoint that loads and resumes, SIGTERM stops with a checkpoint, and a
// full disk or a file-size limit gives a clear error naming the file and
// leaves the previous checkpoint as it was.
#include <gtest/gtest.h>

#include <fcntl.h>
#include <signal.h>
#include <sys/mount.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <atomic>
#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "op_test_util.h"
#include "graph/safetensors.h"

namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

std::string binary() { return clg::test::clgraph_binary(); }

// The smallest training run: Monodepth2 at 64x64, batch 1 (at 32x32 the last encoder stage is 1x1, too small for batch norm), by default a
// checkpoint every step.
std::vector<std::string> train_args(const fs::path& out, int64_t steps, int checkpoint_every = 1) {
  return {"train", "--monodepth2", "--height", "64", "--width", "64", "--batch", "1", "--synthetic-frames", "6",
          "--val-frames", "3", "--no-eval", "--workers", "0", "--checkpoint-every", std::to_string(checkpoint_every), "--steps",
          std::to_string(steps), "--out", out.string()};
}

struct Child {
  pid_t pid = -1;
  fs::path output;  // stdout and stderr
};

// In a forked child: becomes clgraph with `args`.
[[noreturn]] void exec_clgraph(const std::vector<std::string>& args) {
  std::vector<char*> argv = {const_cast<char*>("clgraph")};
  for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
  argv.push_back(nullptr);
  execv(binary().c_str(), argv.data());
  _exit(127);
}

// Starts clgraph with `args`; with `file_size_limit` > 0, under that
// RLIMIT_FSIZE and with SIGXFSZ ignored, so that a write past it fails
// with EFBIG as a full disk fails with ENOSPC.
Child spawn(const std::vector<std::string>& args, const fs::path& output, rlim_t file_size_limit = 0) {
  Child c;
  c.output = output;
  c.pid = fork();
  if (c.pid == 0) {
    const int fd = ::open(output.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    dup2(fd, 1);
    dup2(fd, 2);
    if (file_size_limit > 0) {
      signal(SIGXFSZ, SIG_IGN);
      rlimit r{file_size_limit, file_size_limit};
      setrlimit(RLIMIT_FSIZE, &r);
    }
    exec_clgraph(args);
  }
  return c;
}

std::string read_all(const fs::path& p) {
  std::ifstream f(p, std::ios::binary);
  return {std::istreambuf_iterator<char>(f), std::istreambuf_iterator<char>()};
}

// Waits for the child to exit; returns its wait status.
int wait_for(const Child& c) {
  int status = 0;
  waitpid(c.pid, &status, 0);
  return status;
}

bool exited(const Child& c) {
  int status = 0;
  return waitpid(c.pid, &status, WNOHANG) == c.pid;
}

// Polls `ready` every millisecond for up to `seconds`; false on a timeout or
// when the child exits first.
template <class F>
bool wait_until(const Child& c, double seconds, F ready) {
  const auto end = Clock::now() + std::chrono::duration<double>(seconds);
  while (Clock::now() < end) {
    if (ready()) return true;
    int status = 0;
    if (waitpid(c.pid, &status, WNOHANG) == c.pid) return ready();
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
  }
  return false;
}

// The training step a checkpoint stores; fails the test when it does not load.
int64_t checkpoint_step(const fs::path& file) {
  const clg::SafeTensors st = clg::read_safetensors(file.string());
  EXPECT_EQ(st.metadata.at("format"), "clgraph-checkpoint-1");
  EXPECT_FALSE(st.tensors.empty());
  return std::stoll(st.metadata.at("step"));
}

std::vector<fs::path> temporaries(const fs::path& dir) {
  std::vector<fs::path> t;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.path().filename().string().find(".tmp.") != std::string::npos) t.push_back(e.path());
  return t;
}

struct TempDir {
  fs::path path;
  explicit TempDir(const std::string& name, const fs::path& base = fs::temp_directory_path())
      : path(base / ("clgraph_" + name + "_" + std::to_string(::getpid()))) {
    fs::remove_all(path);
    fs::create_directories(path);
  }
  ~TempDir() {
    std::error_code ec;
    fs::remove_all(path, ec);
  }
};

// One training process of the kill test: resumes (after the first), waits
// until it trains, then dies by SIGKILL at a random moment; on odd rounds
// the moment falls while it writes a checkpoint.
void train_and_kill(const fs::path& out, int round, std::mt19937& rng) {
  std::vector<std::string> args = train_args(out, 1000000);
  if (round > 0) args.insert(args.end(), {"--resume", (out / "checkpoint.safetensors").string()});
  const Child c = spawn(args, out.parent_path() / ("round" + std::to_string(round) + ".txt"));
  const fs::path ckpt = out / "checkpoint.safetensors";
  const fs::path temp = out / ("checkpoint.safetensors.tmp." + std::to_string(c.pid));
  const bool training = wait_until(c, 120, [&] {
    return read_all(c.output).find("training ") != std::string::npos && (round > 0 || fs::exists(ckpt));
  });
  if (!training) {
    kill(c.pid, SIGKILL);
    wait_for(c);
    FAIL() << "round " << round << ": the run did not start training:\n" << read_all(c.output);
  }
  if (round > 0) {
    const std::string out_text = read_all(c.output);
    EXPECT_NE(out_text.find("resumed " + ckpt.string() + " at step "), std::string::npos) << out_text;
  }
  if (round % 2 == 1) {
    EXPECT_TRUE(wait_until(c, 60, [&] { return fs::exists(temp); })) << "round " << round << ": no checkpoint write seen";
    std::this_thread::sleep_for(std::chrono::microseconds(std::uniform_int_distribution<int>(0, 20000)(rng)));
  } else {
    std::this_thread::sleep_for(std::chrono::milliseconds(std::uniform_int_distribution<int>(0, 1500)(rng)));
  }
  ASSERT_FALSE(exited(c)) << "round " << round << ": the run ended before the kill:\n" << read_all(c.output);
  kill(c.pid, SIGKILL);
  const int status = wait_for(c);
  ASSERT_TRUE(WIFSIGNALED(status) && WTERMSIG(status) == SIGKILL) << "round " << round;
}

// `rounds` runs killed by SIGKILL, each resuming the last one's checkpoint,
// then one that resumes and runs to its end. The folder is in memory where
// /dev/shm exists: a kill ends the process, not the machine, so what is
// tested holds on any file system, and 20 rounds of 430 MB checkpoints stay
// off the shared disk.
void kill_and_resume(int rounds) {
  TempDir dir("kill9", fs::is_directory("/dev/shm") ? fs::path("/dev/shm") : fs::temp_directory_path());
  const fs::path out = dir.path / "run";
  std::mt19937 rng(std::random_device{}());
  int64_t last_step = 0;
  for (int round = 0; round < rounds; ++round) {
    train_and_kill(out, round, rng);
    if (::testing::Test::HasFatalFailure()) return;
    int64_t step = 0;
    ASSERT_NO_THROW(step = checkpoint_step(out / "checkpoint.safetensors")) << "round " << round;
    EXPECT_GE(step, last_step) << "round " << round << ": the checkpoint went back";
    // (Absent only when the first kill fell between the first checkpoint
    // and the first weights file.)
    if (fs::exists(out / "weights.safetensors")) {
      EXPECT_NO_THROW(clg::read_safetensors((out / "weights.safetensors").string())) << "round " << round;
    }
    last_step = step;
  }
  // A last resume runs to its end: two more steps, exit 0, and no
  // temporary file of a killed writer is left.
  auto args = train_args(out, last_step + 2);
  args.insert(args.end(), {"--resume", (out / "checkpoint.safetensors").string()});
  const Child c = spawn(args, dir.path / "final.txt");
  const int status = wait_for(c);
  ASSERT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << read_all(c.output);
  EXPECT_EQ(checkpoint_step(out / "checkpoint.safetensors"), last_step + 2);
  EXPECT_TRUE(temporaries(out).empty()) << temporaries(out).front();
  // log.jsonl holds each step once, in order: the records of steps that a
  // killed run did after its last checkpoint are dropped on resume.
  std::ifstream log(out / "log.jsonl");
  int64_t expect = 1;
  for (std::string line; std::getline(log, line); ++expect)
    ASSERT_EQ(nlohmann::json::parse(line).at("step").get<int64_t>(), expect) << line;
  EXPECT_EQ(expect, last_step + 3);
}

// Twenty processes start, resume and die: about 5 s each on 2 cores, over
// the default suite's 2 minutes, hence a Long suite.
TEST(CrashLong, TwentySigkillsEachLeaveACheckpointThatResumes) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  kill_and_resume(20);
}

// The same in the default suite: one kill at a random moment, one during a
// checkpoint write.
TEST(Crash, TwoSigkillsEachLeaveACheckpointThatResumes) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  kill_and_resume(2);
}

TEST(Crash, SigtermStopsAfterTheStepWithACheckpoint) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  TempDir dir("sigterm");
  const fs::path out = dir.path / "run";
  // No periodic checkpoint: the one there is, the stop wrote.
  const Child c = spawn(train_args(out, 1000000, 0), dir.path / "output.txt");
  ASSERT_TRUE(wait_until(c, 120, [&] {
    std::ifstream f(out / "log.jsonl");
    int lines = 0;
    for (std::string l; std::getline(f, l);) ++lines;
    return lines >= 2;
  })) << read_all(c.output);
  EXPECT_FALSE(fs::exists(out / "checkpoint.safetensors"));
  kill(c.pid, SIGTERM);
  const int status = wait_for(c);
  ASSERT_TRUE(WIFEXITED(status)) << "the run died of SIGTERM instead of stopping:\n" << read_all(c.output);
  EXPECT_EQ(WEXITSTATUS(status), 128 + SIGTERM);
  EXPECT_NE(read_all(c.output).find("checkpoint (interrupted)"), std::string::npos) << read_all(c.output);
  EXPECT_GE(checkpoint_step(out / "checkpoint.safetensors"), 2);
}

// A first run's checkpoint at step 1, and its bytes.
std::string first_checkpoint(const fs::path& dir, const fs::path& out) {
  const Child c = spawn(train_args(out, 1), dir / "first.txt");
  const int status = wait_for(c);
  EXPECT_TRUE(WIFEXITED(status) && WEXITSTATUS(status) == 0) << read_all(c.output);
  return read_all(out / "checkpoint.safetensors");
}

// Resumes `out`'s checkpoint for two more steps, expects the write of the
// next checkpoint to fail with `reason`, and the old checkpoint unchanged.
void expect_refused_write(const fs::path& dir, const fs::path& out, const std::string& before,
                          const std::string& reason, rlim_t file_size_limit) {
  auto args = train_args(out, 3);
  args.insert(args.end(), {"--resume", (out / "checkpoint.safetensors").string()});
  const Child c = spawn(args, dir / "second.txt", file_size_limit);
  const int status = wait_for(c);
  const std::string text = read_all(c.output);
  ASSERT_TRUE(WIFEXITED(status)) << "the run crashed:\n" << text;
  EXPECT_EQ(WEXITSTATUS(status), 1) << text;
  const std::string expected = (out / "checkpoint.safetensors").string() + ": writing failed (" + reason;
  EXPECT_NE(text.find(expected), std::string::npos) << "expected '" << expected << "' in:\n" << text;
  EXPECT_NE(text.find("the previous checkpoint.safetensors, if any, is untouched"), std::string::npos) << text;
  EXPECT_TRUE(read_all(out / "checkpoint.safetensors") == before) << "the previous checkpoint changed";
  EXPECT_EQ(checkpoint_step(out / "checkpoint.safetensors"), 1);
  EXPECT_TRUE(temporaries(out).empty()) << temporaries(out).front();
}

TEST(Crash, FileSizeLimitGivesAClearErrorAndKeepsTheCheckpoint) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  TempDir dir("efbig");
  const fs::path out = dir.path / "run";
  const std::string before = first_checkpoint(dir.path, out);
  ASSERT_FALSE(before.empty());
  expect_refused_write(dir.path, out, before, std::strerror(EFBIG), before.size() / 2);
}

// The disk fills while a step's record is appended to log.jsonl: once the
// resumed run has logged a step, its file size limit is lowered to just
// above the log's size (prlimit; no kernel is built after the first step
// with staged builds and the build helper off). The run stops with an error
// that names the log, the checkpoint stays as it was, and the next resume
// drops the torn line and the records past the checkpoint, so each step is
// in the log once.
TEST(Crash, FullDiskDuringALogAppendStopsAndTheNextResumeDropsTheTornLine) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  TempDir dir("logfull");
  const fs::path out = dir.path / "run";
  const std::string before = first_checkpoint(dir.path, out);
  ASSERT_FALSE(before.empty());
  const uintmax_t first_log = fs::file_size(out / "log.jsonl");
  ::setenv("CLGRAPH_STAGED_BUILDS", "0", 1);
  ::setenv("CLGRAPH_BUILD_HELPER", "0", 1);
  auto args = train_args(out, 1000000, 0);
  args.insert(args.end(), {"--resume", (out / "checkpoint.safetensors").string()});
  // The limit holds for every file the process writes, so its output goes
  // to a pipe, which it does not limit; SIGXFSZ is ignored, as in spawn().
  int pipe_fds[2];
  ASSERT_EQ(::pipe(pipe_fds), 0);
  Child c;
  c.pid = fork();
  if (c.pid == 0) {
    dup2(pipe_fds[1], 1);
    dup2(pipe_fds[1], 2);
    ::close(pipe_fds[0]);
    signal(SIGXFSZ, SIG_IGN);
    exec_clgraph(args);
  }
  ::close(pipe_fds[1]);
  ::unsetenv("CLGRAPH_STAGED_BUILDS");
  ::unsetenv("CLGRAPH_BUILD_HELPER");
  const bool logged = wait_until(c, 120, [&] {
    std::error_code ec;
    return fs::file_size(out / "log.jsonl", ec) > first_log && !ec;
  });
  bool limited = false;
  if (logged) {
    const rlimit low{static_cast<rlim_t>(fs::file_size(out / "log.jsonl")) + 40, rlim_t(1) << 40};
    limited = ::prlimit(c.pid, RLIMIT_FSIZE, &low, nullptr) == 0;
    EXPECT_TRUE(limited) << "prlimit: " << std::strerror(errno);
  }
  if (!limited) kill(c.pid, SIGKILL);
  // A run that goes on despite the limit would train for ever: it is killed
  // after two minutes, and the checks below fail.
  std::atomic<bool> ended{false};
  std::thread watchdog([&] {
    for (int i = 0; i < 1200 && !ended; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(100));
    if (!ended) kill(c.pid, SIGKILL);
  });
  std::string text;  // read to the end before the wait: a full pipe would stop the child
  char buf[4096];
  for (ssize_t n; (n = ::read(pipe_fds[0], buf, sizeof buf)) > 0;) text.append(buf, static_cast<size_t>(n));
  ::close(pipe_fds[0]);
  const int status = wait_for(c);
  ended = true;
  watchdog.join();
  ASSERT_TRUE(logged) << "the resumed run logged no step:\n" << text;
  ASSERT_TRUE(WIFEXITED(status)) << "the run crashed:\n" << text;
  EXPECT_EQ(WEXITSTATUS(status), 1) << text;
  // A short write where the limit cuts a record, EFBIG where a record was
  // appended between the size read and the limit.
  const std::string expected = (out / "log.jsonl").string() + ": cannot append the step record (";
  EXPECT_NE(text.find(expected), std::string::npos) << "expected '" << expected << "' in:\n" << text;
  EXPECT_TRUE(text.find("the disk is full or the file size limit is reached") != std::string::npos ||
              text.find(std::strerror(EFBIG)) != std::string::npos)
      << text;
  EXPECT_TRUE(read_all(out / "checkpoint.safetensors") == before) << "the checkpoint changed";

  auto resume = train_args(out, 3, 0);
  resume.insert(resume.end(), {"--resume", (out / "checkpoint.safetensors").string()});
  const Child again = spawn(resume, dir.path / "third.txt");
  const int again_status = wait_for(again);
  ASSERT_TRUE(WIFEXITED(again_status) && WEXITSTATUS(again_status) == 0) << read_all(again.output);
  EXPECT_EQ(checkpoint_step(out / "checkpoint.safetensors"), 3);
  std::ifstream log(out / "log.jsonl");
  int64_t expect = 1;
  for (std::string line; std::getline(log, line); ++expect)
    ASSERT_EQ(nlohmann::json::parse(line).at("step").get<int64_t>(), expect) << line;
  EXPECT_EQ(expect, 4);
}

TEST(Crash, FullDiskGivesAClearErrorAndKeepsTheCheckpoint) {
  if (!fs::exists(binary())) GTEST_SKIP() << binary() << " is not built";
  if (::geteuid() != 0) GTEST_SKIP() << "a full disk is a small tmpfs, which only root can mount (not root here)";
  TempDir dir("enospc");
  const std::string before = first_checkpoint(dir.path, dir.path / "first");
  ASSERT_FALSE(before.empty());
  // Room for the checkpoint, the weights and the log, and half of a second
  // checkpoint: its write runs out of space.
  const fs::path out = dir.path / "full";
  fs::create_directories(out);
  const size_t weights = fs::file_size(dir.path / "first" / "weights.safetensors");
  const std::string size = "size=" + std::to_string(before.size() + weights + before.size() / 2 + (1 << 20));
  if (::mount("tmpfs", out.c_str(), "tmpfs", 0, size.c_str()) != 0)
    GTEST_SKIP() << "cannot mount a tmpfs on " << out << " (" << std::strerror(errno) << ")";
  struct Unmount {
    fs::path p;
    ~Unmount() { ::umount2(p.c_str(), MNT_DETACH); }
  } unmount{out};
  for (const char* f : {"checkpoint.safetensors", "weights.safetensors", "log.jsonl"})
    fs::copy_file(dir.path / "first" / f, out / f);
  expect_refused_write(dir.path, out, before, std::strerror(ENOSPC), 0);
}

}  // namespace
