#!/usr/bin/env bash
# Cold start of the training graph: one training step at 64x96 with both
# kernel caches (PoCL's and clgraph's) empty, as a first run on a fresh
# machine finds them. Prints when the first step ended, the whole command's
# wall and CPU time, and a timeline from the files PoCL leaves in its cache:
# when the program builds (program.bc) and the kernels' code generations
# (one .so each, at a kernel's first launch) ran, in seconds from the start.
#
#   bench/cold_start.sh [CLGRAPH_BINARY] [extra train options...]
#
# Alternate two builds (a worktree of the base commit and this one) for an
# A/B on a shared machine: the machine's speed drifts by 30% or more within
# minutes. Environment variables pass through (CLGRAPH_BUILD_HELPER=0 runs
# everything in one process).
set -euo pipefail
bin=${1:-build/clgraph}
shift || true
dir=$(mktemp -d /tmp/clgraph_cold.XXXXXX)
trap 'rm -rf "$dir"' EXIT
start=$(date +%s.%N)
# Each log line with its time from the start: the first step's line is the
# cold start proper (the end-of-training checkpoint follows it).
stamp() {
  while IFS= read -r line; do
    printf '%s %s\n' "$(date +%s.%N)" "$line"
  done
}
if ! { /usr/bin/time -f "%e %U %S" -o "$dir/time" env POCL_CACHE_DIR="$dir/pocl" CLGRAPH_CACHE_DIR="$dir/clgraph" \
    "$bin" train --steps 1 --no-eval --height 64 --width 96 --batch 2 --out "$dir/out" "$@" 2>&1; } |
    stamp > "$dir/log"; then
  cat "$dir/log" >&2
  exit 1
fi
first_step=$(awk -v s="$start" '$2 == "step" {printf "%.1f", $1 - s; exit}' "$dir/log")
read -r wall user sys < "$dir/time"
span() {  # first-last modification time of the matching files, from the start, and their count
  find "$dir/pocl" -name "$1" -printf "%T@\n" | sort -n |
    awk -v s="$start" 'NR == 1 {f = $1} {l = $1; n++} END {if (n) printf "%.1f-%.1f s (%d)", f - s, l - s, n; else print "none"}'
}
echo "first step at ${first_step:-?} s, wall ${wall} s, CPU $(awk -v u="$user" -v s="$sys" 'BEGIN {print u + s}') s;" \
  "program builds $(span program.bc); code generations $(span '*.so');" \
  "$(grep -o 'graph compiled in [0-9.]* s' "$dir/log" || true)"
