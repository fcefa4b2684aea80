#!/usr/bin/env bash
# Installs every Debian 12 package clgraph needs, then configures and builds.
# Idempotent: packages already present are not reinstalled, and the build is
# incremental. Usage: scripts/setup.sh [build-dir] (default: build)
#        scripts/setup.sh --fuzz   also the fuzzing packages (clang-16 and
#                                  libFuzzer; then scripts/fuzz.sh, docs/fuzzing.md)
set -euo pipefail
cd "$(dirname "$0")/.."

PACKAGES=(
  build-essential cmake ninja-build pkg-config
  ocl-icd-opencl-dev opencl-headers pocl-opencl-icd clinfo
  libclblast-dev clblast-utils
  libeigen3-dev libopencv-dev libgtest-dev nlohmann-json3-dev
  libopenmpi-dev openmpi-bin
  graphviz
  python3 python3-numpy python3-torch python3-torchvision
)

# Optional: only scripts/fuzz.sh needs them.
FUZZ_PACKAGES=(clang-16 libfuzzer-16-dev libclang-rt-16-dev llvm-16)
if [ "${1:-}" = "--fuzz" ]; then
  PACKAGES+=("${FUZZ_PACKAGES[@]}")
  shift
fi

missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

BUILD_DIR="${1:-build}"
BUILD_TYPE="${CLGRAPH_BUILD_TYPE:-Release}"
EXTRA=()
[ "${CLGRAPH_SANITIZE:-0}" = "1" ] && EXTRA+=(-DCLGRAPH_SANITIZE=ON)
cmake -S . -B "$BUILD_DIR" -G Ninja -DCMAKE_BUILD_TYPE="$BUILD_TYPE" "${EXTRA[@]}" >/dev/null
cmake --build "$BUILD_DIR" -j "$(nproc)"
