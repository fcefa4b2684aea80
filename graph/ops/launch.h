#pragma once
// Launch shapes shared by the image-shaped op families.
#include <atomic>
#include <string>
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

// Launches `k` over n work-items along a flat axis, times `outer` along
// dimension 2, in work-groups of `local`. The flat axis is folded into
// dimensions 0 and 1 (each under flat_launch_width() work-items; the kernel
// reads its index with flat_global_id() from kernels/common.cl and guards
// its bounds): PoCL compiles a second variant of a kernel for any launch
// 65535 or more work-items wide in some dimension, so every size shares one.
void launch_flat(EmitContext& c, cl_kernel k, size_t n, size_t outer, size_t local, std::vector<KernelArg> args,
                 double flops = -1, double bytes = -1);

// Launches `k` over (cols, rows, planes) in tiles: each work-item loops over
// `cw` columns x `ch` rows, which launch_tiles appends to `args` as the
// kernel's last two arguments (the kernel clips the last tile). On a CPU a
// tile is `cpu_rows` whole rows in a work-group of its own, so PoCL generates
// the kernel's code once whatever the map size (a work-group shape per size
// had cost 5 code generations per kernel in a training graph) and LLVM
// vectorises the column loop; other devices get a pixel per work-item, in
// work-groups as launch_planes makes.
void launch_tiles(EmitContext& c, cl_kernel k, size_t cols, size_t rows, size_t planes, size_t cpu_rows,
                  std::vector<KernelArg> args, double flops = -1, double bytes = -1);

// Sets one of the process-wide launch switches below for a scope and
// restores the previous value after it, also when a test assertion leaves
// the scope early.
template <typename T>
class ScopedLaunchSwitch {
 public:
  ScopedLaunchSwitch(std::atomic<T>& which, T value) : which_(which), previous_(which.exchange(value)) {}
  ~ScopedLaunchSwitch() { which_.store(previous_); }
  ScopedLaunchSwitch(const ScopedLaunchSwitch&) = delete;
  ScopedLaunchSwitch& operator=(const ScopedLaunchSwitch&) = delete;

 private:
  std::atomic<T>& which_;
  T previous_;
};

// Tests run launch_tiles' per-pixel launch and launch_broadcast_rows'
// element per work-item (other devices') on a CPU too, for a scope.
struct ScopedPixelTiles : ScopedLaunchSwitch<bool> {
  explicit ScopedPixelTiles(bool per_pixel);
};

// Whether work-items loop over rows or planes in work-groups of one (CPUs)
// rather than take a pixel each in larger groups (other devices, and tests
// under ScopedPixelTiles(true)).
bool loops_per_item(EmitContext& c);

// Launches `k` over n elements (times `outer` along dimension 2) in chunks:
// a work-item loops over `chunk` consecutive elements, which launch_chunks
// appends to `args` as the kernel's last argument (kernels/common.cl,
// chunk_range). On CPUs chunks are long and work-groups hold one work-item:
// LLVM's loop vectorizer then takes the loop before the SLP vectorizer can
// pair neighbouring scalars into small vectors, which keeps PoCL's loop over
// work-items scalar (interleaved (u, v) pairs, the x and y statistics of
// SSIM). Elsewhere an element per work-item in groups of `gpu_local`.
void launch_chunks(EmitContext& c, cl_kernel k, size_t n, size_t outer, size_t gpu_local, std::vector<KernelArg> args,
                   double flops = -1, double bytes = -1);

// A broadcast of one or two operands to the shape `out` (NumPy rules), as
// rows: the output is `rows` runs of `inner` contiguous elements, along which
// each operand's stride is 0 or 1 (inner_a, inner_b; a permute fills in any
// stride), and a row's operand offsets come from `rank` outer axes (dims,
// strides; outermost first).
// Adjacent axes that both operands read alike are merged, so that a
// per-channel or per-pixel operand needs one decomposition per row, not per
// element (kernels/common.cl, broadcast_row_offsets).
struct BroadcastRows {
  int rank = 0;
  int dims[8] = {1, 1, 1, 1, 1, 1, 1, 1}, sa[8] = {0}, sb[8] = {0};
  int64_t rows = 1, inner = 1;
  int inner_a = 0, inner_b = 0;
};
BroadcastRows broadcast_rows(const Shape& out, const Shape& a, const Shape& b);

// The same from the output's axes listed innermost first, each with its
// extent and the two operands' strides along it (a permute: the source's).
struct RowAxis {
  int64_t extent, sa, sb;
};
BroadcastRows rows_of_axes(const std::vector<RowAxis>& innermost_first);

// Launches `k`, whose first arguments are a BroadcastRows' (rows, inner,
// chunk, rank, dims, sa, sb, inner_a, inner_b), then `args`. A work-item
// covers `chunk` elements of a row: long runs on CPUs (loops LLVM
// vectorises), one element elsewhere, in work-groups of `gpu_local`.
void launch_broadcast_rows(EmitContext& c, cl_kernel k, const BroadcastRows& b, std::vector<KernelArg> args,
                           size_t gpu_local, double flops = -1, double bytes = -1);

// Build options of kernels that store part of a vector (store16_lanes,
// kernels/common.cl: one masked store where the device compiles with
// AVX-512). Tests turn the masked stores off for a scope to cover the
// lane-by-lane path other devices take.
std::string partial_store_options();
struct ScopedMaskedStores : ScopedLaunchSwitch<bool> {
  explicit ScopedMaskedStores(bool on);
};

// Whether conv2d may read its input in place with lane masks instead of a
// padded gather (graph/ops/conv.cpp, direct_possible): the setting
// CLGRAPH_DIRECT_CONVS (runtime/settings.h; tests set it with ScopedSetting
// to compare the two paths).
bool direct_convs();

// The widest dimension launch_flat makes (default 65535 work-items, PoCL's
// limit). Tests narrow it for a scope to fold small launches into many rows.
size_t flat_launch_width();
struct ScopedFlatLaunchWidth : ScopedLaunchSwitch<size_t> {
  explicit ScopedFlatLaunchWidth(size_t width);
};

}  // namespace clg
