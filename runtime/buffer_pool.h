#pragma once
// Device buffers come from a pool keyed by size class, so that graphs that are
// compiled and dropped repeatedly (tests, benchmarks, evaluation) do not pay
// for clCreateBuffer and page faults each time.
#include <CL/cl.h>

#include <cstddef>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

namespace clg {

class BufferPool;

struct BufferBlock {
  cl_mem mem = nullptr;
  size_t bytes = 0;     // usable size (the size class)
  BufferPool* pool = nullptr;
};

// Shared ownership of a pooled buffer; the last owner returns it to the pool.
using DeviceBuffer = std::shared_ptr<BufferBlock>;

class BufferPool {
 public:
  // Buffers from kHugePage bytes up get host memory of this process with
  // host_pages (a CPU device, whose buffers are host memory anyway): mapped
  // here at a 2 MiB boundary, marked MADV_HUGEPAGE, and handed to the
  // driver with CL_MEM_USE_HOST_PTR, which PoCL's CPU devices then use as
  // the buffer. Debian's kernels make transparent huge pages only where
  // asked (madvise mode), and glibc's allocations, PoCL's, do not ask: each
  // 4 KiB page of an activation then costs its own TLB entry: a training
  // step at 256x320 takes 2% longer without huge pages, Adam 10%
  // (docs/performance.md, "The performance model").
  static constexpr size_t kHugePage = size_t(1) << 21;
  // max_alloc: the device's largest buffer (CL_DEVICE_MAX_MEM_ALLOC_SIZE),
  // which a size class never rounds past; 0 for no limit.
  explicit BufferPool(cl_context ctx, size_t max_alloc = 0, bool host_pages = false)
      : ctx_(ctx), max_alloc_(max_alloc), host_pages_(host_pages) {}
  ~BufferPool();
  BufferPool(const BufferPool&) = delete;
  BufferPool& operator=(const BufferPool&) = delete;

  DeviceBuffer acquire(size_t bytes, const std::string& what);
  size_t bytes_in_use() const { return in_use_; }
  size_t bytes_pooled() const { return pooled_; }
  void trim();  // release every idle buffer to the driver

  static size_t size_class(size_t bytes);
  size_t max_alloc() const { return max_alloc_; }
  bool host_pages() const { return host_pages_; }

 private:
  void release(BufferBlock* b);
  cl_mem create(size_t bytes, const std::string& what);
  cl_context ctx_;
  size_t max_alloc_ = 0;
  bool host_pages_ = false;
  std::mutex mu_;
  std::multimap<size_t, cl_mem> idle_;
  size_t in_use_ = 0;
  size_t pooled_ = 0;
};

}  // namespace clg
