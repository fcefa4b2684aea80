#!/usr/bin/env bash
# The benchmarks behind docs/performance.md, one after the other in one
# run (absolute times drift on shared machines: compare within a run).
set -euo pipefail
cd "$(dirname "$0")/.."
B=build/clgraph
echo "== peak";   $B bench peak
echo "== gemm 1024^3";  $B bench gemm --m 1024 --n 1024 --k 1024 --repeat 10
echo "== gemm 64x5120x576";  $B bench gemm --m 64 --n 5120 --k 576 --repeat 10
echo "== conv 64ch 64x80";  $B bench conv --n 4 --c 64 --k 64 --h 64 --w 80 --kernel 3 --stride 1 --repeat 10
echo "== conv 128ch 32x40"; $B bench conv --n 4 --c 128 --k 128 --h 32 --w 40 --kernel 3 --stride 1 --repeat 10
echo "== losses"; $B bench losses --repeat 5
echo "== cold start (64x96 training step, empty kernel caches)"; bench/cold_start.sh $B
if /usr/bin/python3 -c "import torch" 2>/dev/null; then
  echo "== conv vs PyTorch"; /usr/bin/python3 bench/conv_vs_torch.py --clgraph $B --repeat 5
fi
