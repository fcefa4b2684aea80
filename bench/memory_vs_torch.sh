#!/usr/bin/env bash
# Peak memory of a training run, clgraph against PyTorch: the maximum
# resident set size (/usr/bin/time -v) of
#   clgraph train --steps N --no-eval --height H --width W --batch B [--monodepth2]
# and of tools/torch_reference.py --mode bench-train (the same network,
# losses and Adam, on random frames) at the same size and batch, with two
# threads each, under Debian's torch (/usr/bin/python3) and, where
# /tmp/venv-torch.log says "done", the PyPI torch of /work/venv-torch. Prints
# one line per run and the ratio clgraph / PyTorch. On PoCL the device's
# memory is host memory, so the RSS is the whole of it.
#
#   bench/memory_vs_torch.sh [options]
#     --bin PATH        clgraph binary (default build/clgraph)
#     --batches "4 12"  batch sizes (default "4 12", the paper's is 12)
#     --models "monoindoor monodepth2"  all modules, and every one off
#     --steps N         clgraph steps (default 2)
#     --torch-steps N   PyTorch steps (default 2: Adam's moments exist from
#                       the first update on, so the second step's forward
#                       holds everything a steady-state step does)
#     --height H --width W  (default 256x320)
#     --no-torch        clgraph only
#
# PyTorch steps are slow on the 2-core CPU (256x320 batch 4: 30-80 s a step,
# batch 12 three times that); clgraph's first step generates its kernels'
# code (PoCL's cache keeps it for the next run). A whole run at the
# defaults takes about 25 minutes. Memory, unlike time, does not drift with
# the machine's load, so the runs need no alternation.
set -euo pipefail
bin=build/clgraph
batches="4 12"
models="monoindoor monodepth2"
steps=2
torch_steps=2
height=256
width=320
torch=1
while [ $# -gt 0 ]; do
  case "$1" in
    --bin) bin=$2; shift 2 ;;
    --batches) batches=$2; shift 2 ;;
    --models) models=$2; shift 2 ;;
    --steps) steps=$2; shift 2 ;;
    --torch-steps) torch_steps=$2; shift 2 ;;
    --height) height=$2; shift 2 ;;
    --width) width=$2; shift 2 ;;
    --no-torch) torch=0; shift ;;
    -h|--help) sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
    *) echo "memory_vs_torch.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
  esac
done
for m in $models; do
  case "$m" in
    monoindoor|monodepth2) ;;
    *) echo "memory_vs_torch.sh: unknown model '$m' (monoindoor or monodepth2)" >&2; exit 2 ;;
  esac
done
[ -x "$bin" ] || { echo "memory_vs_torch.sh: no clgraph binary at '$bin' (--bin)" >&2; exit 2; }
here=$(cd "$(dirname "$0")/.." && pwd)
dir=$(mktemp -d /tmp/clgraph_memory.XXXXXX)
trap 'rm -rf "$dir"' EXIT

pythons=()
if [ "$torch" = 1 ]; then
  pythons+=(/usr/bin/python3)
  if [ -x /work/venv-torch/bin/python ] && grep -qx done /tmp/venv-torch.log 2>/dev/null; then
    pythons+=(/work/venv-torch/bin/python)
  fi
fi

# Runs a command under /usr/bin/time -v; prints its peak RSS in MiB, or
# fails with its log.
peak_mib() {
  local log=$1
  shift
  if ! /usr/bin/time -v "$@" > "$log" 2>&1; then
    echo "memory_vs_torch.sh: failed: $*" >&2
    tail -20 "$log" >&2
    return 1
  fi
  awk '/Maximum resident set size/ {printf "%.0f", $NF / 1024}' "$log"
}

printf '%-10s %5s  %-28s %9s  %s\n' model batch run "peak MiB" "clgraph / it"
for b in $batches; do
  for m in $models; do
    flag=()
    [ "$m" = monodepth2 ] && flag=(--monodepth2)
    cg=$(peak_mib "$dir/clgraph.log" env POCL_MAX_PTHREAD_COUNT=2 "$bin" train --steps "$steps" --no-eval \
      --height "$height" --width "$width" --batch "$b" --out "$dir/out" "${flag[@]}")
    printf '%-10s %5s  %-28s %9s\n' "$m" "$b" "clgraph ($steps steps)" "$cg"
    grep -m1 '^device memory:' "$dir/clgraph.log" | sed 's/^/    /'
    for py in "${pythons[@]}"; do
      ver=$("$py" -c 'import torch; print(torch.__version__)')
      t=$(peak_mib "$dir/torch.log" "$py" "$here/tools/torch_reference.py" --mode bench-train --threads 2 \
        --height "$height" --width "$width" --batch "$b" --steps "$torch_steps" "${flag[@]}")
      printf '%-10s %5s  %-28s %9s  %s\n' "$m" "$b" "torch $ver ($torch_steps steps)" "$t" \
        "$(awk -v a="$cg" -v t="$t" 'BEGIN {printf "%.2fx", a / t}')"
    done
  done
done
