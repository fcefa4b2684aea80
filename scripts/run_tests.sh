#!/usr/bin/env bash
# Quick start, tests: set everything up, then run the test suite.
# Usage: scripts/run_tests.sh [--long] [ctest arguments...]
#   (default)  every test but the exhaustive sweeps (ctest -LE long)
#   --long     every test, the sweeps (label long) included
# Other arguments go to ctest (e.g. -R conv, -L long, -j 1). At the end the
# slowest tests are listed, so that one growing slow shows in every log.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD_DIR="${CLGRAPH_BUILD_DIR:-build}"
SELECT=(-LE long)
ARGS=()
for a in "$@"; do
  if [ "$a" = "--long" ]; then SELECT=(); else ARGS+=("$a"); fi
done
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
# ctest's output passes through as it comes; the slowest entries (from its
# result lines, " 3/24 Test  #3: test_cli ....   Passed  156.12 sec") are
# listed just before its summary ("100% tests passed, 0 tests failed out
# of 24"), which stays where CI reads it. The exit status is ctest's.
set +e
ctest --output-on-failure -j "$(nproc)" "${SELECT[@]}" "${ARGS[@]}" 2>&1 | awk -v top=8 '
  function slowest(   i) {
    if (listed || n == 0) return
    listed = 1
    print "Slowest tests:"
    for (i = 1; i <= n; ++i) printf "%10.2f sec  %s\n", secs[i], names[i]
    print ""
  }
  /^ *[0-9]+\/[0-9]+ +Test +#[0-9]+: / && $NF == "sec" {
    name = $0; sub(/^.*Test +#[0-9]+: /, "", name); sub(/ .*/, "", name)
    t = $(NF - 1) + 0
    # Kept longest first: a free slot at the end while there is one, then
    # moved up past the shorter ones.
    if (n < top) secs[++n] = -1
    if (t > secs[n]) {
      for (i = n; i > 1 && secs[i - 1] < t; --i) { secs[i] = secs[i - 1]; names[i] = names[i - 1] }
      secs[i] = t; names[i] = name
    }
  }
  /^[0-9]+% tests passed/ { slowest() }
  { print; fflush() }
  END { slowest() }'
status=${PIPESTATUS[0]}
exit "$status"
