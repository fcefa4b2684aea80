#include "runtime/build_helper.h"

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <sstream>
#include <thread>

#include "runtime/cl_error.h"
#include "runtime/runtime.h"

namespace clg {
namespace fs = std::filesystem;

namespace {

// Work files are text, one item per line, with every string hex-encoded so
// that build options with spaces stay one field.
std::string to_hex(const std::string& s) {
  static const char* digits = "0123456789abcdef";
  std::string out;
  out.reserve(2 * s.size() + 1);
  out += 'x';  // never empty, so that >> reads an empty string back
  for (unsigned char c : s) {
    out += digits[c >> 4];
    out += digits[c & 15];
  }
  return out;
}

std::string from_hex(const std::string& h) {
  if (h.empty() || h[0] != 'x' || h.size() % 2 != 1) throw Error("build helper: malformed field '" + h + "'");
  auto nibble = [&](char c) -> int {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    throw Error("build helper: malformed field '" + h + "'");
  };
  std::string out;
  for (size_t i = 1; i + 1 < h.size(); i += 2) out += static_cast<char>(nibble(h[i]) * 16 + nibble(h[i + 1]));
  return out;
}

std::string encode(const std::vector<std::pair<std::string, std::string>>& programs) {
  std::ostringstream os;
  for (const auto& [family, options] : programs) os << to_hex(family) << ' ' << to_hex(options) << '\n';
  return os.str();
}

std::string encode(const std::vector<std::pair<std::string, std::vector<std::string>>>& bundles) {
  std::ostringstream os;
  for (const auto& [family, members] : bundles) {
    os << to_hex(family);
    for (const auto& m : members) os << ' ' << to_hex(m);
    os << '\n';
  }
  return os.str();
}

std::string encode(const std::vector<HelperLaunch>& launches) {
  std::ostringstream os;
  for (const auto& l : launches) {
    os << to_hex(l.family) << ' ' << to_hex(l.options) << ' ' << to_hex(l.kernel) << ' ' << l.dims;
    for (size_t g : l.global) os << ' ' << g;
    for (size_t g : l.local) os << ' ' << g;
    os << ' ' << l.args.size();
    for (const auto& a : l.args) {
      if (a.kind == HelperArg::Mem) os << " m " << a.bytes << ' ' << a.slack;
      if (a.kind == HelperArg::Local) os << " l " << a.bytes;
      if (a.kind == HelperArg::Value)
        os << " v " << to_hex(std::string(a.value.begin(), a.value.end()));
    }
    os << '\n';
  }
  return os.str();
}

HelperLaunch decode_launch(const std::string& line) {
  std::istringstream is(line);
  HelperLaunch l;
  std::string family, options, kernel;
  size_t nargs = 0;
  is >> family >> options >> kernel >> l.dims;
  for (size_t& g : l.global) is >> g;
  for (size_t& g : l.local) is >> g;
  is >> nargs;
  if (!is || l.dims < 1 || l.dims > 3 || nargs > 256) throw Error("build helper: malformed launch line");
  l.family = from_hex(family), l.options = from_hex(options), l.kernel = from_hex(kernel);
  for (size_t i = 0; i < nargs; ++i) {
    std::string kind, v;
    is >> kind >> v;
    if (!is) throw Error("build helper: malformed argument of " + l.kernel);
    HelperArg a;
    if (kind == "m" || kind == "l") {
      a.kind = kind == "m" ? HelperArg::Mem : HelperArg::Local;
      a.bytes = std::stoull(v);
      if (kind == "m" && !(is >> a.slack)) throw Error("build helper: malformed buffer argument of " + l.kernel);
    } else {
      std::string bytes = from_hex(v);
      a.value.assign(bytes.begin(), bytes.end());
    }
    l.args.push_back(std::move(a));
  }
  return l;
}

std::vector<std::string> read_lines(const std::string& path) {
  std::ifstream f(path);
  std::vector<std::string> lines;
  for (std::string line; std::getline(f, line);)
    if (!line.empty()) lines.push_back(line);
  return lines;
}

// The helper's end of the socket: commands in, reports out.
class Channel {
 public:
  explicit Channel(int fd) : fd_(fd) {}
  // The next command; false at the end (the parent asked us to stop).
  bool next(std::string& line, bool block) {
    for (;;) {
      size_t nl = buf_.find('\n');
      if (nl != std::string::npos) {
        line = buf_.substr(0, nl);
        buf_.erase(0, nl + 1);
        return true;
      }
      if (eof_) return false;
      if (!block) {
        pollfd p{fd_, POLLIN, 0};
        if (poll(&p, 1, 0) <= 0) return false;
      }
      char tmp[4096];
      ssize_t n = ::read(fd_, tmp, sizeof tmp);
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) {
        eof_ = true;
        return false;
      }
      buf_.append(tmp, static_cast<size_t>(n));
      if (!block && buf_.find('\n') == std::string::npos) return false;
    }
  }
  // Between items: has the parent closed its end?
  bool stop_requested() {
    if (!eof_) {
      pollfd p{fd_, POLLIN, 0};
      if (poll(&p, 1, 0) > 0) {
        char tmp[4096];
        ssize_t n = ::read(fd_, tmp, sizeof tmp);
        if (n <= 0) eof_ = true;
        else buf_.append(tmp, static_cast<size_t>(n));
      }
    }
    return eof_;
  }
  void report(const std::string& line) {
    std::string s = line.substr(0, 400) + "\n";
    for (char& c : s)
      if (c == '\n' && &c != &s.back()) c = ' ';
    (void)!::send(fd_, s.data(), s.size(), MSG_NOSIGNAL);
  }

