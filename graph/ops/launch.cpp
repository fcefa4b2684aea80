#include "graph/ops/launch.h"

#include <algorithm>
#include <atomic>
#include <cstdlib>
#include <string>

#include "runtime/runtime.h"
#include "runtime/settings.h"

namespace clg {

size_t group_extent(size_t n, size_t limit) {
  if (n <= limit) return n;
  for (size_t d = limit; d >= 32; --d)
    if (n % d == 0) return d;
  return limit;
}

namespace {

// Work-groups over (column, row) of an image-shaped launch: whole rows (and
// several rows of small maps), up to 256 work-items.
std::vector<size_t> plane_group(EmitContext& c, cl_kernel k, size_t W, size_t H) {
  size_t limit = std::min<size_t>(256, c.max_work_group(k));
  size_t lx = group_extent(W, limit);
  size_t ly = 1;
  for (size_t d = limit / lx; d > 1; --d)
    if (H % d == 0) {
      ly = d;
      break;
    }
  return {lx, ly, 1};
}

}  // namespace

void launch_planes(EmitContext& c, cl_kernel k, const Shape& shape, std::vector<KernelArg> args) {
  size_t W = static_cast<size_t>(shape[3]), H = static_cast<size_t>(shape[2]);
  c.launch(k, {W, H, static_cast<size_t>(shape[0] * shape[1])}, plane_group(c, k, W, H), std::move(args));
}

namespace {
// PoCL's CPU driver specialises a kernel's code for grids whose every
// dimension is under USHRT_MAX work-items ("smallgrid").
constexpr size_t kPoclGridWidthLimit = 65535;
std::atomic<size_t> g_flat_width{kPoclGridWidthLimit - 1};
std::atomic<bool> g_pixel_tiles{false};
std::atomic<bool> g_masked_stores{true};
}  // namespace

std::string partial_store_options() { return g_masked_stores.load() ? "" : " -DCLG_LANE_BY_LANE_STORES=1"; }

ScopedMaskedStores::ScopedMaskedStores(bool on) : ScopedLaunchSwitch(g_masked_stores, on) {}

bool direct_convs() { return settings().direct_convs; }

ScopedPixelTiles::ScopedPixelTiles(bool per_pixel) : ScopedLaunchSwitch(g_pixel_tiles, per_pixel) {}

bool loops_per_item(EmitContext& c) { return c.runtime().device().is_cpu && !g_pixel_tiles.load(); }

size_t flat_launch_width() { return g_flat_width.load(); }

ScopedFlatLaunchWidth::ScopedFlatLaunchWidth(size_t width)
    : ScopedLaunchSwitch(g_flat_width, std::max<size_t>(1, width)) {}

void launch_tiles(EmitContext& c, cl_kernel k, size_t cols, size_t rows, size_t planes, size_t cpu_rows,
                  std::vector<KernelArg> args, double flops, double bytes) {
  if (loops_per_item(c)) {
    size_t ch = std::max<size_t>(1, std::min(cpu_rows, rows));
    args.push_back(KernelArg::i32(static_cast<int64_t>(cols)));
    args.push_back(KernelArg::i32(static_cast<int64_t>(ch)));
    c.launch(k, {1, (rows + ch - 1) / ch, planes}, {1, 1, 1}, std::move(args), flops, bytes);
    return;
  }
  args.push_back(KernelArg::i32(1));
  args.push_back(KernelArg::i32(1));
  c.launch(k, {cols, rows, planes}, plane_group(c, k, cols, rows), std::move(args), flops, bytes);
}

void launch_chunks(EmitContext& c, cl_kernel k, size_t n, size_t outer, size_t gpu_local, std::vector<KernelArg> args,
                   double flops, double bytes) {
  // 1024 elements a work-item: long vector loops, and still hundreds of
  // work-items for the cores at a 64x96 map.
  size_t chunk = loops_per_item(c) ? 1024 : 1;
  args.push_back(KernelArg::i32(static_cast<int64_t>(chunk)));
  launch_flat(c, k, (std::max<size_t>(n, 1) + chunk - 1) / chunk, outer, chunk > 1 ? 1 : gpu_local, std::move(args),
              flops, bytes);
}

BroadcastRows rows_of_axes(const std::vector<RowAxis>& innermost_first) {
  // Axes of extent 1 dropped; an axis merged into the next inner one where
  // both operands step through the two as through one.
  std::vector<RowAxis> axes;
  for (const RowAxis& x : innermost_first) {
    if (x.extent == 1) continue;
    if (!axes.empty()) {
      RowAxis& in = axes.back();
      if (x.sa == in.sa * in.extent && x.sb == in.sb * in.extent) {
        in.extent *= x.extent;
        continue;
      }
    }
    axes.push_back(x);
  }
  BroadcastRows br;
  if (axes.empty()) return br;
  br.inner = axes.front().extent;
  br.inner_a = static_cast<int>(axes.front().sa);
  br.inner_b = static_cast<int>(axes.front().sb);
  br.rank = static_cast<int>(axes.size()) - 1;
  for (int k = 0; k < br.rank; ++k) {
    const RowAxis& x = axes[static_cast<size_t>(br.rank - k)];
    br.dims[k] = static_cast<int>(x.extent);
    br.sa[k] = static_cast<int>(x.sa);
    br.sb[k] = static_cast<int>(x.sb);
    br.rows *= x.extent;
  }
  return br;
}

BroadcastRows broadcast_rows(const Shape& out, const Shape& a, const Shape& b) {
  const int r = static_cast<int>(out.size());
  // An operand's stride along output axis i: 0 where it is stretched.
  auto stride_of = [&](const Shape& s, std::vector<int64_t>& st) {
    st.assign(static_cast<size_t>(r), 0);
    int64_t acc = 1;
    for (int i = r - 1; i >= 0; --i) {
      int j = i - (r - static_cast<int>(s.size()));
      int64_t d = j >= 0 ? s[static_cast<size_t>(j)] : 1;
      st[static_cast<size_t>(i)] = d == 1 ? 0 : acc;
      acc *= d;
    }
  };
  std::vector<int64_t> sta, stb;
  stride_of(a, sta);
  stride_of(b, stb);
  std::vector<RowAxis> axes;
  for (int i = r - 1; i >= 0; --i) {
    auto u = static_cast<size_t>(i);
    axes.push_back({out[u], sta[u], stb[u]});
  }
  return rows_of_axes(axes);
}

void launch_broadcast_rows(EmitContext& c, cl_kernel k, const BroadcastRows& b, std::vector<KernelArg> args,
                           size_t gpu_local, double flops, double bytes) {
  // Up to 4096 elements a work-item (16 KiB in float): loops long enough
  // for LLVM's vector code, and few work-groups for PoCL to deal out.
  bool cpu = loops_per_item(c);
  int64_t chunk = cpu ? std::min<int64_t>(b.inner, 4096) : 1;
  int64_t units = b.rows * ((b.inner + chunk - 1) / chunk);
  cl_int dims[8], sa[8], sb[8];
  for (int i = 0; i < 8; ++i) dims[i] = b.dims[i], sa[i] = b.sa[i], sb[i] = b.sb[i];
  std::vector<KernelArg> all = {KernelArg::i32(b.rows),  KernelArg::i32(b.inner), KernelArg::i32(chunk),
                                KernelArg::i32(b.rank),  KernelArg::of(dims),      KernelArg::of(sa),
                                KernelArg::of(sb),       KernelArg::i32(b.inner_a), KernelArg::i32(b.inner_b)};
  for (auto& a : args) all.push_back(std::move(a));
  launch_flat(c, k, static_cast<size_t>(units), 1, cpu ? 1 : gpu_local, std::move(all), flops, bytes);
}

void launch_flat(EmitContext& c, cl_kernel k, size_t n, size_t outer, size_t local, std::vector<KernelArg> args,
                 double flops, double bytes) {
  local = std::max<size_t>(1, local);
  size_t groups = (std::max<size_t>(1, n) + local - 1) / local;
  size_t widest = std::max<size_t>(1, std::min(groups, flat_launch_width() / local));
  // As few rows as the width allows, evened out: the last row's groups past
  // n only check their bounds, at most one per row.
  size_t rows = (groups + widest - 1) / widest;
  size_t per_row = (groups + rows - 1) / rows;
  c.launch(k, {per_row * local, rows, std::max<size_t>(1, outer)}, {local, 1, 1}, std::move(args), flops, bytes);
}

}  // namespace clg
