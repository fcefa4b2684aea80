#pragma once
// Benchmarks behind `clgraph bench ...`.

namespace clg {

// The machine's fp32 FMA throughput in GFLOP/s: `threads` host threads (0:
// one per hardware thread), each running 12 independent register-resident
// FMA chains, AVX-512 where the CPU has it, else AVX2+FMA, else scalar.
double measure_fp32_peak_gflops(int threads = 0);
// The instruction set measure_fp32_peak_gflops uses on this CPU.
const char* fp32_peak_isa();

// `clgraph bench gemm`: own tiled kernel vs CLBlast, GFLOP/s and share of the
// measured peak. Options: --m --n --k --batch --dtype f32|f64 --repeat N
// --device SEL --json; argv[0] is the command name, as for main. Returns
// the process exit code.
int bench_gemm_main(int argc, char** argv);

}  // namespace clg