 private:
  int fd_;
  std::string buf_;
  bool eof_ = false;
};

// Host memory for one of the helper's buffers that ends where an
// inaccessible page begins (up to the device's base-address alignment
// before it) and starts less than a page after another: a kernel that reads
// past the slack its launch declared faults here, in the helper, whose
// death the parent reports (first_error), instead of reading whatever lies
// beside the buffer.
class GuardedBlock {
 public:
  GuardedBlock(size_t bytes, size_t align) {
    const size_t page = static_cast<size_t>(sysconf(_SC_PAGESIZE));
    const size_t body = (bytes + align + page - 1) / page * page;
    map_bytes_ = body + 2 * page;
    map_ = mmap(nullptr, map_bytes_, PROT_NONE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (map_ == MAP_FAILED) throw Error("build helper: cannot map " + std::to_string(map_bytes_) + " bytes");
    char* lo = static_cast<char*>(map_) + page;
    if (mprotect(lo, body, PROT_READ | PROT_WRITE) != 0) {
      munmap(map_, map_bytes_);
      throw Error("build helper: cannot unprotect a buffer of " + std::to_string(bytes) + " bytes");
    }
    const uintptr_t end = reinterpret_cast<uintptr_t>(lo + body);
    data_ = reinterpret_cast<void*>((end - bytes) / align * align);
  }
  ~GuardedBlock() { munmap(map_, map_bytes_); }
  GuardedBlock(const GuardedBlock&) = delete;
  GuardedBlock& operator=(const GuardedBlock&) = delete;
  void* data() const { return data_; }

 private:
  void* map_ = nullptr;
  size_t map_bytes_ = 0;
  void* data_ = nullptr;
};

void run_launch(Runtime& rt, const HelperLaunch& l) {
  cl_kernel k = rt.create_kernel(l.family, l.kernel, l.options);
  cl_uint align_bits = 0;
  clGetDeviceInfo(rt.device().id, CL_DEVICE_MEM_BASE_ADDR_ALIGN, sizeof align_bits, &align_bits, nullptr);
  const size_t align = std::max<size_t>(64, align_bits / 8);
  std::vector<cl_mem> mems;
  std::vector<std::unique_ptr<GuardedBlock>> blocks;
  auto release = [&] {
    // Views before the buffers they are in, and those before their memory.
    for (auto m = mems.rbegin(); m != mems.rend(); ++m) clReleaseMemObject(*m);
    clReleaseKernel(k);
    blocks.clear();
  };
  try {
    for (size_t i = 0; i < l.args.size(); ++i) {
      const auto& a = l.args[i];
      const auto idx = static_cast<cl_uint>(i);
      if (a.kind == HelperArg::Mem) {
        cl_int err = CL_SUCCESS;
        size_t bytes = std::max<size_t>(a.bytes, 16);
        blocks.push_back(std::make_unique<GuardedBlock>(bytes + 2 * a.slack, align));
        cl_mem block = clCreateBuffer(rt.context(), CL_MEM_READ_WRITE | CL_MEM_USE_HOST_PTR, bytes + 2 * a.slack,
                                      blocks.back()->data(), &err);
        if (err != CL_SUCCESS) throw_cl_error(err, "clCreateBuffer for " + l.kernel);
        mems.push_back(block);
        // Zeros, so that indices read from memory (pooling's argmax) stay
        // in range.
        rt.fill_zero(block, 0, bytes + 2 * a.slack, l.kernel + " argument");
        cl_mem m = block;
        if (a.slack) {
          cl_buffer_region region{a.slack, bytes};
          m = clCreateSubBuffer(block, CL_MEM_READ_WRITE, CL_BUFFER_CREATE_TYPE_REGION, &region, &err);
          if (err != CL_SUCCESS) throw_cl_error(err, "clCreateSubBuffer for " + l.kernel);
          mems.push_back(m);
        }
        CLG_CHECK(clSetKernelArg(k, idx, sizeof(cl_mem), &m), "clSetKernelArg of " + l.kernel);
      } else if (a.kind == HelperArg::Local) {
        CLG_CHECK(clSetKernelArg(k, idx, a.bytes, nullptr), "clSetKernelArg of " + l.kernel);
      } else {
        CLG_CHECK(clSetKernelArg(k, idx, a.value.size(), a.value.data()), "clSetKernelArg of " + l.kernel);
      }
    }
    // One work-group: PoCL's compiled variant depends on the work-group
    // size (and a zero offset), not on the number of groups, and group 0
    // touches a subset of what the real launch does.
    size_t global[3];
    for (int d = 0; d < 3; ++d) global[d] = l.local[0] ? l.local[d] : l.global[d];
    CLG_CHECK(clEnqueueNDRangeKernel(rt.queue(), k, l.dims, nullptr, global, l.local[0] ? l.local : nullptr, 0,
                                     nullptr, nullptr),
              "enqueueing " + l.kernel);
    rt.finish();
  } catch (...) {
    release();
    throw;
  }
  release();
}

}  // namespace

std::string this_executable() {
  std::error_code ec;
  auto p = fs::read_symlink("/proc/self/exe", ec);
  return ec ? std::string() : p.string();
}

namespace {

// A line of a "bundles" or "merged" command: the family (bundles) or the
// options (merged), then the members or families, hex-encoded. Defined at
// once, so that launches of their kernels find them, and built by the first
// of those: the parent builds its bundles first, while this process builds
// the other programs (merged ones included), and it has finished them (they
// are in PoCL's cache) before it records the launches.
void define_group(Runtime& rt, const std::string& what, const std::string& line) {
  std::istringstream ls(line);
  std::string head, item;
  ls >> head;
  std::vector<std::string> items;
  while (ls >> item) items.push_back(from_hex(item));
  if (items.empty()) throw Error("build helper: a " + what + " line without members");
  if (what == "bundles")
    rt.cold_start().define_bundle(from_hex(head), items);
  else
    rt.cold_start().define_merged(from_hex(head), items);
}

// The helper's queue. A stack: the newest work first, each batch from its
// end. The parent runs its step from the front while it is still recording
// the rest, so the latest launches are the ones it reaches last. Deferred
// launches (specialised builds of kernels whose generic builds the parent
// runs first) wait until everything else is done.
class HelperQueue {
 public:
  HelperQueue(Runtime& rt, Channel& ch) : rt_(rt), ch_(ch) {}

