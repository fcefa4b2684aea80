#include <immintrin.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <thread>
#include <vector>

#include "bench/bench.h"

namespace clg {
namespace {

// 12 chains: FMA latency (4 cycles) times 2 FMA ports plus slack, so that the
// loop is throughput-bound, and few enough to stay in registers on AVX2 too.
constexpr long kIters = 20'000'000;

__attribute__((target("avx512f"))) double chains_avx512(long iters) {
  __m512 a = _mm512_set1_ps(0.999999f), b = _mm512_set1_ps(1e-7f);
  __m512 c0 = _mm512_set1_ps(0.f), c1 = _mm512_set1_ps(1.f), c2 = _mm512_set1_ps(2.f), c3 = _mm512_set1_ps(3.f);
  __m512 c4 = _mm512_set1_ps(4.f), c5 = _mm512_set1_ps(5.f), c6 = _mm512_set1_ps(6.f), c7 = _mm512_set1_ps(7.f);
  __m512 c8 = _mm512_set1_ps(8.f), c9 = _mm512_set1_ps(9.f), c10 = _mm512_set1_ps(10.f), c11 = _mm512_set1_ps(11.f);
  for (long i = 0; i < iters; ++i) {
    c0 = _mm512_fmadd_ps(c0, a, b);
    c1 = _mm512_fmadd_ps(c1, a, b);
    c2 = _mm512_fmadd_ps(c2, a, b);
    c3 = _mm512_fmadd_ps(c3, a, b);
    c4 = _mm512_fmadd_ps(c4, a, b);
    c5 = _mm512_fmadd_ps(c5, a, b);
    c6 = _mm512_fmadd_ps(c6, a, b);
    c7 = _mm512_fmadd_ps(c7, a, b);
    c8 = _mm512_fmadd_ps(c8, a, b);
    c9 = _mm512_fmadd_ps(c9, a, b);
    c10 = _mm512_fmadd_ps(c10, a, b);
    c11 = _mm512_fmadd_ps(c11, a, b);
  }
  __m512 s = _mm512_add_ps(_mm512_add_ps(_mm512_add_ps(c0, c1), _mm512_add_ps(c2, c3)),
                           _mm512_add_ps(_mm512_add_ps(c4, c5), _mm512_add_ps(c6, c7)));
  s = _mm512_add_ps(s, _mm512_add_ps(_mm512_add_ps(c8, c9), _mm512_add_ps(c10, c11)));
  alignas(64) float out[16];
  _mm512_store_ps(out, s);
  // The result feeds the return value so that the chains cannot be elided.
  return static_cast<double>(out[0]) * 0.0 + 12.0 * 16 * 2;
}

__attribute__((target("avx2,fma"))) double chains_avx2(long iters) {
  __m256 a = _mm256_set1_ps(0.999999f), b = _mm256_set1_ps(1e-7f);
  __m256 c[12];
  for (int j = 0; j < 12; ++j) c[j] = _mm256_set1_ps(static_cast<float>(j));
  for (long i = 0; i < iters; ++i) {
    c[0] = _mm256_fmadd_ps(c[0], a, b);
    c[1] = _mm256_fmadd_ps(c[1], a, b);
    c[2] = _mm256_fmadd_ps(c[2], a, b);
    c[3] = _mm256_fmadd_ps(c[3], a, b);
    c[4] = _mm256_fmadd_ps(c[4], a, b);
    c[5] = _mm256_fmadd_ps(c[5], a, b);
    c[6] = _mm256_fmadd_ps(c[6], a, b);
    c[7] = _mm256_fmadd_ps(c[7], a, b);
    c[8] = _mm256_fmadd_ps(c[8], a, b);
    c[9] = _mm256_fmadd_ps(c[9], a, b);
    c[10] = _mm256_fmadd_ps(c[10], a, b);
    c[11] = _mm256_fmadd_ps(c[11], a, b);
  }
  __m256 s = c[0];
  for (int j = 1; j < 12; ++j) s = _mm256_add_ps(s, c[j]);
  alignas(32) float out[8];
  _mm256_store_ps(out, s);
  return static_cast<double>(out[0]) * 0.0 + 12.0 * 8 * 2;
}

double chains_scalar(long iters) {
  float c[12];
  for (int j = 0; j < 12; ++j) c[j] = static_cast<float>(j);
  const float a = 0.999999f, b = 1e-7f;
  for (long i = 0; i < iters; ++i)
    for (int j = 0; j < 12; ++j) c[j] = c[j] * a + b;
  float s = 0;
  for (float v : c) s += v;
  return static_cast<double>(s) * 0.0 + 12.0 * 2;
}

enum class Isa { Avx512, Avx2, Scalar };

Isa host_isa() {
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f")) return Isa::Avx512;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return Isa::Avx2;
  return Isa::Scalar;
}

double run_chains(Isa isa, long iters) {
  switch (isa) {
    case Isa::Avx512: return chains_avx512(iters);
    case Isa::Avx2: return chains_avx2(iters);
    default: return chains_scalar(iters);
  }
}

}  // namespace

const char* fp32_peak_isa() {
  switch (host_isa()) {
    case Isa::Avx512: return "avx512f";
    case Isa::Avx2: return "avx2+fma";
    default: return "scalar";
  }
}

double measure_fp32_peak_gflops(int threads) {
  if (threads <= 0) threads = static_cast<int>(std::max(1u, std::thread::hardware_concurrency()));
  const Isa isa = host_isa();
  const long iters = isa == Isa::Scalar ? kIters / 8 : kIters;
  double best = 0;
  // Best of three: the first pass also absorbs frequency ramp-up.
  for (int pass = 0; pass < 3; ++pass) {
    std::atomic<int> ready{0};
    std::atomic<bool> go{false};
    std::vector<double> flops_per_iter(static_cast<size_t>(threads));
    std::vector<std::thread> pool;
    for (int t = 0; t < threads; ++t) {
      pool.emplace_back([&, t] {
        ready.fetch_add(1);
        while (!go.load(std::memory_order_acquire)) std::this_thread::yield();
        flops_per_iter[static_cast<size_t>(t)] = run_chains(isa, iters);
      });
    }
    while (ready.load() < threads) std::this_thread::yield();
    auto t0 = std::chrono::steady_clock::now();
    go.store(true, std::memory_order_release);
    for (auto& th : pool) th.join();
    double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    double flops = 0;
    for (double f : flops_per_iter) flops += f * static_cast<double>(iters);
    best = std::max(best, flops / secs * 1e-9);
  }
  return best;
}

}  // namespace clg
