#include "graph/ops/launch.h"

#include <algorithm>

namespace clg {

size_t group_extent(size_t n, size_t limit) {
  if (n <= limit) return n;
  for (size_t d = limit; d >= 32; --d)
    if (n % d == 0) return d;
  return limit;
}

void launch_planes(EmitContext& c, cl_kernel k, const Shape& shape, std::vector<KernelArg> args) {
  size_t W = static_cast<size_t>(shape[3]), H = static_cast<size_t>(shape[2]);
  size_t limit = std::min<size_t>(256, c.max_work_group(k));
  size_t lx = group_extent(W, limit);
  size_t ly = 1;
  for (size_t d = limit / lx; d > 1; --d)
    if (H % d == 0) {
      ly = d;
      break;
    }
  c.launch(k, {W, H, static_cast<size_t>(shape[0] * shape[1])}, {lx, ly, 1}, std::move(args));
}

}  // namespace clg
