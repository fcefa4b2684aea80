#!/usr/bin/env bash
# Quick start, tests: set everything up, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR="${CLGRAPH_BUILD_DIR:-build}"
scripts/setup.sh "$BUILD_DIR"
# Kernel binaries are cached per checkout so that a run never trusts a cache
# another build wrote; the cache itself is exercised by the runtime tests.
export CLGRAPH_CACHE_DIR="${CLGRAPH_CACHE_DIR:-$PWD/$BUILD_DIR/kernel-cache}"
# Under the sanitizers (CLGRAPH_SANITIZE=1), run this once without them
# first: PoCL's kernel compiler (LLVM 15) leaks its own allocations each time
# it compiles, which LeakSanitizer reports (the stacks are all inside
# libpocl and libLLVM); with PoCL's kernel cache warm it compiles nothing.
# No suppressions: a kernel we forget to release also shows as a leak
# inside PoCL.
cd "$BUILD_DIR"
ctest --output-on-failure -j "$(nproc)" "$@"
