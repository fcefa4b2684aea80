#include "runtime/buffer_pool.h"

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
  if (!mem) {
    cl_int err = CL_SUCCESS;
    mem = clCreateBuffer(ctx_, CL_MEM_READ_WRITE, cls, nullptr, &err);
    if (err != CL_SUCCESS)
      throw_cl_error(err, "clCreateBuffer of " + std::to_string(cls) + " bytes for " + what);
  }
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