  // A command from the parent: the kind and the file that lists its items.
  void take(const std::string& cmd) {
    ++commands_;
    std::istringstream is(cmd);
    std::string what, path;
    is >> what >> path;
    for (auto& line : read_lines(path)) {
      if (what == "bundles" || what == "merged") {
        try {
          define_group(rt_, what, line);
        } catch (const std::exception& e) {
          ch_.report(std::string("E ") + e.what());
        }
      } else if (what == "deferred") {
        deferred_.push_back(std::move(line));
      } else {
        work_.emplace_back(what, std::move(line));
      }
    }
    std::error_code ec;
    fs::remove(path, ec);
  }

  // The next item; false when there is none, deferred ones included.
  bool next(std::pair<std::string, std::string>* item) {
    if (work_.empty() && !deferred_.empty()) {
      // In the order sent: the parent's first launches first.
      std::reverse(deferred_.begin(), deferred_.end());
      for (auto& line : deferred_) work_.emplace_back("launches", std::move(line));
      deferred_.clear();
    }
    if (work_.empty()) return false;
    *item = std::move(work_.back());
    work_.pop_back();
    return true;
  }

  void run(const std::pair<std::string, std::string>& item) {
    const auto& [what, line] = item;
    try {
      if (what == "programs") {
        std::istringstream ls(line);
        std::string family, options;
        ls >> family >> options;
        rt_.program(from_hex(family), from_hex(options));
        ch_.report("P");
      } else if (what == "launches") {
        run_launch(rt_, decode_launch(line));
        ch_.report("K");
      }
    } catch (const std::exception& e) {
      ch_.report(std::string("E ") + e.what());
    }
  }

