#!/usr/bin/env bash
# Quick start, tests: set everything up, then run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR="${CLGRAPH_BUILD_DIR:-build}"
scripts/setup.sh "$BUILD_DIR"
# Kernel binaries are cached per checkout so that a run never trusts a cache
# another build wrote; the cache itself is exercised by the runtime tests.
export CLGRAPH_CACHE_DIR="${CLGRAPH_CACHE_DIR:-$PWD/$BUILD_DIR/kernel-cache}"
cd "$BUILD_DIR"
ctest --output-on-failure -j "$(nproc)" "$@"
