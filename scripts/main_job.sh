#!/usr/bin/env bash
# Quick start, main job: set everything up, then a short MonoIndoor++ training
# run on the embedded synthetic room (a few minutes on 2 cores). It prints the
# depth and pose metrics before and after training and writes
# runs/quickstart/depth.png (input frame | predicted disparity), loss.png,
# log.jsonl and checkpoint.safetensors. Extra arguments go to clgraph train.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh build
exec build/clgraph train --height 64 --width 96 --batch 2 --steps 60 --lr 3e-4 --synthetic-frames 24 \
  --out runs/quickstart "$@"