  long commands() const { return commands_; }

 private:
  Runtime& rt_;
  Channel& ch_;
  std::vector<std::pair<std::string, std::string>> work_;  // (kind, line)
  std::vector<std::string> deferred_;
  long commands_ = 0;
};

}  // namespace

int build_helper_main(int argc, char** argv) {
  if (argc < 3) return 2;
  Channel ch(0);
  std::unique_ptr<Runtime> rt;
  try {
    RuntimeOptions o;
    o.device = argv[2];
    o.disk_cache = DiskCache::Off;
    rt = std::make_unique<Runtime>(o);
  } catch (const std::exception& e) {
    ch.report(std::string("E ") + e.what());
    return 1;
  }
  HelperQueue queue(*rt, ch);
  std::pair<std::string, std::string> item;
  for (std::string cmd;;) {
    while (ch.next(cmd, false)) queue.take(cmd);
    if (!queue.next(&item)) {
      // Idle: say so (commands taken, programs built), then wait.
      ch.report("I " + std::to_string(queue.commands()) + " " + std::to_string(rt->cache_stats().source_builds));
      if (!ch.next(cmd, true)) return 0;
      queue.take(cmd);
      continue;
    }
    if (ch.stop_requested()) return 0;
    queue.run(item);
  }
}

BuildHelper::BuildHelper(const std::string& exe, int device_index) {
  int sv[2];
  if (socketpair(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0, sv) != 0) {
    report_.first_error = std::string("socketpair: ") + std::strerror(errno);
    return;
  }
  int devnull = open("/dev/null", O_RDWR | O_CLOEXEC);
  std::string index = std::to_string(device_index);
  std::vector<char*> args = {const_cast<char*>(exe.c_str()), const_cast<char*>(kBuildHelperFlag),
                             const_cast<char*>(index.c_str()), nullptr};
  pid_t parent = getpid();
  pid_t pid = fork();
  if (pid == 0) {
    // Only async-signal-safe calls between fork and exec (the parent has
    // threads). The helper dies with its parent, and prints nothing: its
    // output would mix into ours (--json).
    prctl(PR_SET_PDEATHSIG, SIGKILL);
    if (getppid() != parent) _exit(0);
    dup2(sv[1], 0);
    if (devnull >= 0) {
      dup2(devnull, 1);
      dup2(devnull, 2);
    }
    execv(exe.c_str(), args.data());
    _exit(127);
  }
  close(sv[1]);
  if (devnull >= 0) close(devnull);
  if (pid < 0) {
    report_.first_error = std::string("fork: ") + std::strerror(errno);
    close(sv[0]);
    return;
  }
  pid_ = pid;
  fd_ = sv[0];
  report_.started = true;
}

BuildHelper::~BuildHelper() { stop(); }

void BuildHelper::send_file(const std::string& command, const std::string& contents) {
  if (!running() || contents.empty()) return;
  std::error_code ec;
  std::string tmpl = (fs::temp_directory_path(ec) / "clgraph-helper-XXXXXX").string();
  int fd = mkstemp(tmpl.data());
  if (fd < 0) return;
  bool ok = ::write(fd, contents.data(), contents.size()) == static_cast<ssize_t>(contents.size());
  close(fd);
  files_.push_back(tmpl);
  if (!ok) return;
  std::string line = command + " " + tmpl + "\n";
  ++sent_;
  if (::send(fd_, line.data(), line.size(), MSG_NOSIGNAL) != static_cast<ssize_t>(line.size())) {
    report_.errors++;
    if (report_.first_error.empty()) report_.first_error = "the helper stopped reading its work";
  }
}

void BuildHelper::send_programs(const std::vector<std::pair<std::string, std::string>>& programs) {
  send_file("programs", encode(programs));
}

void BuildHelper::send_merged(const std::vector<std::pair<std::string, std::vector<std::string>>>& merged) {
  send_file("merged", encode(merged));
}

void BuildHelper::send_bundles(const std::vector<std::pair<std::string, std::vector<std::string>>>& bundles) {
  send_file("bundles", encode(bundles));
}

void BuildHelper::send_launches(const std::vector<HelperLaunch>& launches, bool deferred) {
  send_file(deferred ? "deferred" : "launches", encode(launches));
}

// (Errors count too: a program the helper failed on is one it will not
// build.)
long BuildHelper::programs_reported() {
  read_reports(false);
  return report_.programs + report_.errors;
}

bool BuildHelper::wait_programs(long count, double seconds) {
  auto t0 = std::chrono::steady_clock::now();
  while (running() && report_.programs + report_.errors < count) {
    if (std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() > seconds) return false;
    if (ended()) return false;
    read_reports(true);
  }
  return running();
}

bool BuildHelper::idle() {
  if (!running()) return false;
  read_reports(false);
  return idle_after_ >= sent_;
}

void BuildHelper::read_reports(bool block) {
  if (fd_ < 0) return;
  for (;;) {
    pollfd p{fd_, POLLIN, 0};
    if (poll(&p, 1, block ? 50 : 0) <= 0) return;
    char tmp[4096];
    ssize_t n = ::read(fd_, tmp, sizeof tmp);
    if (n <= 0) return;
    partial_.append(tmp, static_cast<size_t>(n));
    for (size_t nl; (nl = partial_.find('\n')) != std::string::npos;) {
      std::string line = partial_.substr(0, nl);
      partial_.erase(0, nl + 1);
      if (line == "P") {
        report_.programs++;
      } else if (line == "K") {
        report_.kernels++;
      } else if (line.rfind("I ", 0) == 0) {
        std::istringstream is(line.substr(2));
        long builds = 0;
        is >> idle_after_ >> builds;
        report_.builds = std::max(report_.builds, builds);
      } else if (line.rfind("E ", 0) == 0) {
        report_.errors++;
        if (report_.first_error.empty()) report_.first_error = line.substr(2);
      }
    }
  }
}

bool BuildHelper::ended() {
  if (pid_ <= 0) return true;
  int status = 0;
  const pid_t r = waitpid(pid_, &status, WNOHANG);
  if (r == 0) return false;
  read_reports(false);
  if (r > 0) note_exit(status);
  pid_ = -1;
  return true;
}

void BuildHelper::note_exit(int status) {
  if (WIFEXITED(status) && WEXITSTATUS(status) == 127)
    report_.first_error = "the helper executable could not be started";
  if (WIFSIGNALED(status)) {
    report_.errors++;
    if (report_.first_error.empty())
      report_.first_error = "the helper was killed by signal " + std::to_string(WTERMSIG(status));
  }
}

bool BuildHelper::wait_idle(double seconds) {
  auto t0 = std::chrono::steady_clock::now();
  while (running() && idle_after_ < sent_) {
    if (std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() > seconds) return false;
    if (ended()) return false;
    read_reports(true);
  }
  return running();
}

void BuildHelper::request_stop() {
  // Closing our sending side is the stop request; the helper finishes the
  // item it is on (one kernel or program: at most a few seconds) and exits.
  if (fd_ >= 0 && !stop_requested_) shutdown(fd_, SHUT_WR);
  stop_requested_ = true;
}

void BuildHelper::stop(double grace_seconds) {
  if (pid_ > 0) {
    request_stop();
    auto t0 = std::chrono::steady_clock::now();
    int status = 0;
    pid_t r = 0;
    while ((r = waitpid(pid_, &status, WNOHANG)) == 0 &&
           std::chrono::steady_clock::now() - t0 < std::chrono::duration<double>(grace_seconds))
      read_reports(true);
    if (r == 0) {
      kill(pid_, SIGKILL);
      waitpid(pid_, &status, 0);
    }
    read_reports(false);
    if (r > 0) note_exit(status);
    pid_ = -1;
  }
  if (fd_ >= 0) close(fd_);
  fd_ = -1;
  std::error_code ec;
  for (const auto& f : files_) fs::remove(f, ec);
  files_.clear();
}

}  // namespace clg
