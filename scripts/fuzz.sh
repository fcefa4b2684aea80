#!/usr/bin/env bash
# Builds the libFuzzer targets of fuzz/ (clang-16, ASan + UBSan, build dir
# build-fuzz) and runs one, or each in turn, under nice -n 19.
#   scripts/fuzz.sh [target|all|build|list] [seconds per target, default 600]
# Each target's corpus grows in build-fuzz/corpus/<target>, starting from
# tests/fuzz_regressions/<target>/ (the seeds and every input that ever
# found a fault); an input that crashes, hangs, leaks or breaks UBSan is
# written to build-fuzz/findings/<target>/ and the run stops with its trace
# in build-fuzz/logs/<target>.log. Copy such an input into
# tests/fuzz_regressions/<target>/ once it is fixed: test_fuzz_regressions
# then runs it in the default suite. Needs clang-16, libfuzzer-16-dev and
# libclang-rt-16-dev (scripts/setup.sh --fuzz).
set -euo pipefail
cd "$(dirname "$0")/.."

TARGETS=(safetensors npy config intrinsics dvmvs tum euroc index_files image)
BUILD="${CLGRAPH_FUZZ_BUILD:-build-fuzz}"
CXX_FUZZ="${CLGRAPH_FUZZ_CXX:-clang++-16}"
JOBS="${CLGRAPH_FUZZ_JOBS:-2}"
what="${1:-all}"
seconds="${2:-600}"

if [ "$what" = list ]; then
  printf '%s\n' "${TARGETS[@]}"
  exit 0
fi
if ! command -v "$CXX_FUZZ" >/dev/null; then
  echo "fuzz.sh: $CXX_FUZZ not found; install the fuzzing packages with scripts/setup.sh --fuzz" >&2
  exit 1
fi

# -O1 keeps the asserts (no NDEBUG) and ASan's traces readable.
cmake -S . -B "$BUILD" -G Ninja -DCMAKE_CXX_COMPILER="$CXX_FUZZ" -DCLGRAPH_FUZZ=ON -DCMAKE_BUILD_TYPE=Fuzz \
  -DCMAKE_CXX_FLAGS_FUZZ="-O1 -g" >/dev/null
build_targets=()
for t in "${TARGETS[@]}"; do
  if [ "$what" = all ] || [ "$what" = build ] || [ "$what" = "$t" ]; then build_targets+=("fuzz_$t"); fi
done
if [ ${#build_targets[@]} -eq 0 ]; then
  echo "fuzz.sh: unknown target '$what'; targets: ${TARGETS[*]}" >&2
  exit 2
fi
nice -n 19 cmake --build "$BUILD" -j "$JOBS" --target "${build_targets[@]}"
[ "$what" = build ] && exit 0

# The scratch files of each input live in memory where it can; traces name
# functions and lines; OpenCV's decoders keep their complaints about the
# inputs (which are meant to be bad) to themselves.
export TMPDIR="${TMPDIR:-$([ -d /dev/shm ] && echo /dev/shm || echo /tmp)}"
export ASAN_SYMBOLIZER_PATH="${ASAN_SYMBOLIZER_PATH:-$(command -v llvm-symbolizer-16 || echo /usr/lib/llvm-16/bin/llvm-symbolizer)}"
export OPENCV_LOG_LEVEL="${OPENCV_LOG_LEVEL:-SILENT}"
status=0
for t in "${build_targets[@]}"; do
  name="${t#fuzz_}"
  mkdir -p "$BUILD/corpus/$name" "$BUILD/findings/$name" "$BUILD/logs"
  seeds="tests/fuzz_regressions/$name"
  mkdir -p "$seeds"
  echo "fuzz.sh: $name for $seconds s (log: $BUILD/logs/$name.log)"
  # -timeout: one input taking 20 s is a hang; -rss_limit_mb: a run that
  # grows past 2 GiB is a fault (an allocation sized from the input).
  if ! nice -n 19 "$BUILD/fuzz/$t" "$BUILD/corpus/$name" "$seeds" -max_total_time="$seconds" -timeout=20 \
       -rss_limit_mb=2048 -print_final_stats=1 -artifact_prefix="$BUILD/findings/$name/" \
       >"$BUILD/logs/$name.log" 2>&1; then
    echo "fuzz.sh: $name found a fault; see $BUILD/logs/$name.log and $BUILD/findings/$name/" >&2
    status=1
  fi
  grep -E "^stat::number_of_executed_units|^Done|^#[0-9]+.*DONE" "$BUILD/logs/$name.log" | tail -2 || true
done
exit $status
