#pragma once
// Matrix products beyond graph/ops.h: transpose flags, the GEMM backend
// choice, and direct timing of one GEMM (the benchmark and the auto choice).
#include <cstdint>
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
  std::vector<double> c;  // the result, when asked for
};

// Runs the GEMM `repeat` times (after one untimed call that also builds the
// kernels) on deterministic pseudo-random operands. Auto resolves as for a
// graph op.
GemmTiming time_gemm(Runtime& rt, const GemmDims& d, GemmBackend backend, int repeat, bool keep_result = false);

// The backend Auto picks for these dims on this runtime's device.
GemmBackend resolve_gemm_backend(Runtime& rt, const GemmDims& d, GemmBackend requested);

}  // namespace clg
