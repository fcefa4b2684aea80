// 2-D convolution (forward, input gradient, weight gradient) and reflection
// padding: kernels/conv.cl. See the comment at the top of conv.cl for the
// phase-plane layout every convolution kernel works on.
#include "graph/ops/conv.h"

#include <algorithm>
#include <functional>
#include <optional>
#include <string>
#include <vector>

#include "graph/kernel_args.h"
#include "graph/op.h"
#include "graph/ops/launch.h"
#include "graph/ops.h"
#include "graph/tuning.h"
#include "runtime/cl_error.h"
#include "runtime/runtime.h"
#include "runtime/settings.h"
#include "kernel_args/conv.h"

namespace clg {
namespace {

int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }
int64_t round_up(int64_t a, int64_t b) { return ceil_div(a, b) * b; }

struct CoreAlgorithm;

// A device's tuned choice for a forward core (graph/tuning.h): the
// algorithm (kCoreAlgorithms' name; empty: the tables' own choice) and
// conv_fwd_t's pixel tile (0: fwd_t_pixels').
struct CoreChoice {
  std::string algorithm;
  int fp = 0;
};

// One direct convolution as conv_fwd computes it: out[n][ko][oy][ox] = sum
// over ci, ky, kx of wt(ko, ci, ky, kx) * V[n][ci][oy*S+ky][ox*S+kx], where V
// is the virtual padded (and possibly upsampled) source image.
struct Core {
  int64_t N = 0, Cin = 0, Kout = 0;
  int64_t H = 0, W = 0;          // source image
  int64_t Hp = 0, Wp = 0;        // extent of the virtual image
  int64_t pad_t = 0, pad_l = 0;  // where the source starts in it (may be < 0)
  int64_t mode = 0;              // 0 zeros, 1 reflect
  int64_t S = 1, kh = 1, kw = 1, Hout = 0, Wout = 0;
  // Weights given as [Cin][Kout][wkh][wkw] (an input gradient): the taps used
  // are (ry + ws*(kh-1-ty), rx + ws*(kw-1-tx)), flipped and strided.
  bool transpose = false;
  int64_t wkh = 1, wkw = 1, ws = 1, ry = 0, rx = 0;
  // Where output (oy, ox) of channel plane Hfull x Wfull lands:
  // (oy*osy + oa, ox*osx + ob), the phases of a strided input gradient.
  int64_t Hfull = 0, Wfull = 0, osy = 1, osx = 1, oa = 0, ob = 0;
  int64_t phase_offset = 0;  // added to the output offset (a phase's own planes)
  // conv_fwd_t writes the zeros between and below its pixels too (osy = osx
  // = 2, the one phase with taps of a 1x1 stride-2 conv's input gradient):
  // dx needs no fill.
  bool zero_gaps = false;
  int64_t xoff = 0;          // added to every read of the gathered input
  // Derived by plan().
  int KB = 8, PX = 2;
  // Output channels in the lanes (conv_fwd_t): FKV vectors of 16 channels x
  // FP pixels of a row, row_tiles tiles per output row.
  bool lanes = false;
  int FKV = 2, FP = 10;
  int64_t row_tiles = 0;
  // conv_fwd: output-channel blocks per work-item, run one after another
  // over an input tile that stays in L1.
  int64_t kb_per_item = 1;
  // Phase planes kept per channel: only those some tap reads (a 1x1 stride-2
  // conv needs one of the four).
  int64_t phy = 1, phx = 1;
  // conv_fwd reads the source in place, its padding left out of the FMAs
  // by lane masks (-DDIRECT, kernels/conv.cl), instead of a padded gather:
  // where plan() finds it possible, unless the caller needs the gathered
  // layout.
  bool allow_direct = true;
  bool direct = false;
  const CoreAlgorithm* algorithm = nullptr;  // select_core_algorithm's choice
  int64_t Hq = 0, Wq = 0, plane = 0, ntiles = 0, body = 0, total = 0, wp_elems = 0;
};

// conv_fwd_t's pixel tiles (FP pixels of a row): the specialised builds
// pick the FP that wastes fewest pixels per row; the generic build, the
// smallest.
constexpr int kFPChoices[] = {12, 10, 8, 6};
constexpr int kGenericFP = 6;

bool centred_in_place(const Core& a);

// Whether conv_fwd_t (output channels in the lanes) computes this conv
// rather than conv_fwd (pixels in the lanes): where conv_fwd's vectors hold
// under 90% real pixels (the 16x20 and 8x10 maps of layers 3 and 4 on a
// gather: 0.7x the time there), for kernels over 3x3 (conv1's 7x7: 0.75x),
// and for 3x3 convs read in place at stride 1 whose channels fill 90% of
// the lanes (256ch at 16x20: 0.84x, forward and input gradient alike;
// within 2% at 64x80). conv_fwd stays faster for the fewer taps on larger
// gathered maps (1x1 stride 2 at 32x40: 0.6x the time of conv_fwd_t, whose
// stores weigh on few FMAs) and for the phases of strided input gradients
// (conv_igrad_pair). Both need 32+ output channels to fill the lanes.
bool use_lanes_kernel(const Core& a) {
  if (a.Kout < 32) return false;
  if (a.direct && a.kh * a.kw >= 9 && centred_in_place(a)) return 10 * a.Kout >= 9 * round_up(a.Kout, 32);
  double useful = static_cast<double>(a.Hout * a.Wout);
  double computed = static_cast<double>(a.ntiles * 16 * a.PX);
  return useful < 0.9 * computed || a.kh * a.kw > 9;
}

// Whether conv_fwd can read the source in place (Core::direct): stride 1,
// zero padding, an output as large as the input with the kernel centred on
// each pixel (pads (k-1)/2: the centre tap then needs no mask), the taps
// within a generic build's masks, and every read the kernel makes outside
// the source's planes within the read slack the executor leaves before and
// after every buffer (counted in doubles, so that float and double builds
// take the same path). The lanes of the flattened output grid then are all
// real pixels, and the gather (a pass at 10-20 GB/s: 0.5-1.6 ms of a 64x80
// layer's 8-10 ms) goes. centred_in_place: the conditions but the last,
// which conv_fwd_t (its broadcasts read only inside the image and the read
// slack) does not need.
bool centred_in_place(const Core& a) {
  if (!a.allow_direct || !direct_convs() || a.S != 1 || a.mode != 0) return false;
  if (a.kh * a.kw <= 1 || a.kh * a.kw > 49) return false;
  if (a.Hout != a.H || a.Wout != a.W || a.pad_t != (a.kh - 1) / 2 || a.pad_l != (a.kw - 1) / 2) return false;
  return a.Hp == a.H + a.kh - 1 && a.Wp == a.W + a.kw - 1 && a.xoff == 0;
}

bool direct_possible(const Core& a) {
  if (!centred_in_place(a)) return false;
  const int64_t slack = static_cast<int64_t>(kReadSlackBytes / sizeof(double));
  const int64_t before = a.pad_t * a.W + a.pad_l;
  const int64_t after = a.ntiles * 16 * a.PX - a.Hout * a.W + (a.kh - 1 - a.pad_t) * a.W + (a.kw - 1 - a.pad_l);
  return before <= slack && after <= slack;
}

// The flattened output grid and conv_fwd's tile, on the source's grid
// (direct) or the gathered layout.
void plan_grid(Core& a, bool direct) {
  a.direct = direct;
  a.Hq = direct ? a.H : ceil_div(a.Hp, a.S);
  a.Wq = direct ? a.W : ceil_div(a.Wp, a.S);
  // Register tiles: KB accumulating channels x PX 16-lane vectors. 8 x 3
  // (24 of the 32 AVX-512 registers) runs fastest at 64x80 (72% of peak against
  // 61% for 8 x 2); 8 x 2 where the flattened map fits 32-pixel tiles much
  // better (8x10: 96 of 80 lanes used either way, so 8 x 2 for its three
  // times the work-items); fewer channels when there are few.
  if (a.Kout >= 8) {
    int64_t flat = a.Hout * a.Wq;
    int64_t lanes3 = round_up(flat, 48), lanes2 = round_up(flat, 32);
    a.KB = 8, a.PX = static_cast<double>(lanes3) <= 1.1 * static_cast<double>(lanes2) ? 3 : 2;
  } else if (a.Kout >= 3) {
    a.KB = 4, a.PX = 4;
  } else if (a.Kout == 2) {
    a.KB = 2, a.PX = 6;
  } else {
    a.KB = 1, a.PX = 8;
  }
  a.plane = a.Hq * a.Wq;
  a.ntiles = ceil_div(a.Hout * a.Wq, 16 * a.PX);
}

bool weights_outer_order(const Core& a);

// Output-channel blocks per work-item for the many-tap kernels, of nkb,
// over `items` pixel tiles (all samples): 4, or fewer where under 128
// work-items would remain.
int64_t blocks_per_item(int64_t nkb, int64_t items) {
  int64_t per_item = std::min<int64_t>(nkb, 4);
  while (per_item > 1 && items * ceil_div(nkb, per_item) < 128) per_item /= 2;
  return per_item;
}

// conv_fwd_t's pixel tile: the one that wastes the fewest computed pixels
// per row, the longer one on ties (2 x 12, 2 x 10: 24 or 20 accumulators;
// 4 x 6 is 10-20% slower); read in place with a stride and several taps
// a row, 8 on ties: a row of 3 taps then reads 2*FP + 1 input pixels, whose
// 21 broadcasts at FP = 10 spill 2 vectors per row of the channel loop
// unless the pixels run outer (layer 2's 64->128 stride-2 forward kernel:
// 2.93 ms at FP 8, 3.26 at 10; with FWDT_PIXELS_OUTER, 10 is no faster).
int fwd_t_pixels(int64_t Wout, bool prefer_short) {
  int64_t best = INT64_MAX;
  int FP = kGenericFP;
  auto consider = [&](int fp) {
    int64_t waste = ceil_div(Wout, fp) * fp - Wout;
    if (waste < best) best = waste, FP = fp;
  };
  if (prefer_short) consider(8);
  for (int fp : kFPChoices) consider(fp);
  return FP;
}

// Whether conv_fwd_t can read a strided conv's source in place: zero
// padding, pads (k-1)/2, up to 7x7 taps (ResNet's 3x3 and 1x1 stride-2
// convs and its 7x7 stems), 32+ output channels. Its broadcasts read x with
// the stride, and the padding's taps are left out (kernels/conv.cl,
// FWDT_CHECKED): no gather (0.3-0.7 ms of layer 2's 3.5-4 ms 64->128
// forward). The 7x7 stems, their edge checks as masked FMAs (as branches
// in the channel loop they are 1.4x slower in place) and in tiles of 8,
// take 0.81-0.84 of the gathered time, gather included (the 6- and
// 8-channel pose stems 0.80 and 0.83; tiles of 10 in place 0.93, tiles of
// 8 on the gather 1.02).
bool strided_in_place(const Core& a) {
  if (!a.allow_direct || !direct_convs() || a.S < 2 || a.mode != 0 || a.Kout < 32) return false;
  if (a.kh * a.kw > 49 || a.pad_t != (a.kh - 1) / 2 || a.pad_l != (a.kw - 1) / 2 || a.xoff != 0) return false;
  return a.Hp == a.H + 2 * a.pad_t && a.Wp == a.W + 2 * a.pad_l;
}

void emit_conv_fwd_t(EmitContext& c, const Core& a, cl_mem xq, cl_mem wp, cl_mem bias, cl_mem out, DType t,
                     double flops, double conv_bytes);
void emit_conv_fwd(EmitContext& c, const Core& a, cl_mem xq, cl_mem wp, cl_mem bias, cl_mem out, DType t,
                   double flops, double conv_bytes);

// The algorithms CLGRAPH_CONV_ALGORITHMS forces (one per pass at most),
// checked against every table's names.
std::vector<std::string> forced_algorithms();

// The name of `table`'s algorithm that CLGRAPH_CONV_ALGORITHMS forces, or
// null where it forces none of them.
template <typename Table>
const char* forced_in(const Table& table) {
  for (const std::string& f : forced_algorithms())
    for (const auto& algo : table)
      if (f == algo.name) return algo.name;
  return nullptr;
}

// One way to run a convolution core (a forward conv, or one phase of an
// input gradient): its kernel, conv_fwd_t (output channels in the lanes)
// or conv_fwd (pixels in the lanes), over the source where it lies or over
// a gather into the phase-plane layout (kernels/conv.cl).
struct CoreAlgorithm {
  const char* name;
  bool lanes;     // conv_fwd_t
  bool in_place;  // reads the source where it lies (the grid plan_grid lays out)
  // Whether it computes core `a` correctly (planned on its grid).
  bool (*possible)(const Core& a);
  // Whether select_core_algorithm takes it where it is possible.
  bool (*preferred)(const Core& a);
  void (*emit)(EmitContext& c, const Core& a, cl_mem xq, cl_mem wp, cl_mem bias, cl_mem out, DType t,
               double flops, double conv_bytes);
};

bool lanes_possible(const Core& a) { return a.Kout >= 32; }
bool lanes_in_place_possible(const Core& a) { return lanes_possible(a) && centred_in_place(a); }
bool pixels_preferred(const Core& a) { return !use_lanes_kernel(a); }
// At stride 2, conv_fwd_t in place for kernels of several taps (as fast as
// conv_fwd on the gather, without the gather) and for 1x1 convs that would
// take conv_fwd_t on the gather anyway or have 128+ input channels (layer
// 3's 128->256: 0.58 against 0.60-0.62 ms); with fewer, a work-item's
// stores weigh on fewer FMAs, and conv_fwd on the gathered phase is faster
// (layer 2's 64->128: 0.74 against 0.90 ms).
bool strided_in_place_preferred(const Core& a) {
  Core gathered = a;
  plan_grid(gathered, false);
  return use_lanes_kernel(gathered) || a.kh * a.kw > 1 || a.Cin >= 128;
}
bool always(const Core&) { return true; }

// select_core_algorithm's table: the first algorithm that is possible and
// preferred runs (a forced one first, where possible).
// - lanes_in_place: conv_fwd_t at stride 1, the kernel centred on every
//   pixel (ResNet's 3x3 convs), where the lanes kernel wins on the source's
//   grid (use_lanes_kernel): at layer 4's 8x10 maps the gather's 0.2-0.3 ms
//   and 7% of the kernel (its FMAs on the padding) go.
// - pixels_in_place: conv_fwd with the padding masked out of its FMAs
//   (direct_possible), where pixels fill the lanes.
// - lanes_strided_in_place: conv_fwd_t reading a strided conv's source with
//   the stride (strided_in_place, strided_in_place_preferred).
// - lanes_gathered / pixels_gathered: over the gathered phase planes, the
//   kernel use_lanes_kernel prefers; pixels_gathered computes every conv.
//   (Where the gather would copy the source unchanged, the kernel reads it
//   as it is: reads_source_in_place.)
constexpr CoreAlgorithm kCoreAlgorithms[] = {
    {"lanes_in_place", true, true, lanes_in_place_possible, use_lanes_kernel, emit_conv_fwd_t},
    {"pixels_in_place", false, true, direct_possible, pixels_preferred, emit_conv_fwd},
    {"lanes_strided_in_place", true, true, strided_in_place, strided_in_place_preferred, emit_conv_fwd_t},
    {"lanes_gathered", true, false, lanes_possible, use_lanes_kernel, emit_conv_fwd_t},
    {"pixels_gathered", false, false, always, always, emit_conv_fwd},
};

// Lays a out for the algorithm select() picks, and records it: the forced
// one (CLGRAPH_CONV_ALGORITHMS), else `preferred` (a tuning's), where
// possible.
void select_core_algorithm(Core& a, const std::string& preferred) {
  const char* forced = forced_in(kCoreAlgorithms);
  if (!forced && !preferred.empty()) forced = preferred.c_str();
  for (const CoreAlgorithm& algo : kCoreAlgorithms)
    if (forced && algo.name == std::string(forced)) {
      plan_grid(a, algo.in_place);
      if (algo.possible(a)) {
        a.lanes = algo.lanes, a.algorithm = &algo;
        return;
      }
    }
  for (const CoreAlgorithm& algo : kCoreAlgorithms) {
    plan_grid(a, algo.in_place);
    if (algo.possible(a) && algo.preferred(a)) {
      a.lanes = algo.lanes, a.algorithm = &algo;
      return;
    }
  }
}

void plan(Core& a, const CoreChoice& choice = {}) {
  select_core_algorithm(a, choice.algorithm);
  if (a.lanes) {
    a.FKV = 2;
    a.FP = choice.fp ? choice.fp : fwd_t_pixels(a.Wout, a.direct && a.S > 1 && a.kw > 1);
    a.KB = 16 * a.FKV;
    a.row_tiles = ceil_div(a.Wout, a.FP);
  }
  // (A direct pass reads the source's one plane per channel.)
  a.phy = a.direct ? 1 : std::min(a.S, a.kh), a.phx = a.direct ? 1 : std::min(a.S, a.kw);
  a.body = a.N * a.Cin * a.phy * a.phx * a.plane;
  // Few taps (1x1 convs, the phases of strided input gradients) use each
  // loaded input vector for only KB FMAs per tap: 1x1 and 2x2 run at half
  // the GFLOP/s of 3x3 with a work-item per block. Blocks in sequence over
  // one tile, where the tile (Cin x 16*PX values, double precision counted
  // as float) fits in 24 KiB of L1 and enough work-items remain for both
  // cores.
  if (!a.lanes && a.kh * a.kw <= 4 && a.Cin * 16 * a.PX * 4 <= 24 * 1024) {
    int64_t nkb = ceil_div(a.Kout, a.KB);
    int64_t items = a.ntiles * a.N;
    a.kb_per_item = std::max<int64_t>(1, std::min<int64_t>(nkb, items * nkb / 64));
  } else if (!a.lanes && !weights_outer_order(a)) {
    // More taps: 4 blocks in sequence too, where the input is the larger
    // operand (launched with the blocks fastest, weights_outer_order) and
    // 128 work-items remain. Each block reads the whole tile over all
    // channels, which L1 cannot hold, but the 4 reads come from one core's
    // L2: 0-8% off the direct 3x3 forwards (64x80 to 16x20, 64-256
    // channels).
    a.kb_per_item = blocks_per_item(ceil_div(a.Kout, a.KB), a.ntiles * a.N);
  }
  int64_t offmax = (a.kh - 1) / a.S * a.Wq + (a.kw - 1) / a.S;
  // The last tile's vector loads run past the last plane by up to this much.
  int64_t slack = a.lanes ? a.FP + 16 : std::max<int64_t>(0, a.ntiles * 16 * a.PX + offmax - a.plane) + 16;
  a.total = a.body + slack;
  a.wp_elems = ceil_div(a.Kout, a.KB) * a.KB * a.Cin * a.kh * a.kw;
  if (a.Hfull == 0) a.Hfull = a.Hout, a.Wfull = a.Wout;
}

struct CoreBytes {
  double gather, repack, conv;
};

// Whether the gather would copy the source unchanged (stride 1, no padding,
// one phase: 1x1 convs, and the input gradient of a 1x1 stride-2 conv,
// whose one phase with taps is a 1x1 conv of dy): the kernels then read
// the source in place (a pass at 10-25 GB/s saved), their last tile's
// vector loads running into the read slack the executor leaves after
// every buffer (kReadSlackBytes).
bool reads_source_in_place(const Core& a, int64_t total, size_t es) {
  return a.S == 1 && a.pad_t == 0 && a.pad_l == 0 && a.Hp == a.H && a.Wp == a.W && a.Hq == a.H &&
         a.Wq == a.W && a.phy == 1 && a.phx == 1 && a.xoff == 0 &&
         static_cast<size_t>(total - a.body) * es <= kReadSlackBytes;
}

// Whether a pass reads its source without a gather: as a plain copy would
// (above), or directly with the padding masked (Core::direct).
bool no_gather(const Core& a, size_t es) { return a.direct || reads_source_in_place(a, a.total, es); }

CoreBytes core_bytes(const Core& a, size_t es) {
  double e = static_cast<double>(es);
  double src = static_cast<double>(a.N * a.Cin * a.H * a.W);
  double w = static_cast<double>(a.Kout * a.Cin * a.kh * a.kw);
  double out = static_cast<double>(a.N * a.Kout * a.Hout * a.Wout);
  double gather = no_gather(a, es) ? 0 : e * (src + static_cast<double>(a.total));
  return {gather, e * (w + static_cast<double>(a.wp_elems)),
          e * (static_cast<double>(a.body) + static_cast<double>(a.wp_elems) + out + static_cast<double>(a.Kout))};
}

double conv_flops(int64_t N, int64_t K, int64_t C, int64_t kh, int64_t kw, int64_t Hout, int64_t Wout) {
  return 2.0 * static_cast<double>(N * K * C * kh * kw) * static_cast<double>(Hout * Wout);
}

size_t group1d(EmitContext& c, cl_kernel k) { return std::min<size_t>(256, c.max_work_group(k)); }

// Gathers `src` into `dst` (a.total elements) in the phase-plane layout; the
// read slack past the last plane is zeroed.
void emit_gather(EmitContext& c, const Core& a, cl_mem src, cl_mem dst, DType t, double bytes) {
  cl_kernel k = c.kernel("conv", "conv_gather", c.dtype_options(t) + partial_store_options());
  if (a.total > INT32_MAX) throw GraphError("op " + c.node().op + " (" + c.node().label + "): tensor too large");
  int64_t rows = ceil_div(a.plane, a.Wq);
  // Stride 2 with both column phases: a work-item per pair of them (the
  // kernel splits each source row once), or, with all four phases and rows
  // of 64 and more, per channel, reading the rows in order: 11-26% off the
  // gather at 64x80 (stride 2, 64 channels, batch 4), 0-14% slower at 32x40
  // and 16x20.
  bool pairs = a.S == 2 && a.phx == 2;
  bool quads = pairs && a.phy == 2 && a.W >= 64;
  int64_t planes = a.N * a.Cin * a.phy * a.phx / (quads ? 4 : pairs ? 2 : 1);
  c.launch(k, {static_cast<size_t>(planes)}, {1},
           kernel_args::conv_gather{.rows = rows, .planes = planes, .S = a.S, .phx = a.phx, .nph = a.phy * a.phx,
                                    .quads = quads ? 1 : 0, .plane = a.plane, .Wq = a.Wq, .Hq = a.Hq, .H = a.H,
                                    .W = a.W, .Hp = a.Hp, .Wp = a.Wp, .pad_t = a.pad_t, .pad_l = a.pad_l,
                                    .mode = a.mode, .src = src, .dst = dst}
               .pack(),
           0, bytes);
  size_t es = dtype_size(t);
  if (a.total > a.body)
    c.fill_zero(dst, static_cast<size_t>(a.body) * es, static_cast<size_t>(a.total - a.body) * es);
}

// Whether the forward kernel's launch keeps one weight block across the
// pixel tiles and samples (weights larger than the input) rather than one
// input tile across the output-channel blocks.
bool weights_outer_order(const Core& a) {
  double weights = static_cast<double>(a.Kout * a.Cin * a.kh * a.kw);
  double input = static_cast<double>(a.N * a.Cin * a.phy * a.phx * a.plane);
  return weights > input;
}

// The build option that has a forward kernel prefetch the rows of the
// channel kChannelsAhead beyond the one it reads (FWDT_PREFETCH,
// FWD_PREFETCH in kernels/conv.cl), where `wanted` and the device is a CPU
// (measured there only; other drivers' compilers need not know clang's
// builtin). For specialised builds only, so that each generic build stays
// one program.
std::string prefetch_option(EmitContext& c, const char* define, bool wanted) {
  constexpr int kChannelsAhead = 4;
  if (!wanted || !c.runtime().device().is_cpu) return {};
  return std::string(" -D") + define + "=" + std::to_string(kChannelsAhead);
}

// The whole convolution: gather, weight repack, register-tiled kernel.
// A parameter's packed weights are made once per run and shared by every
// node that convolves with it (the pose encoder runs several times a step,
// and each input gradient reads the same packing): parameters change only
// in the optimizer's update, after their last reader. Other weights (graph
// values) are packed by each node into its scratch.
std::string weight_pack_key(EmitContext& c, size_t weight_input, const Core& a) {
  const TensorInfo& w = c.in(weight_input);
  if (w.kind != TensorKind::Param) return {};
  return "conv weights " + w.name + (a.transpose ? " transposed" : "") + " KB" + std::to_string(a.KB) + " taps " +
         std::to_string(a.kh) + "x" + std::to_string(a.kw) + " stride " + std::to_string(a.ws) + " phase " +
         std::to_string(a.ry) + "," + std::to_string(a.rx);
}

// The build constants both forward kernels take: taps, stride, phases. The
// stride only places taps, so a single tap builds as stride 1: the 1x1
// stride-2 convs share the stride-1 variant (one build and code generation
// fewer each).
int64_t tap_stride(const Core& a) { return a.kh * a.kw == 1 ? 1 : a.S; }

std::string tap_options(const Core& a) {
  return " -DKH=" + std::to_string(a.kh) + " -DKW=" + std::to_string(a.kw) + " -DSTRIDE=" +
         std::to_string(tap_stride(a)) + " -DPHY=" + std::to_string(a.phy) + " -DPHX=" + std::to_string(a.phx);
}

// The kernels' taps_* arguments hold the same values, which a generic build
// (without tap_options: a cold start's first steps, kernels/conv.cl) reads
// and a specialised one ignores.

// Rows of pixel tiles per conv_fwd_t work-item (its specialised build's
// FWDT_ROWS): 2 where a block of output channels reads 256 KiB of weights
// or more (ResNet-18's 256- and 512-channel 3x3 convs), so that the second
// row finds each run of 16 channels' weights in L1 (with the weights
// L1-resident those passes run 10-19% faster). With 2 rows: layer 3's
// 256-channel forward and input gradient 0.84-0.97 of one row's time,
// layer 4's 512-channel 0.96-0.99, layer 2's 128-channel (147 KiB of
// weights) 1.00. Not for the strided forwards and the strided input
// gradients' phases (1.07-1.15 with 2 rows); 4 rows are no better than 2.
int64_t fwd_t_rows_per_item(const Core& a, size_t es) {
  const int64_t weight_block = a.Cin * a.kh * a.kw * a.FKV * 16 * static_cast<int64_t>(es);
  const bool strided = a.S > 1 || a.osx > 1 || a.osy > 1 || a.zero_gaps;
  return !strided && a.kh * a.kw > 1 && a.Hout % 2 == 0 && weight_block >= 256 * 1024 ? 2 : 1;
}

// The packed weights of `a`: kept for the whole run under the parameter's
// key (made by the first node that asks: *produce), else scratch.
cl_mem packed_weights(EmitContext& c, const Core& a, DType t, const std::string& pack_key, bool* produce) {
  size_t wp_bytes = static_cast<size_t>(a.wp_elems) * dtype_size(t);
  *produce = true;
  return pack_key.empty() ? c.scratch(wp_bytes) : c.kept(pack_key, wp_bytes, produce);
}

// The packed weights of forward core a, [Kout/KB][Cin][taps][KB] (w
// [Kout][Cin][taps]): conv_repack's, or those an earlier node made under
// pack_key (the forward's, which a paired input gradient reads too).
cl_mem emit_forward_packing(EmitContext& c, const Core& a, cl_mem w, DType t, const std::string& pack_key) {
  bool pack = false;
  cl_mem wp = packed_weights(c, a, t, pack_key, &pack);
  // (A kernel object is created only for a launch: the executable releases
  // the kernels of its launches, and an unlaunched one would leak.)
  // (With a parameter's key, the packing reads that parameter alone.)
  EmitContext::ParamDerived derived(c, !pack_key.empty());
  if (pack)
    c.launch(c.kernel("conv", "conv_repack", c.dtype_options(t)), {static_cast<size_t>(ceil_div(a.Kout, a.KB))}, {1},
             kernel_args::conv_repack{.nkb = ceil_div(a.Kout, a.KB), .Kout = a.Kout, .Cin = a.Cin, .T = a.kh * a.kw,
                                      .KBv = a.KB, .w = w, .wp = wp}
                 .pack(),
             0, core_bytes(a, dtype_size(t)).repack);
  return wp;
}

// Output channels in the lanes (conv_fwd_t), over the gathered input xq or
// in place, with the packed weights wp.
void emit_conv_fwd_t(EmitContext& c, const Core& a, cl_mem xq, cl_mem wp, cl_mem bias, cl_mem out, DType t,
                     double flops, double conv_bytes) {
  std::string precision = c.dtype_options(t) + " -DFKV=" + std::to_string(a.FKV) + partial_store_options();
  const kernel_args::conv_fwd_t args{.C = a.Cin,
                                     .K = a.Kout,
                                     .Hout = a.Hout,
                                     .Wout = a.Wout,
                                     .Wq = a.Wq,
                                     .plane = a.plane,
                                     .xoff = a.xoff - (a.direct ? a.pad_t * a.W + a.pad_l : 0),
                                     .xq = xq,
                                     .wp = wp,
                                     .bias = bias ? bias : wp,
                                     .has_bias = bias ? 1 : 0,
                                     .Hfull = a.Hfull,
                                     .Wfull = a.Wfull,
                                     .osy = a.osy,
                                     .osx = a.osx,
                                     .ooff = a.phase_offset + a.oa * a.Wfull + a.ob,
                                     .out = out,
                                     .taps_kh = a.kh,
                                     .taps_kw = a.kw,
                                     .taps_stride = tap_stride(a),
                                     .taps_phy = a.phy,
                                     .taps_phx = a.phx,
                                     .direct_h = a.direct ? a.H : 0,
                                     .direct_pad_t = a.pad_t,
                                     .direct_pad_l = a.pad_l,
                                     .direct_s = a.S,
                                     .zero_gaps = a.zero_gaps ? 1 : 0};
  // The generic build takes the smallest pixel tile whatever the map: one
  // build for all, and its reads past a row stay within the FP + 16
  // elements of slack planned for the specialised tile (or, direct, within
  // the image and the read slack around it).
  size_t rows = static_cast<size_t>(a.N * a.Hout), kblocks = static_cast<size_t>(ceil_div(a.Kout, a.KB));
  auto grid = [&](int64_t tiles) { return std::vector<size_t>{static_cast<size_t>(tiles), rows, kblocks}; };
  std::string direct = a.direct ? " -DDIRECT -DDIRECT_S=" + std::to_string(a.S) + " -DDIRECT_W=" +
                                      std::to_string(a.W) + " -DDIRECT_WOUT=" + std::to_string(a.Wout)
                                : "";
  // Prefetch for the reads in place with a stride and the 1x1 convs: the
  // 3x3 stride-2 forwards 4-9% faster, the 1x1 stride-2 ones 6-21%, while
  // the 3x3 stride-1 ones, whose rows run on in one plane, are 2-5%
  // slower with it.
  const int64_t rows_per_item = fwd_t_rows_per_item(a, dtype_size(t));
  std::vector<size_t> specialised_grid = grid(a.row_tiles);
  specialised_grid[1] /= static_cast<size_t>(rows_per_item);
  c.launch(c.kernel("conv", "conv_fwd_t",
                    precision + " -DFP=" + std::to_string(a.FP) + tap_options(a) + direct +
                        prefetch_option(c, "FWDT_PREFETCH", (a.direct && a.S > 1) || a.kh * a.kw == 1) +
                        (rows_per_item > 1 ? " -DFWDT_ROWS=" + std::to_string(rows_per_item) : "") +
                        (a.direct && a.S > 1 && a.kw > 1 && a.kw <= 3 ? " -DFWDT_PIXELS_OUTER" : ""),
                    precision + " -DFP=" + std::to_string(kGenericFP)),
           specialised_grid, {1, 1, 1}, args.pack(), flops, conv_bytes, grid(ceil_div(a.Wout, kGenericFP)));
}

// Pixels in the lanes (conv_fwd), over the gathered input xq or in place.
void emit_conv_fwd(EmitContext& c, const Core& a, cl_mem xq, cl_mem wp, cl_mem bias, cl_mem out, DType t,
                   double flops, double conv_bytes) {
  std::string tile = c.dtype_options(t) + " -DKB=" + std::to_string(a.KB) + " -DPX=" + std::to_string(a.PX) +
                     partial_store_options();
  // (The generic build serves direct and gathered launches alike.)
  // Prefetch for 1x1 convs: layer 2's 1x1 stride-2 forward 11-16% faster,
  // and the 1x1 passes of layers 2 and 3's input gradients 6-11%; 3x3
  // convs are as fast or up to 5% slower with it.
  cl_kernel kf = c.kernel("conv", "conv_fwd",
                          tile + tap_options(a) + (a.direct ? " -DDIRECT" : "") +
                              prefetch_option(c, "FWD_PREFETCH", a.kh * a.kw == 1),
                          tile);
  // Work-groups of one work-item: the tile already fills the vector registers
  // and there is nothing to share between work-items.
  bool weights_outer = weights_outer_order(a);
  size_t nkb = static_cast<size_t>(ceil_div(ceil_div(a.Kout, a.KB), a.kb_per_item)), nt = static_cast<size_t>(a.ntiles),
         nn = static_cast<size_t>(a.N);
  const kernel_args::conv_fwd args{.C = a.Cin,
                                   .K = a.Kout,
                                   .Hout = a.Hout,
                                   .Wout = a.Wout,
                                   .Wq = a.Wq,
                                   .plane = a.plane,
                                   .ntiles = a.ntiles,
                                   .xoff = a.xoff - (a.direct ? a.pad_t * a.W + a.pad_l : 0),
                                   .xq = xq,
                                   .wp = wp,
                                   .bias = bias ? bias : wp,
                                   .has_bias = bias ? 1 : 0,
                                   .Hfull = a.Hfull,
                                   .Wfull = a.Wfull,
                                   .osy = a.osy,
                                   .osx = a.osx,
                                   .ooff = a.phase_offset + a.oa * a.Wfull + a.ob,
                                   .weights_outer = weights_outer ? 1 : 0,
                                   .kb_per_item = a.kb_per_item,
                                   .out = out,
                                   .taps_kh = a.kh,
                                   .taps_kw = a.kw,
                                   .taps_stride = tap_stride(a),
                                   .taps_phy = a.phy,
                                   .taps_phx = a.phx,
                                   .direct_h = a.direct ? a.H : 0,
                                   .direct_pad_t = a.pad_t,
                                   .direct_pad_l = a.pad_l,
                                   .zero_gaps = a.zero_gaps ? 1 : 0};
  c.launch(kf, {weights_outer ? nn : nkb, nt, weights_outer ? nkb : nn}, {1, 1, 1}, args.pack(), flops, conv_bytes);
}

// A forward core packs its weights (or finds them packed under pack_key);
// an input gradient's phase is given them (`packed`, from
// emit_phase_packings; null in the collecting pass).
void emit_core(EmitContext& c, const Core& a, cl_mem src, cl_mem w, cl_mem bias, cl_mem out, DType t, double flops,
               const std::string& pack_key = {}, cl_mem gathered = nullptr, cl_mem packed = nullptr) {
  CoreBytes b = core_bytes(a, dtype_size(t));
  cl_mem wp = a.transpose ? packed : emit_forward_packing(c, a, w, t, pack_key);
  cl_mem xq = gathered;
  if (!xq && no_gather(a, dtype_size(t))) xq = src;
  if (!xq) {
    xq = c.scratch(static_cast<size_t>(a.total) * dtype_size(t));
    emit_gather(c, a, src, xq, t, b.gather);
  }
  a.algorithm->emit(c, a, xq, wp, bias, out, t, flops, b.conv);
}

// Bytes of the phases' one repack: w once, every phase's packing written.
double phase_packing_bytes(const std::vector<Core>& phases, size_t es) {
  const Core& a = phases.front();
  double b = static_cast<double>(a.Kout * a.Cin * a.wkh * a.wkw);
  for (const Core& p : phases) b += static_cast<double>(p.wp_elems);
  return static_cast<double>(es) * b;
}

struct Geometry {
  int64_t N, C, H, W, K, kh, kw, s, p, mode, Hp, Wp, Hout, Wout;
};

Geometry geometry(const Shape& x, const Shape& w, const Attrs& at) {
  Geometry g{};
  g.N = x[0], g.C = x[1], g.H = x[2], g.W = x[3];
  g.K = w[0], g.kh = w[2], g.kw = w[3];
  g.s = at.i("stride"), g.p = at.i("padding"), g.mode = at.i("mode", 0);
  g.Hp = g.H + 2 * g.p, g.Wp = g.W + 2 * g.p;
  g.Hout = (g.Hp - g.kh) / g.s + 1;
  g.Wout = (g.Wp - g.kw) / g.s + 1;
  return g;
}

Core forward_core(const Geometry& g, bool allow_direct = true, const CoreChoice& choice = {}) {
  Core a;
  a.allow_direct = allow_direct;
  a.N = g.N, a.Cin = g.C, a.Kout = g.K, a.H = g.H, a.W = g.W, a.Hp = g.Hp, a.Wp = g.Wp, a.pad_t = g.p, a.pad_l = g.p;
  a.mode = g.mode, a.S = g.s, a.kh = g.kh, a.kw = g.kw, a.Hout = g.Hout, a.Wout = g.Wout;
  plan(a, choice);
  return a;
}

// The forward pass gathers its input into a tensor of its own (a second
// output) that the weight gradient reads again instead of gathering the
// same image a second time (a pass at 10-17 GB/s: 0.7-1.0 ms of a 64x80 or
// 32x40 layer's 6-10 ms). Its slack covers the reads of both.
int64_t shared_gather_total(const Core& a) {
  int64_t plane_dy = round_up(a.Hout * a.Wq, 16);
  int64_t offmax = (a.kh - 1) / a.S * a.Wq + (a.kw - 1) / a.S;
  return std::max(a.total, a.body + std::max<int64_t>(0, plane_dy + offmax - a.plane) + 16);
}

// The forward pass's gathered input as conv2d keeps it for the weight
// gradient: none (a one-element placeholder output) where the kernels read
// x in place.
Core forward_gather(const Geometry& g, const CoreChoice& choice = {}) {
  Core a = forward_core(g, true, choice);
  a.total = shared_gather_total(a);
  return a;
}
bool forward_in_place(const Geometry& g, DType t) {
  Core a = forward_gather(g);
  return no_gather(a, dtype_size(t));
}

// The shape class of a tuning of one pass (graph/tuning.h):
// "conv/<pass>/<dtype>/taps<kh>x<kw>/s<stride>/<padding mode>/cin<C>/cout<K>/out<pixels>",
// channels in buckets of powers of 2, output pixels of powers of 4.
std::string conv_tuning_key(const std::string& pass, const Geometry& g, DType t) {
  return "conv/" + pass + "/" + dtype_name(t) + "/taps" + std::to_string(g.kh) + "x" + std::to_string(g.kw) + "/s" +
         std::to_string(g.s) + "/" + (g.mode == 1 ? "reflect" : "zeros") + "/cin" +
         std::to_string(tuning_bucket(g.C, 2)) + "/cout" + std::to_string(tuning_bucket(g.K, 2)) + "/out" +
         std::to_string(tuning_bucket(g.Hout * g.Wout, 4));
}

std::string tuning_entry_name(Runtime& rt, const std::string& key) {
  return "tuning entry '" + key + "' of " + tuning_path(rt.cache_dir(), rt.device());
}

// The algorithm named by a tuned choice, where it is one of `table`'s
// (else a warning and none).
template <typename Table>
std::string tuned_algorithm(Runtime& rt, const std::string& key, const nlohmann::json& choice, const Table& table) {
  const auto it = choice.find("algorithm");
  if (it != choice.end() && it->is_string())
    for (const auto& algo : table)
      if (it->template get<std::string>() == algo.name) return algo.name;
  std::string names;
  for (const auto& algo : table) names += (names.empty() ? "" : ", ") + std::string(algo.name);
  tuning_warning(tuning_entry_name(rt, key) + " has no \"algorithm\" of " + names + " (" + choice.dump() +
                 "); ignored, the built-in choice is used");
  return {};
}

std::optional<CoreChoice> tuned_core_choice(Runtime& rt, const std::string& key) {
  const std::optional<nlohmann::json> choice = tuned_choice(rt, key);
  if (!choice) return std::nullopt;
  CoreChoice c;
  c.algorithm = tuned_algorithm(rt, key, *choice, kCoreAlgorithms);
  if (c.algorithm.empty()) return std::nullopt;
  if (choice->contains("fp")) {
    const nlohmann::json& fp = (*choice)["fp"];
    const bool known = fp.is_number_integer() && std::find(std::begin(kFPChoices), std::end(kFPChoices),
                                                           fp.get<int>()) != std::end(kFPChoices);
    if (!known) {
      tuning_warning(tuning_entry_name(rt, key) + " has fp " + fp.dump() +
                     " (conv_fwd_t's pixel tiles are 12, 10, 8 or 6); ignored, the built-in choice is used");
      return std::nullopt;
    }
    c.fp = fp.get<int>();
  }
  return c;
}

// Whether core t computes the forward conv whose default core is d with
// the layout the graph was built with (conv2d's infer): the gather or none,
// the same planes, within the gathered tensor's size.
bool keeps_forward_layout(const Core& t, const Core& d, size_t es) {
  if (t.direct != d.direct || no_gather(t, es) != no_gather(d, es)) return false;
  if (no_gather(d, es)) return true;
  return t.Hq == d.Hq && t.Wq == d.Wq && t.plane == d.plane && t.phy == d.phy && t.phx == d.phx &&
         t.body == d.body && t.total <= d.total;
}

// The forward core of g that rt's device's tuning chose, where it keeps
// the graph's layout (keeps_forward_layout) and CLGRAPH_CONV_ALGORITHMS
// forces none; else the default (forward_gather).
Core tuned_forward(Runtime& rt, const Geometry& g, DType t) {
  Core d = forward_gather(g);
  const std::optional<CoreChoice> choice = tuned_core_choice(rt, conv_tuning_key("forward", g, t));
  if (!choice) return d;
  Core a = forward_gather(g, *choice);
  if (a.algorithm->name != choice->algorithm || !keeps_forward_layout(a, d, dtype_size(t))) return d;
  return a;
}

// One gather of dy for all phases of a strided input gradient (stride 1,
// every phase's window inside it): padded by the largest top and left pads,
// as tall and wide as the phase that reaches furthest. Each phase is
// re-planned onto its width, reading at its offset.
Core shared_dy_gather(std::vector<Core>& phases) {
  Core g = phases.front();
  for (const Core& a : phases) g.pad_t = std::max(g.pad_t, a.pad_t), g.pad_l = std::max(g.pad_l, a.pad_l);
  g.Hp = 0, g.Wp = 0;
  for (const Core& a : phases) {
    g.Hp = std::max(g.Hp, a.Hp + g.pad_t - a.pad_t);
    g.Wp = std::max(g.Wp, a.Wp + g.pad_l - a.pad_l);
  }
  g.S = 1, g.phy = 1, g.phx = 1, g.Hq = g.Hp, g.Wq = g.Wp, g.plane = g.Hq * g.Wq;
  g.body = g.N * g.Cin * g.plane;
  int64_t slack = 0;
  for (Core& a : phases) {
    a.Wq = g.Wq, a.plane = g.plane;
    a.xoff = (g.pad_t - a.pad_t) * g.Wq + (g.pad_l - a.pad_l);
    a.ntiles = ceil_div(a.Hout * a.Wq, 16 * a.PX);
    int64_t offmax = (a.kh - 1) * a.Wq + (a.kw - 1);
    int64_t reach = a.lanes ? a.FP : std::max<int64_t>(0, a.ntiles * 16 * a.PX + offmax + a.xoff - a.plane);
    slack = std::max(slack, reach);
  }
  g.total = g.body + slack + 16;
  return g;
}

// One conv_repack_phases launch for up to four phases (a group of them).
std::vector<cl_mem> emit_packing_group(EmitContext& c, const std::vector<Core>& phases, size_t weight_input,
                                       DType t) {
  std::vector<cl_mem> wp;
  bool produce = false;
  for (const Core& a : phases) {
    bool p = false;
    wp.push_back(packed_weights(c, a, t, weight_pack_key(c, weight_input, a), &p));
    // Keys are asked for together, so either all of them are made here or
    // an earlier node made them all; making them again is harmless.
    produce = produce || p;
  }
  if (!produce) return wp;
  cl_int4 ry{}, rx{}, kh{}, kw{}, kbv{};
  for (size_t i = 0; i < phases.size(); ++i) {
    const Core& a = phases[i];
    ry.s[i] = static_cast<cl_int>(a.ry), rx.s[i] = static_cast<cl_int>(a.rx);
    kh.s[i] = static_cast<cl_int>(a.kh), kw.s[i] = static_cast<cl_int>(a.kw), kbv.s[i] = a.KB;
  }
  const Core& a = phases.front();
  // Fewer than four phases: the last packing stands in for the missing ones.
  auto packing = [&](size_t i) { return wp[std::min(i, wp.size() - 1)]; };
  const kernel_args::conv_repack_phases args{.Kout = a.Kout, .Cin = a.Cin, .wkh = a.wkh, .wkw = a.wkw, .ws = a.ws,
                                             .nph = static_cast<int64_t>(phases.size()), .ry = ry, .rx = rx,
                                             .kh = kh, .kw = kw, .kbv = kbv, .w = c.in_buf(weight_input),
                                             .wp0 = packing(0), .wp1 = packing(1), .wp2 = packing(2),
                                             .wp3 = packing(3)};
  std::string opts = c.dtype_options(t);
  c.launch(c.kernel("conv", "conv_repack_phases", opts, opts, "conv_repack_phases_plain"), {static_cast<size_t>(a.Cin)}, {1},
           args.pack(), 0, phase_packing_bytes(phases, dtype_size(t)));
  return wp;
}

// The phases in runs of up to four, one conv_repack_phases launch each.
std::vector<std::vector<Core>> packing_groups(const std::vector<Core>& phases) {
  std::vector<std::vector<Core>> groups;
  for (size_t first = 0; first < phases.size(); first += 4)
    groups.emplace_back(phases.begin() + static_cast<std::ptrdiff_t>(first),
                        phases.begin() + static_cast<std::ptrdiff_t>(std::min(phases.size(), first + 4)));
  return groups;
}

// The packings of every phase of an input gradient (one at stride 1, four
// at stride 2): conv_repack_phases makes up to four in one pass over w (a
// repack per phase read all of w each time), 16 output channels at a time
// through a register transpose. Returns each phase's packed weights, in the
// order of `phases`.
std::vector<cl_mem> emit_phase_packings(EmitContext& c, const std::vector<Core>& phases, size_t weight_input,
                                        DType t) {
  std::vector<cl_mem> wp;
  for (const auto& group : packing_groups(phases))
    for (cl_mem m : emit_packing_group(c, group, weight_input, t)) wp.push_back(m);
  return wp;
}

// The input gradient of a zero-padded conv, split by the phase (a, b) of the
// input pixel (s*u + a, s*v + b): only taps ky = r + s*t with r = (a+p) mod s
// reach phase a, so each phase is a stride-1 conv of the output gradient
// with a flipped sub-kernel of ceil((kh - r)/s) taps, written with stride s.
// (Upsampling dy by s instead would multiply zeros in 1 - 1/s^2 of the FMAs.)
// Output [N,C,h,w]; phases without taps (kernel smaller than the stride)
// are zero.
struct InputGradAlgorithm;

struct InputGrad {
  int64_t stride = 1;
  std::vector<Core> phases;
  bool zero_fill = false;
  // Two or more phases read one gather of dy (shared_dy_gather), each at
  // its offset xoff; a gather per phase costs as much as the 1x1 phase's
  // arithmetic.
  bool shared = false;
  Core dy_gather;
  // Stride 2 with every phase reading dy in place on an even map: each row
  // phase's two column phases in one conv_igrad_pair launch, written
  // interleaved into dx (no phase planes and no merge). Their tiles have
  // kPairKB channels, and read the forward's packed weights
  // (paired_forward_core).
  bool paired = false;
  const InputGradAlgorithm* algorithm = nullptr;  // input_grad_plan's choice
};

constexpr int kPairKB = 4;

// Whether the phases (in order (0,0), (0,1), (1,0), (1,1)) can be paired:
// stride 2, all four with taps and on dy's own grid (so dx is twice dy's
// size), pixels in the lanes, and enough channels for the pair's tile.
bool pairable(const std::vector<Core>& phases, int64_t s, int64_t h, int64_t wd) {
  if (s != 2 || phases.size() != 4) return false;
  for (const Core& a : phases)
    if (a.lanes || a.Hout != a.H || a.Wout != a.W || 2 * a.H != h || 2 * a.W != wd || a.Kout < 8) return false;
  return phases[0].kh == phases[1].kh && phases[2].kh == phases[3].kh;
}

InputGrad input_grad_phases(const Shape& dy, const Shape& w, int64_t s, int64_t p, int64_t h, int64_t wd,
                             bool allow_direct) {
  InputGrad g;
  for (int64_t pa = 0; pa < s; ++pa)
    for (int64_t pb = 0; pb < s; ++pb) {
      Core a;
      a.N = dy[0], a.Cin = dy[1], a.Kout = w[1], a.H = dy[2], a.W = dy[3];
      a.transpose = true, a.wkh = w[2], a.wkw = w[3], a.ws = s;
      a.ry = (pa + p) % s, a.rx = (pb + p) % s;
      a.kh = a.ry < w[2] ? ceil_div(w[2] - a.ry, s) : 0;
      a.kw = a.rx < w[3] ? ceil_div(w[3] - a.rx, s) : 0;
      a.Hout = pa < h ? ceil_div(h - pa, s) : 0;
      a.Wout = pb < wd ? ceil_div(wd - pb, s) : 0;
      if (a.Hout == 0 || a.Wout == 0) continue;
      if (a.kh == 0 || a.kw == 0) {
        g.zero_fill = true;
        continue;
      }
      int64_t dya = (pa + p - a.ry) / s, dxb = (pb + p - a.rx) / s;
      a.pad_t = a.kh - 1 - dya, a.pad_l = a.kw - 1 - dxb;
      a.Hp = a.Hout + a.kh - 1, a.Wp = a.Wout + a.kw - 1;
      a.mode = 0, a.S = 1;
      a.Hfull = h, a.Wfull = wd, a.osy = s, a.osx = s, a.oa = pa, a.ob = pb;
      a.allow_direct = allow_direct;
      plan(a);
      g.phases.push_back(a);
    }
  return g;
}

// The phases of a strided input gradient read dy in place where every one
// of them can (a 3x3 stride-2 conv of an even-sized map: phases of 1, 2, 2
// and 4 taps, each a conv centred on its pixels or without padding), else
// one gather of dy that all of them share.
// The input gradient algorithm that writes every phase into planes of its
// own and merges them: any strided input gradient (kInputGradAlgorithms).
constexpr const char* kPhasePlanes = "igrad_phase_planes";

bool forced(const char* name) {
  for (const std::string& f : forced_algorithms())
    if (f == name) return true;
  return false;
}

InputGrad input_grad_layout(const Shape& dy, const Shape& w, int64_t s, int64_t p, int64_t h, int64_t wd,
                            const std::string& preferred) {
  InputGrad g = input_grad_phases(dy, w, s, p, h, wd, true);
  // (Forced or tuned phase planes: the phases are laid out for their
  // planes, with neither zeros between their pixels nor pairs.)
  const bool planes = forced(kPhasePlanes) || preferred == kPhasePlanes;
  if (g.phases.size() == 1 && !planes) {
    // A 1x1 stride-2 conv without padding: dx is the one phase's pixels
    // (2*oy, 2*ox) and zeros, which conv_fwd_t writes along with them,
    // pairs of rows whole: no fill of dx (layer 4's 256->512: 0.59 against
    // 0.69 ms with the fill). Layers 2 and 3 keep conv_fwd (conv_fwd_t so
    // is 20-30% slower there), which on an even dx with rows of 16+
    // interleaves its vectors with zeros into dx the same way: no phase
    // plane and no merge pass (a third of layer 2's pass).
    Core& a = g.phases.front();
    const bool even = h == 2 * a.Hout && wd == 2 * a.Wout && a.Wq == a.Wout && a.Wout >= 8;
    a.zero_gaps = (a.lanes || even) && s == 2 && p == 0 && w[2] == 1 && w[3] == 1 && g.zero_fill;
  }
  if (g.phases.size() < 2) return g;
  bool in_place = std::all_of(g.phases.begin(), g.phases.end(), [](const Core& a) {
    return no_gather(a, sizeof(double));
  });
  if (in_place) {
    g.paired = !planes && pairable(g.phases, s, h, wd);
    if (g.paired)
      for (Core& a : g.phases) {
        a.KB = kPairKB;
        a.ntiles = ceil_div(a.Hout * a.W, 16 * a.PX);
        a.wp_elems = ceil_div(a.Kout, a.KB) * a.KB * a.Cin * a.kh * a.kw;
      }
    return g;
  }
  g = input_grad_phases(dy, w, s, p, h, wd, false);
  g.shared = true;
  g.dy_gather = shared_dy_gather(g.phases);
  return g;
}

void check_conv_attrs(const InferContext& c) {
  const Attrs& at = c.attrs();
  c.expect(at.has("stride") && at.has("padding"), "attributes stride and padding");
  c.expect(at.i("stride") >= 1, "stride >= 1 (got " + std::to_string(at.i("stride")) + ")");
  c.expect(at.i("padding") >= 0, "padding >= 0 (got " + std::to_string(at.i("padding")) + ")");
}

class Conv2dOp : public OpDef {
 public:
  const char* name() const override { return "conv2d"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect(c.num_inputs() == 2 || c.num_inputs() == 3, "inputs x [N,C,H,W], weight [K,C,kh,kw], optional bias [K]");
    c.expect_same_dtype();
    check_conv_attrs(c);
    const Shape& x = c.shape(0);
    const Shape& w = c.shape(1);
    c.expect(x.size() == 4, "x of rank 4 [N,C,H,W]");
    c.expect(w.size() == 4, "weight of rank 4 [K,C,kh,kw]");
    c.expect(w[1] == x[1], "weight input channels (dim 1) equal to x channels (dim 1)");
    for (auto d : x) c.expect(d >= 1, "non-empty x");
    for (auto d : w) c.expect(d >= 1, "non-empty weight");
    if (c.num_inputs() == 3) c.expect(c.shape(2) == Shape{w[0]}, "bias of shape [K] = [" + std::to_string(w[0]) + "]");
    Geometry g = geometry(x, w, c.attrs());
    c.expect(g.mode == 0 || g.mode == 1, "padding mode zeros (0) or reflect (1)");
    if (g.mode == 1) c.expect(g.p < g.H && g.p < g.W, "reflect padding smaller than the input height and width");
    c.expect(g.Hp >= g.kh && g.Wp >= g.kw, "a kernel no larger than the padded input");
    // y, and the gathered input for the weight gradient.
    int64_t kept = forward_in_place(g, c.dtype(0)) ? 1 : forward_gather(g).total;
    return {{{g.N, g.K, g.Hout, g.Wout}, c.dtype(0)}, {{kept}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    Geometry g = geometry(c.in(0).shape, c.in(1).shape, c.attrs());
    DType t = c.in(0).dtype;
    // The gather as the graph was built (d), the kernels as tuned (a).
    const Core d = forward_gather(g);
    const Core a = tuned_forward(c.runtime(), g, t);
    cl_mem xq = c.in_buf(0);
    if (!forward_in_place(g, t)) {
      xq = c.out_buf(1);
      emit_gather(c, d, c.in_buf(0), xq, t, core_bytes(d, dtype_size(t)).gather);
    }
    emit_core(c, a, c.in_buf(0), c.in_buf(1), c.node().inputs.size() == 3 ? c.in_buf(2) : nullptr, c.out_buf(0), t,
              flops(c.graph(), c.node()), weight_pack_key(c, 1, a), xq);
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    Tensor dy = c.grad_output();
    Tensor x = c.input(0), w = c.input(1);
    Geometry g = geometry(x.shape(), w.shape(), c.attrs());
    Graph& gr = c.graph();
    std::vector<Tensor> out(c.node().inputs.size());
    if (c.needs_grad(0)) {
      if (g.mode == 0) {
        out[0] = gr.apply1("conv2d_grad_input", {dy, w}, {{"stride", g.s}, {"padding", g.p}, {"h", g.H}, {"w", g.W}});
      } else {
        // Gradient on the padded image, then folded back by the reflection.
        Tensor dxp =
            gr.apply1("conv2d_grad_input", {dy, w}, {{"stride", g.s}, {"padding", int64_t{0}}, {"h", g.Hp}, {"w", g.Wp}});
        out[0] = gr.apply1("reflect_pad2d_grad", {dxp}, {{"pad", g.p}});
      }
    }
    if (c.needs_grad(1))
      out[1] = gr.apply1("conv2d_grad_weight",
                         gr.options().keep_intermediates && !forward_in_place(g, x.dtype())
                             ? std::vector<Tensor>{dy, x, c.output(1)}
                             : std::vector<Tensor>{dy, x},
                         {{"stride", g.s}, {"padding", g.p}, {"mode", g.mode}, {"kh", g.kh}, {"kw", g.kw}});
    if (out.size() == 3 && c.needs_grad(2)) out[2] = sum(dy, {0, 2, 3});
    return out;
  }
  double flops(const Graph& gr, const Node& n) const override {
    Geometry g = geometry(gr.tensor(n.inputs[0]).shape, gr.tensor(n.inputs[1]).shape, n.attrs);
    return conv_flops(g.N, g.K, g.C, g.kh, g.kw, g.Hout, g.Wout);
  }
  double bytes(const Graph& gr, const Node& n) const override {
    const TensorInfo& x = gr.tensor(n.inputs[0]);
    Core a = forward_core(geometry(x.shape, gr.tensor(n.inputs[1]).shape, n.attrs));
    CoreBytes b = core_bytes(a, dtype_size(x.dtype));
    return b.gather + b.repack + b.conv;
  }
};

// The forward core of the zero-padded conv whose input gradient (dy, w,
// attributes stride, padding, h, w) pairs its phases: whose packed weights
// conv_igrad_pair reads.
Core paired_forward_core(const Shape& dy, const Shape& w, const Attrs& at) {
  return forward_gather(geometry({dy[0], w[1], at.i("h"), at.i("w")}, w, at));
}

// The input gradient of a stride-2 conv whose phases pair up by rows
// (conv_igrad_pair): each kernel writes two phases straight into dx,
// reading the forward's packed weights.
void emit_igrad_pairs(EmitContext& c, const InputGrad& ig, DType t,
                      const std::function<double(const Core&)>& phase_flops) {
  const Attrs& at = c.attrs();
  const int64_t h = at.i("h"), wd = at.i("w");
  const size_t es = dtype_size(t);
  const Core fwd = paired_forward_core(c.in(0).shape, c.in(1).shape, at);
  cl_mem wf = emit_forward_packing(c, fwd, c.in_buf(1), t, weight_pack_key(c, 1, fwd));
  for (size_t row = 0; row < 2; ++row) {
    const Core& a = ig.phases[2 * row];
    const Core& b = ig.phases[2 * row + 1];
    const int64_t nkb = ceil_div(a.Kout, kPairKB), per_item = blocks_per_item(nkb, a.ntiles * a.N);
    std::string tile = c.dtype_options(t) + " -DPKB=" + std::to_string(kPairKB) + " -DPX=" + std::to_string(a.PX) +
                       partial_store_options();
    cl_kernel kp = c.kernel(
        "conv", "conv_igrad_pair",
        tile + " -DKH=" + std::to_string(a.kh) + " -DKW0=" + std::to_string(a.kw) + " -DKW1=" + std::to_string(b.kw) +
            " -DRY=" + std::to_string(a.ry) + " -DRX0=" + std::to_string(a.rx) + " -DRX1=" + std::to_string(b.rx) +
            " -DWKH=" + std::to_string(a.wkh) + " -DWKW=" + std::to_string(a.wkw) + " -DPFKB=" + std::to_string(fwd.KB),
        tile);
    c.launch(kp,
             {static_cast<size_t>(ceil_div(nkb, per_item)), static_cast<size_t>(a.ntiles), static_cast<size_t>(a.N)},
             {1, 1, 1},
             kernel_args::conv_igrad_pair{.C = a.Cin,
                                          .K = a.Kout,
                                          .H = a.H,
                                          .W = a.W,
                                          .ntiles = a.ntiles,
                                          .dy = c.in_buf(0),
                                          .wp = wf,
                                          .py = static_cast<int64_t>(row),
                                          .Hfull = h,
                                          .Wfull = wd,
                                          .dx = c.out_buf(),
                                          .taps_kh = a.kh,
                                          .taps_kw0 = a.kw,
                                          .taps_kw1 = b.kw,
                                          .taps_ry = a.ry,
                                          .taps_rx0 = a.rx,
                                          .taps_rx1 = b.rx,
                                          .taps_wkh = a.wkh,
                                          .taps_wkw = a.wkw,
                                          .taps_fkb = fwd.KB,
                                          .kb_per_item = per_item}
                 .pack(),
             phase_flops(a) + phase_flops(b), core_bytes(a, es).conv + core_bytes(b, es).conv);
  }
}

// The input gradient with pixels in the lanes, through planes of its own
// per phase and one merge.
void emit_igrad_phase_planes(EmitContext& c, const InputGrad& ig, DType t, cl_mem dyq,
                             const std::vector<cl_mem>& packed, const std::function<double(const Core&)>& phase_flops) {
  const Attrs& at = c.attrs();
  const int64_t st = at.i("stride"), h = at.i("h"), wd = at.i("w");
  const size_t es = dtype_size(t);
  // Pixels in the lanes: each phase writes its own [N,C,h/s,w/s] plane
  // set (whole vector stores; writing with stride s takes the
  // element-by-element path), then one pass interleaves them into dx.
  // Where the phases share one flattened grid (the shared dy gather), the
  // planes' rows are as wide as it, so that vectors crossing the dropped
  // columns are stored whole too (garbage in the padding, which the merge
  // skips): element by element, their stores would be a third of a 1-tap
  // phase's time.
  const int64_t N = c.out().shape[0], C = c.out().shape[1];
  const int64_t Hph = ceil_div(h, st);
  int64_t Wph = ceil_div(wd, st);
  if (ig.shared && ig.dy_gather.Wq >= Wph) Wph = ig.dy_gather.Wq;
  const int64_t phase_elems = N * C * Hph * Wph;
  cl_mem phases = c.scratch(static_cast<size_t>(st * st * phase_elems) * es);
  // Phases without taps are zeros that the merge writes, unless there are
  // too many phases for the bit mask: then they are zero-filled and all
  // read (OpenCL masks shift counts, and all bits set reads every phase).
  int present = 0;
  if (st * st > 31) {
    present = -1;
    if (ig.zero_fill) c.fill_zero(phases, 0, static_cast<size_t>(st * st * phase_elems) * es);
  }
  for (size_t i = 0; i < ig.phases.size(); ++i) {
    Core a = ig.phases[i];
    int64_t index = a.oa * st + a.ob;
    if (st * st <= 31) present |= 1 << index;
    a.Hfull = Hph, a.Wfull = Wph, a.osy = 1, a.osx = 1, a.oa = 0, a.ob = 0;
    a.phase_offset = index * phase_elems;
    emit_core(c, a, c.in_buf(0), c.in_buf(1), nullptr, phases, t, phase_flops(a), {}, dyq, packed.at(i));
  }
  cl_kernel km = c.kernel("conv", "conv_merge_phases", c.dtype_options(t));
  c.launch(km, {static_cast<size_t>(N * C)}, {1},
           kernel_args::conv_merge_phases{.planes = N * C, .S = st, .h = h, .w = wd, .Hph = Hph, .Wph = Wph,
                                          .phase_elems = phase_elems, .present = present, .ph = phases,
                                          .dx = c.out_buf()}
               .pack(),
           0, 2.0 * static_cast<double>(c.out().bytes()));
}

// What an input gradient's algorithm launches with.
struct InputGradLaunch {
  EmitContext& c;
  const InputGrad& ig;
  DType t;
  cl_mem dyq;                         // the shared gather of dy, or null
  const std::vector<cl_mem>& packed;  // each phase's packed weights (none where paired)
  double flops;                       // the whole pass's
  std::function<double(const Core&)> phase_flops;
};

// One way to compute an input gradient from its phases (input_grad_phases).
struct InputGradAlgorithm {
  const char* name;
  bool (*possible)(const InputGrad& ig);
  void (*emit)(const InputGradLaunch& l);
};

bool every_phase_into_dx(const InputGrad& ig) {
  return ig.stride > 1 && std::all_of(ig.phases.begin(), ig.phases.end(),
                                      [](const Core& a) { return a.lanes || a.zero_gaps; });
}

void emit_igrad_one_phase(const InputGradLaunch& l) {
  for (size_t i = 0; i < l.ig.phases.size(); ++i)
    emit_core(l.c, l.ig.phases[i], l.c.in_buf(0), l.c.in_buf(1), nullptr, l.c.out_buf(), l.t, l.flops, {}, nullptr,
              l.packed.at(i));
}

void emit_igrad_into_dx(const InputGradLaunch& l) {
  if (l.ig.zero_fill && !l.ig.phases.front().zero_gaps) l.c.fill_zero(l.c.out_buf(), 0, l.c.out().bytes());
  for (size_t i = 0; i < l.ig.phases.size(); ++i) {
    const Core& a = l.ig.phases[i];
    emit_core(l.c, a, l.c.in_buf(0), l.c.in_buf(1), nullptr, l.c.out_buf(), l.t, l.phase_flops(a), {}, l.dyq,
              l.packed.at(i));
  }
}

// select_input_grad_algorithm's table, in order (a forced one first, where
// possible):
// - igrad_one_phase: stride 1, whose one phase is a convolution of dy.
// - igrad_phases_into_dx: every phase's kernel stores straight into its
//   pixels of dx: conv_fwd_t's scalar stores, or a 1x1 conv's one phase
//   with the zeros between its pixels (Core::zero_gaps).
// - igrad_phase_pairs: stride 2 with every phase reading dy in place on an
//   even map (InputGrad::paired): two column phases per conv_igrad_pair.
// - igrad_phase_planes: each phase into planes of its own, whole vector
//   stores, then one merge into dx; computes every strided input gradient.
constexpr InputGradAlgorithm kInputGradAlgorithms[] = {
    {"igrad_one_phase", [](const InputGrad& ig) { return ig.stride == 1; }, emit_igrad_one_phase},
    {"igrad_phases_into_dx", every_phase_into_dx, emit_igrad_into_dx},
    {"igrad_phase_pairs", [](const InputGrad& ig) { return ig.paired; },
     [](const InputGradLaunch& l) { emit_igrad_pairs(l.c, l.ig, l.t, l.phase_flops); }},
    {kPhasePlanes, [](const InputGrad& ig) { return ig.stride > 1; },
     [](const InputGradLaunch& l) { emit_igrad_phase_planes(l.c, l.ig, l.t, l.dyq, l.packed, l.phase_flops); }},
};

// The phases of the input gradient, laid out (input_grad_layout), and the
// algorithm that computes them: the forced one (CLGRAPH_CONV_ALGORITHMS),
// else `preferred` (a tuning's), where possible, else the table's first
// possible one.
InputGrad input_grad_plan(const Shape& dy, const Shape& w, int64_t s, int64_t p, int64_t h, int64_t wd,
                          const std::string& preferred = {}) {
  const char* forced_name = forced_in(kInputGradAlgorithms);
  InputGrad ig = input_grad_layout(dy, w, s, p, h, wd, forced_name ? std::string() : preferred);
  ig.stride = s;
  if (!forced_name && !preferred.empty()) forced_name = preferred.c_str();
  for (const InputGradAlgorithm& algo : kInputGradAlgorithms)
    if (forced_name && forced_name == std::string(algo.name) && algo.possible(ig)) ig.algorithm = &algo;
  for (const InputGradAlgorithm& algo : kInputGradAlgorithms)
    if (!ig.algorithm && algo.possible(ig)) ig.algorithm = &algo;
  return ig;
}

// The geometry of the zero-padded conv whose input gradient a
// conv2d_grad_input node computes (a reflect-padded conv's: of its padded
// image, at padding 0).
Geometry input_grad_geometry(const Shape& dy, const Shape& w, const Attrs& at) {
  return geometry({dy[0], w[1], at.i("h"), at.i("w")}, w, {{"stride", at.i("stride")}, {"padding", at.i("padding")}});
}

// The input gradient algorithm rt's device's tuning chose (empty: none).
std::string tuned_input_grad(Runtime& rt, const Shape& dy, const Shape& w, const Attrs& at, DType t) {
  const std::string key = conv_tuning_key("input_grad", input_grad_geometry(dy, w, at), t);
  const std::optional<nlohmann::json> choice = tuned_choice(rt, key);
  return choice ? tuned_algorithm(rt, key, *choice, kInputGradAlgorithms) : std::string();
}

class Conv2dGradInputOp : public OpDef {
 public:
  const char* name() const override { return "conv2d_grad_input"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(2);
    c.expect_same_dtype();
    check_conv_attrs(c);
    const Shape& dy = c.shape(0);
    const Shape& w = c.shape(1);
    c.expect(dy.size() == 4 && w.size() == 4, "dy [N,K,Hout,Wout] and weight [K,C,kh,kw]");
    c.expect(dy[1] == w[0], "dy channels equal to weight output channels");
    int64_t h = c.attrs().i("h"), wd = c.attrs().i("w"), s = c.attrs().i("stride"), p = c.attrs().i("padding");
    c.expect(h + 2 * p >= w[2] && wd + 2 * p >= w[3] && (h + 2 * p - w[2]) / s + 1 == dy[2] &&
                 (wd + 2 * p - w[3]) / s + 1 == dy[3],
             "dy spatial size matching the convolution of an " + std::to_string(h) + "x" + std::to_string(wd) +
                 " input");
    return {{{dy[0], w[1], h, wd}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Attrs& at = c.attrs();
    InputGrad ig = input_grad_plan(c.in(0).shape, c.in(1).shape, at.i("stride"), at.i("padding"), at.i("h"), at.i("w"),
                                   tuned_input_grad(c.runtime(), c.in(0).shape, c.in(1).shape, at, c.in(0).dtype));
    double taps = 0;
    for (const Core& a : ig.phases) taps += static_cast<double>(a.kh * a.kw * a.Hout * a.Wout);
    DType t = c.in(0).dtype;
    size_t es = dtype_size(t);
    std::vector<cl_mem> packed = ig.paired ? std::vector<cl_mem>{} : emit_phase_packings(c, ig.phases, 1, t);
    cl_mem dyq = nullptr;
    if (ig.shared) {
      dyq = c.scratch(static_cast<size_t>(ig.dy_gather.total) * es);
      emit_gather(c, ig.dy_gather, c.in_buf(0), dyq, t, core_bytes(ig.dy_gather, es).gather);
    }
    auto phase_flops = [&](const Core& a) {
      return flops(c.graph(), c.node()) * static_cast<double>(a.kh * a.kw * a.Hout * a.Wout) / taps;
    };
    ig.algorithm->emit({c, ig, t, dyq, packed, flops(c.graph(), c.node()), phase_flops});
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& gr, const Node& n) const override {
    const Shape& dy = gr.tensor(n.inputs[0]).shape;
    const Shape& w = gr.tensor(n.inputs[1]).shape;
    return conv_flops(dy[0], w[0], w[1], w[2], w[3], dy[2], dy[3]);
  }
  double bytes(const Graph& gr, const Node& n) const override {
    const TensorInfo& dy = gr.tensor(n.inputs[0]);
    InputGrad ig = input_grad_plan(dy.shape, gr.tensor(n.inputs[1]).shape, n.attrs.i("stride"),
                                   n.attrs.i("padding"), n.attrs.i("h"), n.attrs.i("w"));
    double b = ig.zero_fill ? static_cast<double>(gr.tensor(n.outputs[0]).bytes()) : 0;
    if (ig.shared) b += core_bytes(ig.dy_gather, dtype_size(dy.dtype)).gather;
    // The phases' packings, w read once per group (emit_phase_packings);
    // paired phases read the forward's, which they make only where the
    // weight is no parameter (the forward's packing is kept under its name).
    if (!ig.paired) {
      for (const auto& group : packing_groups(ig.phases)) b += phase_packing_bytes(group, dtype_size(dy.dtype));
    } else if (gr.tensor(n.inputs[1]).kind != TensorKind::Param) {
      b += core_bytes(paired_forward_core(dy.shape, gr.tensor(n.inputs[1]).shape, n.attrs), dtype_size(dy.dtype))
               .repack;
    }
    for (const Core& a : ig.phases) {
      CoreBytes cb = core_bytes(a, dtype_size(dy.dtype));
      b += (ig.shared ? 0 : cb.gather) + cb.conv;
    }
    return b;
  }
};

// The weight gradient: dw[k][c][tap] = sum over (n, oy, ox) of dy * x at the
// tap, a GEMM-like reduction of length N*Hout*Wq over the flattened grid,
// split into chunks whose partial sums a second pass adds (no atomics).
struct Wgrad {
  Geometry g{};
  Core x;  // the gather of x (its conv plan fields are unused)
  int KB = 4, CB = 6;
  int64_t taps_per_item = 1;
  // Output channels in the vector lanes (dy channels-last): TKV vectors of
  // 16 output channels x TCB input channels, chunks of chunk_pos positions.
  bool lanes_k = false;
  int TKV = 4, TCB = 6, TTP = 1;
  // The channels-last kernel reads dy as it is and transposes each block
  // itself (-DDY_NCHW), where one work-item's TCBG blocks of input channels
  // cover them all (conv1, the pose stems with one block; layer 1 with
  // all): nothing else would transpose the same dy.
  bool dy_nchw = false;
  int TCBG = 1;
  int64_t Kpad = 0, nkvb = 0, total_pos = 0, chunk_pos = 0;
  int64_t plane_dy = 0, nvec = 0, total_vec = 0, chunk_vec = 0, nchunks = 0, dy_total = 0;
  // The width of dy's grid: x's gathered planes', or, in place, the
  // output's (the source's at stride 1).
  int64_t grid_w = 0;
  const char* algorithm = nullptr;  // kWeightGradAlgorithms' name
};

// The weight gradient's algorithms: conv_wgrad_t, output channels in the
// lanes over dy channels-last (transposed by conv_dy_channels_last, or by
// the kernel itself: Wgrad::dy_nchw), where plan_wgrad_tile finds channels
// enough to fill its tile; else conv_wgrad, channels first over the
// gathered planes of x and dy, which computes every weight gradient.
constexpr const char* kWeightGradChannelsLast = "wgrad_channels_last";
constexpr const char* kWeightGradChannelsFirst = "wgrad_channels_first";

// Positions per work-item of conv_wgrad_t at most (its partial sums per
// chunk are added by conv_wgrad_reduce).
constexpr int64_t kWgradChunkPositions = 2048;

// The channels-last kernel's tile (conv_wgrad_t), where the channels fill
// it; else p keeps the channels-first kernel's.
void plan_wgrad_tile(Wgrad& p, int64_t T) {
  // Enough output and input channels for the channels-last kernel (every
  // accumulator of its 24-register tile does useful work). Its taps'
  // accumulators wait in private memory between blocks: in L1 up to 3x3,
  // in L2 for the pose encoders' 7x7 stem over 6-8 channels (75 KiB in
  // float), which conv_wgrad runs at 76-90 GFLOP/s.
  if (p.g.K >= 32 && p.g.C >= 6 && T <= 64) {
    p.lanes_k = true;
    p.TKV = p.g.K >= 64 ? 4 : 2;
    // conv_wgrad_t's work-items run input-channel blocks fastest, so those
    // of one block of output channels follow each other and share its dy.
    // Where 2 vectors of output channels keep that dy and a work-item's x
    // within 64 KiB and 4 would not, take 2 (L1 has 48 KiB; the bound lies
    // between the cases measured): layer 4's 512-channel 3x3 at 8x10
    // (batch 4), 6-10% off the kernel; at layer 4's stride-2 conv, whose x
    // is 4x larger, 2 is 4-6% slower.
    const auto l1_bytes = [&](int tkv) {
      return std::min<int64_t>(p.g.N * p.g.Hout * p.g.Wout, kWgradChunkPositions) * tkv * 64 +
             (24 / tkv) * p.g.N * p.g.H * p.g.W * 4;
    };
    if (p.TKV == 4 && l1_bytes(2) <= 64 * 1024 && l1_bytes(4) > 64 * 1024) p.TKV = 2;
    p.TCB = 24 / p.TKV;
  } else if (p.g.K >= 32 && p.g.C <= 3 && T <= 64) {
    // conv1 (3 channels, 7x7): the tile is all channels x TTP taps, and
    // every tap's accumulators wait in private memory (up to 48 KiB in
    // float, 96 in double).
    p.lanes_k = true;
    p.TKV = p.g.K >= 64 ? 4 : 2;
    p.TCB = static_cast<int>(p.g.C);
    p.TTP = static_cast<int>(24 / p.TKV / p.g.C);
  }
}

// The channels-last kernel's chunks of positions and dy's layout.
void plan_wgrad_lanes_chunks(Wgrad& p, int64_t T) {
  p.nkvb = ceil_div(p.g.K, 16 * p.TKV);
  p.Kpad = p.nkvb * p.TKV * 16;
  p.total_pos = p.g.N * p.g.Hout * p.grid_w;
  // Chunks of equal length, up to kWgradChunkPositions: every work-item
  // then takes as long, and the two cores finish together. With chunks
  // of 2048 and a short last one (5120 positions at 32x40, batch 4: 2048,
  // 2048 and 1024), the weight gradients of layer 2's 3x3 convs are
  // 12-16% slower.
  p.nchunks = ceil_div(p.total_pos, kWgradChunkPositions);
  p.chunk_pos = ceil_div(p.total_pos, p.nchunks);
  p.dy_nchw = ceil_div(p.g.C, p.TCB) == 1;
  // Few input channels (ResNet's layer 1, 64 -> 64 3x3, and its 64 -> 128
  // 1x1 stride-2 downsample): dy's channels-last copy is a tenth of the
  // pass, so each work-item takes every block of input channels over its
  // chunk and transposes dy itself, once (-DDY_NCHW -DTCBG). Their
  // accumulators wait in private memory, at most 104 taps x blocks (160
  // KiB in float): layer 1's weight gradient 0.91-0.96 of the time, the
  // 1x1 downsample 0.72-0.87. Not where it is slower: 32 output channels
  // (2 x 12 tiles; the decoder's 64 -> 32 0.98-1.04, 96 -> 32 1.09), 3x3
  // stride 2 (64 -> 128, 1.01-1.02), chunks under 1024 positions (layer 1
  // at 32x40, batch 4, 8 chunks of 640: 1.07). At least 8 work-items, so
  // that 2 cores still share the work evenly.
  // 1x1 convs with more input channels too, down to chunks of 256
  // positions: otherwise their work-items are short (layer 4's 256 -> 512
  // stride-2 downsample at batch 4: 344 work-items of 7680 FMAs each) and
  // the transposing pass is a tenth of the pass. That downsample 0.92,
  // 128 -> 128 at 32x40 0.90, 512 -> 512 at 8x10 0.92, layer 3's 128 ->
  // 256 downsample 0.98; not 512 -> 64 at 8x10 (8 chunks of 40 positions:
  // 1.52).
  const int64_t blocks = ceil_div(p.g.C, p.TCB);
  const int64_t cbg_chunks = std::max<int64_t>(p.nchunks, ceil_div(8, p.nkvb));
  const int64_t cbg_positions = p.total_pos / cbg_chunks;
  const bool cbg_few_channels = p.g.C <= 64 && (p.g.s == 1 || T == 1) && cbg_positions >= 1024;
  const bool cbg_1x1 = T == 1 && cbg_positions >= 256;
  if (!p.dy_nchw && p.TTP == 1 && blocks * T <= 104 && p.g.K >= 64 && (cbg_few_channels || cbg_1x1)) {
    p.TCBG = static_cast<int>(blocks);
    p.dy_nchw = true;
    p.nchunks = cbg_chunks;
    p.chunk_pos = ceil_div(p.total_pos, p.nchunks);
  }
  p.dy_total = p.dy_nchw ? p.g.N * p.g.K * p.g.Hout * p.g.Wout : p.total_pos * p.Kpad;
}

// The weight gradient's plan: channels last where plan_wgrad_tile finds
// channels enough, unless channels first is forced (CLGRAPH_CONV_ALGORITHMS)
// or, where neither is forced, `preferred` (a tuning's).
Wgrad wgrad_plan(const Shape& dy, const Shape& xs, const Attrs& at, const std::string& preferred = {}) {
  Wgrad p;
  Shape w = {dy[1], xs[1], at.i("kh"), at.i("kw")};
  p.g = geometry(xs, w, at);
  int64_t T = p.g.kh * p.g.kw;
  const bool any_forced = forced(kWeightGradChannelsFirst) || forced(kWeightGradChannelsLast);
  const bool first = any_forced ? forced(kWeightGradChannelsFirst) : preferred == kWeightGradChannelsFirst;
  if (!first) plan_wgrad_tile(p, T);
  p.algorithm = p.lanes_k ? kWeightGradChannelsLast : kWeightGradChannelsFirst;
  // x in place where the forward reads it so (it keeps no gather) and the
  // channels-last kernel takes it (it then bounds each tap's columns and
  // rows, or with several taps a pass zeroes the broadcasts of the taps
  // outside: the 7x7 stems); else x gathered, here if the forward did not.
  // (On a gather of its own, conv1's weight gradient takes 1.10-1.19 of
  // the time on the forward's.) With a stride the kernel is built for it
  // (-DWDIRECT_S): with the stride an argument, layer 2's 64->128 stride-2
  // weight gradient is 10-25% slower than on the gathered planes; built
  // so, the passes of layers 2-4 (3x3 and 1x1) are 8-15% faster than
  // gather plus kernel.
  p.x = forward_core(p.g);
  if (p.x.direct && !p.lanes_k) p.x = forward_core(p.g, false);
  p.grid_w = p.x.direct ? p.g.Wout : p.x.Wq;
  p.plane_dy = round_up(p.g.Hout * p.grid_w, 16);
  p.nvec = p.plane_dy / 16;
  p.total_vec = p.g.N * p.nvec;
  // Chunks of ~64 vectors keep the KB+CB streamed rows (4 KiB each) in L1
  // while the work-items of neighbouring taps reuse them.
  p.chunk_vec = 64;
  // Few input channels (the 3-channel image of conv1): 8 output channels by
  // all of them, so that no accumulator of the 4 x 6 tile sits idle.
  if (p.g.C < p.CB) p.CB = static_cast<int>(p.g.C), p.KB = 8;
  p.nchunks = ceil_div(p.total_vec, p.chunk_vec);
  // A work-item's reduction of under a chunk (small maps, e.g. 8x10 at
  // batch 4: 20 vectors) covers all taps, so that each work-group does
  // enough work to pay for itself.
  if (p.total_vec < p.chunk_vec) p.taps_per_item = T;
  p.dy_total = p.g.N * p.g.K * p.plane_dy;
  if (p.lanes_k) plan_wgrad_lanes_chunks(p, T);
  // The x gather must cover reads of plane_dy past any plane start.
  p.x.total = shared_gather_total(p.x);
  return p;
}

double wgrad_bytes(const Wgrad& p, size_t es, double* gather_x, double* gather_dy, double* partial) {
  double e = static_cast<double>(es);
  const Geometry& g = p.g;
  double out = static_cast<double>(g.K * g.C * g.kh * g.kw);
  double gx = no_gather(p.x, es)
                  ? 0
                  : e * static_cast<double>(g.N * g.C * g.H * g.W + p.x.total);
  double gd = p.dy_nchw ? 0 : e * static_cast<double>(g.N * g.K * g.Hout * g.Wout + p.dy_total);
  double part = e * (static_cast<double>(p.x.body + p.dy_total) + out * static_cast<double>(p.nchunks));
  double red = p.nchunks > 1 ? e * out * static_cast<double>(p.nchunks + 1) : 0;
  if (gather_x) *gather_x = gx;
  if (gather_dy) *gather_dy = gd;
  if (partial) *partial = part;
  return gx + gd + part + red;
}

// What a weight gradient's algorithm launches with.
struct WeightGradLaunch {
  EmitContext& c;
  const Wgrad& p;
  DType t;
  cl_mem xq = nullptr;       // x, gathered or in place
  cl_mem partial = nullptr;  // the chunks' partial sums (dw itself for one chunk)
  double flops = 0, gather_x_bytes = 0, dy_bytes = 0, partial_bytes = 0;
};

void emit_wgrad_channels_last(const WeightGradLaunch& l) {
  EmitContext& c = l.c;
  const Wgrad& p = l.p;
  const Geometry& g = p.g;
  cl_mem dyt = c.in_buf(0);
  if (!p.dy_nchw) {
    dyt = c.scratch(static_cast<size_t>(p.dy_total) * dtype_size(l.t));
    std::string precision = c.dtype_options(l.t);
    cl_kernel kt = c.kernel("conv", "conv_dy_channels_last", precision, precision, "conv_dy_channels_last_plain");
    // Runs of rows of about 512 positions per work-item (the kernel's
    // comment says why).
    const int64_t rows_per_item = std::clamp<int64_t>(512 / p.grid_w, 1, g.Hout);
    c.launch(kt,
             {static_cast<size_t>(ceil_div(g.Hout, rows_per_item)), static_cast<size_t>(p.Kpad / 16),
              static_cast<size_t>(g.N)},
             {1, 1, 1},
             kernel_args::conv_dy_channels_last{.K = g.K, .Kpad = p.Kpad, .KG = 16 * p.TKV, .Hout = g.Hout,
                                                .Wout = g.Wout, .Wq = p.grid_w, .rows_per_item = rows_per_item,
                                                .dy = c.in_buf(0), .dyt = dyt}
                 .pack(),
             0, l.dy_bytes);
  }
  const int64_t T = g.kh * g.kw;
  std::string opts = c.dtype_options(l.t) + " -DTKV=" + std::to_string(p.TKV) + " -DTCB=" + std::to_string(p.TCB) +
                     " -DTT=" + std::to_string(T) + " -DTTP=" + std::to_string(p.TTP) + (p.dy_nchw ? " -DDY_NCHW" : "") +
                     (p.TCBG > 1 ? " -DTCBG=" + std::to_string(p.TCBG) : "") +
                     (p.x.direct && g.s > 1 ? " -DWDIRECT_S=" + std::to_string(g.s) : "");
  cl_kernel kw = c.kernel("conv", "conv_wgrad_t", opts);
  c.launch(kw, {static_cast<size_t>(ceil_div(g.C, p.TCB * p.TCBG)), static_cast<size_t>(p.nkvb * p.nchunks)}, {1, 1},
           kernel_args::conv_wgrad_t{.C = g.C,
                                     .K = g.K,
                                     .Kpad = p.Kpad,
                                     .KW_ = g.kw,
                                     .S = g.s,
                                     .phx = p.x.phx,
                                     .nph = p.x.phy * p.x.phx,
                                     .Wq = p.grid_w,
                                     .Wout = g.Wout,
                                     .plane_x = p.x.plane,
                                     .plane_dy = g.Hout * p.grid_w,
                                     .total_pos = p.total_pos,
                                     .chunk_pos = p.chunk_pos,
                                     .nkvb = p.nkvb,
                                     .xq = l.xq,
                                     .dyt = dyt,
                                     .partial = l.partial,
                                     .direct_h = p.x.direct ? g.H : 0,
                                     .direct_pad_t = p.x.pad_t,
                                     .direct_pad_l = p.x.pad_l,
                                     .direct_w = g.W}
               .pack(),
           l.flops, l.partial_bytes);
}

void emit_wgrad_channels_first(const WeightGradLaunch& l) {
  EmitContext& c = l.c;
  const Wgrad& p = l.p;
  const Geometry& g = p.g;
  // dy onto the Wq-wide grid, zeros in the dropped columns and tail.
  Core d;
  d.N = g.N, d.Cin = g.K, d.H = g.Hout, d.W = g.Wout, d.Hp = g.Hout, d.Wp = g.Wout, d.S = 1;
  d.Hq = g.Hout, d.Wq = p.x.Wq, d.plane = p.plane_dy, d.body = p.dy_total, d.total = p.dy_total;
  cl_mem dyf = c.scratch(static_cast<size_t>(p.dy_total) * dtype_size(l.t));
  emit_gather(c, d, c.in_buf(0), dyf, l.t, l.dy_bytes);
  const int64_t nkb = ceil_div(g.K, p.KB), T = g.kh * g.kw;
  std::string opts = c.dtype_options(l.t) + " -DWKB=" + std::to_string(p.KB) + " -DWCB=" + std::to_string(p.CB);
  cl_kernel kw = c.kernel("conv", "conv_wgrad", opts);
  c.launch(kw,
           {static_cast<size_t>(ceil_div(T, p.taps_per_item)), static_cast<size_t>(ceil_div(g.C, p.CB)),
            static_cast<size_t>(nkb * p.nchunks)},
           {1, 1, 1},
           kernel_args::conv_wgrad{.C = g.C,
                                   .K = g.K,
                                   .T = T,
                                   .KW_ = g.kw,
                                   .S = g.s,
                                   .phx = p.x.phx,
                                   .nph = p.x.phy * p.x.phx,
                                   .Wq = p.x.Wq,
                                   .plane_x = p.x.plane,
                                   .plane_dy = p.plane_dy,
                                   .nvec = p.nvec,
                                   .total_vec = p.total_vec,
                                   .chunk_vec = p.chunk_vec,
                                   .nkb = nkb,
                                   .taps_per_item = p.taps_per_item,
                                   .xq = l.xq,
                                   .dyf = dyf,
                                   .partial = l.partial}
               .pack(),
           l.flops, l.partial_bytes);
}

// One way to compute a weight gradient.
struct WeightGradAlgorithm {
  const char* name;
  void (*emit)(const WeightGradLaunch& l);
};

// wgrad_plan picks one (Wgrad::algorithm): channels last where
// plan_wgrad_tile finds channels enough to fill its tile, else channels
// first, which computes every weight gradient.
constexpr WeightGradAlgorithm kWeightGradAlgorithms[] = {
    {kWeightGradChannelsLast, emit_wgrad_channels_last},
    {kWeightGradChannelsFirst, emit_wgrad_channels_first},
};

const WeightGradAlgorithm& weight_grad_algorithm(const Wgrad& p) {
  for (const WeightGradAlgorithm& algo : kWeightGradAlgorithms)
    if (algo.name == std::string(p.algorithm)) return algo;
  throw GraphError(std::string("conv2d_grad_weight: no algorithm ") + p.algorithm);
}

// The weight gradient algorithm rt's device's tuning chose (empty: none).
std::string tuned_weight_grad(Runtime& rt, const Shape& dy, const Shape& xs, const Attrs& at, DType t) {
  const std::string key = conv_tuning_key("weight_grad", geometry(xs, {dy[1], xs[1], at.i("kh"), at.i("kw")}, at), t);
  const std::optional<nlohmann::json> choice = tuned_choice(rt, key);
  return choice ? tuned_algorithm(rt, key, *choice, kWeightGradAlgorithms) : std::string();
}

class Conv2dGradWeightOp : public OpDef {
 public:
  const char* name() const override { return "conv2d_grad_weight"; }
  // Inputs dy, x, and optionally x as the forward pass gathered it.
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect(c.num_inputs() == 2 || c.num_inputs() == 3, "inputs dy, x and optionally the gathered x");
    c.expect_same_dtype();
    check_conv_attrs(c);
    const Shape& dy = c.shape(0);
    const Shape& x = c.shape(1);
    c.expect(dy.size() == 4 && x.size() == 4, "dy [N,K,Hout,Wout] and x [N,C,H,W]");
    int64_t kh = c.attrs().i("kh"), kw = c.attrs().i("kw");
    c.expect(kh >= 1 && kw >= 1, "kernel size >= 1");
    Geometry g = geometry(x, {dy[1], x[1], kh, kw}, c.attrs());
    c.expect(dy[0] == x[0] && g.Hp >= kh && g.Wp >= kw && dy[2] == g.Hout && dy[3] == g.Wout,
             "dy of the convolution's output shape [" + std::to_string(x[0]) + "," + std::to_string(dy[1]) + "," +
                 std::to_string(g.Hout) + "," + std::to_string(g.Wout) + "]");
    if (c.num_inputs() == 3) {
      int64_t total = forward_gather(g).total;
      c.expect(!forward_in_place(g, c.dtype(0)), "no gathered x (this conv reads x in place)");
      c.expect(c.shape(2) == Shape{total}, "the gathered x of the forward pass, [" + std::to_string(total) + "]");
    }
    return {{{dy[1], x[1], kh, kw}, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    DType t = c.in(0).dtype;
    Wgrad p = wgrad_plan(c.in(0).shape, c.in(1).shape, c.attrs(),
                         tuned_weight_grad(c.runtime(), c.in(0).shape, c.in(1).shape, c.attrs(), t));
    const Geometry& g = p.g;
    WeightGradLaunch l{c, p, t};
    double total_bytes = wgrad_bytes(p, dtype_size(t), &l.gather_x_bytes, &l.dy_bytes, &l.partial_bytes);
    size_t es = dtype_size(t);
    const bool gathered = c.node().inputs.size() == 3;
    const bool in_place = no_gather(p.x, es);
    l.xq = gathered ? c.in_buf(2) : in_place ? c.in_buf(1) : c.scratch(static_cast<size_t>(p.x.total) * es);
    if (!gathered && !in_place) emit_gather(c, p.x, c.in_buf(1), l.xq, t, l.gather_x_bytes);
    int64_t outn = g.K * g.C * g.kh * g.kw;
    l.partial = p.nchunks > 1 ? c.scratch(static_cast<size_t>(outn * p.nchunks) * es) : c.out_buf();
    l.flops = flops(c.graph(), c.node());
    weight_grad_algorithm(p).emit(l);
    if (p.nchunks > 1) {
      cl_kernel kr = c.kernel("conv", "conv_wgrad_reduce", c.dtype_options(t));
      launch_chunks(c, kr, static_cast<size_t>(outn), 1, group1d(c, kr),
                    kernel_args::conv_wgrad_reduce{.n = outn, .nchunks = p.nchunks, .partial = l.partial,
                                                   .dw = c.out_buf()}
                        .pack(),
                    0, total_bytes - l.gather_x_bytes - l.dy_bytes - l.partial_bytes);
    }
  }
  bool differentiable() const override { return false; }
  double flops(const Graph& gr, const Node& n) const override {
    const Shape& dy = gr.tensor(n.inputs[0]).shape;
    const Shape& x = gr.tensor(n.inputs[1]).shape;
    return conv_flops(dy[0], dy[1], x[1], n.attrs.i("kh"), n.attrs.i("kw"), dy[2], dy[3]);
  }
  double bytes(const Graph& gr, const Node& n) const override {
    const TensorInfo& dy = gr.tensor(n.inputs[0]);
    double gather_x = 0;
    double all = wgrad_bytes(wgrad_plan(dy.shape, gr.tensor(n.inputs[1]).shape, n.attrs), dtype_size(dy.dtype),
                             &gather_x, nullptr, nullptr);
    return n.inputs.size() == 3 ? all - gather_x : all;
  }
  // With the forward's gathered x, x itself is only a shape: the planner
  // frees it (a decoder's concatenations and ELU outputs) after the forward.
  bool reads_input(const Node& n, size_t i) const override { return !(i == 1 && n.inputs.size() == 3); }
};

void emit_reflect(EmitContext& c, const char* kernel, int64_t H, int64_t W) {
  DType t = c.in(0).dtype;
  cl_kernel k = c.kernel("conv", kernel, c.dtype_options(t));
  const Shape& o = c.out().shape;
  int64_t oh = o[o.size() - 2], ow = o[o.size() - 1];
  launch_planes(c, k, {numel(o) / (oh * ow), 1, oh, ow},
                kernel_args::reflect_pad2d_fwd{.H = H, .W = W, .pad = c.attrs().i("pad"), .x = c.in_buf(0),
                                               .y = c.out_buf()}
                    .pack());
}

class ReflectPad2dOp : public OpDef {
 public:
  const char* name() const override { return "reflect_pad2d"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    Shape s = c.shape(0);
    int64_t p = c.attrs().i("pad");
    c.expect(s.size() >= 2, "x of rank >= 2 (padded on the last two axes)");
    c.expect(p >= 0, "pad >= 0");
    c.expect(p < s[s.size() - 2] && p < s[s.size() - 1], "pad (" + std::to_string(p) + ") smaller than height and width");
    s[s.size() - 2] += 2 * p;
    s[s.size() - 1] += 2 * p;
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.in(0).shape;
    emit_reflect(c, "reflect_pad2d_fwd", s[s.size() - 2], s[s.size() - 1]);
  }
  std::vector<Tensor> gradient(GradContext& c) const override {
    return {c.graph().apply1("reflect_pad2d_grad", {c.grad_output()}, {{"pad", c.attrs().i("pad")}})};
  }
};

class ReflectPad2dGradOp : public OpDef {
 public:
  const char* name() const override { return "reflect_pad2d_grad"; }
  std::vector<TensorType> infer(const InferContext& c) const override {
    c.expect_inputs(1);
    Shape s = c.shape(0);
    int64_t p = c.attrs().i("pad");
    c.expect(s.size() >= 2 && p >= 0, "dy of rank >= 2 and pad >= 0");
    s[s.size() - 2] -= 2 * p;
    s[s.size() - 1] -= 2 * p;
    c.expect(p < s[s.size() - 2] && p < s[s.size() - 1], "a padded gradient of a pad smaller than the input");
    return {{s, c.dtype(0)}};
  }
  void emit(EmitContext& c) const override {
    const Shape& s = c.out().shape;
    int64_t H = s[s.size() - 2], W = s[s.size() - 1], planes = numel(s) / (H * W);
    DType t = c.in(0).dtype;
    c.launch(c.kernel("conv", "reflect_pad2d_bwd", c.dtype_options(t)), {static_cast<size_t>(planes)}, {1},
             kernel_args::reflect_pad2d_bwd{.H = H, .W = W, .pad = c.attrs().i("pad"), .planes = planes,
                                            .dy = c.in_buf(0), .dx = c.out_buf()}
                 .pack());
  }
  bool differentiable() const override { return false; }
};

template <typename Table>
void append_names(const Table& table, std::vector<std::string>* names) {
  for (const auto& algo : table) names->push_back(algo.name);
}

// At most one forced algorithm of `table`: two would leave which one runs
// to their order.
template <typename Table>
void check_one_forced(const Table& table, const std::vector<std::string>& forced) {
  std::string first;
  for (const std::string& f : forced)
    for (const auto& algo : table) {
      if (f != algo.name) continue;
      if (!first.empty())
        throw Error("CLGRAPH_CONV_ALGORITHMS names " + first + " and " + f +
                    ", two algorithms for the same pass: name one of each kind at most");
      first = f;
    }
}

std::vector<std::string> forced_algorithms() {
  std::vector<std::string> forced;
  const std::string list = settings().conv_algorithms;
  const std::vector<std::string> known = conv_algorithm_names();
  for (size_t start = 0; start < list.size();) {
    size_t end = std::min(list.find(',', start), list.size());
    std::string name = list.substr(start, end - start);
    start = end + 1;
    if (name.empty()) continue;
    if (std::find(known.begin(), known.end(), name) == known.end()) {
      std::string all;
      for (const std::string& k : known) all += (all.empty() ? "" : ", ") + k;
      throw Error("CLGRAPH_CONV_ALGORITHMS names '" + name + "': expected a comma-separated list of " + all);
    }
    forced.push_back(name);
  }
  check_one_forced(kCoreAlgorithms, forced);
  check_one_forced(kInputGradAlgorithms, forced);
  check_one_forced(kWeightGradAlgorithms, forced);
  return forced;
}

// A core's algorithm, and where it reads the source as it is though the
// algorithm gathers (the gather would copy it unchanged).
std::string core_description(const Core& a, DType t) {
  std::string name = a.algorithm->name;
  if (!a.algorithm->in_place && no_gather(a, dtype_size(t))) name += " (source read as it is)";
  return name;
}

std::string input_grad_description(const InputGrad& ig, DType t) {
  std::string d = ig.algorithm->name;
  if (ig.paired) return d;
  std::vector<std::string> phases;
  for (const Core& a : ig.phases) {
    std::string p = core_description(a, t);
    if (std::find(phases.begin(), phases.end(), p) == phases.end()) phases.push_back(p);
  }
  for (size_t i = 0; i < phases.size(); ++i) d += (i ? ", " : ": ") + phases[i];
  return d + (ig.shared ? "; one gather of dy" : "");
}

}  // namespace

std::vector<std::string> conv_algorithm_names() {
  std::vector<std::string> names;
  append_names(kCoreAlgorithms, &names);
  append_names(kInputGradAlgorithms, &names);
  append_names(kWeightGradAlgorithms, &names);
  return names;
}

ConvAlgorithmChoice conv_algorithms(const Shape& x, const Shape& w, int stride, int padding, PaddingMode mode,
                                    DType t) {
  const Attrs at = {{"stride", int64_t{stride}}, {"padding", int64_t{padding}},
                    {"mode", int64_t{mode == PaddingMode::Reflect ? 1 : 0}}, {"kh", w[2]}, {"kw", w[3]}};
  const Geometry g = geometry(x, w, at);
  ConvAlgorithmChoice choice;
  choice.forward = core_description(forward_gather(g), t);
  // A reflect-padded conv's input gradient is that of the padded image.
  const int64_t p = g.mode == 1 ? 0 : g.p, h = g.mode == 1 ? g.Hp : g.H, wd = g.mode == 1 ? g.Wp : g.W;
  choice.input_grad = input_grad_description(input_grad_plan({g.N, g.K, g.Hout, g.Wout}, w, g.s, p, h, wd), t);
  choice.weight_grad = wgrad_plan({g.N, g.K, g.Hout, g.Wout}, x, at).algorithm;
  return choice;
}

ConvAlgorithmChoice conv_algorithms(Runtime& rt, const Shape& x, const Shape& w, int stride, int padding,
                                    PaddingMode mode, DType t) {
  const Attrs at = {{"stride", int64_t{stride}}, {"padding", int64_t{padding}},
                    {"mode", int64_t{mode == PaddingMode::Reflect ? 1 : 0}}, {"kh", w[2]}, {"kw", w[3]}};
  const Geometry g = geometry(x, w, at);
  ConvAlgorithmChoice choice;
  choice.forward = core_description(tuned_forward(rt, g, t), t);
  const int64_t p = g.mode == 1 ? 0 : g.p, h = g.mode == 1 ? g.Hp : g.H, wd = g.mode == 1 ? g.Wp : g.W;
  const Shape dy = {g.N, g.K, g.Hout, g.Wout};
  const Attrs igrad_at = {{"stride", g.s}, {"padding", p}, {"h", h}, {"w", wd}};
  choice.input_grad =
      input_grad_description(input_grad_plan(dy, w, g.s, p, h, wd, tuned_input_grad(rt, dy, w, igrad_at, t)), t);
  choice.weight_grad = wgrad_plan(dy, x, at, tuned_weight_grad(rt, dy, x, at, t)).algorithm;
  return choice;
}

namespace {

void forward_candidates(const Geometry& g, DType t, bool quick, std::vector<ConvTuningCandidate>* out) {
  const Core d = forward_gather(g);
  const std::string key = conv_tuning_key("forward", g, t);
  auto choice_of = [](const Core& a) {
    nlohmann::json c = {{"algorithm", a.algorithm->name}};
    if (a.lanes) c["fp"] = a.FP;
    return c;
  };
  auto name_of = [](const Core& a) {
    return std::string(a.algorithm->name) + (a.lanes ? " FP=" + std::to_string(a.FP) : "");
  };
  out->push_back({"forward", key, name_of(d), choice_of(d), true});
  for (const CoreAlgorithm& algo : kCoreAlgorithms) {
    std::vector<int> fps = {0};
    if (algo.lanes && !quick) fps.assign(std::begin(kFPChoices), std::end(kFPChoices));
    for (int fp : fps) {
      const Core a = forward_gather(g, {algo.name, fp});
      if (a.algorithm != &algo || !keeps_forward_layout(a, d, dtype_size(t))) continue;
      if (a.algorithm == d.algorithm && (!a.lanes || a.FP == d.FP)) continue;
      out->push_back({"forward", key, name_of(a), choice_of(a), false});
    }
  }
}

}  // namespace

std::vector<ConvTuningCandidate> conv_tuning_candidates(const Shape& x, const Shape& w, int stride, int padding,
                                                        PaddingMode mode, DType t, bool quick) {
  const Attrs at = {{"stride", int64_t{stride}}, {"padding", int64_t{padding}},
                    {"mode", int64_t{mode == PaddingMode::Reflect ? 1 : 0}}, {"kh", w[2]}, {"kw", w[3]}};
  const Geometry g = geometry(x, w, at);
  std::vector<ConvTuningCandidate> out;
  forward_candidates(g, t, quick, &out);
  const int64_t p = g.mode == 1 ? 0 : g.p, h = g.mode == 1 ? g.Hp : g.H, wd = g.mode == 1 ? g.Wp : g.W;
  const Shape dy = {g.N, g.K, g.Hout, g.Wout};
  const std::string igrad_key =
      conv_tuning_key("input_grad", input_grad_geometry(dy, w, {{"stride", g.s}, {"padding", p}, {"h", h}, {"w", wd}}), t);
  const char* igrad_default = input_grad_plan(dy, w, g.s, p, h, wd).algorithm->name;
  out.push_back({"input_grad", igrad_key, igrad_default, {{"algorithm", igrad_default}}, true});
  for (const InputGradAlgorithm& algo : kInputGradAlgorithms)
    if (algo.name != std::string(igrad_default) && input_grad_plan(dy, w, g.s, p, h, wd, algo.name).algorithm == &algo)
      out.push_back({"input_grad", igrad_key, algo.name, {{"algorithm", algo.name}}, false});
  const std::string wgrad_key = conv_tuning_key("weight_grad", g, t);
  const std::string wgrad_default = wgrad_plan(dy, x, at).algorithm;
  out.push_back({"weight_grad", wgrad_key, wgrad_default, {{"algorithm", wgrad_default}}, true});
  for (const WeightGradAlgorithm& algo : kWeightGradAlgorithms)
    if (algo.name != wgrad_default && wgrad_plan(dy, x, at, algo.name).algorithm == std::string(algo.name))
      out.push_back({"weight_grad", wgrad_key, algo.name, {{"algorithm", algo.name}}, false});
  return out;
}

CLG_REGISTER_OP(new Conv2dOp());
CLG_REGISTER_OP(new Conv2dGradInputOp());
CLG_REGISTER_OP(new Conv2dGradWeightOp());
CLG_REGISTER_OP(new ReflectPad2dOp());
CLG_REGISTER_OP(new ReflectPad2dGradOp());

Tensor conv2d(Tensor x, Tensor weight, Tensor bias, int stride, int padding, PaddingMode mode) {
  std::vector<Tensor> ins = {x, weight};
  if (bias.valid()) ins.push_back(bias);
  return x.graph().apply("conv2d", ins,
                         {{"stride", int64_t{stride}},
                          {"padding", int64_t{padding}},
                          {"mode", int64_t{mode == PaddingMode::Reflect ? 1 : 0}}})[0];
}

Tensor reflect_pad2d(Tensor x, int pad) { return x.graph().apply1("reflect_pad2d", {x}, {{"pad", int64_t{pad}}}); }

}  // namespace clg
