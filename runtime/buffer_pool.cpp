#include "runtime/buffer_pool.h"

#include <sys/mman.h>

#include <cstdint>

#include "runtime/cl_error.h"

namespace clg {

size_t BufferPool::size_class(size_t bytes) {
  if (bytes <= 256) return 256;
  // Four classes per power of two: at most about 19% slack.
  size_t p = 256;
  while (p * 2 < bytes) p *= 2;
  size_t step = p / 4;
  return (bytes + step - 1) / step * step;
}

namespace {

struct HostMapping {
  void* start;
  size_t length;
};

void CL_CALLBACK unmap_host_pages(cl_mem, void* mapping) {
  auto* m = static_cast<HostMapping*>(mapping);
  munmap(m->start, m->length);
  delete m;
}

// `bytes` of anonymous memory starting at a huge-page boundary (the head
// and tail of an over-sized mapping cut off), marked for huge pages; null
// where the mapping fails, and the driver then allocates as usual. Where
// the kernel makes no huge pages (transparent huge pages "never"), madvise
// fails and the pages stay small: no error.
HostMapping map_huge_pages(size_t bytes) {
  const size_t page = 4096, length = (bytes + page - 1) / page * page;
  void* raw = mmap(nullptr, length + BufferPool::kHugePage, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS,
                   -1, 0);
  if (raw == MAP_FAILED) return {nullptr, 0};
  const uintptr_t first = reinterpret_cast<uintptr_t>(raw);
  const uintptr_t start = (first + BufferPool::kHugePage - 1) & ~(uintptr_t(BufferPool::kHugePage) - 1);
  if (start > first) munmap(raw, start - first);
  const uintptr_t end = start + length, mapped_end = first + length + BufferPool::kHugePage;
  if (mapped_end > end) munmap(reinterpret_cast<void*>(end), mapped_end - end);
  madvise(reinterpret_cast<void*>(start), length, MADV_HUGEPAGE);
  return {reinterpret_cast<void*>(start), length};
}

}  // namespace

cl_mem BufferPool::create(size_t bytes, const std::string& what) {
  cl_int err = CL_SUCCESS;
  if (host_pages_ && bytes >= kHugePage) {
    HostMapping m = map_huge_pages(bytes);
    if (m.start) {
      cl_mem mem = clCreateBuffer(ctx_, CL_MEM_READ_WRITE | CL_MEM_USE_HOST_PTR, bytes, m.start, &err);
      if (err != CL_SUCCESS) {
        munmap(m.start, m.length);
        throw_cl_error(err, "clCreateBuffer of " + std::to_string(bytes) + " bytes (host pages) for " + what);
      }
      // Unmapped once the driver is done with the buffer, not at the last
      // clReleaseMemObject, which may come before queued kernels finish.
      err = clSetMemObjectDestructorCallback(mem, unmap_host_pages, new HostMapping(m));
      if (err != CL_SUCCESS) {
        clReleaseMemObject(mem);
        munmap(m.start, m.length);
        throw_cl_error(err, "clSetMemObjectDestructorCallback for " + what);
      }
      return mem;
    }
  }
  cl_mem mem = clCreateBuffer(ctx_, CL_MEM_READ_WRITE, bytes, nullptr, &err);
  if (err != CL_SUCCESS) throw_cl_error(err, "clCreateBuffer of " + std::to_string(bytes) + " bytes for " + what);
  return mem;
}

DeviceBuffer BufferPool::acquire(size_t bytes, const std::string& what) {
  if (max_alloc_ && bytes > max_alloc_)
    throw Error("clCreateBuffer of " + std::to_string(bytes) + " bytes for " + what + ": the device allows at most " +
                std::to_string(max_alloc_) + " bytes in one buffer (CL_DEVICE_MAX_MEM_ALLOC_SIZE)");
  // A size class past the limit would fail where the exact size does not
  // (a training step's activation arena of 8.1 GiB against 8 GiB).
  size_t cls = size_class(bytes);
  if (max_alloc_ && cls > max_alloc_) cls = bytes;
  cl_mem mem = nullptr;
  {
    std::lock_guard<std::mutex> lock(mu_);
    auto it = idle_.find(cls);
    if (it != idle_.end()) {
      mem = it->second;
      idle_.erase(it);
      pooled_ -= cls;
    }
  }
  if (!mem) mem = create(cls, what);
  {
    std::lock_guard<std::mutex> lock(mu_);
    in_use_ += cls;
  }
  auto* block = new BufferBlock{mem, cls, this};
  return DeviceBuffer(block, [](BufferBlock* b) { b->pool->release(b); });
}

void BufferPool::release(BufferBlock* b) {
  {
    std::lock_guard<std::mutex> lock(mu_);
    in_use_ -= b->bytes;
    pooled_ += b->bytes;
    idle_.emplace(b->bytes, b->mem);
  }
  delete b;
}

void BufferPool::trim() {
  std::lock_guard<std::mutex> lock(mu_);
  for (auto& [size, mem] : idle_) clReleaseMemObject(mem);
  idle_.clear();
  pooled_ = 0;
}

BufferPool::~BufferPool() { trim(); }

}  // namespace clg
