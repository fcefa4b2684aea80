#!/usr/bin/env bash
# Quick start, tests: set everything up, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR="${CLGRAPH_BUILD_DIR:-build}"
scripts/setup.sh "$BUILD_DIR"
# Kernel binaries are cached per checkout so that a run never trusts a cache
# another build wrote; the cache itself is exercised by the runtime tests.
export CLGRAPH_CACHE_DIR="${CLGRAPH_CACHE_DIR:-$PWD/$BUILD_DIR/kernel-cache}"
# Under the sanitizers, programs come from our binary cache (off by default
# on PoCL): PoCL's path that generates kernels lazily at their first launch
# leaks about 1.8 MB of its own allocations per process and twice crashed
# LeakSanitizer's tracer, so only the binary path is clean enough to check
# our own code. (No suppressions: a kernel we forget to release also shows
# as a leak inside PoCL.)
if [ "${CLGRAPH_SANITIZE:-0}" = "1" ]; then export CLGRAPH_DISK_CACHE="${CLGRAPH_DISK_CACHE:-1}"; fi
cd "$BUILD_DIR"
ctest --output-on-failure -j "$(nproc)" "$@"
