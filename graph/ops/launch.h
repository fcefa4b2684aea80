#pragma once
// Launch shapes shared by the image-shaped op families.
#include <vector>

#include "graph/op.h"

namespace clg {

// A work-group extent along an axis of length n: the whole axis when it fits,
// else its largest divisor in [32, limit] (no padded work-items), else limit.
size_t group_extent(size_t n, size_t limit);

// (column, row, plane) launch over the pixels of an NCHW `shape`. PoCL pays a
// fixed cost per work-group, so groups span whole rows (and several rows of
// small maps), up to 256 work-items.
void launch_planes(EmitContext& c, cl_kernel k, const Shape& shape, std::vector<KernelArg> args);

}  // namespace clg
