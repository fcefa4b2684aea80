#pragma once
// Every fuzz target, for the regression test that runs them all over
// tests/fuzz_regressions/<name>/ (and for scripts/fuzz.sh's list).
#include <cstddef>
#include <cstdint>

#define CLGRAPH_FUZZ_TARGETS(X) \
  X(safetensors) X(npy) X(intrinsics) X(dvmvs) X(tum) X(euroc) X(index_files) X(image) X(config)

#define CLGRAPH_FUZZ_DECLARE(name) int clgraph_fuzz_##name(const uint8_t* data, size_t size);
CLGRAPH_FUZZ_TARGETS(CLGRAPH_FUZZ_DECLARE)
#undef CLGRAPH_FUZZ_DECLARE
