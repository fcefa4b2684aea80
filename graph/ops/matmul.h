#pragma once
// Matrix products beyond graph/ops.h: transpose flags, the GEMM backend
// choice, and direct timing of one GEMM (the benchmark and the auto choice).
#include <cstdint>
#include <map>
#include <string>
#include <vector>

#include "graph/graph.h"

namespace clg {

class Runtime;

// Own: kernels/gemm.cl. CLBlast: clblast::Gemm on the runtime's queue.
// Auto: Own on CPU devices; on other devices both are timed once per
// (device, driver, dtype, batch, M, N, K, transposes) and the faster one is
// remembered in <cache_dir>/gemm_backend.txt.
enum class GemmBackend { Auto, Own, CLBlast };

// The process-wide backend: the setting CLGRAPH_GEMM (runtime/settings.h;
// auto|own|clblast). An op's "backend" attribute overrides it.
GemmBackend gemm_backend();
GemmBackend parse_gemm_backend(const std::string& s);  // throws GraphError on other names
const char* gemm_backend_name(GemmBackend b);

// C = op(a) * op(b) where op transposes the last two axes when asked; a
// [..., M, K] (trans_a: [..., K, M]), b [..., K, N] (trans_b: [..., N, K]).
// Batch axes are equal or one operand is 2-D. `backend` "" follows the
// process-wide setting.
Tensor matmul(Tensor a, Tensor b, bool trans_a, bool trans_b, const std::string& backend = "");

// One GEMM outside a graph, on buffers of the runtime.
struct GemmDims {
  int64_t batch = 1, m = 0, n = 0, k = 0;
  bool trans_a = false, trans_b = false;
  bool a_batched = true, b_batched = true;  // false: the operand is shared by the batch
  DType dtype = DType::F32;
};

struct GemmTiming {
  double seconds = 0;  // best of the repeats, one call
  double gflops = 0;
  std::vector<double> runs;  // every repeat's seconds
  std::vector<double> c;  // the result, when asked for
};

// The own kernel's tile parameters, build constants of kernels/gemm.cl: TM
// rows of C per work-item (1..14), TN columns (32: the kernel's two 16-wide
// vectors), PACK_ROWS rows of B per packing work-item. The defaults are
// the ones measured on the development CPU (AVX-512, PoCL); a device's
// tuning (graph/tuning.h, `clgraph bench tune --gemm`) replaces them per
// shape class.
struct GemmTiles {
  int tm = 6, tn = 32, pack_rows = 64;
  bool operator==(const GemmTiles&) const = default;
};
// Empty where the kernel takes these tiles, else what is wrong.
std::string gemm_tiles_problem(const GemmTiles& t);
std::string gemm_tiles_name(const GemmTiles& t);  // "TM=6 TN=32 PACK_ROWS=64"
// The shape class a tuning of the own kernel applies to:
// "gemm/own/<dtype>/m<M>/n<N>/k<K>", M, N, K in buckets of powers of 4
// (after folding a batch into M where the kernel does).
std::string gemm_tuning_key(const GemmDims& d);
// The tiles the own kernel runs d with on rt's device: the tuned ones of
// its shape class, else the defaults.
GemmTiles gemm_tiles(Runtime& rt, const GemmDims& d);
// Build options of the tile kernel's and the packing kernel's programs.
struct GemmBuild {
  std::string tile_options, pack_options;
};
GemmBuild gemm_build(Runtime& rt, const GemmDims& d, const GemmTiles& t);

// CLBlast's kernels whose parameters a tuning may override (clblast.h
// OverrideParameters), and the shape class of such a tuning:
// "clblast/<kernel>/<dtype>", one per kernel and precision.
const std::vector<std::string>& clblast_tuned_kernels();  // "Xgemm", "XgemmDirect"
std::string clblast_tuning_key(const std::string& kernel, DType t);
// Hands CLBlast the tuned parameters of rt's device for dtype t (once per
// process and parameter set; the CLBlast GEMM path calls it at plan time).
void apply_clblast_tuning(Runtime& rt, DType t);
// CLBlast's own parameters for one kernel on rt's device (those it had
// before any override), and a change of them (empty: back to its own).
std::map<std::string, size_t> clblast_default_parameters(Runtime& rt, const std::string& kernel, DType t);
void set_clblast_parameters(Runtime& rt, const std::string& kernel, DType t, const std::map<std::string, size_t>& p);

// Runs the GEMM `repeat` times (after one untimed call that also builds the
// kernels) on deterministic pseudo-random operands. Auto resolves as for a
// graph op; the own kernel runs with `tiles` where given, else with
// gemm_tiles().
GemmTiming time_gemm(Runtime& rt, const GemmDims& d, GemmBackend backend, int repeat, bool keep_result = false,
                     const GemmTiles* tiles = nullptr);

// The backend Auto picks for these dims on this runtime's device.
GemmBackend resolve_gemm_backend(Runtime& rt, const GemmDims& d, GemmBackend requested);

}  // namespace clg
