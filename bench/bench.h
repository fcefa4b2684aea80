#pragma once
// Benchmarks behind `clgraph bench ...`.

#include <chrono>

#include "app/cli.h"

namespace clg {

// Short kernels run up to 3x slower until the load has been sustained for
// a while: conv_fwd_t of a 1x1 conv at 16x20 took 0.5-1.2 ms a launch over
// its first ~0.2 s, then 0.31-0.33 ms. PoCL's worker threads sleep between
// bursts and the (virtual) cores come back slowly. A fixed count of warm-up
// runs is a few milliseconds for such a pass, so a benchmark runs the work
// it times for `seconds` first (and at least twice).
constexpr double kBenchWarmupSeconds = 0.3;
template <class Work>
void warm_up(double seconds, Work&& work) {
  auto t0 = std::chrono::steady_clock::now();
  for (int r = 0; r < 2 || std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() < seconds; ++r)
    work();
}

// The machine's fp32 FMA throughput in GFLOP/s: `threads` host threads (0:
// one per hardware thread), each running 12 independent register-resident
// FMA chains, AVX-512 where the CPU has it, else AVX2+FMA, else scalar.
double measure_fp32_peak_gflops(int threads = 0);
// The instruction set measure_fp32_peak_gflops uses on this CPU.
const char* fp32_peak_isa();

// `clgraph bench gemm`: own tiled kernel vs CLBlast, GFLOP/s and share of the
// measured peak. Its options (`clgraph options` lists them); the main
// parses them from argv after argv[0], the command name, and returns the
// process exit code.
cli::Args bench_gemm_args();
int bench_gemm_main(int argc, char** argv);

}  // namespace clg
